"""Time-parallel windows (``flexjax.windows``) against the serial simulation.

The serial ``rollout.simulate`` is the reference (itself tested against SciPy Radau and MuJoCo C,
tests/test_reference.py). The windowed result is exact for one window; for several it is the
serial state up to what the Newton corrections leave, measured here and asserted with a modest
margin. The sweep's algebra is checked in closed form with an affine segment map, for which one
pass is exact. The Pallas segment kernel (interpreted on this CPU) must equal the scan segment to
round-off. Short horizons and few lanes: the cost is the XLA compiles.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flexjax as fj
from flexjax import lanes, rollout, windows
from flexjax.errors import ConfigError

A_DEG = [-48.2, -20.4, 42.8, 66.9]  # experiment A's start and target (configs fast_a, quick_a)
B_DEG = [-40.7, -33.1, 70.1, 62.5]


def _problem(model="lbr4", joints=None, integrator="gl3", dt=0.01, newton=1, duration=2.0,
             settle=0.0, start_deg=None, target_deg=None, waypoints=4):
    robot = fj.load_robot(model, joints=joints)
    n = robot.n_joints
    start = np.radians(A_DEG[:n] if start_deg is None else start_deg)
    target = np.radians(B_DEG[:n] if target_deg is None else target_deg)
    w = fj.initial_waypoints(start, target, waypoints)
    return fj.make_problem(robot, w, duration, dt=dt, settle=settle, newton_iterations=newton,
                           integrator=integrator, dtype=jnp.float64)


def _increments(problem, batch, deg=1.0, seed=0):
    rng = np.random.default_rng(seed)
    shape = (batch, problem.n_waypoints, problem.n_joints)
    return jnp.asarray(np.radians(rng.uniform(-deg, deg, shape)))


def _deviation(out, ref) -> dict[str, float]:
    """Largest relative deviation of each energy at arrival over the lanes."""
    return {f: float(np.max(np.abs(np.asarray(getattr(out, f)) / np.asarray(getattr(ref, f))
                                   - 1.0)))
            for f in rollout.AT_ARRIVAL}


# --------------------------------------------------------------------------------------------
# The cut of the horizon.


@pytest.mark.parametrize("n_steps, n_windows, expect_windows, expect_steps", [
    (1595, 29, 29, 55),  # experiment A at paper scale: 29 windows of 55 steps exactly
    (10, 3, 3, 4),       # 4, 4, 2
    (10, 4, 4, 3),       # 3, 3, 3, 1
    (9, 4, 3, 3),        # ⌈9/4⌉ = 3 steps leaves only 3 windows: fewer, none empty
    (7, 7, 7, 1),
    (5, 9, 5, 1),        # more windows than steps: one step each
    (200, 1, 1, 200),
])
def test_cut_covers_the_horizon_exactly(n_steps, n_windows, expect_windows, expect_steps):
    cw = windows.cut(n_steps, n_windows)
    start, length = np.asarray(cw.start), np.asarray(cw.length)
    assert start.size == length.size == expect_windows <= n_windows
    assert cw.steps == expect_steps == length.max()
    assert start[0] == 0 and np.all(length >= 1)
    np.testing.assert_array_equal(start[1:], start[:-1] + length[:-1])  # contiguous
    assert start[-1] + length[-1] == n_steps  # ends at n
    assert np.all(length[:-1] == cw.steps)  # all full but the last
    covered = np.concatenate([np.arange(s, s + m) for s, m in zip(start, length)])
    np.testing.assert_array_equal(covered, np.arange(n_steps))


@pytest.mark.parametrize("n_windows", [0, -1])
def test_cut_refuses_fewer_than_one_window(n_windows):
    with pytest.raises(ValueError, match="windows must be >= 1"):
        windows.cut(100, n_windows)


# --------------------------------------------------------------------------------------------
# The 4-joint arm against the serial simulation.


@pytest.fixture(scope="module")
def lbr4():
    """lbr4 (4 joints, K = 1e4/5e3 Nm/rad, 15-55 Hz modes), experiment A's move in 2 s, gl3 at
    10 ms (200 steps) with one Newton iteration (fast_a's), three lanes of ±1 degree: the serial
    Metrics and those of (W, passes) = (1, 2), (4, 1), (4, 2), as one program (one compile)."""
    p = _problem("lbr4")
    x = _increments(p, 3)
    runs = ((1, 2), (4, 1), (4, 2))

    @jax.jit
    def all_runs(x):
        ref = jax.vmap(lambda v: fj.simulate(p, v, tip=False))(x)
        return ref, [windows.simulate_windows(p, x, w, passes=k) for w, k in runs]

    ref, out = all_runs(x)
    assert np.all(np.asarray(ref.ok))
    return ref, dict(zip(runs, out))


def test_one_window_is_the_serial_simulation(lbr4):
    """W = 1: one segment from rest over the whole motion, no correction: the serial run's
    arithmetic (measured 2e-13 relative in E_vib, 3e-15 in V_d)."""
    ref, run = lbr4
    out = run[1, 2]  # passes are ignored for one window
    for f, dev in _deviation(out, ref).items():
        assert dev < 1e-9, (f, dev)
    np.testing.assert_allclose(out.newton_residual, ref.newton_residual, rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(out.ok, ref.ok)
    assert np.all(np.asarray(out.peak_residual_torque) == 0)
    assert np.all(np.asarray(out.tip_amplitude) == 0)


def test_four_windows_converge_to_the_serial_simulation(lbr4):
    """W = 4 windows of 50 steps. Measured (this float64 CPU build): after pass 1 E_vib 2.0e-3
    and V_d 1.7e-5 relative; after pass 2 E_vib 1.1e-5 and V_d 4.8e-7 (180x and 37x closer).
    With one Newton iteration a window's end depends to first order on the stage accelerations
    it starts from (the predictor), which Φ leaves out; so pass 1 is only first-order exact and
    the passes converge linearly (2 Newton iterations: pass 1 1.3e-4, pass 2 9.6e-8)."""
    ref, run = lbr4
    one, two = _deviation(run[4, 1], ref), _deviation(run[4, 2], ref)
    assert two["residual_vibration_energy"] < 1e-4, two  # measured 1.1e-5
    assert two["residual_elastic_energy"] < 5e-6, two  # measured 4.8e-7
    assert one["residual_vibration_energy"] < 2e-2, one  # measured 2.0e-3
    for f in rollout.AT_ARRIVAL:  # the second pass corrects what the first left
        assert two[f] * 10 < one[f], (f, one, two)
    assert np.all(np.asarray(run[4, 2].ok))


def test_four_windows_report_the_serial_newton_residual(lbr4):
    ref, run = lbr4
    np.testing.assert_allclose(run[4, 2].newton_residual, ref.newton_residual, rtol=1e-2)


# --------------------------------------------------------------------------------------------
# The correction in closed form: an affine segment map, and the near-linear 1-joint arm.


def _affine_segment(n_windows, n, s, seed=5):
    """A ``windows.Segment`` whose window k maps a lane's start x = (δ, δ̇) to
    A_k x + G_k θ_1 + e (k_0 + 2 m) (θ_1 the lane's first interior waypoint, so lanes differ;
    k_0 and m the window's first step and length, so windows must get their own), its end stage
    accelerations to C_k x, and leaves M̄ as it is; residual 1e-12 (k + 1). Returns the segment
    and the closed form's step x → (A_k x + G_k θ_1 + e (k_0 + 2 m))."""
    rng = np.random.default_rng(seed)
    a = jnp.asarray(np.eye(2 * n) + 0.3 * rng.normal(size=(n_windows, 2 * n, 2 * n)))
    g = jnp.asarray(1e-4 * rng.normal(size=(n_windows, 2 * n, n)))  # states of a few mrad
    c = jnp.asarray(rng.normal(size=(n_windows, s * n, 2 * n)))
    e = jnp.asarray(1e-7 * rng.normal(size=2 * n))

    def step(k, x, theta_1, k0, m):  # (B, 2n) → (B, 2n)
        return (jnp.einsum("ij,bj->bi", a[k], x) + jnp.einsum("ij,bj->bi", g[k], theta_1)
                + (k0 + 2.0 * m) * e[None, :])

    def segment(problem, w, state, starts, lengths, steps):
        W, L = state.deflection.shape[:2]
        w = jnp.tile(w, (1, L // w.shape[1], 1, 1))  # lane l: waypoint group l mod G
        assert W == n_windows and len(starts) == len(lengths) == W
        x = jnp.concatenate([state.deflection, state.deflection_rate], axis=-1)  # (W, L, 2n)
        end = jnp.stack([step(k, x[k], w[k, :, 1], starts[k], lengths[k]) for k in range(W)])
        acc = jnp.einsum("kij,klj->kli", c, x).reshape(W, L, s, n)
        res = jnp.broadcast_to(1e-12 * jnp.arange(1.0, W + 1.0)[:, None], (W, L))
        return windows.SegmentState(end[..., :n], end[..., n:], acc, state.frozen_mass), res

    return segment, step


def test_one_pass_is_exact_for_an_affine_segment_map():
    """For segments affine in the start state the corrected sweep is the serial composition
    x_{k+1} = A_k x_k + G_k θ_1 + e (k_0 + 2 m) from the exact start (rest, static deflection),
    whatever the guesses; Φ by forward differences is then exact but for rounding, ~1e-16 |x| /
    1e-8 of the state (measured: pass 1 8.1e-11 relative in E_vib and 1.2e-11 in V_d; pass 2,
    which starts every window from the exact state, 4e-16)."""
    p = _problem("lbr4", joints=("joint1", "joint2"))
    n, s, n_windows, batch = p.n_joints, p.stages, 5, 3
    x = _increments(p, batch, seed=1)
    segment, step = _affine_segment(n_windows, n, s)
    cw = windows.cut(p.n_steps, n_windows)

    @jax.jit
    def expected(x):
        w = rollout.waypoints(p, x)  # (B, P, n)
        state = jnp.concatenate([jnp.broadcast_to(p.start_deflection, (batch, n)),
                                 jnp.zeros((batch, n))], axis=-1)
        for k in range(n_windows):
            state = step(k, state, w[:, 1], cw.start[k], cw.length[k])
        zero = jnp.zeros(batch)
        return jax.vmap(lambda *v: rollout.metrics_at_arrival(p, *v))(
            w[:, -1], state[:, :n], state[:, n:], zero, zero, zero + 1e-12 * n_windows)

    both = jax.jit(lambda x: [windows.simulate_windows(p, x, n_windows, passes=k,
                                                       segment=segment) for k in (1, 2)])(x)
    expect = expected(x)
    for passes, out, tol in zip((1, 2), both, (1e-9, 1e-13)):
        for f, dev in _deviation(out, expect).items():
            assert dev < tol, (passes, f, dev)
        np.testing.assert_allclose(out.newton_residual, 1e-12 * n_windows, rtol=1e-12)
        assert np.all(np.asarray(out.ok))


def test_near_linear_single_joint_arm_is_corrected_in_one_pass():
    """The 1-joint arm (a pendulum on a stiff spring, 30° in 2 s): its deflection enters the
    dynamics nearly linearly, so one pass of first-order corrections already reaches the serial
    state. Measured (gl3, one Newton iteration, 200 steps): pass 1 with 3 windows (67, 67, 66
    steps: the last one shorter) 3.1e-11 relative (with 7 windows 7.7e-12; pass 2 2.3e-15)."""
    p = _problem("single", start_deg=[0.0], target_deg=[30.0])
    x = _increments(p, 3)
    assert [int(m) for m in windows.cut(p.n_steps, 3).length] == [67, 67, 66]
    ref, out = jax.jit(lambda x: (jax.vmap(lambda v: fj.simulate(p, v, tip=False))(x),
                                  windows.simulate_windows(p, x, 3, passes=1)))(x)
    dev = _deviation(out, ref)
    assert max(dev.values()) < 3e-10, dev
    assert np.all(np.asarray(out.ok))


def test_quasi_static_guess_is_the_static_deflection_and_its_rate():
    """The windows' start guess against ``energy.static_deflection`` (Newton's method to
    round-off) at random motor angles, and its rate against forward mode through that solve
    along random θ̇: measured 2.4e-9 and 4.8e-9 relative (four fixed-point iterations; the
    central difference at 1e-3 s instead of 1e-4 s leaves 9.5e-8 in the rate)."""
    from flexjax import energy

    p = _problem("lbr4")
    rng = np.random.default_rng(3)
    theta = jnp.asarray(np.radians(rng.uniform(-60, 60, (2, 3, 4))))
    rate = jnp.asarray(rng.normal(0, 0.3, (2, 3, 4)))
    d, dd = jax.jit(lambda a, b: windows._quasi_static(p, a, b))(theta, rate)
    exact = jax.vmap(lambda q: energy.static_deflection(p.dynamics, p.stiffness, q))
    d_ref, dd_ref = jax.jvp(exact, (theta.reshape(-1, 4),), (rate.reshape(-1, 4),))
    for got, ref, tol in ((d, d_ref, 1e-8), (dd, dd_ref, 2e-8)):
        ref = ref.reshape(got.shape)
        assert float(jnp.max(jnp.abs(got - ref)) / jnp.max(jnp.abs(ref))) < tol
    assert float(jnp.max(jnp.abs(dd_ref))) > 1e-3  # the rates are not trivially zero


# --------------------------------------------------------------------------------------------
# The Pallas segment kernel.


@pytest.mark.parametrize("integrator, layout", [("gl3", "stages"), ("gl2", "lanes")])
def test_pallas_segments_equal_the_scan_segments(integrator, layout):
    """``lanes.simulate_segments_pallas`` (interpreted) against ``windows.segment_scan`` for the
    same inputs: 2 windows of 17 and 23 steps (a program's loop runs its own window's length),
    3 lanes in blocks of 4 (a padded lane), starts near the static deflection with a small
    rate, random predictor accelerations and M̄ = M(θ_0 − δ). Measured ≤ 1.2e-15 relative."""
    p = _problem("lbr4", joints=("joint1", "joint2"), integrator=integrator, duration=0.4,
                 start_deg=[0.0, 0.0], target_deg=[10.0, 20.0], waypoints=3)
    assert p.n_steps == 40
    n, s, n_windows, n_lanes = p.n_joints, p.stages, 2, 3
    starts, lengths = np.array([0, 17]), np.array([17, 23])
    rng = np.random.default_rng(2)
    x = _increments(p, n_windows * n_lanes)
    w = rollout.waypoints(p, x).reshape(n_windows, n_lanes, -1, n)
    d = p.start_deflection[None, None] + jnp.asarray(rng.normal(0, 1e-6, (n_windows, n_lanes, n)))
    v = jnp.asarray(rng.normal(0, 1e-4, (n_windows, n_lanes, n)))
    acc = jnp.asarray(rng.normal(0, 1e-2, (n_windows, n_lanes, s, n)))
    mass = jax.vmap(jax.vmap(lambda q: p.dynamics.terms(q, jnp.zeros_like(q))[0]))(w[:, :, 0] - d)
    state = windows.SegmentState(d, v, acc, mass)
    (ref, ref_res), (out, res) = jax.jit(lambda st: (
        windows.segment_scan(p, w, st, starts, lengths, 23),
        lanes.simulate_segments_pallas(p, w, st, starts, lengths, 23, block=4, layout=layout)))(
        state)
    for name, a, b in zip(windows.SegmentState._fields, ref, out):
        assert b.shape == a.shape, name
        scale = float(jnp.max(jnp.abs(a)))
        assert float(jnp.max(jnp.abs(b - a))) <= 1e-10 * scale, name
    np.testing.assert_allclose(res, ref_res, rtol=1e-10)
    # the windows moved: the comparison is not of states left as they came in
    assert float(jnp.max(jnp.abs(ref.deflection - d))) > 1e-3


# --------------------------------------------------------------------------------------------
# Bad input.


def test_simulate_windows_refuses_a_settle_window_and_no_pass():
    p = _problem("single", start_deg=[0.0], target_deg=[30.0], settle=0.1)
    x = _increments(p, 2)
    with pytest.raises(ValueError, match="motion_only"):
        windows.simulate_windows(p, x, 4)
    q = rollout.motion_only(p)
    for passes in (0, -1):
        with pytest.raises(ValueError, match="passes must be >= 1"):
            windows.simulate_windows(q, x, 4, passes=passes)


@pytest.mark.parametrize("value", [0, 1025, 2.5, True, "many"])
def test_config_windows_out_of_range_is_a_config_error(value):
    from flexjax.io.config import load_config, with_overrides

    with pytest.raises(ConfigError, match="simulation.windows") as info:
        with_overrides(load_config("fast_a"), {"simulation.windows": value})
    assert info.value.field == "simulation.windows"
    assert with_overrides(load_config("fast_a"), {"simulation.windows": 1024}) \
        .simulation.windows == 1024


def _resolved_windows(monkeypatch, backend, **over):
    """``make_optimisation``'s windows for fast_a with ``over`` (config keys), the default
    backend reported as ``backend`` (the resolution only; nothing is compiled)."""
    from flexjax import experiments
    from flexjax.io.config import load_config, with_overrides

    monkeypatch.setattr(jax, "default_backend", lambda: backend)
    cfg = with_overrides(load_config("fast_a"), {"simulation.windows": "auto", **over})
    return experiments.make_optimisation(experiments.make_setup(cfg)).windows


def test_auto_windows_fill_a_gpu_with_a_small_swarm(monkeypatch):
    """"auto": on a GPU with a Pallas kernel, the segment kernel's lanes layout (a thread a
    lane, experiments.SEGMENT_LAYOUT): fast_a's 64 particles (9 lanes a window) get
    67,584 // 576 = 117 windows by the thread budget, cut to 495 // 55 = 9 by the shortest
    window; experiment A's 1,595 steps at gl3 12.5 ms 1,595 // 55 = 29, as do 100 particles
    (75 by the budget); above 128 particles (where 7 windows did not pay at 256 on an H100) 1.
    The default stays 1."""
    from flexjax import experiments
    from flexjax.io.config import load_config

    assert load_config("fast_a").simulation.windows == 1
    assert experiments.SEGMENT_LAYOUT == "lanes"
    assert experiments.AUTO_WINDOW_THREADS // (64 * 9) == 117
    expa = {"task.duration_s": 20.0, "simulation.dt": 0.0125}
    for kernel in ("pallas-stages", "pallas"):
        gpu = {"simulation.kernel": kernel}
        assert _resolved_windows(monkeypatch, "gpu", **gpu) == 495 // 55 == 9
        assert _resolved_windows(monkeypatch, "gpu", **gpu, **expa) == 1595 // 55 == 29
        assert _resolved_windows(monkeypatch, "gpu", **gpu, **expa,
                                 **{"optimizer.swarm": 100}) == 29
        assert _resolved_windows(monkeypatch, "gpu", **gpu, **expa,
                                 **{"optimizer.swarm": 129}) == 1
    # where the budget binds: 128 particles are 1,152 threads a window
    monkeypatch.setattr(experiments, "AUTO_WINDOW_THREADS", 1152 * 19 + 1151)
    assert _resolved_windows(monkeypatch, "gpu", **expa, **{"simulation.kernel": "pallas",
                                                            "optimizer.swarm": 128}) == 19


def test_auto_windows_are_one_where_windows_do_not_pay_or_cannot_run(monkeypatch):
    """"auto" is 1 on a CPU (throughput-bound: windows only add work), with the scan or the
    LLVM kernel, in float32 and for an objective over the settle window; an explicit count
    stands."""
    stages = {"simulation.kernel": "pallas-stages"}
    assert _resolved_windows(monkeypatch, "cpu") == 1
    assert _resolved_windows(monkeypatch, "cpu", **stages) == 1
    assert _resolved_windows(monkeypatch, "gpu", **{"simulation.kernel": "scan"}) == 1
    assert _resolved_windows(monkeypatch, "gpu", **stages, **{"simulation.dtype": "float32"}) == 1
    assert _resolved_windows(monkeypatch, "cpu", **{"simulation.kernel": "scan",
                                                    "simulation.windows": 4}) == 4


def test_cli_windows_zero_is_one_line_exit_2(tmp_path, capsys):
    from flexjax.cli import main

    out = tmp_path / "out"
    code = main(["optimize", "fast_a", "--set", "simulation.windows=0", "--out", str(out),
                 "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith("flexjax: error: simulation.windows"), err[0]
    assert not out.exists()


def test_windows_need_an_objective_at_arrival_and_a_segment_kernel():
    """The config admits only objectives at arrival, so an objective over the settle window
    reaches ``make_optimisation`` only through a hand-built config; "llvm" has no segment
    entry: both are refused naming ``simulation.windows``."""
    from flexjax import experiments
    from flexjax.io.config import load_config, with_overrides

    with pytest.raises(ConfigError, match="optimizer.objective"):
        with_overrides(load_config("fast_a"), {"optimizer.objective": "peak_residual_torque"})
    cfg = with_overrides(load_config("fast_a"), {"simulation.windows": 4,
                                                 "simulation.kernel": "scan"})
    peak = dataclasses.replace(cfg, optimizer=dataclasses.replace(
        cfg.optimizer, objective="peak_residual_torque"))
    with pytest.raises(ConfigError, match="simulation.windows") as info:
        experiments.make_optimisation(experiments.make_setup(peak))
    assert info.value.field == "simulation.windows" and "arrival" in info.value.message
    llvm = with_overrides(cfg, {"simulation.kernel": "llvm"})
    with pytest.raises(ConfigError, match="simulation.windows") as info:
        experiments.make_optimisation(experiments.make_setup(llvm))
    assert info.value.field == "simulation.windows" and "llvm" in info.value.message
    f32 = with_overrides(cfg, {"simulation.dtype": "float32"})
    with pytest.raises(ConfigError, match="simulation.windows") as info:
        experiments.make_optimisation(experiments.make_setup(f32))
    assert info.value.field == "simulation.windows" and "float64" in info.value.message
    # one window: "llvm" as before (resolved, not run here)
    assert experiments.make_optimisation(experiments.make_setup(with_overrides(
        llvm, {"simulation.windows": 1}))).kernel == "llvm"


# --------------------------------------------------------------------------------------------
# CP-PSO with windows.


@pytest.fixture(scope="module")
def pso_runs():
    """fast_a (lbr4, 2 s, gl3 at 4 ms: 500 steps, 10 waypoints) for 2 iterations of a swarm of
    4 from seed 0 with the scan kernel, with 4 windows and with none."""
    from flexjax import experiments
    from flexjax.io.config import load_config, with_overrides

    over = {"optimizer.swarm": 4, "optimizer.iterations": 2, "optimizer.chunk": 2,
            "simulation.kernel": "scan"}
    runs = {}
    for n_windows in (1, 4):
        opt = experiments.make_optimisation(experiments.make_setup(with_overrides(
            load_config("fast_a"), {**over, "simulation.windows": n_windows})))
        assert opt.kernel == "scan"
        runs[n_windows] = experiments.run_pso(opt, [0], None, progress=False)
    return runs


def test_cp_pso_with_windows_finds_the_serial_best(pso_runs):
    """The global best (the initial trajectory, particle 0) and the best-so-far history agree
    within what the windows leave (measured 3.3e-7 relative)."""
    one, four = pso_runs[1]["state"], pso_runs[4]["state"]
    assert np.all(np.isfinite(np.asarray(one.best_fitness)))
    np.testing.assert_allclose(np.asarray(four.global_best_fitness),
                               np.asarray(one.global_best_fitness), rtol=3e-6)
    np.testing.assert_array_equal(np.asarray(four.global_best_position),
                                  np.asarray(one.global_best_position))
    np.testing.assert_allclose(np.asarray(pso_runs[4]["history"]),
                               np.asarray(pso_runs[1]["history"]), rtol=3e-6)


def test_cp_pso_with_windows_follows_the_serial_swarm(pso_runs):
    """Every particle's best fitness agrees (where the ok flags agree: measured ≤ 3.2e-6)."""
    one, four = pso_runs[1]["state"], pso_runs[4]["state"]
    np.testing.assert_allclose(np.asarray(four.best_fitness), np.asarray(one.best_fitness),
                               rtol=3e-5)
    np.testing.assert_array_equal(np.asarray(four.best_position),
                                  np.asarray(one.best_position))


def _primitives(jaxpr) -> list[str]:
    """Every primitive's name in a jaxpr and the jaxprs its equations hold, recursively."""
    names = []
    for eqn in jaxpr.eqns:
        names.append(eqn.primitive.name)
        for v in eqn.params.values():
            for sub in v if isinstance(v, (tuple, list)) else (v,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    names += _primitives(inner)
    return names


@pytest.mark.parametrize("n_windows", [1, 4])
def test_lane_kernel_fitness_on_a_gpu_holds_no_dot(monkeypatch, n_windows):
    """With a lane kernel on a GPU the contractions outside it (the endpoint constraints'
    kinematics, E_vib, the windows' M̄) are traced elementwise: no dot_general, which XLA would
    make a GEMM fusion to autotune while compiling. The scan keeps its dots (the check can
    see them). Traced only (the GPU is simulated by ``jax.default_backend``)."""
    from flexjax import experiments
    from flexjax.io.config import load_config, with_overrides

    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    counts = {}
    for kernel in ("pallas-stages", "scan"):
        cfg = with_overrides(load_config("fast_a"), {
            "simulation.kernel": kernel, "simulation.windows": n_windows,
            "simulation.dtype": "float64", "optimizer.swarm": 4})
        opt = experiments.make_optimisation(experiments.make_setup(cfg))
        x = jnp.zeros((4, opt.params.lower.shape[0]), jnp.float64)
        counts[kernel] = _primitives(jax.make_jaxpr(opt.fitness)(x).jaxpr).count("dot_general")
    assert counts["pallas-stages"] == 0
    assert counts["scan"] > 0
