"""DKA three-section trajectory (paper eqs. 17-24) against its defining conditions.

The reference here is independent of flexjax.online.dka's evaluation code: each section's
coefficients (in the paper's form, eq. 19) are expanded into monomials and evaluated with
numpy.polynomial, the junction positions are integrated from the reference velocity by
Gauss-Legendre quadrature, and the conditions of eqs. (20) and (24) are checked one by one.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.polynomial import polynomial as npoly

from flexjax.online import dka

_TOL = 1e-9  # relative to the section's own position / velocity / acceleration scale
_N = 1000


def _random_inputs(seed=0, n=_N):
    """Feasible inputs over wide ranges: times 0.05-20 s left, speeds 1e-6-3 rad/s, any sign."""
    rng = np.random.default_rng(seed)
    t_sd0 = rng.uniform(0.0, 15.0, n)
    remaining = np.exp(rng.uniform(np.log(0.05), np.log(20.0), n))
    pos0 = rng.uniform(-np.pi, np.pi, n)
    vel0 = rng.choice([-1.0, 1.0], n) * np.exp(rng.uniform(np.log(1e-6), np.log(3.0), n))
    acc0 = rng.uniform(-5.0, 5.0, n)
    target = pos0 + rng.uniform(-2.0, 2.0, n)
    k_v = rng.uniform(0.05, 0.95, n)
    k_t1 = rng.uniform(0.02, 0.6, n)
    k_t2 = rng.uniform(0.02, 0.97 - k_t1)
    return dict(
        t_sd0=t_sd0, T=t_sd0 + remaining, pos0=pos0, vel0=vel0, acc0=acc0, target=target,
        k_v=k_v, k_t1=k_t1, k_t2=k_t2,
    )  # fmt: skip


@pytest.fixture(scope="module")
def inputs():
    return _random_inputs()


@pytest.fixture(scope="module")
def plan(inputs):
    plan = jax.jit(dka.dka_plan)(**inputs)
    return jax.tree.map(np.asarray, plan)


def _sections(plan):
    """Monomial coefficients (ascending, shape (deg + 1, n)) of the three sections of eq. (19).

    Section 1 in u = t - t_sd0: cubic + lf1 (u - h)^3 u^2, h = t_sd2 - t_sd0.
    Section 2 in s = t - t_sd2: cubic.
    Section 3 in w = t - t_sd3: cubic + lf3 w^3 (w - g)^2, g = t_lvk0 - t_sd3.
    """
    c = plan.dec_coef
    h = plan.t_sd2 - plan.t_sd0
    g = plan.t_lvk0 - plan.t_sd3
    lf1, lf3 = c[:, 4], c[:, 13]
    sec1 = np.stack(
        [c[:, 0], c[:, 1], c[:, 2] - lf1 * h**3, c[:, 3] + 3 * lf1 * h**2, -3 * lf1 * h, lf1]
    )
    sec2 = np.stack([c[:, 5], c[:, 6], c[:, 7], c[:, 8]])
    sec3 = np.stack([c[:, 9], c[:, 10], c[:, 11], c[:, 12] + lf3 * g**2, -2 * lf3 * g, lf3])
    return sec1, sec2, sec3


def _eval(coef, x):
    """Position, velocity, acceleration of monomial polynomials (one per column) at x (n,)."""
    return [
        npoly.polyval(x, npoly.polyder(coef, m, axis=0) if m else coef, tensor=False)
        for m in range(3)
    ]


def _reference_positions(inputs, plan):
    """theta_sd2, theta_sd3, theta_lvk0 = theta_sd0 + integral of smoothstep v_ref (8-point GL)."""
    d = plan.t_lvk0 - plan.t_sd0
    v0, v_sdd = inputs["vel0"], inputs["k_v"] * inputs["vel0"]
    nodes, weights = np.polynomial.legendre.leggauss(8)

    def theta_ref(frac):
        tau = 0.5 * frac * (nodes[:, None] + 1.0)  # (8, 1) nodes on [0, frac]
        s = 3 * tau**2 - 2 * tau**3
        v = v0[None, :] + (v_sdd - v0)[None, :] * s
        return inputs["pos0"] + d * 0.5 * frac * np.sum(weights[:, None] * v, axis=0)

    return theta_ref(1 / 3), theta_ref(2 / 3), theta_ref(1.0)


def _scales(inputs, plan, duration):
    pos = (
        np.abs(inputs["pos0"]) + np.abs(inputs["target"])
        + duration * np.abs(inputs["vel0"]) + duration**2 * np.abs(inputs["acc0"])
    )  # fmt: skip
    return pos, pos / duration, pos / duration**2


def _assert_small(errors, scale, what):
    rel = np.abs(errors) / scale
    worst = int(np.argmax(rel))
    assert rel[worst] <= _TOL, f"{what}: relative error {rel[worst]:.3g} at joint {worst}"


def test_all_feasible(plan):
    assert np.all(plan.status == dka.OK)
    assert plan.overall_status == dka.OK


def test_times_eqs_18_21(inputs, plan):
    """t_lvk0 - t_sd0 = K_t1 T_sd, t_a0 - t_lvk0 = K_t2 T_sd, junctions at equal thirds."""
    remaining = inputs["T"] - inputs["t_sd0"]
    scale = np.abs(inputs["T"])
    _assert_small(plan.t_lvk0 - plan.t_sd0 - inputs["k_t1"] * remaining, scale, "eq. 18")
    _assert_small(plan.t_a0 - plan.t_lvk0 - inputs["k_t2"] * remaining, scale, "eq. 21")
    d = plan.t_lvk0 - plan.t_sd0
    _assert_small(plan.t_sd2 - plan.t_sd0 - d / 3, scale, "t_sd2")
    _assert_small(plan.t_sd3 - plan.t_sd0 - 2 * d / 3, scale, "t_sd3")
    np.testing.assert_array_equal(plan.t_end, inputs["T"])


def test_deceleration_conditions_eq20(inputs, plan):
    """All 14 conditions of eq. (20), with the junction positions of the documented decision."""
    sec1, sec2, sec3 = _sections(plan)
    d = plan.t_lvk0 - plan.t_sd0
    p_scale, v_scale, a_scale = _scales(inputs, plan, d)
    th2, th3, th_lvk0 = _reference_positions(inputs, plan)
    zero = np.zeros(_N)
    s1_start, s1_end = _eval(sec1, zero), _eval(sec1, plan.t_sd2 - plan.t_sd0)
    s2_start, s2_end = _eval(sec2, zero), _eval(sec2, plan.t_sd3 - plan.t_sd2)
    s3_start, s3_end = _eval(sec3, zero), _eval(sec3, plan.t_lvk0 - plan.t_sd3)
    conditions = [
        ("theta_sd1(t_sd0) = theta_sd0", s1_start[0] - inputs["pos0"], p_scale),
        ("dtheta_sd1(t_sd0) = dtheta_sd0", s1_start[1] - inputs["vel0"], v_scale),
        ("ddtheta_sd1(t_sd0) = ddtheta_sd0", s1_start[2] - inputs["acc0"], a_scale),
        ("theta_sd1(t_sd2) = theta_sd2", s1_end[0] - th2, p_scale),
        ("theta_sd2(t_sd2) = theta_sd2", s2_start[0] - th2, p_scale),
        ("dtheta continuous at t_sd2", s1_end[1] - s2_start[1], v_scale),
        ("ddtheta continuous at t_sd2", s1_end[2] - s2_start[2], a_scale),
        ("theta_sd2(t_sd3) = theta_sd3", s2_end[0] - th3, p_scale),
        ("theta_sd3(t_sd3) = theta_sd3", s3_start[0] - th3, p_scale),
        ("dtheta continuous at t_sd3", s2_end[1] - s3_start[1], v_scale),
        ("ddtheta continuous at t_sd3", s2_end[2] - s3_start[2], a_scale),
        ("theta_sd3(t_lvk0) = theta_lvk0", s3_end[0] - th_lvk0, p_scale),
        (
            "dtheta_sd3(t_lvk0) = K_v dtheta_sd0",
            s3_end[1] - inputs["k_v"] * inputs["vel0"],
            v_scale,
        ),
        ("ddtheta_sd3(t_lvk0) = 0", s3_end[2], a_scale),
    ]
    assert len(conditions) == 14
    for what, error, scale in conditions:
        _assert_small(error, scale, what)
    # Eq. (22) starts where the deceleration ends, at the reduced speed (eq. 17).
    _assert_small(plan.pos_lvk0 - th_lvk0, p_scale, "theta_lvk(t_lvk0)")
    _assert_small(plan.vel_low - inputs["k_v"] * inputs["vel0"], v_scale, "eq. 17")


def test_acceleration_conditions_eq24(inputs, plan):
    """The 6 conditions of eq. (24), the end state being the target at rest."""
    duration = plan.t_end - plan.t_a0
    p_scale, v_scale, a_scale = _scales(inputs, plan, duration)
    quintic = plan.acc_coef.T  # monomials in t - t_a0
    start, end = _eval(quintic, np.zeros(_N)), _eval(quintic, duration)
    lvk_pos = plan.pos_lvk0 + plan.vel_low * (plan.t_a0 - plan.t_lvk0)  # eq. (22) at t_a0
    conditions = [
        ("theta_a(t_a0) = theta_lvk(t_a0)", start[0] - lvk_pos, p_scale),
        ("dtheta_a(t_a0) = dtheta_sdd", start[1] - plan.vel_low, v_scale),
        ("ddtheta_a(t_a0) = 0", start[2], a_scale),
        ("theta_a(T) = target", end[0] - inputs["target"], p_scale),
        ("dtheta_a(T) = 0", end[1], v_scale),
        ("ddtheta_a(T) = 0", end[2], a_scale),
    ]
    for what, error, scale in conditions:
        _assert_small(error, scale, what)


def _initial_trajectory(inputs, t):
    """A stand-in initial trajectory through (pos0, vel0, acc0) at t_sd0, for fallback values."""
    u = t - inputs["t_sd0"]
    p0, v0, a0 = inputs["pos0"], inputs["vel0"], inputs["acc0"]
    jerk = 0.3
    pos = p0 + v0 * u + 0.5 * a0 * u**2 + jerk * u**3 / 6
    vel = v0 + a0 * u + 0.5 * jerk * u**2
    acc = a0 + jerk * u
    return pos, vel, acc


_evaluate_vmapped = jax.jit(jax.vmap(dka.dka_evaluate))


def _per_joint(plan):
    """The plan as a batch of single-joint plans (joint shape ()), for vmap over joints."""
    return plan._replace(overall_status=np.broadcast_to(plan.overall_status, plan.status.shape))


def _evaluate_per_joint(plan, t, fallback):
    """dka_evaluate with joint i at its own time t[i]."""
    return [np.asarray(x) for x in _evaluate_vmapped(_per_joint(plan), t, *fallback)]


@jax.jit
@jax.vmap
def _evaluate_and_rate(plan_j, t_j, state_j):
    def at(t):
        return dka.dka_evaluate(plan_j, t, *_initial_trajectory(state_j, t))

    return jax.jvp(at, (t_j,), (jnp.ones_like(t_j),))


def _evaluate_with_rate(plan, t, inputs):
    """(pos, vel, acc) of joint i at t[i] and their time derivatives, by jax.jvp in t.

    The fallback is the initial trajectory evaluated inside, so its rate is right too.
    """
    state = {k: inputs[k] for k in ("t_sd0", "pos0", "vel0", "acc0")}
    values, rates = _evaluate_and_rate(_per_joint(plan), jnp.asarray(t), state)
    return [np.asarray(x) for x in values], [np.asarray(x) for x in rates]


def test_evaluate_continuous_at_junctions(inputs, plan):
    """pos, vel, acc of dka_evaluate continuous at t_sd0, t_sd2, t_sd3, t_lvk0, t_a0 and T.

    One-sided values at t_j -+ eps, eps = 1e-6 of the shorter adjacent section; the smooth
    change 2 eps f' is removed with the one-sided rates (trapezoid), leaving O(eps^2) ~ 1e-12
    of the scale, so a residual above the 1e-9 tolerance is a real discontinuity.
    """
    third = (plan.t_lvk0 - plan.t_sd0) / 3
    low, acc = plan.t_a0 - plan.t_lvk0, plan.t_end - plan.t_a0
    adjacent = {
        "t_sd0": third, "t_sd2": third, "t_sd3": third, "t_lvk0": np.minimum(third, low),
        "t_a0": np.minimum(low, acc), "t_end": acc,
    }  # fmt: skip
    for name, duration in adjacent.items():
        t_j = getattr(plan, name)
        eps = 1e-6 * duration
        before, rate_before = _evaluate_with_rate(plan, t_j - eps, inputs)
        after, rate_after = _evaluate_with_rate(plan, t_j + eps, inputs)
        for k, scale in enumerate(_scales(inputs, plan, duration)):
            jump = after[k] - before[k] - eps * (rate_after[k] + rate_before[k])
            _assert_small(jump, scale, f"jump of derivative {k} at {name}")


def test_evaluate_outside_window(inputs, plan):
    """Before t_sd0 the initial trajectory (exactly), after T the target at rest."""
    t = plan.t_sd0 - 0.5
    fallback = _initial_trajectory(inputs, t)
    for got, want in zip(_evaluate_per_joint(plan, t, fallback), fallback):
        np.testing.assert_array_equal(got, want)
    pos, vel, acc = _evaluate_per_joint(plan, plan.t_end + 1.0, fallback)
    np.testing.assert_array_equal(pos, inputs["target"])
    np.testing.assert_array_equal(vel, 0.0)
    np.testing.assert_array_equal(acc, 0.0)


def test_evaluate_matches_sections(inputs, plan):
    """Inside each section, dka_evaluate equals the independent monomial evaluation."""
    rng = np.random.default_rng(1)
    sec1, sec2, sec3 = _sections(plan)
    lvk = np.stack([plan.pos_lvk0, plan.vel_low])
    pieces = [
        (plan.t_sd0, plan.t_sd2, sec1, plan.t_sd0),
        (plan.t_sd2, plan.t_sd3, sec2, plan.t_sd2),
        (plan.t_sd3, plan.t_lvk0, sec3, plan.t_sd3),
        (plan.t_lvk0, plan.t_a0, lvk, plan.t_lvk0),
        (plan.t_a0, plan.t_end, plan.acc_coef.T, plan.t_a0),
    ]
    duration = np.minimum(plan.t_lvk0 - plan.t_sd0, plan.t_end - plan.t_a0)
    scales = _scales(inputs, plan, duration)
    for start, end, coef, origin in pieces:
        t = start + rng.uniform(0.01, 0.99, _N) * (end - start)
        got = _evaluate_per_joint(plan, t, _initial_trajectory(inputs, t))
        want = _eval(coef, t - origin)
        for k, scale in enumerate(scales):
            _assert_small(got[k] - want[k], scale, f"derivative {k} inside a section")


def _mixed_inputs():
    """Every status, several ways, one joint each (arrays of shape (12,)), with expected codes."""
    ok = dict(t_sd0=6.1, T=20.0, pos0=0.2, vel0=0.05, acc0=0.01, target=0.698, k_v=0.6,
              k_t1=0.2, k_t2=0.2)  # fmt: skip
    cases = [
        ("OK", {}),
        ("ZERO_VELOCITY", dict(vel0=0.0)),
        ("ZERO_VELOCITY", dict(vel0=-5e-10)),
        ("TOO_LITTLE_TIME", dict(T=6.1 + 0.049)),
        ("TOO_LITTLE_TIME", dict(T=5.0)),
        ("BAD_FACTOR", dict(k_v=1.0)),
        ("BAD_FACTOR", dict(k_t1=0.0)),
        ("BAD_FACTOR", dict(k_t1=0.5, k_t2=0.5)),
        ("BAD_FACTOR", dict(k_t2=np.nan)),
        ("BAD_INPUT", dict(pos0=np.nan)),
        ("BAD_INPUT", dict(acc0=np.inf)),
        ("OK", dict(vel0=-1e-9, t_sd0=0.0, T=0.05)),  # both limits are inclusive
    ]
    args = {k: np.array([{**ok, **over}[k] for _, over in cases]) for k in ok}
    expected = np.array([getattr(dka, name) for name, _ in cases])
    return args, expected


def test_infeasible_returns_status_and_fallback():
    args, expected = _mixed_inputs()
    plan = jax.jit(dka.dka_plan)(**args)
    np.testing.assert_array_equal(plan.status, expected)
    assert int(plan.overall_status) == dka.BAD_INPUT
    ok_only = jax.jit(dka.dka_plan)(**{k: v[:1] for k, v in args.items()})
    assert int(ok_only.overall_status) == dka.OK
    for leaf in jax.tree.leaves(plan):
        assert np.all(np.isfinite(leaf)), "plan fields must stay finite"

    times = jnp.linspace(0.0, 25.0, 501)
    n = expected.size
    fallback = tuple(
        x[:, None] * jnp.ones((1, n)) for x in (jnp.sin(times), jnp.cos(times), -jnp.sin(times))
    )
    out = jax.jit(dka.dka_evaluate)(plan, times, *fallback)
    bad = expected != dka.OK
    for got, want in zip(out, fallback):
        assert np.all(np.isfinite(got))
        np.testing.assert_array_equal(np.asarray(got)[:, bad], np.asarray(want)[:, bad])
    assert not np.array_equal(np.asarray(out[0])[:, 0], np.asarray(fallback[0])[:, 0])


def test_gradients_finite_for_every_status():
    """Gradients through plan and evaluation stay finite, NaN and inf inputs included."""
    args, _ = _mixed_inputs()
    t = jnp.linspace(0.0, 25.0, 101)

    def loss(state):
        plan = dka.dka_plan(**{**args, **state})
        zeros = jnp.zeros((101, args["pos0"].size))
        pos, vel, acc = dka.dka_evaluate(plan, t, zeros, zeros, zeros)
        return jnp.sum(pos) + jnp.sum(vel) + jnp.sum(acc)

    state = {k: args[k] for k in ("t_sd0", "T", "pos0", "vel0", "acc0", "target")}
    value, grads = jax.jit(jax.value_and_grad(loss))(state)
    assert np.isfinite(value)
    for name, g in grads.items():
        assert np.all(np.isfinite(g)), name
    assert np.any(grads["vel0"] != 0.0)  # the feasible joints do depend on their state


def _assert_plans_close(got, want, rtol=1e-13):
    """Plans agree: times and statuses, and coefficients in normalised form (all in rad).

    Coefficient j of a section is compared as lambda_j D^j against the joint's largest such
    term, since coefficients that cancel to ~0 (lambda_23 for the reference deceleration) carry
    only rounding noise.
    """
    got, want = jax.tree.map(np.asarray, got), jax.tree.map(np.asarray, want)
    np.testing.assert_array_equal(got.status, want.status)
    np.testing.assert_array_equal(got.overall_status, want.overall_status)
    for name in ("t_sd0", "t_sd2", "t_sd3", "t_lvk0", "t_a0", "t_end", "pos_lvk0", "vel_low",
                 "target"):  # fmt: skip
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=rtol, err_msg=name)
    d = (want.t_lvk0 - want.t_sd0)[:, None]
    da = (want.t_end - want.t_a0)[:, None]
    for name, dur, powers in (
        ("dec_coef", d, dka._DEC_POWERS[None, :]),
        ("acc_coef", da, np.arange(6)[None, :]),
    ):
        a, b = getattr(got, name) * dur**powers, getattr(want, name) * dur**powers
        scale = np.max(np.abs(b), axis=1, keepdims=True)
        excess = np.max(np.abs(a - b) / scale)
        assert excess <= rtol, f"{name}: normalised difference {excess:.3g}"


def test_jit_equals_eager(inputs):
    small = {k: v[:50] for k, v in inputs.items()}
    eager = dka.dka_plan(**small)
    jitted = jax.jit(dka.dka_plan)(**small)
    _assert_plans_close(jitted, eager)
    t = jnp.linspace(small["t_sd0"].min() - 1, small["T"].max() + 1, 64)
    fb = jnp.zeros((64, 50))
    for a, b in zip(dka.dka_evaluate(eager, t, fb, fb, fb),
                    jax.jit(dka.dka_evaluate)(jitted, t, fb, fb, fb)):  # fmt: skip
        scale = np.max(np.abs(np.asarray(b)), axis=0, keepdims=True) + 1e-300
        np.testing.assert_array_less(np.abs(np.asarray(a) - np.asarray(b)) / scale, 1e-12)


def test_vmap_over_joints_equals_batched(inputs, plan):
    """vmap of the joint-scalar plan equals the batched call; scalar t equals vector t."""
    vmapped = jax.jit(jax.vmap(dka.dka_plan))(**inputs)
    _assert_plans_close(vmapped._replace(overall_status=jnp.max(vmapped.status)), plan)
    t_vec = jnp.array([8.0, 12.0])  # inside most joints' windows
    fb = jnp.zeros((2, _N))
    at_vec = jax.jit(dka.dka_evaluate)(plan, t_vec, fb, fb, fb)
    for i in range(2):
        at_scalar = jax.jit(dka.dka_evaluate)(plan, t_vec[i], fb[i], fb[i], fb[i])
        for v, s in zip(at_vec, at_scalar):
            np.testing.assert_allclose(np.asarray(v)[i], np.asarray(s), rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("backend", ["numba", "xla"])
@pytest.mark.parametrize("n_joints", [1, 7])
def test_planner_matches_dka_plan(inputs, n_joints, backend):
    planner = dka.DKAPlanner(n_joints, backend=backend)
    assert planner.backend == backend
    sl = slice(0, n_joints)
    state = [inputs[k][sl] for k in ("t_sd0", "T", "pos0", "vel0", "acc0", "target")]
    for _ in range(2):  # the input buffer is reused between calls
        got = planner(*state)
    want = dka.dka_plan(*state)
    _assert_plans_close(got, want)
    assert got.status.dtype == np.int32 and isinstance(got.dec_coef, np.ndarray)
    packed = planner.replan(*state)  # the low-latency path: the same numbers, lazily named
    assert packed.overall_status == int(want.overall_status)
    for name in dka.DKAPlan._fields:
        np.testing.assert_array_equal(getattr(packed, name), getattr(got, name), err_msg=name)


@pytest.mark.parametrize("backend", ["numba", "xla"])
def test_planner_backends_on_random_and_infeasible_inputs(backend):
    """1,000 joints in chunks of 7, a fifth of them infeasible (NaN, zero speed, no time left):
    the compiled planner gives dka_plan's plan, statuses included, to 1e-12."""
    rng = np.random.default_rng(7)
    raw = _random_inputs(seed=3, n=1001)
    state = np.stack([raw[k] for k in ("t_sd0", "T", "pos0", "vel0", "acc0", "target")])
    bad = rng.choice(1001, 200, replace=False)
    state[3, bad[:70]] = 0.0  # ZERO_VELOCITY
    state[1, bad[70:140]] = state[0, bad[70:140]] + 0.01  # TOO_LITTLE_TIME
    state[rng.integers(0, 6, 60), bad[140:]] = np.nan  # BAD_INPUT
    planner = dka.DKAPlanner(7, 0.55, 0.25, 0.3, backend=backend)
    statuses = set()
    for j in range(0, 1001, 7):
        chunk = state[:, j : j + 7]
        got = planner(*chunk)
        want = jax.tree.map(np.asarray, dka.dka_plan(*chunk, 0.55, 0.25, 0.3))
        ok = want.status == dka.OK
        pick = lambda plan, m: jax.tree.map(lambda x: x[m] if x.ndim else x, plan)  # noqa: E731
        if ok.any():
            _assert_plans_close(pick(got, ok), pick(want, ok), rtol=1e-12)
        for name in dka.DKAPlan._fields:  # infeasible joints: the same (safe, finite) fields
            np.testing.assert_allclose(getattr(pick(got, ~ok), name),
                                       getattr(pick(want, ~ok), name),
                                       rtol=1e-12, atol=1e-12, err_msg=name)
        statuses.update(want.status.tolist())
    assert statuses == {dka.OK, dka.ZERO_VELOCITY, dka.TOO_LITTLE_TIME, dka.BAD_INPUT}
    feasible = np.setdiff1d(np.arange(1001), bad)[:7]
    # The planner refuses factors outside eqs. (17)-(21) when built; its compiled kernel still
    # reports them per joint, as dka_plan does, when called with them.
    with pytest.raises(ValueError, match="k_v, k_t1, k_t2"):
        dka.DKAPlanner(7, k_v=1.5, backend=backend)
    inputs = np.ascontiguousarray(state[:, feasible])
    if backend == "numba":
        from flexjax.online._dka_host import host_kernel

        packed = host_kernel()(inputs, 1.5, 0.2, 0.2, 0.05, 1e-9)
    else:
        packed = jax.jit(lambda x: dka._packed_plan(x, (1.5, 0.2, 0.2), 0.05, 1e-9))(inputs)
    bad_factor = dka.PackedPlan(np.asarray(packed)).to_plan()
    assert np.all(bad_factor.status == dka.BAD_FACTOR)
    assert bad_factor.overall_status == dka.BAD_FACTOR


def test_planner_rejects_unknown_backend():
    with pytest.raises(ValueError, match="backend"):
        dka.DKAPlanner(2, backend="cuda")


def test_paper_experiment_c():
    """0 -> 40 deg in 20 s (quintic), criterion fired at 6.1 s: slows to 60 %, arrives on time."""
    T, target = 20.0, np.deg2rad(40.0)
    s = 6.1 / T
    pos0 = target * (10 * s**3 - 15 * s**4 + 6 * s**5)
    vel0 = target * (30 * s**2 - 60 * s**3 + 30 * s**4) / T
    acc0 = target * (60 * s - 180 * s**2 + 120 * s**3) / T**2
    plan = dka.dka_plan(6.1, T, np.array([pos0]), np.array([vel0]), np.array([acc0]),
                        np.array([target]))  # fmt: skip
    assert int(plan.overall_status) == dka.OK
    t = jnp.linspace(6.1, 20.0, 2001)
    fb = jnp.zeros((2001, 1))
    pos, vel, acc = dka.dka_evaluate(plan, t, fb, fb, fb)
    np.testing.assert_allclose(vel[(t >= plan.t_lvk0[0]) & (t < plan.t_a0[0])], 0.6 * vel0)
    np.testing.assert_allclose(pos[-1], target, rtol=1e-12)
    assert float(jnp.min(vel)) > -1e-12  # a monotone move stays monotone
