"""A commanded trajectory, simulated: the problem setup and the residual-vibration metrics.

``make_problem`` turns a robot, waypoints and a time grid into device arrays once (basis matrices
of the spline at every stage time, the static equilibria at start and target); ``simulate`` is a
pure function of (problem, waypoint increments), so it jits, vmaps over a swarm and differentiates.

References: Cao et al. 2019, section II.C–D and IV.A; flexjax DESIGN §2–5.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from flexjax import _small
from flexjax import trajectory as traj
from flexjax.dynamics import Dynamics, make_dynamics
from flexjax.energy import elastic_energy, static_deflection, vibration_energy
from flexjax.integrate import TABLEAUS, StageDrive, gauss_step, initial_state, stage_times
from flexjax.robot import Robot

_mm = _small.matmul

TRAJECTORY_KINDS = ("spline", "quintic", "cycloid")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Problem:
    """Everything a simulation needs, as device arrays (leaves) and static sizes (meta).

    n joints, N interior waypoints (N = 0 for the point-to-point baselines), S motion steps.
    """

    dynamics: Dynamics
    stiffness: jax.Array  # (n,) K [Nm/rad]
    damping: jax.Array  # (n,) D [Nm s/rad]
    basis_pos: jax.Array  # (S + S_settle, s, N+2) θ at the s stage times = basis_pos @ W
    basis_vel: jax.Array  # (S + S_settle, s, N+2)
    basis_acc: jax.Array  # (S + S_settle, s, N+2)
    base_waypoints: jax.Array  # (N+2, n) [rad]; rows start, interior, target
    start_deflection: jax.Array  # (n,) static δ at the start [rad]
    target_deflection: jax.Array  # (n,) static δ* at the target [rad]
    step: float = dataclasses.field(metadata=dict(static=True))  # h [s]
    n_steps: int = dataclasses.field(metadata=dict(static=True))  # S
    n_settle: int = dataclasses.field(metadata=dict(static=True))  # steps after T
    newton_iterations: int = dataclasses.field(metadata=dict(static=True))
    duration: float = dataclasses.field(metadata=dict(static=True))  # arrival [s]: T (+ shaper)

    @property
    def stages(self) -> int:
        """s, the integrator's stage count (2: GL2, order 4; 3: GL3, order 6; 4: GL4, order 8)."""
        return self.basis_pos.shape[1]

    @property
    def n_joints(self) -> int:
        """n, the number of elastic joints."""
        return self.base_waypoints.shape[1]

    @property
    def n_waypoints(self) -> int:
        """N, the interior waypoints (0 for the quintic and the cycloid)."""
        return self.base_waypoints.shape[0] - 2

    @property
    def target(self) -> jax.Array:
        """(n,) the target waypoint B [rad]."""
        return self.base_waypoints[-1]


def make_problem(
    robot: Robot,
    waypoints,
    duration: float,
    dt: float = 0.002,
    settle: float = 1.0,
    kind: str = "spline",
    newton_iterations: int = 2,
    dtype=None,
    backend: str = "chain",
    stiffness=None,
    shaper=None,
    integrator: str = "gl2",
) -> Problem:
    """Sets up the simulation of one commanded trajectory.

    Args:
      robot: the arm.
      waypoints: (N+2, n) [rad] start, interior waypoints, target (for ``quintic``/``cycloid``
        only the first and last rows are used).
      duration: T [s]; the step is T / round(T / dt) so that a step ends exactly at T.
      settle: window after T [s] over which the peak residual torque and tip amplitude are taken.
      kind: ``spline`` (paper IV.A), ``quintic`` or ``cycloid`` (baselines, DESIGN §4).
      newton_iterations: simplified-Newton iterations per step (static; the stage Jacobian is
        frozen at the step's start).
      dtype: float dtype of the device arrays (default: JAX's default float).
      backend: dynamics backend, ``chain`` (flexjax's serial-chain kernel) or ``mjx``.
      stiffness: (n,) override of the robot's K [Nm/rad].
      shaper: optional input shaper ``(times (m,) [s], amplitudes (m,))``, times[0] = 0,
        amplitudes summing to 1, the same for every joint: the command becomes
        θ_s(t) = Σ_i A_i θ(t − t_i), which arrives at T + times[-1]; the simulation then runs to
        that arrival (``duration`` of the Problem) and the energies are taken there.
      integrator: ``gl2`` (2-stage Gauss–Legendre, order 4: the paper's), ``gl3`` (3 stages,
        order 6: 1.5× the work per step, for longer steps at the same accuracy) or ``gl4``
        (4 stages, order 8: 2× the work of ``gl2``). With ``gl3`` and ``gl4`` an unshaped
        spline's step count is rounded to a multiple of its N+1 intervals, so that every step
        ends on a knot.
    """
    if kind not in TRAJECTORY_KINDS:
        raise ValueError(f"trajectory kind must be one of {TRAJECTORY_KINDS}, got {kind!r}")
    if integrator not in TABLEAUS:
        raise ValueError(f"integrator must be one of {tuple(TABLEAUS)}, got {integrator!r}")
    tableau = TABLEAUS[integrator]
    dtype = dtype or jnp.zeros(()).dtype
    w = np.asarray(waypoints, dtype=np.float64)
    _check_problem_args(robot, w, duration, dt, settle, newton_iterations, dtype, stiffness)
    if shaper is None:
        delays, weights = np.zeros(1), np.ones(1)
    else:
        delays, weights = (np.asarray(a, dtype=np.float64).reshape(-1) for a in shaper)
        if (delays.shape != weights.shape or delays[0] != 0 or np.any(np.diff(delays) < 0)
                or abs(weights.sum() - 1.0) > 1e-12):
            raise ValueError("shaper: times must start at 0 and increase, amplitudes sum to 1")
    arrival = float(duration) + float(delays[-1])
    n_steps = max(1, int(round(arrival / dt)))
    if tableau.b.size > 2 and kind == "spline" and shaper is None:
        # Steps end on the spline's knots: its third derivative jumps there, and a jump inside a
        # step caps the global order at 2. Measured on paper_a (8 swarm lanes, against Radau
        # rtol 1e-11): GL3 at 4 ms is within 5.2e-4 unaligned and 2.7e-5 aligned.
        knots = w.shape[0] - 1  # spline intervals
        n_steps = knots * max(1, int(round(arrival / (knots * dt))))
    h = arrival / n_steps
    n_settle = int(round(settle / h))
    times = stage_times(0.0, h, n_steps + n_settle, tableau).reshape(-1)
    parts = [_basis(kind, times - d, duration, w.shape[0] - 2) for d in delays]
    basis = traj.Basis(*(sum(a * getattr(b, f) for a, b in zip(weights, parts))
                         for f in ("pos", "vel", "acc")))
    shape = (n_steps + n_settle, tableau.b.size, w.shape[0])
    dyn = make_dynamics(robot, backend, dtype)
    k = jnp.asarray(robot.stiffness if stiffness is None else stiffness, dtype)
    as_ = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    start, target = as_(w[0]), as_(w[-1])
    return Problem(
        dynamics=dyn,
        stiffness=k,
        damping=as_(robot.damping),
        basis_pos=as_(basis.pos.reshape(shape)),
        basis_vel=as_(basis.vel.reshape(shape)),
        basis_acc=as_(basis.acc.reshape(shape)),
        base_waypoints=as_(w),
        start_deflection=_static_deflection(dyn, k, start),
        target_deflection=_static_deflection(dyn, k, target),
        step=float(h),
        n_steps=n_steps,
        n_settle=n_settle,
        newton_iterations=int(newton_iterations),
        duration=arrival,
    )


def _check_problem_args(robot, w, duration, dt, settle, newton_iterations, dtype, stiffness):
    """A ValueError naming the argument of `make_problem` that cannot give a simulation (each
    of these once ran: a step longer than the move was clamped to one step, a negative settle
    window ended the scan before T, both with ok = True)."""
    from flexjax.errors import check_number as number
    from flexjax.io.config import MAX_STEPS

    n = robot.n_joints
    if w.ndim != 2 or w.shape[0] < 2 or w.shape[1] != n:
        raise ValueError(f"waypoints: need shape (N+2, {n}) (start, N interior waypoints, target; "
                         f"one column per joint of the robot), got {w.shape}")
    if not np.all(np.isfinite(w)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(w))[0])
        raise ValueError(f"waypoints: must be finite joint angles [rad], got {w[bad]} at row "
                         f"{bad[0]}, joint {bad[1]}")

    t = number("duration", duration, lambda x: x > 0, "> 0 [s]")
    number("dt", dt, lambda x: 0 < x <= t, f"in (0, duration = {t:g}] [s]")
    number("settle", settle, lambda x: x >= 0, ">= 0 [s]")
    if (t + float(settle)) / float(dt) > MAX_STEPS:
        raise ValueError(f"dt: (duration + settle) / dt = {(t + float(settle)) / float(dt):.3g} "
                         f"steps; at most {MAX_STEPS}")
    if isinstance(newton_iterations, bool) or not isinstance(newton_iterations, (int, np.integer)) \
            or newton_iterations < 1:
        raise ValueError(f"newton_iterations: must be an integer >= 1, got {newton_iterations!r}")
    if jnp.dtype(dtype) not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64)):
        raise ValueError(f"dtype: must be float32 or float64, got {jnp.dtype(dtype).name}")
    if stiffness is not None:
        k = np.asarray(stiffness, dtype=np.float64)
        if k.shape != (n,) or not np.all(np.isfinite(k)) or np.any(k <= 0):
            raise ValueError(f"stiffness: must be {n} finite values > 0 [Nm/rad], one per joint, "
                             f"got {np.asarray(stiffness).tolist()}")


def _basis(kind: str, times: np.ndarray, duration: float, n_waypoints: int) -> traj.Basis:
    """Basis over all N+2 waypoint rows; the point-to-point baselines use only the first and
    last, so every kind shares one array layout (and one compiled simulation)."""
    if kind == "spline":
        return traj.spline_basis(times, duration, n_waypoints)
    ptp = traj.quintic_basis(times, duration) if kind == "quintic" else traj.cycloid_basis(
        times, duration
    )

    def embed(b):
        out = np.zeros((b.shape[0], n_waypoints + 2))
        out[:, 0], out[:, -1] = b[:, 0], b[:, 1]
        return out

    return traj.Basis(embed(ptp.pos), embed(ptp.vel), embed(ptp.acc))


_LOOP_EMITTERS = {"xla_cpu_use_fusion_emitters": False}
# LLVM's -O0 for the one-shot programs: they run once or a few times for tens of ms, so the
# optimiser's passes cost more than they save.
_ONE_SHOT_LEVEL = {"xla_backend_optimization_level": 0}
# LLVM's -O1 for the programs around the CPU kernel: -O0 would change CP-PSO's swarm (XLA's
# arithmetic rounds differently there) and slow each iteration by 40%; -O1 does neither.
_KERNEL_HOST_LEVEL = {"xla_backend_optimization_level": 1}


@functools.cache
def _loop_emitters_available() -> bool:
    """Whether JAX runs on a CPU whose XLA has the fusion-emitter switch (XLA of jax 0.11
    removed it and rejects the option: "No such compile option"); probed once a process."""
    if jax.default_backend() != "cpu":
        return False
    try:
        jax.jit(lambda x: x + 1, compiler_options=_LOOP_EMITTERS).lower(1.0).compile()
    except Exception as err:  # noqa: BLE001 - XLA's error type differs between releases
        if "compile option" in str(err):
            return False
        raise
    return True


def _cpu_options(level: dict) -> dict | None:
    """On a CPU, ``level`` (the back end's optimisation level) and, where XLA has them
    (jax < 0.11), its loop emitters; elsewhere None (the GPU programs keep XLA's defaults)."""
    if jax.default_backend() != "cpu":
        return None
    return {**level, **(_LOOP_EMITTERS if _loop_emitters_available() else {})}


def one_shot_options() -> dict | None:
    """XLA options of :func:`one_shot_jit` here: on a CPU, the back end at ``-O0`` and, where
    XLA has them (jax < 0.11), its loop emitters; elsewhere none."""
    return _cpu_options(_ONE_SHOT_LEVEL)


def one_shot_jit(fn, **jit_kw):
    """``jax.jit(fn)`` for a program that a command runs once or a few times (an evaluation,
    not the optimiser's loop), compiled on a CPU for a short compile (:func:`one_shot_options`):
    XLA's loop emitters instead of its fusion emitters (``xla_cpu_use_fusion_emitters =
    False``: experiment A's recorded simulation 3.8 → 2.6 s, the static deflection 2.8 → 1.9 s)
    and LLVM at ``-O0`` (``xla_backend_optimization_level = 0``: fast_a's recorded
    simulations 1.6× less compile again, on jax 0.10 and 0.12, for 20 ms more run each; results
    equal to 1e-12). The backend is read at the first call."""
    @functools.cache
    def jitted():
        return jax.jit(fn, compiler_options=one_shot_options(), **jit_kw)

    return lambda *args, **kwargs: jitted()(*args, **kwargs)


def kernel_host_options() -> dict | None:
    """XLA options, on a CPU, of a program whose simulations run in the CPU kernel (an FFI call,
    :mod:`flexjax.cpu_kernel`), so that XLA compiles only the light work around them (CP-PSO's
    update, the penalties, the energies at arrival): the back end at ``-O1`` and, where XLA has
    them (jax < 0.11), the loop emitters; elsewhere none. Experiment A's CP-PSO program
    (fast_a) compiles in 1.7 s instead of 3.4 s with jax 0.10 and iterates as fast: a cold
    ``flexjax optimize`` 1.11–1.12× faster (``benchmarks/bench_one_shot.py --without kernel_host``),
    1.01× with jax 0.12 (-O1 alone). The swarm is the same in float32; in float64 the loop
    emitters round differently, and best-fitness histories agree to 1e-9 relative."""
    return _cpu_options(_KERNEL_HOST_LEVEL)


_static_deflection = one_shot_jit(static_deflection, static_argnames="iterations")


#: A step whose Newton force residual exceeds this fraction of max(K)·1 rad counts as diverged.
NEWTON_TOLERANCE_REL = 1e-3

# Time steps per iteration of the scan's loop, read at trace time. Unrolling lets XLA fuse
# across consecutive steps and pays the loop's per-iteration cost once per SCAN_UNROLL steps,
# for a longer program to compile. On the 2-core CPU 4 and 16 were slower (0.56× and 0.31× at
# batch 1, benchmarks/scan_unroll_cpu.json), so 1 it is; bench_newton_solver.py's variants
# (SOLVER:DOTS:UNROLL) measure it on other devices.
SCAN_UNROLL = 1


def newton_tolerance(problem: Problem) -> jax.Array:
    """Largest acceptable Newton force residual [Nm] (a divergence detector, not an accuracy
    target: converged steps sit orders of magnitude below it)."""
    return NEWTON_TOLERANCE_REL * jnp.max(problem.stiffness)


class Metrics(NamedTuple):
    """What a simulated trajectory leaves behind. Scalars (or batched leading axes)."""

    residual_elastic_energy: jax.Array  # V_d = ½ δ(T)ᵀ K δ(T) [J], paper eq. 12
    residual_vibration_energy: jax.Array  # E_vib at T [J], DESIGN §5
    peak_residual_torque: jax.Array  # max_t∈[T, T+settle], j |K_j (δ_j − δ*_j)| [Nm]
    tip_amplitude: jax.Array  # max_t∈[T, T+settle] |p_tip(q) − p_tip(q*)| [m]
    newton_residual: jax.Array  # max over steps of the force residual before the last Newton
    #   correction [Nm]: an upper bound on the residual left (with one iteration it is that of
    #   the predictor)
    ok: jax.Array  # bool: every quantity finite and Newton converged (residual ≤ tolerance)


class Rollout(NamedTuple):
    """Time series of one simulation (``record=True``), sampled at every step end."""

    time: jax.Array  # (S + S_settle + 1,) [s]
    deflection: jax.Array  # (S + S_settle + 1, n) δ [rad]
    deflection_rate: jax.Array  # (S + S_settle + 1, n) δ̇ [rad/s]


#: Metrics fields taken at arrival T: they do not depend on the settle window.
AT_ARRIVAL = ("residual_elastic_energy", "residual_vibration_energy")


def motion_only(problem: Problem) -> Problem:
    """``problem`` without its settle window (n_settle = 0): the same state and energies at T
    for fewer steps (a third fewer for a 2-s move with the default 1-s window). Peak residual
    torque and tip amplitude, taken over the window, are then zero: use it only for the
    ``AT_ARRIVAL`` fields. Traceable (static slicing), so it works under vmap over problems."""
    if problem.n_settle == 0:
        return problem
    s = problem.n_steps
    return dataclasses.replace(
        problem, basis_pos=problem.basis_pos[:s], basis_vel=problem.basis_vel[:s],
        basis_acc=problem.basis_acc[:s], n_settle=0)


def waypoints(problem: Problem, increments: jax.Array) -> jax.Array:
    """(N+2, n) waypoints: the base ones with increments (N, n) [rad] added to the interior."""
    if problem.n_waypoints == 0:
        return problem.base_waypoints
    return traj.waypoints_from_increments(problem.base_waypoints, increments)


def _scan(problem: Problem, w: jax.Array, record: bool, tip: bool, remat: bool = False):
    """One scan over the motion and the settle window (the basis rows after T hold the target).

    Carries the state at T (for the energies) and the running peaks over the settle window.
    """
    dyn = problem.dynamics
    state0 = initial_state(dyn, problem.start_deflection, w[0], problem.stages)
    target = w[-1]
    static = problem.target_deflection
    tip_star = dyn.tip_position(target - static)
    n_motion = problem.n_steps
    zero = jnp.zeros((), target.dtype)

    def peaks(state):
        torque = jnp.max(jnp.abs(problem.stiffness * (state.deflection - static)))
        amp = (jnp.linalg.norm(dyn.tip_position(target - state.deflection) - tip_star)
               if tip else zero)
        return torque, amp

    def body(carry, rows):
        state, at_T, torque_max, tip_max, res_max = carry
        index, bp, bv, ba = rows
        drive = StageDrive(_mm(bp, w), _mm(bv, w), _mm(ba, w))
        state, res = gauss_step(
            dyn, problem.stiffness, problem.damping, problem.step, state, drive,
            problem.newton_iterations,
        )
        arrived = index + 1 == n_motion
        at_T = jax.tree_util.tree_map(lambda new, old: jnp.where(arrived, new, old), state, at_T)
        torque, amp = peaks(state)
        settling = index + 1 >= n_motion
        carry = (
            state,
            at_T,
            jnp.where(settling, jnp.maximum(torque_max, torque), torque_max),
            jnp.where(settling, jnp.maximum(tip_max, amp), tip_max),
            jnp.maximum(res_max, res),
        )
        out = (state.deflection, state.deflection_rate) if record else None
        return carry, out

    n_total = problem.basis_pos.shape[0]
    rows = (jnp.arange(n_total), problem.basis_pos, problem.basis_vel, problem.basis_acc)
    if remat:
        # Reverse mode keeps only each step's carry and recomputes the step's internals: the
        # backward pass then needs O(steps × state) memory instead of O(steps × intermediates).
        body = jax.checkpoint(body)
    return jax.lax.scan(body, (state0, state0, zero, zero, zero), rows, unroll=SCAN_UNROLL)


def metrics_at_arrival(problem: Problem, target, deflection, deflection_rate, torque_max,
                       tip_max, newton_residual) -> Metrics:
    """``Metrics`` of one simulation from its state at T (δ (n,) [rad], δ̇ (n,) [rad/s]) and
    the running maxima over the steps (torque_max () [Nm], tip_max () [m], newton_residual ()
    [Nm]), at ``target`` (n,) [rad]; ``ok`` is every value finite and the Newton residual within
    tolerance. V_d is eq. (12)."""
    k = problem.stiffness
    v_d = elastic_energy(k, deflection)
    e_vib = vibration_energy(problem.dynamics, k, target, deflection, deflection_rate,
                             problem.target_deflection)
    values = (v_d, e_vib, torque_max, tip_max, newton_residual)
    finite = jnp.all(jnp.stack([jnp.isfinite(x) for x in values]))
    ok = finite & (newton_residual <= newton_tolerance(problem))
    return Metrics(v_d, e_vib, torque_max, tip_max, newton_residual, ok)


def simulate(problem: Problem, increments: jax.Array, record: bool = False, tip: bool = True,
             remat: bool = False):
    """Simulates the trajectory with waypoint increments (N, n) [rad] from rest at the start.

    Args:
      record: also return the time series (static).
      tip: compute the tip amplitude (static; the optimiser's fitness does not need it).
      remat: rematerialise each step in reverse mode (static): bounded memory for ``jax.grad``
        through long horizons at the cost of one more forward evaluation per step.

    Returns:
      ``Metrics`` (and a ``Rollout`` when ``record``).
    """
    w = waypoints(problem, increments)
    target = w[-1]
    (_, state_T, torque_max, tip_max, newton_residual), rec = _scan(
        problem, w, record, tip, remat
    )
    d_T, v_T = state_T.deflection, state_T.deflection_rate
    metrics = metrics_at_arrival(problem, target, d_T, v_T, torque_max, tip_max, newton_residual)
    if not record:
        return metrics
    h = problem.step
    n_total = problem.n_steps + problem.n_settle
    time = h * jnp.arange(n_total + 1, dtype=d_T.dtype)
    d0 = problem.start_deflection[None, :]
    rollout = Rollout(
        time,
        jnp.concatenate([d0, rec[0]]),
        jnp.concatenate([jnp.zeros_like(d0), rec[1]]),
    )
    return metrics, rollout


def commanded(kind: str, waypoints_, duration: float, times) -> tuple[np.ndarray, ...]:
    """θ, θ̇, θ̈ (len(times), n) [rad, rad/s, rad/s²] of a trajectory kind at times [s] (numpy)."""
    w = np.asarray(waypoints_, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    basis = _basis(kind, times, duration, w.shape[0] - 2)
    return tuple(np.asarray(x) for x in traj.evaluate(basis, w))
