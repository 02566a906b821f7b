"""Tests for flexjax.trajectory against an independent scipy / direct-solve reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from flexjax import trajectory as tr

_TOLERANCE = 1e-10  # basis vs. reference, both float64
_FD_STEP = 1e-5  # [s] central finite-difference step
_FD_TOLERANCE = 1e-5  # relative to the signal's scale
_DURATION = 1.7  # [s]
_N_JOINTS = 3


def _random_waypoints(n_waypoints, seed=0):
    return np.random.default_rng(seed).normal(size=(n_waypoints + 2, _N_JOINTS))


def _reference(times, duration, waypoints):
    """Direct evaluation: scipy clamped CubicSpline inside, 6×6 quintic solves on end segments."""
    knots = np.linspace(0.0, duration, waypoints.shape[0])
    n = waypoints.shape[0] - 2
    if n > 0:
        spline = CubicSpline(knots, waypoints, bc_type="clamped")
        knot_vel, knot_acc = spline(knots, 1), spline(knots, 2)
    else:
        spline = None
        knot_vel = np.zeros_like(waypoints)
        knot_acc = np.zeros_like(waypoints)
    knot_acc[0] = knot_acc[-1] = 0.0  # quintic ends bring the acceleration to zero

    def quintic(j, t, d):
        t0, t1 = knots[j], knots[j + 1]

        def rows(tt):
            p = np.arange(6)
            r0 = tt**p
            r1 = np.where(p >= 1, p * tt ** np.maximum(p - 1, 0), 0.0)
            r2 = np.where(p >= 2, p * (p - 1) * tt ** np.maximum(p - 2, 0), 0.0)
            return r0, r1, r2

        a0, a1 = rows(0.0), rows(t1 - t0)
        system = np.stack([a0[0], a0[1], a0[2], a1[0], a1[1], a1[2]])
        rhs = np.stack([waypoints[j], knot_vel[j], knot_acc[j]]
                       + [waypoints[j + 1], knot_vel[j + 1], knot_acc[j + 1]])
        coeffs = np.linalg.solve(system, rhs)  # (6, n_joints)
        return rows(t - t0)[d] @ coeffs

    step = duration / (n + 1)
    out = np.zeros((3, len(times), waypoints.shape[1]))
    for i, t in enumerate(times):
        tc = min(max(t, 0.0), duration)
        j = min(int(tc // step), n)
        for d in range(3):
            if t <= 0.0 or t >= duration:
                out[d, i] = waypoints[0] if t <= 0.0 else waypoints[-1]
                if d > 0:
                    out[d, i] = 0.0
            elif j == 0 or j == n:
                out[d, i] = quintic(j, tc, d)
            else:
                out[d, i] = spline(tc, d)
    return out


@pytest.mark.parametrize("n_waypoints", [0, 1, 2, 3, 6])
def test_matches_direct_reference(n_waypoints):
    """basis @ W equals the direct piecewise evaluation with W (linearity in the waypoints)."""
    times = np.linspace(-0.2, _DURATION + 0.2, 301)
    waypoints = _random_waypoints(n_waypoints)
    basis = tr.spline_basis(times, _DURATION, n_waypoints)
    ref = _reference(times, _DURATION, waypoints)
    for got, want in zip(tr.evaluate(basis, waypoints), ref):
        np.testing.assert_allclose(np.asarray(got), want, atol=_TOLERANCE, rtol=0)
    # Also as a plain numpy matrix product.
    np.testing.assert_allclose(basis.pos @ waypoints, ref[0], atol=_TOLERANCE, rtol=0)


@pytest.mark.parametrize("n_waypoints", [0, 1, 2, 5])
def test_passes_through_waypoints(n_waypoints):
    knots = tr.waypoint_times(_DURATION, n_waypoints)
    waypoints = _random_waypoints(n_waypoints, seed=1)
    pos, _, _ = tr.evaluate(tr.spline_basis(knots, _DURATION, n_waypoints), waypoints)
    np.testing.assert_allclose(np.asarray(pos), waypoints, atol=_TOLERANCE, rtol=0)


@pytest.mark.parametrize("n_waypoints", [1, 2, 3, 6])
def test_continuous_at_knots(n_waypoints):
    """θ, θ̇, θ̈ agree on both sides of every knot (C² trajectory)."""
    knots = tr.waypoint_times(_DURATION, n_waypoints)[1:-1]
    eps = 1e-9
    waypoints = _random_waypoints(n_waypoints, seed=2)
    before = tr.evaluate(tr.spline_basis(knots - eps, _DURATION, n_waypoints), waypoints)
    after = tr.evaluate(tr.spline_basis(knots + eps, _DURATION, n_waypoints), waypoints)
    # A 2e-9 s gap moves θ̈ by jerk × 2e-9 (jerk ~ 1e3 rad/s³ here); a real jump would be O(1).
    for b, a in zip(before, after):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("n_waypoints", [0, 1, 2, 4])
def test_zero_velocity_and_acceleration_at_ends(n_waypoints):
    times = np.array([0.0, 1e-12, _DURATION - 1e-12, _DURATION])
    waypoints = _random_waypoints(n_waypoints, seed=3)
    pos, vel, acc = tr.evaluate(tr.spline_basis(times, _DURATION, n_waypoints), waypoints)
    np.testing.assert_allclose(np.asarray(pos[0]), waypoints[0], atol=_TOLERANCE)
    np.testing.assert_allclose(np.asarray(pos[-1]), waypoints[-1], atol=_TOLERANCE)
    # 1e-12 s inside, θ̈ is jerk × 1e-12, not exactly zero.
    np.testing.assert_allclose(np.asarray(vel), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(acc), 0.0, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(acc)[[0, -1]], 0.0)


@pytest.mark.parametrize("n_waypoints", [2, 3, 6])
def test_interior_segments_are_clamped_cubic_spline(n_waypoints):
    knots = tr.waypoint_times(_DURATION, n_waypoints)
    waypoints = _random_waypoints(n_waypoints, seed=4)
    spline = CubicSpline(knots, waypoints, bc_type="clamped")
    times = np.linspace(knots[1], knots[-2], 200)
    got = tr.evaluate(tr.spline_basis(times, _DURATION, n_waypoints), waypoints)
    for d, g in enumerate(got):
        np.testing.assert_allclose(np.asarray(g), spline(times, d), atol=1e-9, rtol=0)


@pytest.mark.parametrize("n_waypoints", [1, 2, 5])
def test_end_quintics_match_spline_at_inner_knots(n_waypoints):
    """The quintic end segments take the cubic spline's θ, θ̇, θ̈ at t_1 and t_N."""
    knots = tr.waypoint_times(_DURATION, n_waypoints)
    waypoints = _random_waypoints(n_waypoints, seed=5)
    spline = CubicSpline(knots, waypoints, bc_type="clamped")
    eps = 1e-10
    times = np.array([knots[1] - eps, knots[-2] + eps])  # inside the first and last segments
    got = tr.evaluate(tr.spline_basis(times, _DURATION, n_waypoints), waypoints)
    for d, g in enumerate(got):
        want = spline(np.array([knots[1], knots[-2]]), d)
        np.testing.assert_allclose(np.asarray(g), want, atol=1e-7, rtol=0)


@pytest.mark.parametrize(
    "make_basis",
    [
        lambda t: tr.spline_basis(t, _DURATION, 0),
        lambda t: tr.spline_basis(t, _DURATION, 1),
        lambda t: tr.spline_basis(t, _DURATION, 4),
        lambda t: tr.quintic_basis(t, _DURATION),
        lambda t: tr.cycloid_basis(t, _DURATION),
    ],
    ids=["spline0", "spline1", "spline4", "quintic", "cycloid"],
)
def test_derivatives_match_finite_differences(make_basis):
    times = np.random.default_rng(6).uniform(0.01, _DURATION - 0.01, size=200)
    mid = make_basis(times)
    plus, minus = make_basis(times + _FD_STEP), make_basis(times - _FD_STEP)
    fd_vel = (plus.pos - minus.pos) / (2 * _FD_STEP)
    fd_acc = (plus.vel - minus.vel) / (2 * _FD_STEP)
    vel_scale = np.max(np.abs(mid.vel)) + 1.0
    acc_scale = np.max(np.abs(mid.acc)) + 1.0
    np.testing.assert_allclose(mid.vel, fd_vel, atol=_FD_TOLERANCE * vel_scale, rtol=0)
    np.testing.assert_allclose(mid.acc, fd_acc, atol=_FD_TOLERANCE * acc_scale, rtol=0)


def test_linearity():
    n = 3
    times = np.linspace(0.0, _DURATION, 101)
    basis = tr.spline_basis(times, _DURATION, n)
    w1, w2 = _random_waypoints(n, 7), _random_waypoints(n, 8)
    combined = tr.evaluate(basis, 2.0 * w1 - 0.5 * w2)
    separate = zip(tr.evaluate(basis, w1), tr.evaluate(basis, w2))
    for c, (a, b) in zip(combined, separate):
        np.testing.assert_allclose(np.asarray(c), 2.0 * np.asarray(a) - 0.5 * np.asarray(b),
                                   atol=1e-12)


def test_no_waypoints_is_point_to_point_quintic():
    times = np.linspace(-0.1, _DURATION + 0.1, 77)
    spline, quintic = tr.spline_basis(times, _DURATION, 0), tr.quintic_basis(times, _DURATION)
    for a, b in zip(spline, quintic):
        np.testing.assert_allclose(a, b, atol=1e-12)


def test_one_waypoint_two_quintics_meet_with_spline_derivatives():
    """N = 1: θ̇(t_1) = 3(B − A)/(4h) and θ̈(t_1) = 0 for the clamped 3-knot cubic spline."""
    waypoints = _random_waypoints(1, seed=9)
    step = _DURATION / 2
    pos, vel, acc = tr.evaluate(tr.spline_basis(np.array([step]), _DURATION, 1), waypoints)
    spline = CubicSpline([0.0, step, _DURATION], waypoints, bc_type="clamped")
    np.testing.assert_allclose(np.asarray(pos[0]), waypoints[1], atol=_TOLERANCE)
    np.testing.assert_allclose(np.asarray(vel[0]), spline(step, 1), atol=_TOLERANCE)
    np.testing.assert_allclose(np.asarray(acc[0]), spline(step, 2), atol=1e-8)
    np.testing.assert_allclose(
        np.asarray(vel[0]), 3 * (waypoints[2] - waypoints[0]) / (4 * step), atol=_TOLERANCE
    )


@pytest.mark.parametrize(
    "make_basis",
    [
        lambda t: tr.spline_basis(t, _DURATION, 3),
        lambda t: tr.quintic_basis(t, _DURATION),
        lambda t: tr.cycloid_basis(t, _DURATION),
    ],
    ids=["spline", "quintic", "cycloid"],
)
def test_outside_duration_is_clamped(make_basis):
    basis = make_basis(np.array([-5.0, -1e-3, 0.0, _DURATION, _DURATION + 1e-3, 10.0]))
    k = basis.pos.shape[1]
    start, target = np.eye(k)[0], np.eye(k)[-1]
    np.testing.assert_allclose(basis.pos[:3], np.broadcast_to(start, (3, k)), atol=1e-15)
    np.testing.assert_allclose(basis.pos[3:], np.broadcast_to(target, (3, k)), atol=1e-15)
    np.testing.assert_array_equal(basis.vel, 0.0)
    np.testing.assert_array_equal(basis.acc, 0.0)


def test_quintic_and_cycloid_values():
    times = np.array([0.0, _DURATION / 2, _DURATION])
    ab = np.array([[0.3, -1.0], [1.3, 2.0]])
    for make_basis in (tr.quintic_basis, tr.cycloid_basis):
        pos, vel, acc = (np.asarray(x) for x in tr.evaluate(make_basis(times, _DURATION), ab))
        np.testing.assert_allclose(pos, np.stack([ab[0], ab.mean(0), ab[1]]), atol=1e-12)
        np.testing.assert_allclose(vel[[0, 2]], 0.0, atol=1e-12)
        np.testing.assert_allclose(acc, 0.0, atol=1e-12)  # zero at ends, inflection at middle
    # Peak velocities: 15/8 (B−A)/T for the quintic, 2 (B−A)/T for the cycloid.
    _, qv, _ = tr.evaluate(tr.quintic_basis(times, _DURATION), ab)
    _, cv, _ = tr.evaluate(tr.cycloid_basis(times, _DURATION), ab)
    np.testing.assert_allclose(np.asarray(qv[1]), 15 / 8 * (ab[1] - ab[0]) / _DURATION)
    np.testing.assert_allclose(np.asarray(cv[1]), 2 * (ab[1] - ab[0]) / _DURATION)


def test_waypoint_times():
    np.testing.assert_allclose(tr.waypoint_times(2.0, 3), [0.0, 0.5, 1.0, 1.5, 2.0])
    np.testing.assert_allclose(tr.waypoint_times(2.0, 0), [0.0, 2.0])
    with pytest.raises(ValueError):
        tr.waypoint_times(-1.0, 3)
    with pytest.raises(ValueError):
        tr.waypoint_times(1.0, -1)


def test_initial_waypoints():
    start, target = np.array([0.0, 1.0]), np.array([1.0, -1.0])
    w = tr.initial_waypoints(start, target, 3)
    assert w.shape == (5, 2)
    np.testing.assert_allclose(w[0], start)
    np.testing.assert_allclose(w[-1], target)
    s = 0.25
    np.testing.assert_allclose(w[1], start + (target - start) * (3 * s**2 - 2 * s**3))
    np.testing.assert_allclose(w[2], (start + target) / 2)
    assert np.all(np.diff(w[:, 0]) > 0) and np.all(np.diff(w[:, 1]) < 0)


@pytest.mark.parametrize("start, target, name", [
    ([0.0, np.nan], [1.0, -1.0], "start"),  # gave NaN waypoints and a RuntimeWarning
    ([0.0, 1.0], [np.inf, -1.0], "target"),
])
def test_initial_waypoints_refuse_non_finite_ends(start, target, name):
    with pytest.raises(ValueError, match=f"^{name} must be finite"):
        tr.initial_waypoints(np.array(start), np.array(target), 3)


def test_waypoints_from_increments():
    base = tr.initial_waypoints(np.zeros(2), np.ones(2), 3)
    increments = np.random.default_rng(10).normal(size=(4, 3, 2))
    w = tr.waypoints_from_increments(base, increments)
    assert w.shape == (4, 5, 2)
    np.testing.assert_allclose(np.asarray(w[:, 0]), np.broadcast_to(base[0], (4, 2)))
    np.testing.assert_allclose(np.asarray(w[:, -1]), np.broadcast_to(base[-1], (4, 2)))
    np.testing.assert_allclose(np.asarray(w[:, 1:-1]), base[None, 1:-1] + increments)
    single = tr.waypoints_from_increments(base, increments[0])
    np.testing.assert_allclose(np.asarray(single), np.asarray(w[0]))
    with pytest.raises(ValueError):
        tr.waypoints_from_increments(base, increments[:, :2])


def test_evaluate_batched_jit_vmap_grad():
    """Same result batched, under jit, under vmap; gradient equals the (linear) basis sum."""
    n = 3
    times = np.linspace(0.0, _DURATION, 50)
    basis = tr.spline_basis(times, _DURATION, n)
    base = tr.initial_waypoints(np.zeros(_N_JOINTS), np.ones(_N_JOINTS), n)
    increments = jnp.asarray(np.random.default_rng(11).normal(size=(5, n, _N_JOINTS)))

    def trajectory(inc):
        return tr.evaluate(basis, tr.waypoints_from_increments(base, inc))

    batched = trajectory(increments)
    assert all(x.shape == (5, 50, _N_JOINTS) for x in batched)
    jitted = jax.jit(trajectory)(increments)
    vmapped = jax.vmap(trajectory)(increments)
    for b, j, v in zip(batched, jitted, vmapped):
        np.testing.assert_allclose(np.asarray(j), np.asarray(b), atol=1e-12)
        np.testing.assert_allclose(np.asarray(v), np.asarray(b), atol=1e-12)

    grad = jax.grad(lambda inc: jnp.sum(trajectory(inc)[0]))(increments[0])
    want = np.broadcast_to(basis.pos.sum(0)[1:-1, None], (n, _N_JOINTS))
    np.testing.assert_allclose(np.asarray(grad), want, atol=1e-12)


def test_large_grid_is_fast_and_partition_of_unity():
    """10⁴ samples build without a Python loop; positions are an affine combination."""
    times = np.linspace(0.0, _DURATION, 10_000)
    basis = tr.spline_basis(times, _DURATION, 8)
    assert basis.pos.shape == (10_000, 10)
    np.testing.assert_allclose(basis.pos.sum(1), 1.0, atol=1e-12)
    np.testing.assert_allclose(basis.vel.sum(1), 0.0, atol=1e-9)
    np.testing.assert_allclose(basis.acc.sum(1), 0.0, atol=1e-8)
