"""Peer simulators of paper experiment A's move, for flexjax's CPU benchmarks.

Every peer simulates the same thing as ``flexjax.simulate``: the ``lbr4`` arm (K = [1e4, 1e4, 5e3,
5e3] Nm/rad, no damping) starting at rest in the static equilibrium at A, its motors following the
waypoint spline of experiment A (10 interior waypoints, optionally with increments) for T seconds;
the result is the deflection δ(T), δ̇(T) and from it V_d and E_vib at T. The accuracy target is
V_d and E_vib within ``ACCURACY`` = 0.5 % of a tight-tolerance float64 reference.

Peers (none goes through flexjax's integrator):

* ``tight_reference``: SciPy Radau at rtol 1e-11 / atol 1e-14 of the deflection ODE with M(q) and
  the bias from MuJoCo C (``radau_reference`` of ``tests/test_reference.py``, imported, not
  copied), cached on disk by an exact key (robot, stiffness, waypoints, T, tolerances, versions).
* ``scipy_peer``: the same ODE with SciPy ``Radau`` or ``LSODA`` at a peer's tolerance
  (rtol 1e-8), M and bias from MuJoCo C, the spline evaluated exactly (``SplineDrive``).
* ``MujocoPeer``: MuJoCo C itself on ``export_mjcf(robot)`` (position actuators kp = K, so
  ctrl = θ applies K(θ − q) exactly), RK4; ctrl is held over a step, so θ is sampled at each
  step's midpoint (as ``tests/test_reference.mujoco_replay`` does). Single runs through
  ``mj_step``; batches through ``mujoco.rollout`` with a thread pool, the control sequence
  precomputed and handed over in time chunks (so the state output buffer stays small).
* ``DiffraxPeer``: diffrax ``Kvaerno5`` (ESDIRK, order 5, adaptive PID step control) of the same
  ODE in JAX, M and bias from flexjax's ``make_dynamics(robot).terms`` (the ``chain`` backend,
  itself tested against MuJoCo C), jitted and vmapped over a batch; the spline's knot times are
  given as ``step_ts`` so that no step straddles a jump of θ'''.
* ``RadauObjective``: the CP-PSO objective of experiment A evaluated particle by particle with
  SciPy Radau (what a pyswarms user would write): F = E_vib + K_penalty · #(|Δθ| > 2°).

Energies of every peer come from MuJoCo C (``MujocoArm.energies``: deviation form), so peers
differ only in how they integrate.

References: Cao et al. 2019, eqs. (7), (12), (15), (25); flexjax DESIGN §2–3, §5–6.
"""

from __future__ import annotations

import datetime
import hashlib
import importlib.util
import json
import os
import time
from typing import NamedTuple

import mujoco
import numpy as np
import scipy
from mujoco import rollout as mj_rollout
from scipy.integrate import solve_ivp

import flexjax
from flexjax import trajectory as traj

_HERE = os.path.dirname(os.path.abspath(__file__))
_REFERENCE_MODULE = os.path.join(_HERE, os.pardir, "tests", "test_reference.py")
REFERENCE_CACHE = os.path.join(_HERE, ".reference_cache.json")

# Experiment A (paper IV.A; configs/paper_a.toml, fast_a.toml).
START_DEG = (-48.2, -20.4, 42.8, 66.9)
TARGET_DEG = (-40.7, -33.1, 70.1, 62.5)
N_WAYPOINTS = 10
PAPER_DURATION = 20.0  # [s]
FAST_DURATION = 2.0  # [s]
SEARCH_DEG = 4.0  # paper_a's search box half-width [deg]
MAX_INCREMENT_DEG = 2.0  # paper's joint-increment bound [deg]
PENALTY = 100.0  # K_penalty

ACCURACY = 5e-3  # relative, V_d and E_vib against the tight reference
#: Lanes on which accuracy is checked: the initial trajectory and 7 random swarm lanes. (Two were
#: not enough: GL2 at 4 ms is within 0.41% on lanes 0-1 but 0.64% off on lane 3.)
ACCURACY_LANES = 8
REFERENCE_RTOL = 1e-11
REFERENCE_ATOL = 1e-14  # [rad], [rad/s]; deflections are ~1e-3 rad
PEER_RTOL = 1e-8  # SciPy peers (issue 5)
PEER_ATOL = 1e-12


def _load_reference_module():
    """``tests/test_reference.py`` (MujocoArm, SplineDrive, radau_reference), loaded by path."""
    spec = importlib.util.spec_from_file_location("flexjax_test_reference", _REFERENCE_MODULE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


ref = _load_reference_module()
MujocoArm = ref.MujocoArm
SplineDrive = ref.SplineDrive


# ---------------------------------------------------------------------------------------------
# The task.


def experiment_a():
    """(robot, waypoints (N+2, 4) [rad]) of experiment A: lbr4, A → B, 10 interior waypoints."""
    robot = flexjax.load_robot("lbr4")
    w = flexjax.initial_waypoints(np.deg2rad(START_DEG), np.deg2rad(TARGET_DEG), N_WAYPOINTS)
    return robot, np.asarray(w, dtype=np.float64)


def move_problem(robot, waypoints, dt: float = 0.0125, newton: int = 1,
                 integrator: str = "gl3", dtype=None):
    """``flexjax.make_problem`` of the 20-s move at a step setting, settle 0: what the peers and
    the fitness compute (energies at T). Defaults: the fastest setting meeting ACCURACY."""
    return flexjax.make_problem(robot, waypoints, PAPER_DURATION, dt=dt, settle=0.0,
                                newton_iterations=newton, integrator=integrator, dtype=dtype)


def with_increments(waypoints, increments) -> np.ndarray:
    """Waypoints (N+2, n) with increments (N, n) [rad] added to the interior rows."""
    w = np.array(waypoints, dtype=np.float64)
    w[1:-1] += np.asarray(increments, dtype=np.float64).reshape(w[1:-1].shape)
    return w


def swarm_increments(batch: int, seed: int = 0, search_deg: float = SEARCH_DEG) -> np.ndarray:
    """(batch, N, 4) increments [rad] drawn like a CP-PSO initial swarm (uniform in the search
    box); row 0 is zero (the initial trajectory itself). Accuracy is checked on the first
    ``ACCURACY_LANES`` rows; a row does not depend on ``batch`` (the draws fill rows in order)."""
    rng = np.random.default_rng(seed)
    half = np.deg2rad(search_deg)
    inc = rng.uniform(-half, half, size=(batch, N_WAYPOINTS, len(START_DEG)))
    inc[0] = 0.0
    return inc


class Energies(NamedTuple):
    """Residual energies at T of one simulation."""

    residual_elastic_energy: float  # V_d [J]
    residual_vibration_energy: float  # E_vib [J]


def lane_energies(metrics, lanes: int) -> list[Energies]:
    """The Energies of lanes 0 .. lanes-1 of a batched ``Metrics`` (host or device arrays)."""
    return [Energies(float(metrics.residual_elastic_energy[i]),
                     float(metrics.residual_vibration_energy[i])) for i in range(lanes)]


def relative_error(value: Energies, reference: Energies) -> float:
    """max of the relative errors of V_d and E_vib (the accuracy measure of every benchmark)."""
    return max(
        abs(value.residual_elastic_energy / reference.residual_elastic_energy - 1.0),
        abs(value.residual_vibration_energy / reference.residual_vibration_energy - 1.0),
    )


class _Energetics:
    """Energies at T from (δ(T), δ̇(T)) with MuJoCo C, for every peer alike."""

    def __init__(self, robot):
        self.arm = MujocoArm(robot.mj_model, robot.stiffness, robot.damping)
        self._static: dict[bytes, np.ndarray] = {}

    def static(self, theta) -> np.ndarray:
        theta = np.asarray(theta, dtype=np.float64)
        key = theta.tobytes()
        if key not in self._static:
            self._static[key] = self.arm.static_deflection(theta)
        return self._static[key]

    def __call__(self, target, deflection, deflection_rate) -> Energies:
        v_d, e_vib, _ = self.arm.energies(target, deflection, deflection_rate, self.static(target))
        return Energies(v_d, e_vib)


# ---------------------------------------------------------------------------------------------
# Tight reference (SciPy Radau, rtol 1e-11), cached by an exact key.


def _reference_key(robot, waypoints, duration, rtol, atol) -> str:
    with open(_REFERENCE_MODULE, "rb") as f:
        source = hashlib.sha256(f.read()).hexdigest()
    payload = {
        "robot": robot.name,
        "stiffness": [float(x).hex() for x in robot.stiffness],
        "damping": [float(x).hex() for x in robot.damping],
        "waypoints": [float(x).hex() for x in np.asarray(waypoints, np.float64).ravel()],
        "duration": float(duration).hex(),
        "rtol": rtol,
        "atol": atol,
        "mujoco": mujoco.__version__,
        "scipy": scipy.__version__,
        "reference_source": source,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def tight_reference(robot, waypoints, duration: float, use_cache: bool = True) -> dict:
    """Radau at rtol 1e-11, atol 1e-14 (``tests/test_reference.radau_reference``).

    Returns a dict with ``energies`` (Energies), ``wall_s`` (of the run that produced it),
    ``rhs_evaluations``, ``cached`` (bool) and ``date``. The cache key covers everything the
    result depends on, including the reference module's source.
    """
    key = _reference_key(robot, waypoints, duration, REFERENCE_RTOL, REFERENCE_ATOL)
    cache = {}
    if use_cache and os.path.exists(REFERENCE_CACHE):
        try:
            with open(REFERENCE_CACHE) as f:
                cache = json.load(f)
        except (OSError, ValueError):
            cache = {}
    if use_cache and key in cache:
        c = cache[key]
        return {
            "energies": Energies(c["V_d"], c["E_vib"]),
            "wall_s": c["wall_s"],
            "rhs_evaluations": c["rhs_evaluations"],
            "cached": True,
            "date": c["date"],
        }
    t0 = time.perf_counter()
    r = ref.radau_reference(robot, waypoints, duration, rtol=REFERENCE_RTOL, atol=REFERENCE_ATOL)
    wall = time.perf_counter() - t0
    entry = {
        "V_d": r.residual_elastic_energy,
        "E_vib": r.residual_vibration_energy,
        "wall_s": wall,
        "rhs_evaluations": r.evaluations,
        "duration_s": float(duration),
        "rtol": REFERENCE_RTOL,
        "atol": REFERENCE_ATOL,
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
    }
    if use_cache:
        try:  # re-read: another benchmark may have added entries meanwhile
            with open(REFERENCE_CACHE) as f:
                cache = json.load(f)
        except (OSError, ValueError):
            cache = {}
        cache[key] = entry
        tmp = f"{REFERENCE_CACHE}.{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            json.dump(cache, f, indent=1)
        os.replace(tmp, REFERENCE_CACHE)
    return {
        "energies": Energies(entry["V_d"], entry["E_vib"]),
        "wall_s": wall,
        "rhs_evaluations": r.evaluations,
        "cached": False,
        "date": entry["date"],
    }


# ---------------------------------------------------------------------------------------------
# SciPy (Radau, LSODA) with M and bias from MuJoCo C.


class ScipyResult(NamedTuple):
    energies: Energies
    wall_s: float  # the solve alone (set-up of the spline and equilibria excluded)
    rhs_evaluations: int
    steps: int


def scipy_peer(
    robot,
    waypoints,
    duration: float,
    method: str = "Radau",
    rtol: float = PEER_RTOL,
    atol: float = PEER_ATOL,
    energetics: _Energetics | None = None,
) -> ScipyResult:
    """One simulation by ``scipy.integrate.solve_ivp`` (finite-difference Jacobian, as a user
    would run it): δ̈ = θ̈ − M(q)⁻¹ (K δ + D δ̇ − bias(q, q̇)), q = θ − δ, via ``mj_forward``."""
    energetics = energetics or _Energetics(robot)
    arm = energetics.arm
    drive = SplineDrive(waypoints, duration)
    n = arm.n

    def rhs(t, x):
        theta, theta_vel, theta_acc = drive(t)
        acc = arm.deflection_acceleration(theta, theta_vel, theta_acc, x[:n], x[n:])
        return np.concatenate([x[n:], acc])

    x0 = np.concatenate([energetics.static(drive.start), np.zeros(n)])
    t0 = time.perf_counter()
    sol = solve_ivp(rhs, (0.0, duration), x0, method=method, rtol=rtol, atol=atol)
    wall = time.perf_counter() - t0
    if sol.status != 0:
        raise RuntimeError(f"{method} failed: {sol.message}")
    energies = energetics(drive.target, sol.y[:n, -1], sol.y[n:, -1])
    return ScipyResult(energies, wall, int(sol.nfev), int(sol.t.size - 1))


# ---------------------------------------------------------------------------------------------
# MuJoCo C.


class MujocoPeer:
    """MuJoCo C replaying the exported model (position actuators kp = K), RK4 at ``timestep``.

    Args:
      robot: the arm.
      duration: T [s]; the step is T / round(T / timestep) so that a step ends at T.
      timestep: h [s].
    """

    STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS

    def __init__(self, robot, duration: float, timestep: float,
                 energetics: _Energetics | None = None):
        self.robot = robot
        self.energetics = energetics or _Energetics(robot)
        self.model = mujoco.MjModel.from_xml_string(flexjax.export_mjcf(robot))
        self.model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
        self.n_steps = max(1, int(round(duration / timestep)))
        self.model.opt.timestep = duration / self.n_steps
        self.duration = float(duration)
        self.nu = self.model.nu
        self.nstate = mujoco.mj_stateSize(self.model, self.STATE)
        # θ at each step's midpoint, as a linear map of the waypoints (precomputed once).
        mid = (np.arange(self.n_steps) + 0.5) * self.model.opt.timestep
        self._basis = traj.spline_basis(mid, duration, N_WAYPOINTS).pos  # (S, N+2)
        self._scratch = mujoco.MjData(self.model)

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def controls(self, waypoints_batch) -> np.ndarray:
        """(B, S, nu) ctrl = θ(t_n + h/2) for waypoints (B, N+2, n)."""
        w = np.asarray(waypoints_batch, dtype=np.float64)
        return np.ascontiguousarray(np.einsum("sk,bkj->bsj", self._basis, w))

    def initial_state(self, start) -> np.ndarray:
        """(nstate,) full physics state at rest in the static equilibrium with motors at start."""
        d = self._scratch
        mujoco.mj_resetData(self.model, d)
        d.qpos[:] = np.asarray(start) - self.energetics.static(start)
        d.qvel[:] = 0.0
        x = np.zeros(self.nstate)
        mujoco.mj_getState(self.model, d, x, self.STATE)
        return x

    def energies(self, target, state) -> Energies:
        d = self._scratch
        mujoco.mj_setState(self.model, d, np.asarray(state, dtype=np.float64), self.STATE)
        return self.energetics(target, np.asarray(target) - d.qpos, -d.qvel.copy())

    def run_serial(self, start, ctrl) -> tuple[np.ndarray, float]:
        """One simulation through ``mj_step`` on the calling thread; ctrl (S, nu).

        Returns (final state (nstate,), wall seconds of the stepping loop)."""
        d = mujoco.MjData(self.model)
        mujoco.mj_setState(self.model, d, self.initial_state(start), self.STATE)
        model, step = self.model, mujoco.mj_step
        t0 = time.perf_counter()
        for c in ctrl:
            d.ctrl[:] = c
            step(model, d)
        wall = time.perf_counter() - t0
        x = np.zeros(self.nstate)
        mujoco.mj_getState(model, d, x, self.STATE)
        return x, wall


class MujocoBatch:
    """Batched MuJoCo C rollouts with ``mujoco.rollout`` and a persistent thread pool.

    ``prepare`` splits the control sequence into contiguous time chunks once (not timed);
    ``run`` rolls every chunk out from the last state of the previous one, so the (B, chunk,
    nstate) output buffer is reused and stays small. Use as a context manager (closes the pool).
    """

    def __init__(self, peer: MujocoPeer, nthread: int = 2, chunk_steps: int = 1000):
        self.peer = peer
        self.nthread = nthread
        self.chunk_steps = chunk_steps
        self.pool = mj_rollout.Rollout(nthread=nthread)
        self.datas = [mujoco.MjData(peer.model) for _ in range(max(1, nthread))]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.pool.close()

    def prepare(self, waypoints_batch):
        """(initial states (B, nstate), [ctrl chunks (B, ≤chunk, nu)], output buffers)."""
        w = np.asarray(waypoints_batch, dtype=np.float64)
        ctrl = self.peer.controls(w)
        x0 = np.stack([self.peer.initial_state(wi[0]) for wi in w])
        chunks = [
            np.ascontiguousarray(ctrl[:, s : s + self.chunk_steps])
            for s in range(0, ctrl.shape[1], self.chunk_steps)
        ]
        buffers = {c.shape[1]: np.zeros((w.shape[0], c.shape[1], self.peer.nstate)) for c in chunks}
        return x0, chunks, buffers

    def run(self, prepared) -> np.ndarray:
        """Final states (B, nstate) after the whole control sequence."""
        x, chunks, buffers = prepared
        model = self.peer.model
        for c in chunks:
            out = buffers[c.shape[1]]
            self.pool.rollout(model, self.datas, x, c, state=out)
            x = out[:, -1].copy()
        return x


# ---------------------------------------------------------------------------------------------
# diffrax Kvaerno5.


def spline_coefficient_basis(duration: float, n_waypoints: int = N_WAYPOINTS) -> np.ndarray:
    """(N+1, 6, 3, N+2) P: on knot interval k, θ^(d)(t) = Σ_p u^p (P[k, p, d] @ W), u ∈ [0, 1].

    The spline is a polynomial of degree ≤ 5 on each knot interval, so 6 samples of
    ``spline_basis`` per interval determine it exactly (as ``SplineDrive`` does in numpy)."""
    step = duration / (n_waypoints + 1)
    u = 0.5 - 0.5 * np.cos(np.pi * (np.arange(6) + 0.5) / 6)
    vander = np.vander(u, 6, increasing=True)
    out = []
    for k in range(n_waypoints + 1):
        b = traj.spline_basis((k + u) * step, duration, n_waypoints)
        values = np.stack([b.pos, b.vel, b.acc], axis=1)  # (6 samples, 3, N+2)
        out.append(np.linalg.solve(vander, values.reshape(6, -1)).reshape(6, 3, -1))
    return np.stack(out)


class DiffraxPeer:
    """diffrax ``Kvaerno5`` of the deflection ODE, jitted and vmapped over waypoint batches.

    Args:
      robot, duration: the arm and T [s].
      rtol, atol: PID step-size controller tolerances (also the Newton solver's).
      max_steps: diffrax's step limit (a failure is reported, not hidden: ``throw=False`` and
        the result code is returned).
    """

    def __init__(self, robot, duration: float, rtol: float, atol: float,
                 max_steps: int = 200_000, energetics: _Energetics | None = None):
        import diffrax
        import jax
        import jax.numpy as jnp

        self.robot = robot
        self.duration = float(duration)
        self.energetics = energetics or _Energetics(robot)
        self.rtol, self.atol = rtol, atol
        dyn = flexjax.make_dynamics(robot, "chain", jnp.float64)
        k = jnp.asarray(robot.stiffness, jnp.float64)
        damping = jnp.asarray(robot.damping, jnp.float64)
        n = robot.n_joints
        interval = duration / (N_WAYPOINTS + 1)
        self._basis = jnp.asarray(spline_coefficient_basis(duration))
        knots = interval * np.arange(1, N_WAYPOINTS + 1)
        powers = jnp.arange(6)

        def drive(coef, t):
            idx = jnp.clip(jnp.floor(t / interval).astype(jnp.int32), 0, N_WAYPOINTS)
            u = t / interval - idx
            values = jnp.einsum("p,pdj->dj", u**powers, coef[idx])
            return values[0], values[1], values[2]

        def field(t, y, coef):
            delta, rate = y[:n], y[n:]
            theta, theta_vel, theta_acc = drive(coef, t)
            mass, bias = dyn.terms(theta - delta, theta_vel - rate)
            acc = theta_acc - jnp.linalg.solve(mass, k * delta + damping * rate - bias)
            return jnp.concatenate([rate, acc])

        controller = diffrax.ClipStepSizeController(
            diffrax.PIDController(rtol=rtol, atol=atol), step_ts=jnp.asarray(knots)
        )

        def solve(coef, y0):
            sol = diffrax.diffeqsolve(
                diffrax.ODETerm(field),
                diffrax.Kvaerno5(),
                t0=0.0,
                t1=self.duration,
                dt0=1e-3,
                y0=y0,
                args=coef,
                stepsize_controller=controller,
                max_steps=max_steps,
                throw=False,
            )
            return sol.ys[-1], sol.stats["num_steps"], sol.result._value

        self._solve = jax.jit(jax.vmap(solve))
        self._jnp = jnp
        self._jax = jax

    def prepare(self, waypoints_batch):
        """(coefficients (B, N+1, 6, 3, n), y0 (B, 2n)) as device arrays."""
        jnp = self._jnp
        w = np.asarray(waypoints_batch, dtype=np.float64)
        coef = jnp.einsum("kpdK,bKj->bkpdj", self._basis, jnp.asarray(w))
        y0 = np.stack([np.concatenate([self.energetics.static(wi[0]), np.zeros(w.shape[2])])
                       for wi in w])
        return coef, jnp.asarray(y0)

    def compile(self, prepared):
        """AOT-compiles for this batch shape; returns the compiled callable."""
        return self._solve.lower(*prepared).compile()

    def energies(self, target, y) -> Energies:
        n = self.robot.n_joints
        y = np.asarray(y)
        return self.energetics(target, y[:n], y[n:])


# ---------------------------------------------------------------------------------------------
# The CP-PSO objective, particle by particle with SciPy Radau (the pyswarms peer).


def sign_penalty(increments, bound_rad: float, weight: float = PENALTY) -> float:
    """K_penalty · Σ_j min(0, sign(bound − |Δθ_j|))² = weight · #(|Δθ_j| > bound) (eq. 25)."""
    return weight * float(np.sum(np.abs(np.asarray(increments)) > bound_rad))


class RadauObjective:
    """F(x) = E_vib(x) + K_penalty · #violations for a swarm x (S, N·n) [rad], by SciPy Radau.

    Records the wall time of every particle's simulation in ``times``; ``limit`` (if set) stops
    after that many particles (the rest get NaN), so a few evaluations can be timed and the
    whole run extrapolated; ``skip`` particles are passed over first (NaN, not simulated), so
    timed evaluations can be split into groups interleaved with other work.
    """

    def __init__(self, robot, waypoints, duration: float, method: str = "Radau",
                 rtol: float = PEER_RTOL, atol: float = PEER_ATOL):
        self.robot, self.waypoints, self.duration = robot, waypoints, duration
        self.method, self.rtol, self.atol = method, rtol, atol
        self.energetics = _Energetics(robot)
        self.bound = np.deg2rad(MAX_INCREMENT_DEG)
        self.times: list[float] = []
        self.values: list[float] = []
        self.limit: int | None = None
        self.skip = 0
        self._seen = 0

    def __call__(self, x) -> np.ndarray:
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        out = np.full(x.shape[0], np.nan)
        for i, xi in enumerate(x):
            self._seen += 1
            if self._seen <= self.skip:
                continue
            if self.limit is not None and len(self.times) >= self.limit:
                break
            t0 = time.perf_counter()
            w = with_increments(self.waypoints, xi)
            r = scipy_peer(self.robot, w, self.duration, self.method, self.rtol, self.atol,
                           self.energetics)
            out[i] = r.energies.residual_vibration_energy + sign_penalty(xi, self.bound)
            self.times.append(time.perf_counter() - t0)
            self.values.append(float(out[i]))
        return out
