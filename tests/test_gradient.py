"""Gradient optimisation, the CP-PSO → gradient hybrid and the robust objective (issue 6).

Tiny problems (the built-in one-joint arm ``single``, T = 0.5 s, dt = 10 ms, N = 3 waypoints)
so that the few compilations dominate and the module stays under a minute.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexjax import rollout
from flexjax.experiments import make_optimisation, make_setup
from flexjax.io import config as cfgmod
from flexjax.optim import gradient, robust

#: Checkpointing only reorders the same float64 operations (recomputed, not approximated).
CHECKPOINT_TOLERANCE = 1e-10
#: The robust objective with rel = 0 recomputes the nominal static deflections under vmap.
NOMINAL_TOLERANCE = 1e-12
#: Mean over samples vs the explicit average of separately set-up simulations.
MEAN_TOLERANCE = 1e-10
#: Loss after the gradient path, relative to the start, must fall by at least this factor.
DECREASE_FACTOR = 0.9

STEPS = 12
LEARNING_RATE = math.radians(0.5)
SWARM, PSO_ITERATIONS, TOP_K = 6, 3, 2
SAMPLES, REL = 3, 0.2


@pytest.fixture(scope="module")
def opt():
    cfg = cfgmod.with_overrides(cfgmod.load_config("quick_a"), {
        "robot.model": "single",
        "task.start_deg": [0.0],
        "task.target_deg": [30.0],
        "task.duration_s": 0.5,
        "task.waypoints": 3,
        "simulation.dt": 0.01,
        "simulation.settle_s": 0.1,
        # The linear one-joint arm: two Newton iterations converge to round-off.
        "simulation.newton_iterations": 2,
        "optimizer.swarm": SWARM,
        "optimizer.method": "hybrid",
    })
    return make_optimisation(make_setup(cfg))


@pytest.fixture(scope="module")
def hybrid_result(opt):
    return gradient.hybrid(opt, [0, 1], PSO_ITERATIONS, STEPS, TOP_K, LEARNING_RATE)


def test_checkpointed_gradient_equals_plain_gradient(opt):
    """Three levels of jax.checkpoint (S = 50 → segments of 13, 13, 13, 11 → of 4, 4, 4, 1 and
    3, 3, 3, 2 steps: every tail path; two levels, the default, is the inner part of it) change
    memory, not values: the same E_vib as rollout.simulate and the same gradient as the plain
    scan's."""
    p = opt.problem
    x = jnp.asarray(np.deg2rad([[1.0], [-0.5], [0.7]]), opt.setup.dtype)

    def energy(x, checkpoint):
        return gradient.arrival_energies(p, x, checkpoint).residual_vibration_energy

    def both(x):
        plain = jax.value_and_grad(energy)(x, None)
        ckpt = jax.value_and_grad(energy)(x, gradient.Checkpoint(levels=3))
        return plain, ckpt, rollout.simulate(p, x, tip=False).residual_vibration_energy

    (e_plain, g_plain), (e_ckpt, g_ckpt), e_sim = jax.jit(both)(x)
    assert float(e_sim) > 0
    np.testing.assert_allclose(e_plain, e_sim, rtol=CHECKPOINT_TOLERANCE)
    np.testing.assert_allclose(e_ckpt, e_sim, rtol=CHECKPOINT_TOLERANCE)
    assert np.all(np.isfinite(g_plain)) and np.max(np.abs(g_plain)) > 0
    np.testing.assert_allclose(g_ckpt, g_plain, rtol=CHECKPOINT_TOLERANCE,
                               atol=CHECKPOINT_TOLERANCE * np.max(np.abs(g_plain)))
    assert p.n_steps == 50 and gradient.Checkpoint(3).branching(50) == 4


def test_gradient_path_decreases_loss_and_respects_bound_exactly(opt, hybrid_result):
    """Projected Adam: every polished point's loss falls, and |Δθ| ≤ 2° holds exactly (the
    constraint margins are ≥ 0, not just nearly)."""
    h = hybrid_result.history
    loss = np.asarray(h.loss)  # (B, k, steps + 1)
    assert np.all(np.asarray(h.status) == gradient.OK)
    assert np.all(np.isfinite(loss))
    assert np.all(np.asarray(h.best_loss) <= DECREASE_FACTOR * loss[..., 0])
    bound = gradient.increment_bound(opt)
    pos = np.asarray(hybrid_result.position)
    assert np.all(np.abs(pos) <= bound)
    assert np.all(np.asarray(opt.margins(jnp.asarray(pos).reshape(-1, 3, 1))) >= 0.0)


def test_hybrid_no_worse_than_its_pso_stage(hybrid_result):
    r = hybrid_result
    fit, pso_fit = np.asarray(r.fitness), np.asarray(r.pso_fitness)
    assert np.all(fit <= pso_fit)
    assert np.all(fit == np.minimum(pso_fit, np.min(np.asarray(r.polished_fitness), axis=1)))
    assert r.pso_simulations == SWARM * (1 + PSO_ITERATIONS)
    np.testing.assert_array_equal(r.simulations, r.pso_simulations + TOP_K * (
        STEPS * gradient.GRADIENT_STEP_COST + 2))


def test_gradient_stops_on_nonfinite_loss(opt):
    """A loss that turns NaN past a point freezes the iterate there and reports it."""
    p = opt.problem

    def loss(problem, x):
        value = jnp.sum((x - 0.01) ** 2)
        return jnp.where(x[0, 0] > 0.004, jnp.nan, value)

    x, h = jax.jit(lambda x0: gradient.optimize_gradient(p, x0, loss, 20, 1e-3, 0.02))(
        jnp.zeros((3, 1)))
    assert int(h.status) == gradient.NONFINITE
    assert 0 < int(h.stopped_at) < 20
    assert np.all(np.isfinite(np.asarray(x))) and float(x[0, 0]) <= 0.004
    assert np.isfinite(float(h.best_loss))


def test_robust_fitness_with_zero_spread_is_the_nominal_fitness(opt):
    # (B·k, D) = (4, 3), the shape the hybrid re-scores with opt.fitness: its compilation is reused.
    x = jnp.asarray(np.deg2rad([[0.0, 0.0, 0.0], [1.5, -1.0, 0.5], [3.0, 0.2, -3.0],
                                [-2.5, 2.0, 1.0]]), opt.setup.dtype)  # rows 3, 4 violate 2°
    nominal = np.asarray(jax.jit(opt.fitness)(x))
    assert np.all(np.isfinite(nominal)) and np.all(nominal[2:] > 100.0)
    f = jax.jit(robust.robust_fitness(opt, 0.0, SAMPLES, "mean"))(x)
    np.testing.assert_allclose(f, nominal, rtol=NOMINAL_TOLERANCE)


def test_robust_mean_is_the_average_of_separate_simulations(opt):
    """With rel > 0: the vmapped objective equals the average over samples of simulations each
    set up from scratch by make_problem(stiffness=K_i) (its own static deflections)."""
    x = jnp.asarray(np.deg2rad([[0.5, -1.0, 1.5], [-1.5, 0.0, 1.0]]), opt.setup.dtype)
    ks = robust.stiffness_samples(opt.setup.robot.stiffness, REL, SAMPLES, seed=0)
    assert ks.shape == (SAMPLES, 1) and np.isclose(ks.min(), 0.8 * 2000.0)
    mean = jax.jit(robust.robust_fitness(opt, REL, SAMPLES, "mean"))(x)
    worst = jax.jit(robust.robust_fitness(opt, REL, SAMPLES, "worst"))(x)
    s = opt.setup.cfg.simulation
    sim = jax.jit(jax.vmap(lambda p, x: rollout.simulate(p, x, tip=False), (None, 0)))
    per_sample = []
    for k in ks:
        p = rollout.make_problem(opt.setup.robot, opt.setup.waypoints, opt.setup.duration,
                                 dt=s.dt, settle=s.settle_s, newton_iterations=s.newton_iterations,
                                 stiffness=k)
        per_sample.append(np.asarray(sim(p, x.reshape(2, 3, 1)).residual_vibration_energy))
    per_sample = np.stack(per_sample)  # (M, S), all feasible: no penalty
    np.testing.assert_allclose(mean, per_sample.mean(axis=0), rtol=MEAN_TOLERANCE)
    np.testing.assert_allclose(worst, per_sample.max(axis=0), rtol=MEAN_TOLERANCE)
    assert np.all(np.ptp(per_sample, axis=0) > 0)  # the samples do differ


def test_stiffness_samples_latin_hypercube_and_corners():
    ks = robust.stiffness_samples([1.0, 2.0, 4.0], 0.2, 9, seed=3, scheme="lhs")
    np.testing.assert_array_equal(ks[0], [1.0, 2.0, 4.0])
    levels = np.linspace(0.8, 1.2, 8)
    for j, k in enumerate([1.0, 2.0, 4.0]):
        np.testing.assert_allclose(np.sort(ks[1:, j] / k), levels, rtol=1e-15)
    np.testing.assert_array_equal(ks, robust.stiffness_samples([1.0, 2.0, 4.0], 0.2, 9, seed=3,
                                                               scheme="lhs"))
    corners = robust.stiffness_samples([1.0, 2.0], 0.1, 0, scheme="corners")
    assert corners.shape == (5, 2)
    assert robust.stiffness_grid([1.0, 2.0], 0.2, 3).shape == (9, 2)


def test_half_corner_design_covers_every_pair_of_joints():
    """robust_samples = 9 on four joints (robust_a): the nominal K and the 2^(4-1) half-fraction
    corners, in which every pair of joints takes all four (±, ±) combinations."""
    ks = robust.stiffness_samples(np.ones(4), 0.2, 9)  # auto → half-corners
    np.testing.assert_array_equal(ks, robust.stiffness_samples(np.ones(4), 0.2, 9,
                                                               scheme="half-corners"))
    signs = np.sign(ks[1:] - 1.0)
    assert ks.shape == (9, 4) and np.all(ks[0] == 1.0) and np.all(np.abs(ks[1:] - 1.0) > 0.19)
    for a in range(4):
        for b in range(a + 1, 4):
            assert len({(x, y) for x, y in signs[:, [a, b]]}) == 4
