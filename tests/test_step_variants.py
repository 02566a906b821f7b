"""The step's interchangeable parts agree with their references: the eigenbasis Newton solve
with a dense pivoted solve, the elementwise contractions with ``jnp.einsum``, and whole
simulations under every variant with each other."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flexjax as fj
from flexjax import _small, integrate, rollout


def _newton_system(tab, n, rng, h=0.0125):
    g = rng.normal(size=(n, n))
    mass = g @ g.T + n * np.eye(n)
    k = rng.uniform(1e3, 4e4, n)
    d = rng.uniform(0.0, 5.0, n)
    s = tab.b.size
    dense = (np.kron(np.eye(s), mass) + h * h * np.kron(tab.a @ tab.a, np.diag(k))
             + h * np.kron(tab.a, np.diag(d)))
    return mass, k, d, dense


@pytest.mark.parametrize("name", ["gl2", "gl3", "gl4"])
@pytest.mark.parametrize("n", [1, 4, 7])
def test_eigenbasis_newton_solve_equals_dense_pivoted_solve(name, n):
    tab = integrate.TABLEAUS[name]
    rng = np.random.default_rng(n)
    mass, k, d, dense = _newton_system(tab, n, rng)
    r = rng.normal(size=(tab.b.size, n))
    want = np.linalg.solve(dense, r.reshape(-1)).reshape(r.shape)
    f = integrate.newton_factor(tab, 0.0125, jnp.asarray(mass), jnp.asarray(k), jnp.asarray(d))
    got = np.asarray(integrate.newton_solve(tab, f, jnp.asarray(r)))
    assert got.dtype == np.float64
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())


def test_eigenbasis_newton_solve_in_float32_stays_real_float32():
    tab = integrate.GAUSS_LEGENDRE_3
    rng = np.random.default_rng(0)
    mass, k, d, dense = _newton_system(tab, 4, rng)
    r = rng.normal(size=(3, 4))
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    f = integrate.newton_factor(tab, 0.0125, f32(mass), f32(k), f32(d))
    got = integrate.newton_solve(tab, f, f32(r))
    assert got.dtype == jnp.float32
    want = np.linalg.solve(dense, r.reshape(-1)).reshape(r.shape)
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-5 * np.abs(want).max())


def test_computed_gauss_legendre_tableaus_equal_the_closed_forms():
    for tab in (integrate.GAUSS_LEGENDRE_2, integrate.GAUSS_LEGENDRE_3):
        got = integrate.gauss_legendre_tableau(tab.b.size)
        for name in ("a", "b", "c"):
            np.testing.assert_allclose(getattr(got, name), getattr(tab, name), rtol=0, atol=1e-15)
        assert got.order == tab.order


def test_four_stage_tableau_satisfies_the_order_conditions():
    """B(8), C(4) and D(4) (Hairer & Wanner II, §IV.5): together they give order 8. Tolerance:
    round-off of float64 sums of four terms of order 1 (the tableau's own check uses 1e-14)."""
    tab = integrate.GAUSS_LEGENDRE_4
    a, b, c = tab.a, tab.b, tab.c
    assert tab.order == 8
    tol = 1e-14
    for k in range(1, 9):
        assert abs(b @ c ** (k - 1) - 1.0 / k) < tol, k
    for k in range(1, 5):
        np.testing.assert_allclose(a @ c ** (k - 1), c**k / k, rtol=0, atol=tol)
        np.testing.assert_allclose((b * c ** (k - 1)) @ a, b * (1.0 - c**k) / k, rtol=0,
                                   atol=tol)


def test_real_block_form_reconstructs_the_tableau():
    for tab in integrate.TABLEAUS.values():
        w, blocks = integrate._real_block_form(tab.a)
        lam = np.zeros_like(tab.a)
        i = 0
        for blk in blocks:
            if blk[0] == "r":
                lam[i, i] = blk[1]
                i += 1
            else:
                lam[i:i + 2, i:i + 2] = [[blk[1], blk[2]], [-blk[2], blk[1]]]
                i += 2
        np.testing.assert_allclose(w @ lam @ np.linalg.inv(w), tab.a, atol=1e-14)


@pytest.mark.parametrize("spec,shapes", [
    ("ij,j->i", [(3, 3), (3,)]),
    ("ij,jk->ik", [(3, 4), (4, 2)]),
    ("bjx,bkx,b->jk", [(5, 4, 3), (5, 4, 3), (5,)]),
    ("bjx,bxy,bky->jk", [(5, 4, 3), (5, 3, 3), (5, 4, 3)]),
    ("bij,bjk,blk->bil", [(5, 3, 3), (5, 3, 3), (5, 3, 3)]),
    ("sij,sj->si", [(3, 4, 4), (3, 4)]),
])
def test_elementwise_einsum_equals_jnp_einsum(spec, shapes, monkeypatch):
    rng = np.random.default_rng(len(spec))
    ops = [jnp.asarray(rng.normal(size=s)) for s in shapes]
    monkeypatch.setattr(_small, "SMALL_DOTS", "elementwise")
    got = _small.einsum(spec, *ops)
    want = jnp.einsum(spec, *ops)
    assert got.shape == want.shape
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-13, atol=1e-13)
    a, b = ops[0][0] if ops[0].ndim == 3 else ops[0], jnp.asarray(rng.normal(size=(3,)))
    if a.shape[-1] == 3:
        np.testing.assert_allclose(np.asarray(_small.matmul(a, b)), np.asarray(a @ b),
                                   rtol=1e-13, atol=1e-13)


def test_einsum_refuses_a_spec_that_does_not_fit(monkeypatch):
    monkeypatch.setattr(_small, "SMALL_DOTS", "elementwise")
    with pytest.raises(ValueError, match="operands"):
        _small.einsum("ij,j->i", jnp.ones((2, 2)))
    with pytest.raises(ValueError, match="dims"):
        _small.einsum("ij,j->i", jnp.ones((2, 2)), jnp.ones((2, 2)))


@pytest.mark.parametrize("integrator,dt", [("gl2", 0.004), ("gl3", 0.005)])
def test_every_step_variant_gives_the_same_simulation(integrator, dt, monkeypatch):
    """lu:dot (sessions 1-4), eigen:dot (the CPU default) and eigen:elementwise (meant for
    the GPU), and the scan unrolled 3 steps per iteration, on fast_a's move, a batch of 3: the
    energies and peaks agree to round-off."""
    robot = fj.load_robot("lbr4")
    a, b = np.deg2rad([-48.2, -20.4, 42.8, 66.9]), np.deg2rad([-40.7, -33.1, 70.1, 62.5])
    problem = fj.make_problem(robot, fj.initial_waypoints(a, b, 10), 2.0, dt=dt, settle=0.2,
                              newton_iterations=1, integrator=integrator)
    x = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (3, 10, 4)) * np.deg2rad(2.0))
    out = {}
    for solver, dots, unroll in (("lu", "dot", 1), ("eigen", "dot", 1),
                                 ("eigen", "elementwise", 1), ("eigen", "dot", 3)):
        monkeypatch.setattr(integrate, "NEWTON_SOLVER", solver)
        monkeypatch.setattr(_small, "SMALL_DOTS", dots)
        # 3 does not divide the step count: the scan's remainder steps must be taken too.
        monkeypatch.setattr(rollout, "SCAN_UNROLL", unroll)
        out[solver, dots, unroll] = jax.jit(jax.vmap(lambda v: fj.simulate(problem, v)))(x)
    ref = out["lu", "dot", 1]
    assert bool(np.all(ref.ok))
    for key, m in out.items():
        assert bool(np.all(m.ok)), key
        for field in ("residual_vibration_energy", "residual_elastic_energy",
                      "peak_residual_torque", "tip_amplitude"):
            np.testing.assert_allclose(np.asarray(getattr(m, field)),
                                       np.asarray(getattr(ref, field)), rtol=1e-8,
                                       err_msg=f"{key} {field}")
