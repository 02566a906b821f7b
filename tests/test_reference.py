"""flexjax's dynamics, integrator and residual energies against independent references.

References used here, none of which goes through flexjax's kernel:

* MuJoCo C (``mj_forward``, ``mj_fullM``, ``qfrc_bias``, ``mj_energyPos``) on a private ``MjData``;
* SciPy ``solve_ivp(method="Radau")`` at rtol 1e-11 of the same deflection dynamics, with M and the
  bias from MuJoCo C (``radau_reference``);
* MuJoCo C replaying the exported MJCF and a trajectory CSV with its RK4 integrator at 0.1 ms
  (``mujoco_replay``).

The reference helpers are plain numpy / MuJoCo functions so that
``benchmarks/validate_reference.py`` can run the same checks at full length.

Compiling one ``jax.jit(simulate)`` costs ~10 s on a 2-core CPU, so the compiled problems are
module-scoped fixtures and the number of distinct (problem shape, dt) combinations is kept small.

References: Cao et al. 2019, eqs. (7), (9)–(12); flexjax DESIGN §2–5.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from flexjax import rollout
from flexjax import trajectory as traj
from flexjax.dynamics import make_dynamics
from flexjax.energy import vibration_energy
from flexjax.integrate import TABLEAUS, StageDrive, gauss_step, initial_state, stage_times
from flexjax.robot import Robot, export_mjcf, load_robot

# The paper's experiment A (DESIGN §5): lbr4, 10 interior waypoints, zero increments.
START_DEG = (-48.2, -20.4, 42.8, 66.9)
TARGET_DEG = (-40.7, -33.1, 70.1, 62.5)
N_WAYPOINTS = 10
FAST_DURATION = 2.0  # [s] fast_a; paper_a is the same move in 20 s

_DYNAMICS_TOLERANCE = 1e-9  # relative, M and bias vs MuJoCo C, float64
_ORDER = {"gl2": 4.0, "gl3": 6.0, "gl4": 8.0}  # 2-, 3- and 4-stage Gauss–Legendre
_ORDER_TOLERANCE = 0.3
_RADAU_TOLERANCE = 5e-3  # relative, V_d and E_vib vs Radau
_REPLAY_TOLERANCE = 1e-2  # relative, V_d and E_vib vs MuJoCo C RK4
_FLOAT32_TOLERANCE = 1e-2  # relative, float32 vs float64
_DRIFT_TOLERANCE = 1e-6  # relative, undamped energy over 20 s
_GRADIENT_TOLERANCE = 1e-4  # relative, grad vs central finite differences
_BATCH_TOLERANCE = 1e-12  # relative, eager / jit / vmap
_NOISE_TOLERANCE = 1e-4  # relative, reference E_vib total form vs deviation form

RADAU_RTOL = 1e-11
RADAU_ATOL = 1e-14  # [rad], [rad/s]; deflections are ~1e-3 rad
REPLAY_TIMESTEP = 1e-4  # [s] MuJoCo RK4


def fast_a_waypoints() -> np.ndarray:
    """(N+2, 4) initial waypoints of experiment A [rad]."""
    return traj.initial_waypoints(np.deg2rad(START_DEG), np.deg2rad(TARGET_DEG), N_WAYPOINTS)


# ---------------------------------------------------------------------------------------------
# Independent references: numpy + MuJoCo C only.
# ---------------------------------------------------------------------------------------------


class MujocoArm:
    """Rigid-body terms, equilibria and energies of an arm from MuJoCo C, on a private MjData.

    Args:
      model: compiled MuJoCo model whose generalised coordinates are the n elastic joints
        (actuators, if any, are ignored: only M, bias, positions and energies are read).
      stiffness, damping: (n,) K [Nm/rad] and D [Nm s/rad].
    """

    def __init__(self, model: mujoco.MjModel, stiffness, damping=None):
        self.model = model
        self.data = mujoco.MjData(model)
        self.n = model.nv
        self.stiffness = np.asarray(stiffness, dtype=np.float64)
        self.damping = np.zeros(self.n) if damping is None else np.asarray(damping, np.float64)
        self._mass = np.zeros((self.n, self.n))

    def _forward(self, q, qd, applied=None):
        d = self.data
        d.qpos[:] = q
        d.qvel[:] = qd
        d.qfrc_applied[:] = 0.0 if applied is None else applied
        d.ctrl[:] = 0.0
        mujoco.mj_forward(self.model, d)
        return d

    def terms(self, q, qd):
        """(M (n,n), bias (n,)) [kg m², Nm] from ``mj_fullM`` and ``qfrc_bias``."""
        d = self._forward(q, qd)
        mujoco.mj_fullM(self.model, d, self._mass)
        return self._mass.copy(), d.qfrc_bias.copy()

    def gravity(self, q) -> np.ndarray:
        """g(q) = ∂U/∂q (n,) [Nm]: the bias at zero velocity."""
        return self._forward(q, np.zeros(self.n)).qfrc_bias.copy()

    def potential(self, q) -> float:
        """Gravitational potential U(q) [J] from ``mj_energyPos`` (the model has no springs)."""
        d = self._forward(q, np.zeros(self.n))
        mujoco.mj_energyPos(self.model, d)
        return float(d.energy[0])

    def deflection_acceleration(self, theta, theta_vel, theta_acc, deflection, deflection_rate):
        """δ̈ = θ̈ − M⁻¹(K δ + D δ̇ − bias) via MuJoCo's forward dynamics (qfrc_applied = spring).

        Only for models without actuators (``robot.mj_model``), whose qacc is M⁻¹(applied − bias).
        """
        assert self.model.nu == 0, "the spring is applied here, not by actuators"
        spring = self.stiffness * deflection + self.damping * deflection_rate
        d = self._forward(theta - deflection, theta_vel - deflection_rate, spring)
        return theta_acc - d.qacc

    def static_deflection(self, theta, iterations: int = 60) -> np.ndarray:
        """δ* solving K δ = g(θ − δ), by fixed-point iteration (|∂g/∂q| ≪ K: a contraction)."""
        delta = np.zeros(self.n)
        for _ in range(iterations):
            delta = self.gravity(theta - delta) / self.stiffness
        return delta

    def energies(self, theta, deflection, deflection_rate, static, theta_vel=None):
        """Residual energies with the motors at θ (at rest unless ``theta_vel``), float64.

        Returns:
          (V_d, E_vib, E_vib_total) [J]: V_d = ½ δᵀKδ; E_vib in deviation form (e = δ − δ*,
          kinetic + ½ eᵀKe + eᵀ(Kδ* − g(q*)) + ∫₀¹ (g(q*) − g(q* − s e))ᵀ e ds, 8-point
          Gauss–Legendre); E_vib_total = kinetic + V(δ) − V(δ*) from ``mj_energyPos`` totals,
          whose difference from E_vib measures the evaluation noise.
        """
        k = self.stiffness
        theta_vel = np.zeros(self.n) if theta_vel is None else theta_vel
        q, q_star = theta - deflection, theta - static
        qd = theta_vel - deflection_rate
        mass, _ = self.terms(q, qd)
        kinetic = 0.5 * qd @ mass @ qd
        v_d = 0.5 * k @ (deflection * deflection)
        e = deflection - static
        g_star = self.gravity(q_star)
        nodes, weights = np.polynomial.legendre.leggauss(8)
        s, w = 0.5 + 0.5 * nodes, 0.5 * weights
        remainder = sum(wi * (g_star - self.gravity(q_star - si * e)) @ e for si, wi in zip(s, w))
        e_vib = kinetic + 0.5 * k @ (e * e) + e @ (k * static - g_star) + remainder
        total = (
            kinetic + v_d - 0.5 * k @ (static * static) + self.potential(q) - self.potential(q_star)
        )
        return float(v_d), float(e_vib), float(total)


class SplineDrive:
    """θ, θ̇, θ̈ (n,) of the waypoint spline at one time, for adaptive solvers.

    ``traj.spline_basis`` costs ~160 µs per call, which would dominate a Radau run with ~2e5
    right-hand-side evaluations; the spline is a polynomial of degree ≤ 5 on each knot interval,
    so its values from ``spline_basis`` at 6 Chebyshev points per interval determine it exactly.
    ``test_spline_drive_matches_spline_basis`` checks it against ``spline_basis``.
    """

    def __init__(self, waypoints, duration: float):
        w = np.asarray(waypoints, dtype=np.float64)
        self.n_waypoints = w.shape[0] - 2
        self.duration = float(duration)
        self.step = self.duration / (self.n_waypoints + 1)
        self.n = w.shape[1]
        self.start, self.target = w[0].copy(), w[-1].copy()
        u = 0.5 - 0.5 * np.cos(np.pi * (np.arange(6) + 0.5) / 6)
        vander = np.vander(u, 6, increasing=True)
        coefs = []
        for k in range(self.n_waypoints + 1):
            b = traj.spline_basis((k + u) * self.step, self.duration, self.n_waypoints)
            values = np.concatenate([b.pos @ w, b.vel @ w, b.acc @ w], axis=1)  # (6, 3n)
            coefs.append(np.linalg.solve(vander, values))
        self.coefs = np.stack(coefs)  # (N+1, 6, 3n): powers of u on each interval
        self._powers = np.arange(6)

    def __call__(self, t: float):
        n = self.n
        if t <= 0.0:
            return self.start, np.zeros(n), np.zeros(n)
        if t >= self.duration:
            return self.target, np.zeros(n), np.zeros(n)
        k = min(int(t / self.step), self.n_waypoints)
        v = (t / self.step - k) ** self._powers @ self.coefs[k]
        return v[:n], v[n : 2 * n], v[2 * n :]


class ReferenceResult(NamedTuple):
    """Residual energies at T from a reference run."""

    residual_elastic_energy: float  # V_d [J]
    residual_vibration_energy: float  # E_vib [J], deviation form
    residual_vibration_energy_total: float  # E_vib [J] from potential totals (noise check)
    deflection: np.ndarray  # (n,) δ(T) [rad]
    deflection_rate: np.ndarray  # (n,) δ̇(T) [rad/s]
    evaluations: int  # right-hand-side evaluations (Radau) or steps (MuJoCo)


def radau_reference(
    robot: Robot, waypoints, duration: float, rtol: float = RADAU_RTOL, atol: float = RADAU_ATOL
) -> ReferenceResult:
    """Deflection dynamics from the static equilibrium at the start to T by SciPy's Radau.

    δ̈ = θ̈ − M(q)⁻¹ (K δ + D δ̇ − bias(q, q̇)), q = θ − δ, with M and bias from MuJoCo C and
    θ, θ̇, θ̈ of the spline at the solver's times; energies at T from MuJoCo C.
    """
    arm = MujocoArm(robot.mj_model, robot.stiffness, robot.damping)
    drive = SplineDrive(waypoints, duration)
    n = arm.n

    def rhs(t, x):
        theta, theta_vel, theta_acc = drive(t)
        acc = arm.deflection_acceleration(theta, theta_vel, theta_acc, x[:n], x[n:])
        return np.concatenate([x[n:], acc])

    start_deflection = arm.static_deflection(drive.start)
    x0 = np.concatenate([start_deflection, np.zeros(n)])
    sol = solve_ivp(rhs, (0.0, duration), x0, method="Radau", rtol=rtol, atol=atol)
    if sol.status != 0:
        raise RuntimeError(f"Radau failed: {sol.message}")
    delta, delta_rate = sol.y[:n, -1], sol.y[n:, -1]
    static = arm.static_deflection(drive.target)
    v_d, e_vib, total = arm.energies(drive.target, delta, delta_rate, static)
    return ReferenceResult(v_d, e_vib, total, delta, delta_rate, int(sol.nfev))


def write_trajectory_csv(path: str, times, pos, vel, acc) -> None:
    """CSV with columns t, theta_1..n, dtheta_1..n, ddtheta_1..n (as flexjax writes it)."""
    n = pos.shape[1]
    header = ",".join(
        ["t"]
        + [f"theta_{i + 1}" for i in range(n)]
        + [f"dtheta_{i + 1}" for i in range(n)]
        + [f"ddtheta_{i + 1}" for i in range(n)]
    )
    table = np.concatenate([np.asarray(times)[:, None], pos, vel, acc], axis=1)
    np.savetxt(path, table, delimiter=",", header=header, comments="", fmt="%.17g")


def hermite(times, pos, vel, t) -> np.ndarray:
    """Cubic Hermite interpolation of θ (S, n) with slopes θ̇ (S, n) sampled at ``times`` (S,)."""
    i = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    h = (times[i + 1] - times[i])[:, None]
    u = (t - times[i])[:, None] / h
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    return h00 * pos[i] + h10 * h * vel[i] + h01 * pos[i + 1] + h11 * h * vel[i + 1]


def mujoco_replay(
    robot: Robot,
    waypoints,
    duration: float,
    directory: str,
    sample_dt: float = 0.002,
    timestep: float = REPLAY_TIMESTEP,
) -> ReferenceResult:
    """MuJoCo C replaying ``export_mjcf(robot)`` and a trajectory CSV, RK4 at ``timestep``.

    Writes ``model.xml`` and ``trajectory.csv`` (sampled every ``sample_dt``) to ``directory``,
    loads both back, starts at rest in the static equilibrium at the start and drives the
    position actuators with ctrl = θ(t), cubic Hermite between CSV samples. MuJoCo holds ctrl
    over a step, so θ is sampled at each step's midpoint (a hold of θ(t_n) lags by h/2, which
    moves V_d by 5e-5 relative on fast_a). Energies at T from the loaded model.
    """
    w = np.asarray(waypoints, dtype=np.float64)
    model_path = os.path.join(directory, "model.xml")
    csv_path = os.path.join(directory, "trajectory.csv")
    with open(model_path, "w") as f:
        f.write(export_mjcf(robot))
    n_samples = int(round(duration / sample_dt))
    samples = np.arange(n_samples + 1) * (duration / n_samples)
    b = traj.spline_basis(samples, duration, w.shape[0] - 2)
    write_trajectory_csv(csv_path, samples, b.pos @ w, b.vel @ w, b.acc @ w)

    model = mujoco.MjModel.from_xml_path(model_path)
    table = np.loadtxt(csv_path, delimiter=",", skiprows=1)
    n = model.nv
    t_csv, pos_csv, vel_csv = table[:, 0], table[:, 1 : 1 + n], table[:, 1 + n : 1 + 2 * n]
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    n_steps = int(round(duration / timestep))
    model.opt.timestep = duration / n_steps
    ctrl = hermite(t_csv, pos_csv, vel_csv, (np.arange(n_steps) + 0.5) * model.opt.timestep)

    arm = MujocoArm(model, robot.stiffness, robot.damping)
    start, target = pos_csv[0], pos_csv[-1]
    data = mujoco.MjData(model)
    data.qpos[:] = start - arm.static_deflection(start)
    data.qvel[:] = 0.0
    for c in ctrl:
        data.ctrl[:n] = c
        mujoco.mj_step(model, data)
    delta, delta_rate = target - data.qpos, -data.qvel.copy()
    v_d = 0.5 * float(np.sum(robot.stiffness * (target - data.qpos) ** 2))
    _, e_vib, total = arm.energies(target, delta, delta_rate, arm.static_deflection(target))
    return ReferenceResult(v_d, e_vib, total, delta, delta_rate, n_steps)


def _rel(a, b) -> float:
    return abs(float(a) - float(b)) / abs(float(b))


# ---------------------------------------------------------------------------------------------
# Shared fixtures (each compiled once per module).
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lbr4():
    return load_robot("lbr4")


@pytest.fixture(scope="module")
def radau_fast(lbr4):
    return radau_reference(lbr4, fast_a_waypoints(), FAST_DURATION)


@pytest.fixture(scope="module")
def fast_run(lbr4):
    """fast_a, float64, dt 2 ms, 2 Newton iterations, with a 20 s recorded settle window."""
    problem = rollout.make_problem(lbr4, fast_a_waypoints(), FAST_DURATION, dt=0.002, settle=20.0)
    simulate = jax.jit(rollout.simulate, static_argnames="record")
    metrics, record = simulate(problem, jnp.zeros((N_WAYPOINTS, 4)), record=True)
    return problem, metrics, record


# ---------------------------------------------------------------------------------------------
# 1. M(q) and bias against MuJoCo C.
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", ["chain", "mjx"])
@pytest.mark.parametrize("name", ["lbr4", "iiwa7dof"])
def test_terms_match_mujoco(name, backend):
    """M(q) and C(q, q̇)q̇ + g(q) equal mj_fullM and qfrc_bias on 100 random states, float64."""
    robot = load_robot(name)
    n = robot.n_joints
    rng = np.random.default_rng(7)
    q = rng.uniform(-np.pi, np.pi, size=(100, n))
    qd = rng.uniform(-3.0, 3.0, size=(100, n))
    dyn = make_dynamics(robot, backend=backend, dtype=jnp.float64)
    # MJX itself relies on implicit rank promotion, which conftest turns into an error; the
    # library's mjx backend does not lift that yet (reported), so it is lifted here.
    promotion = "allow" if backend == "mjx" else "raise"
    with jax.numpy_rank_promotion(promotion):
        mass, bias = jax.jit(jax.vmap(dyn.terms))(jnp.asarray(q), jnp.asarray(qd))
    assert mass.dtype == jnp.float64 and bias.dtype == jnp.float64
    arm = MujocoArm(robot.mj_model, robot.stiffness)
    for i in range(q.shape[0]):
        mass_ref, bias_ref = arm.terms(q[i], qd[i])
        err_m = np.max(np.abs(np.asarray(mass[i]) - mass_ref)) / np.max(np.abs(mass_ref))
        err_b = np.max(np.abs(np.asarray(bias[i]) - bias_ref)) / np.max(np.abs(bias_ref))
        assert err_m < _DYNAMICS_TOLERANCE, (i, err_m)
        assert err_b < _DYNAMICS_TOLERANCE, (i, err_b)


# ---------------------------------------------------------------------------------------------
# 2. Measured order of the integrator.
# ---------------------------------------------------------------------------------------------

_ORDER_DURATION = 0.5  # [s] the fast_a move in 0.5 s (E_vib ≈ 0.04 J)
# Steps per knot interval: h = T/176 … T/1408 (gl2); gl3 is coarser, so that its errors stay far
# above rounding (1e-13 of the state) at the finest h. gl4 starts at 8: at 1, 2 and 4 steps per
# interval it is not yet in its asymptotic range (measured local slopes 3.6, 5.9, 7.6, 7.9 from
# 1 to 16).
_ORDER_MULTIPLES = {"gl2": (16, 32, 64, 128), "gl3": (4, 8, 16, 32), "gl4": (8, 16, 32)}
_ORDER_REFERENCE_MULTIPLE = 512
_ORDER_NEWTON = 4


def _gl_final_state(robot: Robot, waypoints, duration: float, newton_iterations: int,
                    integrator: str = "gl2"):
    """Jitted map (n_steps, stage drive) → (δ(T), δ̇(T)) with ``gauss_step``, one compilation.

    The step h = T / n_steps and the step count are traced, so every step size runs through the
    same executable (rollout.simulate would compile once per step size).
    """
    dyn = make_dynamics(robot)
    k = jnp.asarray(robot.stiffness)
    damping = jnp.asarray(robot.damping)
    start = jnp.asarray(waypoints[0])
    delta0 = jnp.asarray(MujocoArm(robot.mj_model, robot.stiffness).static_deflection(waypoints[0]))

    @jax.jit
    def run(n_steps, pos, vel, acc):
        h = duration / n_steps

        def body(i, state):
            drive = StageDrive(pos[i], vel[i], acc[i])
            return gauss_step(dyn, k, damping, h, state, drive, newton_iterations)[0]

        state0 = initial_state(dyn, delta0, start, stages)
        state = jax.lax.fori_loop(0, n_steps, body, state0)
        return state.deflection, state.deflection_rate

    max_steps = (N_WAYPOINTS + 1) * _ORDER_REFERENCE_MULTIPLE
    tableau = TABLEAUS[integrator]
    stages = tableau.b.size

    def final_state(n_steps: int):
        times = stage_times(0.0, duration / n_steps, n_steps, tableau).reshape(-1)
        b = traj.spline_basis(times, duration, waypoints.shape[0] - 2)
        padded = []
        for m in (b.pos, b.vel, b.acc):
            x = np.zeros((max_steps, stages, waypoints.shape[1]))
            x[:n_steps] = (m @ waypoints).reshape(n_steps, stages, -1)
            padded.append(jnp.asarray(x))
        return run(n_steps, *padded)

    return final_state


@pytest.mark.parametrize("integrator", ["gl2", "gl3", "gl4"])
def test_gauss_legendre_order(lbr4, integrator):
    """The slope of log error against log h is 4 ± 0.3 (gl2), 6 ± 0.3 (gl3) or 8 ± 0.3 (gl4) on a
    brisk lbr4 move (T = 0.5 s).

    Error: energy norm √(ΔδᵀKΔδ + Δδ̇ᵀM(B)Δδ̇) of the state at T against the same integrator at
    h = T/5632 (256× more accurate than the finest h tested). 4 Newton iterations, so that the
    simplified-Newton error cannot pollute the slope (measured: slope 3.988 with 4 and with 3,
    whose errors agree to 4 digits; with 2 the errors move by up to 2.5%). Every step ends on a
    spline knot: the spline's θ''' jumps at the knots, and a knot inside a step reduces the
    global order to 2 (measured local slopes 3.7, 1.7, 2.8 with the same step counts off-knot).
    """
    w = fast_a_waypoints()
    final_state = _gl_final_state(lbr4, w, _ORDER_DURATION, _ORDER_NEWTON, integrator)
    ref_d, ref_v = final_state((N_WAYPOINTS + 1) * _ORDER_REFERENCE_MULTIPLE)
    mass_b, _ = MujocoArm(lbr4.mj_model, lbr4.stiffness).terms(w[-1], np.zeros(4))
    steps, errors = [], []
    for m in _ORDER_MULTIPLES[integrator]:
        n_steps = (N_WAYPOINTS + 1) * m
        d, v = final_state(n_steps)
        dd, dv = np.asarray(d - ref_d), np.asarray(v - ref_v)
        errors.append(np.sqrt(np.sum(lbr4.stiffness * dd * dd) + dv @ mass_b @ dv))
        steps.append(_ORDER_DURATION / n_steps)
    slope = np.polyfit(np.log(steps), np.log(errors), 1)[0]
    assert abs(slope - _ORDER[integrator]) < _ORDER_TOLERANCE, (slope, errors)


# ---------------------------------------------------------------------------------------------
# 3. fast_a against Radau, MuJoCo C replay, and float32.
# ---------------------------------------------------------------------------------------------


def test_spline_drive_matches_spline_basis():
    """The per-interval polynomials the references use reproduce spline_basis to round-off."""
    w = fast_a_waypoints()
    drive = SplineDrive(w, FAST_DURATION)
    times = np.random.default_rng(3).uniform(-0.1, FAST_DURATION + 0.1, 400)
    b = traj.spline_basis(times, FAST_DURATION, N_WAYPOINTS)
    got = np.array([np.concatenate(drive(t)) for t in times])
    expected = np.concatenate([b.pos @ w, b.vel @ w, b.acc @ w], axis=1)
    scale = np.max(np.abs(expected), axis=0)
    assert np.max(np.abs(got - expected) / scale) < 1e-12


def test_radau_energy_noise(radau_fast):
    """The reference's E_vib from potential totals agrees with its deviation form."""
    r = radau_fast
    assert _rel(r.residual_vibration_energy_total, r.residual_vibration_energy) < _NOISE_TOLERANCE


def test_fast_a_matches_radau(fast_run, radau_fast):
    """V_d and E_vib of fast_a (dt 2 ms, 2 Newton iterations) within 0.5% of Radau rtol 1e-11."""
    _, metrics, _ = fast_run
    assert bool(metrics.ok)
    assert _rel(metrics.residual_elastic_energy, radau_fast.residual_elastic_energy) < (
        _RADAU_TOLERANCE
    )
    assert _rel(metrics.residual_vibration_energy, radau_fast.residual_vibration_energy) < (
        _RADAU_TOLERANCE
    )


@pytest.mark.parametrize("integrator,dt,newton_iterations", [
    ("gl3", 0.005, 1),  # order 6 at 2.5× the paper's step, one Newton iteration
    ("gl4", 0.02, 3),  # order 8 at 10× the paper's step, converged (measured: 4e-6 and 4e-4)
])
def test_fast_a_at_longer_step_matches_radau(lbr4, radau_fast, integrator, dt, newton_iterations):
    """The 3- and 4-stage integrators at longer steps still put V_d and E_vib of fast_a within
    0.5% of Radau rtol 1e-11."""
    problem = rollout.make_problem(lbr4, fast_a_waypoints(), FAST_DURATION, dt=dt, settle=0.0,
                                   newton_iterations=newton_iterations, integrator=integrator)
    assert problem.stages == TABLEAUS[integrator].b.size
    metrics = jax.jit(rollout.simulate)(problem, jnp.zeros((N_WAYPOINTS, 4)))
    assert bool(metrics.ok)
    assert _rel(metrics.residual_elastic_energy, radau_fast.residual_elastic_energy) < (
        _RADAU_TOLERANCE
    )
    assert _rel(metrics.residual_vibration_energy, radau_fast.residual_vibration_energy) < (
        _RADAU_TOLERANCE
    )


def test_fast_a_matches_mujoco_replay(fast_run, radau_fast, lbr4, tmp_path):
    """V_d and E_vib within 1% of MuJoCo C replaying the exported MJCF and CSV with RK4 0.1 ms."""
    replay = mujoco_replay(lbr4, fast_a_waypoints(), FAST_DURATION, str(tmp_path))
    _, metrics, _ = fast_run
    for ours, theirs in (
        (metrics.residual_elastic_energy, replay.residual_elastic_energy),
        (metrics.residual_vibration_energy, replay.residual_vibration_energy),
    ):
        assert _rel(ours, theirs) < _REPLAY_TOLERANCE
    # The two references agree with each other as well.
    assert _rel(replay.residual_vibration_energy, radau_fast.residual_vibration_energy) < (
        _RADAU_TOLERANCE
    )


def test_fast_a_float32_matches_float64(fast_run, lbr4):
    """fast_a in float32 (with x64 enabled) gives V_d and E_vib within 1% of float64."""
    _, metrics64, _ = fast_run
    problem = rollout.make_problem(
        lbr4, fast_a_waypoints(), FAST_DURATION, dt=0.002, settle=0.0, dtype=jnp.float32
    )
    metrics = jax.jit(rollout.simulate)(problem, jnp.zeros((N_WAYPOINTS, 4), jnp.float32))
    assert metrics.residual_vibration_energy.dtype == jnp.float32
    assert bool(metrics.ok)
    assert _rel(metrics.residual_elastic_energy, metrics64.residual_elastic_energy) < (
        _FLOAT32_TOLERANCE
    )
    assert _rel(metrics.residual_vibration_energy, metrics64.residual_vibration_energy) < (
        _FLOAT32_TOLERANCE
    )


# ---------------------------------------------------------------------------------------------
# 4. Undamped energy conservation after T.
# ---------------------------------------------------------------------------------------------


def _settle_energy_drift(problem, record) -> float:
    """max |E(t) − E(T)| / E(T) over the recorded settle window (motors held at the target)."""
    i0 = problem.n_steps
    energy = jax.jit(
        jax.vmap(
            lambda d, v: vibration_energy(
                problem.dynamics,
                problem.stiffness,
                problem.target,
                d,
                v,
                problem.target_deflection,
            )
        )
    )(record.deflection[i0:], record.deflection_rate[i0:])
    energy = np.asarray(energy)
    assert energy.shape[0] == problem.n_settle + 1
    return float(np.max(np.abs(energy - energy[0])) / energy[0])


def test_energy_drift_fast_a(fast_run):
    """fast_a's residual vibration (E ≈ 3.7e-5 J) keeps its energy to 1e-6 over 20 s, 2 Newton."""
    problem, _, record = fast_run
    assert problem.newton_iterations == 2
    assert _settle_energy_drift(problem, record) < _DRIFT_TOLERANCE


def test_energy_drift_brisk_move(lbr4):
    """A brisk move (fast_a in 0.5 s, E ≈ 0.04 J) keeps its energy to 1e-6 over 20 s, 3 Newton.

    With the default 2 simplified-Newton iterations the drift is 2.5e-6 (Newton residual
    5e-3 Nm; 1.3e-4 before the second-order predictor): the stage equations are not solved well
    enough for the method's symmetry to hold. 3 iterations give 2.7e-8, 4 the same.
    """
    problem = rollout.make_problem(
        lbr4, fast_a_waypoints(), _ORDER_DURATION, dt=0.002, settle=20.0, newton_iterations=3
    )
    simulate = jax.jit(rollout.simulate, static_argnames="record")
    _, record = simulate(problem, jnp.zeros((N_WAYPOINTS, 4)), record=True)
    assert _settle_energy_drift(problem, record) < _DRIFT_TOLERANCE


# ---------------------------------------------------------------------------------------------
# 5. Gradient against finite differences; 6. eager, jit and vmap agree.
# ---------------------------------------------------------------------------------------------

_FD_EPS = 1e-6  # [rad] along unit directions; truncation and round-off both ~1e-10 relative


@pytest.fixture(scope="module")
def coarse_fast_a(lbr4):
    """fast_a at dt 4 ms with a short settle window, and its jitted simulate.

    Items 5 and 6 share it, so that one compiled ``simulate`` serves both (the eager run compiles
    its scans anyway, so a smaller problem would not be much cheaper).
    """
    problem = rollout.make_problem(lbr4, fast_a_waypoints(), FAST_DURATION, dt=0.004, settle=0.2)
    return problem, jax.jit(rollout.simulate)


def test_gradient_matches_finite_differences(coarse_fast_a):
    """jax.grad of E_vib w.r.t. the increments equals central differences of the discrete map.

    fast_a at dt 4 ms (the map, not the ODE, is differentiated), float64: 4 random unit
    directions and 3 single components.
    """
    problem, simulate = coarse_fast_a

    def e_vib(increments):
        return rollout.simulate(problem, increments).residual_vibration_energy

    def value(increments):
        return float(simulate(problem, increments).residual_vibration_energy)

    grad = np.asarray(jax.jit(jax.grad(e_vib))(jnp.zeros((N_WAYPOINTS, 4))))
    assert np.all(np.isfinite(grad))
    rng = np.random.default_rng(11)
    directions = [rng.standard_normal((N_WAYPOINTS, 4)) for _ in range(4)]
    directions = [d / np.linalg.norm(d) for d in directions]
    for idx in ((0, 0), (4, 1), (9, 3)):
        d = np.zeros((N_WAYPOINTS, 4))
        d[idx] = 1.0
        directions.append(d)
    for d in directions:
        step = _FD_EPS * jnp.asarray(d)
        fd = (value(step) - value(-step)) / (2 * _FD_EPS)
        analytic = float(np.sum(grad * d))
        assert abs(fd - analytic) < _GRADIENT_TOLERANCE * abs(analytic), (d, fd, analytic)


# Absolute floors for the two metrics that are small differences of large numbers.
_ABSOLUTE_FLOOR = {
    "newton_residual": 1e-10,  # [Nm] a difference of ~100 Nm forces: 1e-12 of them
    "tip_amplitude": 1e-15,  # [m] a difference of ~1 m tip positions: a few ulp
}


def _assert_same_metrics(a, b, i=None):
    """Every Metrics field of a equals b's (row i of a if given) to 1e-12 relative.

    The Newton residual and the tip amplitude are small differences of large numbers, so their
    last bits differ between batched and single kernels; they get an absolute floor.
    """
    for name in rollout.Metrics._fields:
        x = np.asarray(getattr(a, name))
        x = x if i is None else x[i]
        y = np.asarray(getattr(b, name))
        if name == "ok":
            assert bool(x) and bool(y), (name, i)
            continue
        tolerance = max(_BATCH_TOLERANCE * abs(float(y)), _ABSOLUTE_FLOOR.get(name, 0.0))
        assert abs(float(x) - float(y)) <= tolerance, (name, i, x, y)


def test_eager_jit_vmap_agree(coarse_fast_a):
    """simulate un-jitted, under jit, and under vmap over 64 trajectories gives the same Metrics.

    Row i of the vmapped batch equals the jitted single run of increments i to 1e-12 relative.
    """
    problem, single = coarse_fast_a
    increments = jnp.asarray(np.random.default_rng(5).normal(scale=2e-3, size=(64, N_WAYPOINTS, 4)))
    eager = rollout.simulate(problem, increments[0])
    jitted = single(problem, increments[0])
    _assert_same_metrics(eager, jitted)

    batched = jax.jit(jax.vmap(rollout.simulate, in_axes=(None, 0)))(problem, increments)
    assert batched.residual_vibration_energy.shape == (64,)
    for i in range(64):
        _assert_same_metrics(batched, single(problem, increments[i]), i)
