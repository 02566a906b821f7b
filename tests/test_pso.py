"""CP-PSO (flexjax.optim.pso): convergence, determinism, chunking, batching, NaN handling."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexjax.optim import pso

#: Sphere: 30 particles, 300 iterations, box [-5.12, 5.12]^10. Measured over seeds 0..19 the
#: worst final f is 1.1e-13, so 1e-8 leaves five orders of margin.
SPHERE_TOLERANCE = 1e-8
SPHERE_SWARM, SPHERE_ITERATIONS = 30, 300
#: Rosenbrock: 50 particles, 5000 iterations, box [-5, 10]^10, seeds 0..7. Measured: every one of
#: these 8 seeds ends below 1.6e-3 (median 5e-4). Global-best PSO is trapped in Rosenbrock's
#: local minimum near x1 = -1 (f ≈ 3.99) for about 1 seed in 15 (3 of seeds 0..39), so the test
#: asks for 6 of 8 below the tolerance rather than all.
ROSENBROCK_TOLERANCE = 1e-2
ROSENBROCK_SWARM, ROSENBROCK_ITERATIONS, ROSENBROCK_SEEDS = 50, 5000, 8
DIM = 10
#: Swarm size and chunk length shared by the small tests, so their jit caches are reused.
SWARM = 12
CHUNK = 50


def sphere(x):
    return jnp.sum(x * x, axis=-1)


def rosenbrock(x):
    return jnp.sum(100.0 * (x[:, 1:] - x[:, :-1] ** 2) ** 2 + (1.0 - x[:, :-1]) ** 2, axis=-1)


def _sphere_params():
    return pso.make_params(jnp.full(DIM, -5.12), jnp.full(DIM, 5.12))


@functools.partial(jax.jit, static_argnums=(2, 3))
def _run(params, state, fitness_fn, n):
    return pso.run(params, state, fitness_fn, n)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _init(key, params, fitness_fn, swarm_size):
    return pso.init(key, params, fitness_fn, swarm_size)


def _assert_trees_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_constriction_factor():
    assert pso.constriction(2.05, 2.05) == pytest.approx(0.7298437881283576, abs=1e-12)
    assert pso.constriction(2.05, 2.05) == pytest.approx(0.7298, abs=1e-4)
    with pytest.raises(ValueError):
        pso.constriction(2.0, 2.0)
    with pytest.raises(ValueError):
        pso.make_params(jnp.zeros(3), jnp.ones(3), c1=1.5, c2=1.5)
    # The traced twin used inside `step` agrees.
    traced = pso._constriction(jnp.asarray(2.05), jnp.asarray(2.05))
    assert float(traced) == pytest.approx(pso.constriction(2.05, 2.05), rel=1e-14)


def test_make_params_validates():
    with pytest.raises(ValueError):
        pso.make_params(jnp.ones(3), jnp.zeros(3))
    with pytest.raises(ValueError):
        pso.make_params(jnp.zeros(3), jnp.ones(3), v_max=0.0)
    params = pso.make_params(-1.0, jnp.ones(4))
    assert params.lower.shape == params.upper.shape == params.v_max.shape == (4,)
    np.testing.assert_allclose(params.v_max, pso.DEFAULT_VELOCITY_FRACTION * 2.0)


def test_sphere_converges():
    params = _sphere_params()
    state = _init(jax.random.PRNGKey(0), params, sphere, SPHERE_SWARM)
    state, history = _run(params, state, sphere, SPHERE_ITERATIONS)
    assert float(state.global_best_fitness) < SPHERE_TOLERANCE
    assert history.shape == (SPHERE_ITERATIONS,)
    assert np.all(np.diff(np.asarray(history)) <= 0.0), "global best must never get worse"
    assert float(history[-1]) == float(state.global_best_fitness)
    assert int(state.iteration) == SPHERE_ITERATIONS
    assert int(state.evaluations) == SPHERE_SWARM * (SPHERE_ITERATIONS + 1)


def test_rosenbrock_converges():
    params = pso.make_params(jnp.full(DIM, -5.0), jnp.full(DIM, 10.0))

    @jax.jit
    def final_fitness(keys):
        def one(key):
            state = pso.init(key, params, rosenbrock, ROSENBROCK_SWARM)
            state, _ = pso.run(params, state, rosenbrock, ROSENBROCK_ITERATIONS)
            return state.global_best_fitness

        return jax.vmap(one)(keys)

    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(ROSENBROCK_SEEDS))
    fitness = np.asarray(final_fitness(keys))
    assert np.sum(fitness < ROSENBROCK_TOLERANCE) >= ROSENBROCK_SEEDS - 2, fitness
    assert np.median(fitness) < ROSENBROCK_TOLERANCE, fitness


def test_same_seed_is_bitwise_identical():
    params = _sphere_params()
    results = []
    for _ in range(2):
        state = _init(jax.random.PRNGKey(7), params, sphere, SWARM)
        results.append(_run(params, state, sphere, CHUNK))
    _assert_trees_equal(results[0], results[1])
    other = _run(params, _init(jax.random.PRNGKey(8), params, sphere, SWARM), sphere, CHUNK)
    assert not np.array_equal(other[0].position, results[0][0].position)


def test_typed_key_equals_raw_key():
    params = _sphere_params()
    raw = _init(jax.random.PRNGKey(3), params, sphere, SWARM)
    typed = _init(jax.random.wrap_key_data(jax.random.PRNGKey(3)), params, sphere, SWARM)
    _assert_trees_equal(raw, typed)
    assert typed.key.dtype == jnp.uint32 and typed.key.shape == (2,)


def test_chunked_run_equals_single_run():
    """run(100) must equal run(50) followed by run(50): the key travels in the state."""
    params = _sphere_params()
    state0 = _init(jax.random.PRNGKey(1), params, sphere, SWARM)
    whole, history = _run(params, state0, sphere, 2 * CHUNK)
    half, history_a = _run(params, state0, sphere, CHUNK)
    half, history_b = _run(params, half, sphere, CHUNK)
    _assert_trees_equal(whole, half)
    np.testing.assert_array_equal(history, jnp.concatenate([history_a, history_b]))


def test_vmap_over_seeds_and_tasks_equals_single_runs():
    """A leading batch axis over (params, state): 3 seeds with 3 different boxes."""
    boxes = [(-5.0, 5.0), (-2.0, 3.0), (-1.0, 1.0)]
    params_list = [pso.make_params(jnp.full(DIM, lo), jnp.full(DIM, hi)) for lo, hi in boxes]
    keys = [jax.random.PRNGKey(s) for s in (11, 12, 13)]
    singles = [
        _run(p, _init(k, p, sphere, SWARM), sphere, CHUNK)
        for p, k in zip(params_list, keys, strict=True)
    ]

    params_b = jax.tree.map(lambda *xs: jnp.stack(xs), *params_list)
    keys_b = jnp.stack(keys)

    @jax.jit
    def batched(params_b, keys_b):
        def one(p, k):
            return pso.run(p, pso.init(k, p, sphere, SWARM), sphere, CHUNK)

        return jax.vmap(one)(params_b, keys_b)

    state_b, history_b = batched(params_b, keys_b)
    assert state_b.position.shape == (3, SWARM, DIM) and history_b.shape == (3, CHUNK)
    for i, (state, history) in enumerate(singles):
        _assert_trees_equal(jax.tree.map(lambda x, i=i: x[i], state_b), state)
        np.testing.assert_array_equal(history_b[i], history)


def _reference_init(key, params, fitness_fn, swarm_size):
    """The initial swarm written out directly (uniform box, ±½ v_max, evaluated, argmin)."""
    key, key_x, key_v = jax.random.split(key, 3)
    dim = params.lower.shape[0]
    x = params.lower[None, :] + jax.random.uniform(key_x, (swarm_size, dim)) * (
        params.upper - params.lower)[None, :]
    v = pso.INIT_VELOCITY_FRACTION * jax.random.uniform(
        key_v, (swarm_size, dim), minval=-1.0, maxval=1.0) * params.v_max[None, :]
    f = fitness_fn(x)
    return x, v, f, key


def test_init_is_the_first_step_of_an_unevaluated_swarm():
    """init = init_unevaluated then one step: positions and velocities not moved, the key not
    consumed, the bests those of the initial positions (written out independently here)."""
    params = _sphere_params()
    key = jax.random.PRNGKey(3)
    fresh = pso.init_unevaluated(key, params, SWARM)
    assert int(fresh.iteration) == -1 and int(fresh.evaluations) == 0
    assert np.all(np.isinf(np.asarray(fresh.best_fitness)))
    state = _init(key, params, sphere, SWARM)
    x, v, f, k = _reference_init(key, params, sphere, SWARM)
    np.testing.assert_allclose(np.asarray(state.position), np.asarray(x), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(state.velocity), np.asarray(v), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(state.best_fitness), np.asarray(f), rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(state.key), np.asarray(k))
    assert int(np.argmin(np.asarray(f))) == int(np.argmin(np.asarray(state.best_fitness)))
    np.testing.assert_allclose(float(state.global_best_fitness), float(np.min(f)), rtol=1e-5)
    assert int(state.iteration) == 0 and int(state.evaluations) == SWARM


def test_advance_with_a_traced_count_equals_run():
    """One compiled ``advance`` (traced step count ≤ length) serves every chunk: from an
    unevaluated swarm, 21 steps then 20 are bitwise 41 in one call, and equal init then run(40)
    (another program, so to round-off), state and history."""
    params = _sphere_params()
    key = jax.random.PRNGKey(4)
    length = 41
    adv = jax.jit(lambda st, n: pso.advance(params, st, sphere, n, length))
    fresh = pso.init_unevaluated(key, params, SWARM)
    a, h1 = adv(fresh, jnp.int32(21))
    a, h2 = adv(a, jnp.int32(20))
    assert np.all(np.isinf(np.asarray(h2)[20:]))  # entries past a chunk's steps stay empty
    whole, h = adv(fresh, jnp.int32(41))
    _assert_trees_equal(a, whole)
    np.testing.assert_array_equal(np.asarray(h), np.concatenate([h1[:21], h2[:20]]))
    ref0 = _init(key, params, sphere, SWARM)
    ref, hist = _run(params, ref0, sphere, 40)
    assert int(whole.iteration) == 40 and int(whole.evaluations) == 41 * SWARM
    for x, y in zip(jax.tree.leaves(whole), jax.tree.leaves(ref), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(
        np.asarray(h), np.concatenate([[float(ref0.global_best_fitness)], np.asarray(hist)]),
        rtol=1e-10)
    _, h0 = adv(whole, jnp.int32(0))  # zero steps: nothing changes
    assert np.all(np.isinf(np.asarray(h0)))


def test_nan_fitness_counts_as_inf():
    """Particles whose fitness is NaN never become personal or global bests."""

    def half_nan(x):
        return jnp.where(x[:, 0] > 0.0, jnp.nan, sphere(x))

    params = _sphere_params()
    state = _init(jax.random.PRNGKey(2), params, half_nan, SWARM)
    assert not np.any(np.isnan(state.best_fitness))
    nan_rows = np.asarray(state.position[:, 0] > 0.0)
    assert nan_rows.any() and np.all(np.isinf(np.asarray(state.best_fitness)[nan_rows]))
    state, history = _run(params, state, half_nan, CHUNK)
    assert np.all(np.isfinite(history))
    assert float(state.global_best_position[0]) <= 0.0
    assert not np.any(np.isnan(state.best_fitness))
    assert np.all(np.asarray(state.best_position[:, 0])[np.isfinite(state.best_fitness)] <= 0.0)

    all_nan = _init(jax.random.PRNGKey(2), params, lambda x: jnp.full(x.shape[:1], jnp.nan), 5)
    assert float(all_nan.global_best_fitness) == np.inf


def test_include_rows_are_first_particles():
    """The zero increment (the paper's initial trajectory) as particle 0: never worse than it."""

    def shifted(x):
        return sphere(x - 1.0)

    params = _sphere_params()
    zero = jnp.zeros((1, DIM))
    state = pso.init(jax.random.PRNGKey(4), params, shifted, SWARM, include=zero)
    np.testing.assert_array_equal(state.position[0], zero[0])
    assert float(state.best_fitness[0]) == float(shifted(zero)[0])
    assert float(state.global_best_fitness) <= float(shifted(zero)[0])
    with pytest.raises(ValueError):
        pso.init(jax.random.PRNGKey(4), params, shifted, 2, include=jnp.zeros((3, DIM)))


def test_positions_stay_in_box_and_velocity_is_clamped():
    params = pso.make_params(jnp.full(DIM, -1.0), jnp.full(DIM, 1.0), v_max=0.3)

    def pull_out(x):  # Optimum far outside the box: particles pile up on the upper wall.
        return sphere(x - 10.0)

    state = _init(jax.random.PRNGKey(5), params, pull_out, SWARM)
    assert np.all(np.abs(np.asarray(state.velocity)) <= pso.INIT_VELOCITY_FRACTION * 0.3)
    for _ in range(2):
        state, _ = _run(params, state, pull_out, CHUNK)
        position = np.asarray(state.position)
        assert np.all(position >= -1.0) and np.all(position <= 1.0)
        assert np.all(np.abs(np.asarray(state.velocity)) <= 0.3)
        # Absorbing walls: a component sitting on the wall was clipped there and stopped.
        on_wall = position == 1.0
        assert on_wall.any()
        np.testing.assert_array_equal(np.asarray(state.velocity)[on_wall], 0.0)
    np.testing.assert_allclose(state.global_best_position, jnp.ones(DIM))


def test_absorbing_wall_zeroes_clipped_velocity():
    params = pso.make_params(jnp.full(2, -1.0), jnp.full(2, 1.0), v_max=1.0)
    state = pso.init(jax.random.PRNGKey(0), params, sphere, 1)
    # Particle at the upper wall moving outwards, already its own (and the global) best.
    at_wall = jnp.array([[1.0, 0.0]])
    state = state._replace(
        position=at_wall,
        velocity=jnp.array([[0.5, 0.0]]),
        best_position=at_wall,
        global_best_position=at_wall[0],
    )
    state = pso.step(params, state, sphere)
    np.testing.assert_array_equal(state.position, at_wall)
    np.testing.assert_array_equal(state.velocity, jnp.zeros((1, 2)))


def test_ties_keep_old_best():
    params = _sphere_params()

    def flat(x):
        return jnp.zeros(x.shape[:1])

    state0 = _init(jax.random.PRNGKey(6), params, flat, SWARM)
    np.testing.assert_array_equal(state0.global_best_position, state0.position[0])
    state, _ = _run(params, state0, flat, CHUNK)
    np.testing.assert_array_equal(state.best_position, state0.position)
    np.testing.assert_array_equal(state.global_best_position, state0.position[0])


def test_eager_step_matches_jit():
    params = _sphere_params()
    state = _init(jax.random.PRNGKey(9), params, sphere, SWARM)
    eager = pso.step(params, state, sphere)
    jitted = jax.jit(pso.step, static_argnums=2)(params, state, sphere)
    for x, y in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-13, atol=1e-15)


def test_state_dtypes_and_shapes():
    params = _sphere_params()
    state = pso.init(jax.random.PRNGKey(0), params, sphere, SWARM)
    shape = (SWARM, DIM)
    assert state.position.shape == state.velocity.shape == state.best_position.shape == shape
    assert state.best_fitness.shape == (SWARM,)
    assert state.global_best_position.shape == (DIM,) and state.global_best_fitness.shape == ()
    assert state.key.shape == (2,) and state.key.dtype == jnp.uint32
    assert state.iteration.dtype == jnp.int32 and state.evaluations.dtype == jnp.int32
    assert state.position.dtype == jnp.float64
    stepped = pso.step(params, state, sphere)
    assert jax.tree.structure(stepped) == jax.tree.structure(state)
    for x, y in zip(jax.tree.leaves(stepped), jax.tree.leaves(state), strict=True):
        assert x.shape == y.shape and x.dtype == y.dtype


@pytest.mark.parametrize("kernel", ["llvm", "scan"])
def test_one_seed_runs_unbatched_to_the_same_swarm(kernel):
    """``run_pso`` with one seed runs the unbatched loop (``pso_programs(n_seeds=1)``, traced
    without vmap); with two it vmaps over them. Seed 0's history and final swarm are the same
    either way."""
    from flexjax import experiments
    from flexjax.io.config import load_config, with_overrides

    over = {"optimizer.swarm": 8, "optimizer.iterations": 3, "optimizer.chunk": 2,
            "task.duration_s": 0.5, "simulation.settle_s": 0.1, "simulation.kernel": kernel}
    opt = experiments.make_optimisation(experiments.make_setup(
        with_overrides(load_config("quick_a"), over)))
    one = experiments.run_pso(opt, [0], None, progress=False)
    two = experiments.run_pso(opt, [0, 1], None, progress=False)
    assert len(one["history"][0]) == 4 and np.all(np.isfinite(one["history"][0]))
    np.testing.assert_allclose(one["history"][0], two["history"][0], rtol=1e-12, atol=0)
    np.testing.assert_allclose(np.asarray(one["state"].position)[0],
                               np.asarray(two["state"].position)[0], rtol=1e-12, atol=1e-15)
    assert not np.allclose(two["history"][0], two["history"][1])  # the seeds differ
