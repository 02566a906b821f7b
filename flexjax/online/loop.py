"""The online closed loop of paper experiment C: plant, torque monitor and DKA switching at 1 kHz.

Per sample k (t_k = k h, h = 1 ms, one control cycle = one integrator step):

1. the commanded trajectory at t_k: the initial one (a quintic from start to target in T, closed
   form, optionally input-shaped) until the monitor first fires, then the current DKA plan,
   ``dka_evaluate(plan, t, fallback=initial(t))``;
2. the torque sensor reads τ_meas from the plant state (K δ + D δ̇ + noise, `plant`), the rigid
   model gives τ_theo along the command, and τ_err = τ_theo − τ_meas goes to Algorithm 1
   (`monitor_step`);
3. if the monitor fires and modification is on: ``dka_plan`` at t_sd0 = t_k from the *commanded*
   state at t_k (the initial trajectory's, or the current DKA plan's when DKA fires again in its
   accelerating section), and the monitor restarts (`monitor_reset`). A fire is acted on only on
   the initial trajectory or in the accelerating section of the plan in force (paper §III.B.2:
   the restarted criterion watches the accelerating process); one during the plan's
   deceleration or low-velocity section is recorded as ``HELD``, because the vibration amplitude
   lags the deceleration by a few cycles and replanning then would only restart the
   deceleration. Joints whose new plan is infeasible (status not OK: too little time left, no
   velocity) keep their current command;
4. one Gauss–Legendre step of the deflection dynamics to t_{k+1}, driven by the command through
   the harmonic drive's transmission error (θ_eff = θ + e(θ)) at the two stage times.

The run goes on past T (target held) for a settle window. Everything is one ``lax.scan`` over
samples in pure JAX; modification on/off is a numeric flag and every shaper is padded to three
impulses, so the unmodified, DKA, ZV and ZVD runs are one vmapped call (one compilation).

Trigger bookkeeping: up to ``max_triggers`` fire times (the sample at which the switch happens;
the firing peak itself is 2 samples earlier with the monitor's 3-sample smoothing) and a code for
each: the overall status of the plan made (`flexjax.online.dka`'s codes, the largest over the
joints), `HELD`, or `NOT_PLANNED` when modification is off; NaN and -1 pad the unused entries.
Without modification the monitor still runs and restarts on firing, to record when it would
have fired.

References:
    Cao et al., "Trajectory modified in joint space for vibration suppression of manipulator",
    IEEE Access 2019, §III.B (Algorithm 1, eqs. 16-24) and §IV.C (Figs 14-19); DESIGN §7.
"""

from __future__ import annotations

import dataclasses
import math
import time as _time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from flexjax.dynamics import Dynamics, make_dynamics
from flexjax.errors import ConfigError
from flexjax.integrate import GAUSS_LEGENDRE_2, DeflectionState, StageDrive, gl2_step
from flexjax.online import dka as dka_mod
from flexjax.online import plant as plant_mod
from flexjax.online import shaping
from flexjax.online.monitor import (
    MonitorParams,
    monitor_init,
    monitor_params,
    monitor_reset,
    monitor_step,
)

__all__ = [
    "LoopStatic",
    "LoopParams",
    "LoopRecord",
    "LoopResult",
    "quintic",
    "reference",
    "simulate",
    "run_loop",
    "OnlineSetup",
    "make_online_setup",
    "run_online",
    "METHODS",
]

#: Methods compared in experiment C, in the order of the vmapped batch.
METHODS = ("unmodified", "dka", "zv", "zvd")
#: Impulses every shaper is padded to (ZVD has three), so all methods share one compilation.
_MAX_IMPULSES = 3
#: Trigger status codes besides `flexjax.online.dka`'s (which are >= 0).
NOT_PLANNED = -1  # modification off: the fire is only recorded
HELD = -2  # fire during a DKA plan's deceleration or low-velocity section: not acted on
#: Largest acceptable Newton residual of a step [Nm]: 1/50 of the paper C sensor noise.
NEWTON_TOLERANCE_NM = 1e-3
#: Settling band of the link angle q about the target [deg] (acceptance of experiment C).
SETTLE_BAND_DEG = 0.01


@dataclasses.dataclass(frozen=True)
class LoopStatic:
    """Static configuration of the loop (hashable; changing it recompiles)."""

    n_samples: int  # samples S (t_k = k h, k = 0..S-1)
    sample_time: float  # h [s]: control cycle = integrator step
    newton_iterations: int = 2  # simplified-Newton iterations per step
    mode: str = "any"  # monitor mode, "any" | "norm"
    smooth_samples: int = 3  # monitor's moving-average window
    max_triggers: int = 8  # fire times recorded


class LoopParams(NamedTuple):
    """Numeric parameters of one closed-loop run (a pytree; vmap over it to compare methods)."""

    start: jax.Array  # (n,), rad: θ(0)
    target: jax.Array  # (n,), rad: θ(T)
    duration: jax.Array  # (), s: T
    k_v: jax.Array  # (): DKA decelerating velocity factor (eq. 17)
    k_t1: jax.Array  # (): DKA decelerating time factor (eq. 18)
    k_t2: jax.Array  # (): DKA low-velocity time factor (eq. 21)
    modify: jax.Array  # (), bool: switch to DKA when the monitor fires
    shaper: shaping.Shaper  # (m, n) impulses applied to the initial trajectory
    monitor: MonitorParams
    plant: plant_mod.PlantParams
    initial: DeflectionState  # plant at rest at the start, in static equilibrium
    initial_residual: jax.Array  # (), Nm: its convergence (see initial_plant_state)


class LoopRecord(NamedTuple):
    """Per-sample record, S samples, n joints."""

    time: jax.Array  # (S,), s
    pos: jax.Array  # (S, n), rad: commanded θ
    vel: jax.Array  # (S, n), rad/s: commanded θ̇
    acc: jax.Array  # (S, n), rad/s²: commanded θ̈
    link_pos: jax.Array  # (S, n), rad: link (output) angle q
    torque_measured: jax.Array  # (S, n), Nm: τ_meas (with noise)
    torque_theoretical: jax.Array  # (S, n), Nm: τ_theo
    torque_error: jax.Array  # (S, n), Nm: τ_err = τ_theo − τ_meas
    fired: jax.Array  # (S,), bool: the monitor fired at this sample
    newton_residual: jax.Array  # (S,), Nm: last Newton residual of the step from this sample


class LoopResult(NamedTuple):
    """Outcome of one closed-loop run."""

    record: LoopRecord
    trigger_times: jax.Array  # (max_triggers,), s: fire times, NaN-padded
    trigger_status: jax.Array  # (max_triggers,), int32: DKA status / HELD / NOT_PLANNED
    # (entries past n_triggers are padded with -1, the NOT_PLANNED code: read only those whose
    # trigger_times are finite)
    n_triggers: jax.Array  # (), int32: fires counted (may exceed max_triggers)
    plan: dka_mod.DKAPlan  # the plan in force at the end (status per joint)
    replanned: jax.Array  # (n,), bool: the joint ever left its initial trajectory
    initial_residual: jax.Array  # (), Nm: static-equilibrium residual of the initial state


def _joint(x, like):
    return jnp.reshape(x, (1,) * (like.ndim - 1) + x.shape)


def quintic(start, target, duration, tau):
    """Point-to-point quintic (zero velocity and acceleration at both ends), held outside [0, T].

    Args:
        start, target: (n,) [rad].
        duration: () T [s].
        tau: times [s], shape (..., n).

    Returns:
        ``(pos, vel, acc)`` of shape (..., n) [rad, rad/s, rad/s²].
    """
    u = jnp.clip(tau / duration, 0.0, 1.0)  # vel and acc polynomials vanish at u = 0 and 1
    span = _joint(target - start, tau)
    u2 = u * u
    pos = _joint(start, tau) + span * u2 * u * (10.0 + u * (-15.0 + 6.0 * u))
    vel = span / duration * u2 * (30.0 + u * (-60.0 + 30.0 * u))
    acc = span / duration**2 * u * (60.0 + u * (-180.0 + 120.0 * u))
    return pos, vel, acc


def reference(params: LoopParams, t):
    """The initial (possibly shaped) command at times ``t`` (k,): ``(pos, vel, acc)``, (k, n)."""
    return shaping.shape(
        params.shaper, lambda tau: quintic(params.start, params.target, params.duration, tau), t
    )


def initial_plant_state(robot, plant: plant_mod.PlantParams, start, iterations: int = 12):
    """Integrator state of the plant at rest at ``start``, in static equilibrium (host side).

    Solves K δ = g(θ_eff − δ), θ_eff the drive output at the start, by the fixed-point iteration
    δ ← g(θ_eff − δ)/K with MuJoCo C's gravity, a contraction because the spring is far stiffer
    than gravity's gradient (|∂g/∂q| / K ~ 1e-2 for the built-ins): 12 iterations reach
    round-off. Host side on purpose: inside the loop's jit, rigid-body evaluations for this (or
    the Hessian of `flexjax.energy.static_deflection`) added up to half the compile time of a
    7-joint loop, and eagerly in JAX they cost seconds.

    Args:
        robot: `flexjax.robot.Robot` (its MuJoCo model gives g(q) and M(q)).
        plant: :class:`~flexjax.online.plant.PlantParams`.
        start: (n,) motor angle θ(0) [rad].
        iterations: fixed-point iterations.

    Returns:
        ``(state, residual)``: the `DeflectionState` (δ, δ̇ = 0, M(q) frozen for Newton) and the
        last iteration's change of K δ [Nm], large if a joint is too soft to hold its weight.
    """
    import mujoco

    model = robot.mj_model
    data = mujoco.MjData(model)
    start = np.asarray(start, np.float64)
    k = np.asarray(plant.stiffness, np.float64)
    zeros = jnp.zeros(start.shape, plant.stiffness.dtype)
    eff = np.asarray(plant_mod.transmission_drive(
        plant, jnp.asarray(start, plant.stiffness.dtype), zeros, zeros)[0], np.float64)
    delta = np.zeros_like(start)
    residual = np.inf
    mass = np.zeros((model.nv, model.nv))
    for _ in range(iterations):
        data.qpos[:] = eff - delta
        data.qvel[:] = 0.0
        mujoco.mj_forward(model, data)
        new = data.qfrc_bias / k  # bias at rest = g(q)
        residual = float(np.max(np.abs(k * (new - delta))))
        delta = new
    data.qpos[:] = eff - delta
    mujoco.mj_forward(model, data)
    mujoco.mj_fullM(model, data, mass)
    dtype = plant.stiffness.dtype
    state = DeflectionState(
        deflection=jnp.asarray(delta, dtype),
        deflection_rate=jnp.zeros(start.shape, dtype),
        stage_accel=jnp.zeros((2,) + start.shape, dtype),
        frozen_mass=jnp.asarray(mass, dtype),
    )
    return state, jnp.asarray(residual, dtype)


def _null_plan(params: LoopParams) -> dka_mod.DKAPlan:
    """A plan with no OK joint (planned at t_sd0 = T): evaluates to the fallback everywhere."""
    zeros = jnp.zeros_like(params.start)
    return dka_mod.dka_plan(
        params.duration, params.duration, params.start, zeros, zeros, params.target,
        params.k_v, params.k_t1, params.k_t2,
    )


def _merge_plan(old: dka_mod.DKAPlan, new: dka_mod.DKAPlan, take) -> dka_mod.DKAPlan:
    """Per joint: the new plan where ``take`` (n,) bool, else the old one."""

    def pick(a, b):
        mask = jnp.reshape(take, take.shape + (1,) * (a.ndim - take.ndim))
        return jnp.where(mask, b, a)

    fields = {
        name: pick(getattr(old, name), getattr(new, name))
        for name in dka_mod.DKAPlan._fields
        if name != "overall_status"
    }
    return dka_mod.DKAPlan(**fields, overall_status=jnp.max(fields["status"]))


def simulate(static: LoopStatic, dyn: Dynamics, params: LoopParams, noise) -> LoopResult:
    """Runs the closed loop (pure; jit it at the entry point, see :data:`run_loop`).

    Args:
        static: :class:`LoopStatic`.
        dyn: rigid-body terms of the arm.
        params: :class:`LoopParams`.
        noise: (S, n) standard-normal samples of the torque sensor noise (scaled by σ here).

    Returns:
        :class:`LoopResult`.
    """
    h = static.sample_time
    dtype = params.start.dtype
    n = params.start.shape[0]
    plant = params.plant
    # Times evaluated in step k, relative to t_k: the two stages, then the next sample (whose
    # command is carried, so the DKA plan is evaluated once per step).
    offsets = jnp.asarray(np.concatenate([h * GAUSS_LEGENDRE_2.c, [h]]), dtype)

    cmd0 = tuple(x[0] for x in reference(params, jnp.zeros((1,), dtype)))
    eff0 = plant_mod.transmission_drive(plant, *cmd0)[0]
    mon = monitor_init(n, mode=static.mode, smooth_samples=static.smooth_samples, dtype=dtype)
    m = static.max_triggers
    carry = (
        params.initial,
        mon,
        _null_plan(params),
        cmd0,
        eff0,
        jnp.zeros((), jnp.int32),
        jnp.full((m,), jnp.nan, dtype),
        jnp.full((m,), -1, jnp.int32),
        jnp.zeros((n,), bool),
    )

    def body(carry, xs):
        integ, mon, plan, cmd, eff_pos, count, trig_t, trig_s, replanned = carry
        t, xi = xs
        pos, vel, acc = cmd  # commanded state at t, (n,) each

        tau_meas = plant_mod.measured_torque(plant, integ.deflection, integ.deflection_rate, xi)
        tau_theo = plant_mod.theoretical_torque(dyn, pos, vel, acc)
        tau_err = tau_theo - tau_meas
        mon, fired = monitor_step(params.monitor, mon, t, tau_err, mode=static.mode)

        # Replan from the commanded state at t (DKA is continuous there to second order).
        new = dka_mod.dka_plan(
            t, params.duration, pos, vel, acc, params.target, params.k_v, params.k_t1, params.k_t2
        )
        # Act on a fire on the initial trajectory, or in the accelerating section of the plan in
        # force (paper §III.B.2: the criterion watches the accelerating process); a fire while
        # the plan still decelerates or keeps low velocity is recorded but not acted on, since
        # the amplitude lags the deceleration by a few cycles and replanning then would only
        # restart the deceleration.
        planned = plan.status == dka_mod.OK
        may_replan = ~jnp.any(planned) | jnp.any(planned & (t >= plan.t_a0))
        act = fired & params.modify & may_replan
        take = act & (new.status == dka_mod.OK)
        plan = _merge_plan(plan, new, take)
        restarted = monitor_reset(mon)
        mon = jax.tree_util.tree_map(lambda a, b: jnp.where(fired, a, b), restarted, mon)
        slot = (jnp.arange(m) == count) & fired
        trig_t = jnp.where(slot, t, trig_t)
        code = jnp.where(act, new.overall_status, jnp.where(params.modify, HELD, NOT_PLANNED))
        trig_s = jnp.where(slot, code, trig_s)
        count = count + fired.astype(jnp.int32)
        replanned = replanned | take

        times = t + offsets
        ahead = dka_mod.dka_evaluate(plan, times, *reference(params, times))  # (3, n) each
        eff = plant_mod.transmission_drive(plant, *ahead)
        drive = StageDrive(*(x[:2] for x in eff))
        link_pos = eff_pos - integ.deflection
        integ, residual = gl2_step(
            dyn, plant.stiffness, plant.damping, h, integ, drive, static.newton_iterations
        )
        out = (pos, vel, acc, link_pos, tau_meas, tau_theo, tau_err, fired, residual)
        cmd = tuple(x[2] for x in ahead)
        carry = (integ, mon, plan, cmd, eff[0][2], count, trig_t, trig_s, replanned)
        return carry, out

    t_grid = h * jnp.arange(static.n_samples, dtype=dtype)
    carry, out = jax.lax.scan(body, carry, (t_grid, jnp.asarray(noise, dtype)))
    plan, count, trig_t, trig_s, replanned = carry[2], *carry[5:]
    record = LoopRecord(t_grid, *out)
    return LoopResult(record, trig_t, trig_s, count, plan, replanned, params.initial_residual)


#: :func:`simulate` under ``jit`` (static config hashed); vmap it over params to batch methods.
run_loop = jax.jit(simulate, static_argnums=0)


def _run_batch(static: LoopStatic, dyn: Dynamics, params: LoopParams, noise) -> LoopResult:
    """Every leading-axis lane of ``params`` with the same noise record."""
    return jax.vmap(lambda p: simulate(static, dyn, p, noise))(params)


run_batch = jax.jit(_run_batch, static_argnums=0)


# ----------------------------------------------------------------------------------------------
# From a config: host-side setup, the four methods of experiment C, metrics and outputs.

#: Time simulated after T with the target held [s] (experiment C: to T + 2 s).
SETTLE_AFTER_S = 2.0
#: The fewest control cycles a move may take: the monitor counts peaks over several cycles of
#: the vibration and DKA's three sections (eqs. 17-24) each need samples of their own.
MIN_SAMPLES_PER_MOVE = 100
#: Time the link must stay in the settling band, and the final window of the output error [s].
SETTLE_HOLD_S = 0.5


@dataclasses.dataclass(frozen=True, eq=False)
class OnlineSetup:
    """A config turned into arrays (host side, once)."""

    static: LoopStatic
    dyn: Dynamics
    params: LoopParams  # the DKA run; the other methods are variants of it
    noise: jax.Array  # (S, n) standard normal, shared by every method
    robot: Any  # flexjax.robot.Robot
    frequency_hz: np.ndarray  # (n,) nominal natural frequency per joint [Hz]
    damping_ratio: np.ndarray  # (n,) ζ per joint, of the plant's damping
    peak_speed: np.ndarray  # (n,) peak |θ̇| of the initial quintic [rad/s]
    settle_s: float  # simulated time after T [s]


def _pad_shaper(s: shaping.Shaper) -> shaping.Shaper:
    pad = ((0, _MAX_IMPULSES - s.times.shape[0]), (0, 0))
    return shaping.Shaper(jnp.pad(s.times, pad), jnp.pad(s.amplitudes, pad))


def make_online_setup(
    cfg,
    *,
    settle_s: float = SETTLE_AFTER_S,
    plant: plant_mod.PlantParams | None = None,
    mode: str | None = None,
    seed: int | None = None,
) -> OnlineSetup:
    """Builds the loop for ``cfg`` (a `flexjax.io.config.Config`), host side.

    The control cycle is ``1 / online.sample_rate_hz`` and the integrator takes one step per
    cycle (``simulation.dt`` is not used by the online loop). Plant keys read from ``cfg.plant``
    (``getattr`` with a default where the config does not define them yet):
    ``excitation_amplitude_Nm`` (K ε), ``excitation_cycles_per_rad`` (ν), ``noise_std_Nm`` (σ),
    ``damping_ratio`` (ζ, default `plant.DEFAULT_DAMPING_RATIO`, giving D = 2 ζ √(K M_jj(θ_0))
    unless ``robot.damping`` is set), ``excitation_joints`` (1-based joints with a transmission
    error; default all) and ``seed`` (sensor noise; default 0).

    Args:
        cfg: the config.
        settle_s: time simulated after T with the target held [s].
        plant: explicit plant parameters (replace the config's).
        mode: monitor mode (default ``cfg.online.mode``).
        seed: noise seed (default ``cfg.plant.seed``, else 0).
    """
    from flexjax.io.config import MAX_STEPS
    from flexjax.robot import load_robot

    task, online, pc = cfg.task, cfg.online, cfg.plant
    if task.circle is not None:
        raise ConfigError("task.circle", "flexjax online runs a point-to-point move "
                          "(task.start_deg to task.target_deg), not a [task.circle] task")
    duration = float(task.duration_s)
    h = 1.0 / float(online.sample_rate_hz)
    samples = (duration + settle_s) * float(online.sample_rate_hz)  # not / h: h may underflow
    if not samples < MAX_STEPS:
        raise ConfigError("online.sample_rate_hz", f"{online.sample_rate_hz:g} Hz gives "
                          f"{samples:.3g} samples over the move and its {settle_s:g} s settle "
                          f"window; at most {MAX_STEPS}")
    n_samples = int(round((duration + settle_s) / h)) + 1
    if duration / h < MIN_SAMPLES_PER_MOVE:
        raise ConfigError("online.sample_rate_hz", f"{online.sample_rate_hz:g} Hz gives "
                          f"{duration / h:.3g} samples in the {duration:g} s move; the monitor "
                          f"and DKA need at least {MIN_SAMPLES_PER_MOVE} "
                          f"(>= {MIN_SAMPLES_PER_MOVE / duration:g} Hz)")
    r = cfg.robot
    robot = load_robot(r.model, r.stiffness, r.damping, r.joints, r.tip)
    dtype = jnp.float64 if cfg.simulation.dtype == "float64" else jnp.float32
    dyn = make_dynamics(robot, "chain", dtype)
    n = robot.n_joints
    start = np.deg2rad(np.asarray(task.start_deg, np.float64))
    target = np.deg2rad(np.asarray(task.target_deg, np.float64))

    stiffness = np.asarray(robot.stiffness, np.float64)
    mass = plant_mod.mass_matrix(robot, start)
    critical = 2.0 * np.sqrt(stiffness * np.diag(mass))  # 2 √(K M_jj) [Nm s/rad]
    freq = np.sqrt(stiffness / np.diag(mass)) / (2.0 * np.pi)
    if plant is None:
        if r.damping is not None:
            damping = np.asarray(robot.damping, np.float64)
        else:
            ratio = float(getattr(pc, "damping_ratio", plant_mod.DEFAULT_DAMPING_RATIO))
            damping = critical * ratio
        joints = getattr(pc, "excitation_joints", None)
        excited = None
        if joints is not None:
            excited = np.zeros(n, bool)
            excited[np.asarray(joints, int) - 1] = True
        plant = plant_mod.plant_params(
            stiffness, damping, pc.excitation_amplitude_Nm, pc.excitation_cycles_per_rad,
            pc.noise_std_Nm, excited=excited, dtype=dtype,
        )
    zeta = np.asarray(plant.damping, np.float64) / critical
    if np.any(zeta >= 1.0):
        j = int(np.argmax(zeta))
        raise ConfigError("robot.damping", f"joint {j + 1} is overdamped at the start "
                          f"(damping ratio {zeta[j]:.3g} >= 1: D >= 2 sqrt(K M_jj) = "
                          f"{critical[j]:.3g} Nm s/rad): it does not vibrate, and the ZV/ZVD "
                          "shapers compared against DKA need a ratio < 1")
    static = LoopStatic(
        n_samples=n_samples,
        sample_time=h,
        newton_iterations=int(cfg.simulation.newton_iterations),
        mode=online.mode if mode is None else mode,
    )
    as_ = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    params = LoopParams(
        start=as_(start),
        target=as_(target),
        duration=as_(duration),
        k_v=as_(online.k_v),
        k_t1=as_(online.k_t1),
        k_t2=as_(online.k_t2),
        modify=jnp.asarray(True),
        shaper=_pad_shaper(shaping.identity_shaper(n, dtype)),
        monitor=monitor_params(n, online.tau_limit_Nm, online.dt_limit_s, online.k_limit),
        plant=plant,
        initial=None,
        initial_residual=None,
    )
    initial, initial_residual = initial_plant_state(robot, plant, start)
    params = params._replace(initial=initial, initial_residual=initial_residual)
    seed = int(getattr(pc, "seed", 0)) if seed is None else int(seed)
    noise = jax.random.normal(jax.random.PRNGKey(seed), (n_samples, n), dtype)
    peak_speed = 1.875 * np.abs(target - start) / duration  # quintic: 15/8 of the mean speed
    return OnlineSetup(static, dyn, params, noise, robot, freq, zeta, peak_speed, settle_s)


def method_params(setup: OnlineSetup) -> tuple[LoopParams, dict[str, shaping.Shaper]]:
    """The runs of :data:`METHODS` stacked on a leading axis, and the ZV / ZVD shapers.

    The shapers are tuned to each joint's nominal frequency and damping ratio.
    """
    p = setup.params
    dtype = p.start.dtype
    f = jnp.asarray(setup.frequency_hz, dtype)
    zeta = jnp.asarray(setup.damping_ratio, dtype)
    shapers = {"zv": shaping.zv_shaper(f, zeta), "zvd": shaping.zvd_shaper(f, zeta)}
    off = jnp.asarray(False)
    variants = [
        p._replace(modify=off),
        p,
        p._replace(modify=off, shaper=_pad_shaper(shapers["zv"])),
        p._replace(modify=off, shaper=_pad_shaper(shapers["zvd"])),
    ]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *variants), shapers


def settling_time(time, link_pos, target, band_rad, hold_s: float = SETTLE_HOLD_S) -> float:
    """First time from which every joint stays within ``band_rad`` of its target to the end.

    Args:
        time: (S,) [s]; link_pos: (S, n) [rad]; target: (n,) [rad]; band_rad: [rad].
        hold_s: the link must stay in the band at least this long before the record ends [s].

    Returns:
        The time [s], or NaN if the link is not settled for ``hold_s`` at the end of the record.
    """
    time = np.asarray(time)
    outside = np.any(np.abs(np.asarray(link_pos) - np.asarray(target)[None, :]) > band_rad, axis=1)
    settled = float(time[0]) if not outside.any() else (
        float(time[int(np.nonzero(outside)[0][-1]) + 1]) if not outside[-1] else math.nan)
    return settled if time[-1] - settled >= hold_s else math.nan


def _status_name(code: int) -> str:
    if code == NOT_PLANNED:
        return "NOT_PLANNED"
    if code == HELD:
        return "HELD"
    if 0 <= code < len(dka_mod.STATUS_NAMES):
        return dka_mod.STATUS_NAMES[code]
    return f"UNKNOWN({code})"


def _fires(res: LoopResult) -> tuple[list[float], list[str]]:
    keep = np.isfinite(res.trigger_times)
    return ([float(x) for x in res.trigger_times[keep]],
            [_status_name(int(c)) for c in res.trigger_status[keep]])


def evaluate_methods(setup: OnlineSetup) -> dict[str, Any]:
    """Runs :data:`METHODS` on the same plant and noise and computes experiment C's metrics.

    Metrics (per method; torque errors as the Euclidean norm over joints, |τ_err| for one):
    peak and RMS torque error over the interval from the unmodified run's first fire to the end
    (T + settle), the peak over the whole run, the command's arrival time (when it reaches the
    target: T, or T + shaper duration) and delay, the commanded error at arrival and at T, the
    link error at the end and its maximum over the last `SETTLE_HOLD_S`, the settling time of
    the link into ±`SETTLE_BAND_DEG`, the monitor's fire times and the Newton residual.

    Returns:
        A dict: ``results`` (method -> numpy `LoopResult`), ``shapers``, ``metrics``
        (metric -> method -> value), ``interval_s``, ``errors`` (messages), ``delays`` (method ->
        arrival delay [s]: the shaper's duration, 0 for the unmodified run and DKA),
        ``wall_time_s``.
    """
    stacked, shapers = method_params(setup)
    t0 = _time.perf_counter()
    batch = jax.device_get(
        jax.block_until_ready(run_batch(setup.static, setup.dyn, stacked, setup.noise)))
    wall = _time.perf_counter() - t0
    results = {name: jax.tree_util.tree_map(lambda x, i=i: np.asarray(x[i]), batch)
               for i, name in enumerate(METHODS)}
    h = setup.static.sample_time
    T = float(setup.params.duration)
    target = np.asarray(setup.params.target, np.float64)
    t = np.asarray(results["dka"].record.time, np.float64)
    end = float(t[-1])

    errors: list[str] = []
    failed = set()
    for name, res in results.items():
        rec = res.record
        fields = ("pos", "link_pos", "torque_error")
        bad = [f for f in fields if not np.all(np.isfinite(getattr(rec, f)))]
        resid = float(np.max(rec.newton_residual))
        if bad or not math.isfinite(resid):
            failed.add(name)
            what = ", ".join(bad) or "Newton residual"
            errors.append(f"{name}: numerical failure, non-finite {what}")
        elif resid > NEWTON_TOLERANCE_NM:
            failed.add(name)
            errors.append(f"{name}: Newton residual {resid:.3g} Nm above "
                          f"{NEWTON_TOLERANCE_NM:g} Nm (not converged)")
        init = float(res.initial_residual)
        if not init <= NEWTON_TOLERANCE_NM:
            failed.add(name)
            errors.append(f"{name}: no static equilibrium at the start (residual {init:.3g} Nm)")

    first = float(results["unmodified"].trigger_times[0])  # NaN if it never fired
    if not math.isfinite(first):
        errors.append("unmodified: the monitor never fired, so the after-trigger interval is empty")
    window = (t >= first) & (t <= end) if math.isfinite(first) else np.zeros(t.shape, bool)
    final = t >= end - SETTLE_HOLD_S
    delays = {"unmodified": 0.0, "dka": 0.0}
    delays.update({k: float(np.max(np.asarray(shaping.shaper_duration(s))))
                   for k, s in shapers.items()})
    band = np.deg2rad(SETTLE_BAND_DEG)

    def sample(time_s):
        k = int(round(time_s / h))
        return k if 0 <= k < t.shape[0] else None

    names = ("peak_abs_torque_error_after_trigger_Nm", "rms_torque_error_after_trigger_Nm",
             "peak_abs_torque_error_Nm", "arrival_time_s", "arrival_delay_s", "arrival_error_deg",
             "commanded_error_at_T_deg", "output_error_at_end_deg",
             "output_error_final_window_deg", "settling_time_s", "monitor_fire_times_s",
             "newton_residual_Nm")
    metrics: dict[str, dict[str, Any]] = {k: {} for k in names}
    for name, res in results.items():
        rec = res.record
        err = np.asarray(rec.torque_error, np.float64)
        norm = np.sqrt(np.sum(err * err, axis=1))
        link_err = np.rad2deg(np.max(np.abs(rec.link_pos - target[None, :]), axis=1))
        cmd_err = np.rad2deg(np.max(np.abs(rec.pos - target[None, :]), axis=1))
        arrival = T + delays[name]
        if name == "dka" and np.any(res.replanned):
            arrival = float(np.max(np.where(res.replanned, res.plan.t_end, T)))
        k_arr, k_T = sample(arrival), sample(T)
        values = {
            "peak_abs_torque_error_after_trigger_Nm":
                float(np.max(norm[window])) if window.any() else math.nan,
            "rms_torque_error_after_trigger_Nm":
                float(np.sqrt(np.mean(norm[window] ** 2))) if window.any() else math.nan,
            "peak_abs_torque_error_Nm": float(np.max(norm)),
            "arrival_time_s": arrival,
            "arrival_delay_s": arrival - T,
            "arrival_error_deg": float(cmd_err[k_arr]) if k_arr is not None else math.nan,
            "commanded_error_at_T_deg": float(cmd_err[k_T]) if k_T is not None else math.nan,
            "output_error_at_end_deg": float(link_err[-1]),
            "output_error_final_window_deg": float(np.max(link_err[final])),
            "settling_time_s": settling_time(t, rec.link_pos, target, band),
            "monitor_fire_times_s": _fires(res)[0],
            "newton_residual_Nm": float(np.max(rec.newton_residual)),
        }
        for key, value in values.items():
            if name in failed and key != "newton_residual_Nm":
                value = None  # a failed run reports no numbers, only its message in "errors"
            metrics[key][name] = value
    return dict(results=results, shapers=shapers, metrics=metrics, errors=errors,
                interval_s=[first, end], delays=delays, wall_time_s=wall)


def _plant_report(setup: OnlineSetup) -> dict[str, Any]:
    pp = setup.params.plant
    k = np.asarray(pp.stiffness, np.float64)
    eps = np.asarray(pp.transmission_error, np.float64)
    nu = np.asarray(pp.cycles_per_rad, np.float64)
    return {
        "model": "harmonic-drive kinematic transmission error e(θ) = ε sin(2π ν θ) added to the "
                 "motor angle at the spring; torque sensor K(θ_eff − q) + D(θ̇_eff − q̇) + N(0, σ²)",
        "stiffness_Nm_per_rad": k.tolist(),
        "damping_Nm_s_per_rad": np.asarray(pp.damping).tolist(),
        "damping_ratio": setup.damping_ratio.tolist(),
        "transmission_error_rad": eps.tolist(),
        "transmission_error_deg": np.rad2deg(eps).tolist(),
        "excitation_amplitude_Nm": (k * eps).tolist(),
        "excitation_cycles_per_rad": nu.tolist(),
        "noise_std_Nm": np.asarray(pp.noise_std).tolist(),
        "natural_frequency_hz": setup.frequency_hz.tolist(),
        "initial_peak_speed_rad_per_s": setup.peak_speed.tolist(),
        "excitation_frequency_at_peak_speed_hz": (nu * setup.peak_speed).tolist(),
        "resonant_cycles_per_rad": plant_mod.resonant_cycles_per_rad(
            setup.frequency_hz, setup.peak_speed).tolist(),
        "sample_rate_hz": 1.0 / setup.static.sample_time,
    }


def run_online(cfg, out_dir: str, figures: bool = True) -> dict:
    """``flexjax online``: experiment C, the unmodified, DKA, ZV and ZVD runs on one plant.

    Writes into ``out_dir`` (published only on success): ``result.json``, ``trajectory.csv``
    (the DKA run's commanded θ, θ̇, θ̈ at every sample) and, with ``figures``,
    ``online_trajectory.png`` (Fig 14), ``online_torque.png`` (Figs 15/18),
    ``online_torque_error.png`` (Figs 16/19), ``online_modified.png`` (Fig 17) and
    ``comparison.png`` (peak and RMS torque error per method).

    Returns:
        The dict written to ``result.json``; ``trigger_times_s`` are the DKA run's switches.
    """
    from flexjax.io import config as cfgmod
    from flexjax.io import results as res_io

    setup = make_online_setup(cfg)
    with res_io.output_dir(out_dir) as out:
        ev = evaluate_methods(setup)
        metrics = ev["metrics"]
        dka_res = ev["results"]["dka"]
        rec = dka_res.record
        res_io.write_trajectory_csv(out.path("trajectory.csv"), rec.time, rec.pos, rec.vel,
                                    rec.acc)
        fire_t, fire_s = _fires(dka_res)
        switches = [(tt, ss) for tt, ss in zip(fire_t, fire_s) if ss not in ("HELD",)]
        peaks = metrics["peak_abs_torque_error_after_trigger_Nm"]
        ratio = None
        if peaks["dka"] is not None and peaks["unmodified"]:
            ratio = peaks["dka"] / peaks["unmodified"]
        result = {
            "command": "online",
            "ok": not ev["errors"],
            "trigger_times_s": [tt for tt, _ in switches],
            "dka_status": [ss for _, ss in switches],
            "held_fire_times_s": [tt for tt, ss in zip(fire_t, fire_s) if ss == "HELD"],
            "n_fires": int(dka_res.n_triggers),
            "dka_final_status_per_joint": [
                _status_name(int(c)) if moved else "NOT_REPLANNED"
                for c, moved in zip(dka_res.plan.status, dka_res.replanned)],
            "after_trigger_interval_s": ev["interval_s"],
            **metrics,
            "dka_peak_ratio_to_unmodified": ratio,
            "shaper_delay_s": {k: ev["delays"][k] for k in ("zv", "zvd")},
            "shapers": {name: {"times_s": np.asarray(s.times).tolist(),
                               "amplitudes": np.asarray(s.amplitudes).tolist()}
                        for name, s in ev["shapers"].items()},
            "settle_band_deg": SETTLE_BAND_DEG,
            "settle_hold_s": SETTLE_HOLD_S,
            "plant": _plant_report(setup),
            "monitor": {"tau_limit_Nm": cfg.online.tau_limit_Nm,
                        "dt_limit_s": cfg.online.dt_limit_s, "k_limit": cfg.online.k_limit,
                        "mode": setup.static.mode, "smooth_samples": setup.static.smooth_samples},
            "dka_factors": {"k_v": cfg.online.k_v, "k_t1": cfg.online.k_t1,
                            "k_t2": cfg.online.k_t2},
            "duration_s": float(setup.params.duration),
            "end_time_s": ev["interval_s"][1],
            "dt_s": setup.static.sample_time,
            "joint_names": list(setup.robot.joint_names),
            "wall_time_s": ev["wall_time_s"],
            "versions": res_io.versions(),
            "config": cfgmod.config_to_dict(cfg),
        }
        if ev["errors"]:
            result["error"] = "; ".join(ev["errors"])
        if figures:
            _figures(out, setup, ev, result["trigger_times_s"])
        res_io.write_json(out.path("result.json"), result)
    return result


_LABELS = {"unmodified": "initial", "dka": "modified (DKA)", "zv": "ZV shaped",
           "zvd": "ZVD shaped"}


def _figures(out, setup: OnlineSetup, ev: dict, triggers: list[float]) -> None:
    try:
        from flexjax.io import plots
    except ImportError:  # figures are optional output
        return
    results = ev["results"]
    unmod, dka_res = results["unmodified"], results["dka"]
    # One joint per figure set: the one with the largest unmodified torque error.
    j = int(np.argmax(np.max(np.abs(unmod.record.torque_error), axis=0)))

    def series(res, field):
        return np.asarray(getattr(res.record, field))[:, j]

    initial = tuple(series(unmod, f) for f in ("pos", "vel", "acc"))
    modified = tuple(series(dka_res, f) for f in ("pos", "vel", "acc")) if triggers else None
    torque = {_LABELS[k]: series(results[k], "torque_measured") for k in ("unmodified", "dka")}
    errors = {_LABELS[k]: series(results[k], "torque_error") for k in METHODS}
    plots.plot_online(out.path("online"), dka_res.record.time, initial, modified, torque, errors,
                      float(setup.params.monitor.tau_limit), triggers,
                      float(setup.params.duration))
    m = ev["metrics"]
    table = {
        "peak |τ_err| after trigger": {
            _LABELS[k]: m["peak_abs_torque_error_after_trigger_Nm"][k] for k in METHODS},
        "RMS τ_err after trigger": {
            _LABELS[k]: m["rms_torque_error_after_trigger_Nm"][k] for k in METHODS},
    }
    table = {g: {k: (np.nan if v is None else v) for k, v in row.items()}
             for g, row in table.items()}
    plots.plot_comparison_bars(out.path("comparison.png"), table, "torque error [N·m]",
                               log=False, title="Experiment C: torque error after the first fire")
