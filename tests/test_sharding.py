"""Sharded CP-PSO (flexjax.optim.sharding) against the unsharded run, on 8 fake CPU devices.

The rest of the suite runs in this process with one CPU device, and XLA fixes the device count
when JAX starts, so the 8-device checks run in a fresh interpreter with
``XLA_FLAGS=--xla_force_host_platform_device_count=8``; it prints one JSON line of results,
which the test asserts on.
"""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexjax.optim import pso, sharding

N_DEVICES = 8
#: The flexjax simulator rounds differently in the last bits for a batch of 16 particles (one
#: device) than for blocks of 2 (each of 8 devices): XLA CPU compiles the vmapped rollout
#: differently for the two batch sizes. Measured after 3 iterations: fitness ≤ 3.8e-15 relative
#: (3.4e-15 at backend optimisation level 0), positions bitwise equal. The sharding itself is
#: exact: against an unsharded run that evaluates the fitness in the same blocks of 2,
#: everything is bitwise equal.
SIMULATOR_RTOL = 1e-12
_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_TIMEOUT_S = 600


def sphere(x):
    return jnp.sum(x * x, axis=-1)


def _run_with_devices(code: str, fast_compile: bool = False) -> dict:
    """Runs ``code`` in a fresh interpreter with N_DEVICES CPU devices; its last stdout line
    must be JSON. ``fast_compile`` lowers XLA's backend optimisation level to 0, which halves
    the compile time of the simulator; every program of the run is compiled alike, so the
    comparisons are unaffected (they hold at the default level too)."""
    env = dict(os.environ)
    flags = [env.get("XLA_FLAGS", ""), f"--xla_force_host_platform_device_count={N_DEVICES}"]
    if fast_compile:
        flags.append("--xla_backend_optimization_level=0")
    env["XLA_FLAGS"] = " ".join(filter(None, flags))
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [_REPO, env.get("PYTHONPATH")]))
    prelude = f"N_DEVICES = {N_DEVICES}\n" + textwrap.dedent(
        """
        import json
        import jax
        import jax.numpy as jnp
        import numpy as np
        jax.config.update("jax_enable_x64", True)
        jax.config.update("jax_numpy_rank_promotion", "raise")
        from flexjax.optim import pso, sharding
        assert jax.device_count() == N_DEVICES, jax.devices()

        def same(a, b):
            return all(np.array_equal(np.asarray(x), np.asarray(y))
                       for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))

        def n_devices(state):
            return len(state.position.sharding.device_set)
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", prelude + textwrap.dedent(code)],
        env=env, cwd=_REPO, capture_output=True, text=True, timeout=_TIMEOUT_S,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


_SPHERE_SETUP = """
def sphere(x):
    traced_shapes.append(tuple(x.shape))
    return jnp.sum(x * x, axis=-1)

traced_shapes = []
out = {}
mesh = sharding.make_mesh()
params = pso.make_params(jnp.full(10, -5.12), jnp.full(10, 5.12))
key = jax.random.PRNGKey(0)
include = jnp.zeros((1, 10))
"""

_SPHERE_CODE = _SPHERE_SETUP + """
# (a) one swarm of 64 particles, 30 iterations; params passed as a jit argument in both.
init = jax.jit(lambda k, p: pso.init(k, p, sphere, 64, include=include))
run = jax.jit(lambda p, s: pso.run(p, s, sphere, 30))
state0 = init(key, params)
reference, reference_history = run(params, state0)
traced_shapes.clear()
sharded0 = sharding.init_sharded(key, params, sphere, 64, mesh, include=include)
final, history = sharding.run_sharded(params, sharded0, sphere, 30, mesh)
out["init_equal"] = same(state0, sharded0)
out["run_equal"] = same(reference, final) and same(reference_history, history)
out["fitness_shapes"] = sorted(set(traced_shapes))
out["devices"] = n_devices(final)
out["spec"] = list(final.position.sharding.spec)
out["global_best_spec"] = list(final.global_best_position.sharding.spec)
try:
    sharding.init_sharded(key, params, sphere, 60, mesh)
    out["indivisible"] = None
except ValueError as err:
    out["indivisible"] = str(err)
print(json.dumps(out))
"""

_BATCHES_CODE = _SPHERE_SETUP + """
state0 = jax.jit(lambda k, p: pso.init(k, p, sphere, 64))(key, params)
reference = jax.jit(lambda p, s: pso.run(p, s, sphere, 30))(params, state0)
# An unsharded state is moved to its sharding by run_sharded itself; chunks of 10 + 20.
first, first_history = sharding.run_sharded(params, state0, sphere, 10, mesh)
chunked, chunked_history = sharding.run_sharded(params, first, sphere, 20, mesh)
out["chunks_equal"] = same(reference, (chunked, jnp.concatenate([first_history,
                                                                 chunked_history])))

# Batches of 8 seeds × 16 particles, as experiments.run_pso vmaps them, in both layouts.
keys = jnp.stack([jax.random.PRNGKey(seed) for seed in range(8)])
batch0 = jax.jit(jax.vmap(lambda k: pso.init(k, params, sphere, 16)))(keys)
batch_reference = jax.jit(
    jax.vmap(lambda p, s: pso.run(p, s, sphere, 30), in_axes=(None, 0)))(params, batch0)
for layout in ("particles", "batch"):
    sharded = sharding.init_sharded(keys, params, sphere, 16, mesh, layout=layout)
    result = sharding.run_sharded(params, sharded, sphere, 30, mesh, layout=layout)
    out[layout] = {
        "init_equal": same(batch0, sharded),
        "run_equal": same(batch_reference, result),
        "devices": n_devices(result[0]),
        "spec": list(result[0].position.sharding.spec),
    }

# A task batch: swarm b minimises |x - centre_b|², its task given to the fitness, as
# experiments.run_pso passes stacked problems to Optimisation.fitness_of.
def shifted_sphere(centre, x):
    return jnp.sum((x - centre[None, :]) ** 2, axis=-1)

centres = jnp.linspace(-2.0, 2.0, 8)[:, None] * jnp.ones((8, 10))
task0 = jax.jit(jax.vmap(lambda k, c: pso.init(k, params, lambda x: shifted_sphere(c, x), 16)))(
    keys, centres)
task_reference = jax.jit(jax.vmap(
    lambda p, s, c: pso.run(p, s, lambda x: shifted_sphere(c, x), 30), in_axes=(None, 0, 0)))(
    params, task0, centres)
for layout in ("particles", "batch"):
    sharded = sharding.init_sharded(keys, params, shifted_sphere, 16, mesh, layout=layout,
                                    tasks=centres)
    result = sharding.run_sharded(params, sharded, shifted_sphere, 30, mesh, layout=layout,
                                  tasks=centres)
    out["tasks_" + layout] = same(task0, sharded) and same(task_reference, result)
print(json.dumps(out))
"""


def test_sharded_sphere_equals_unsharded_bitwise():
    """Acceptance (a): on 8 devices, init and 30 iterations of a 64-particle swarm equal the
    unsharded run bitwise (default XLA settings); the state stays split over all 8 devices and
    the fitness is traced only on blocks of 8 particles."""
    out = _run_with_devices(_SPHERE_CODE)
    assert out["init_equal"]
    assert out["run_equal"]
    assert out["fitness_shapes"] == [[64 // N_DEVICES, 10]]  # shard-local evaluation only
    assert out["devices"] == N_DEVICES
    assert out["spec"] == ["particles"]
    assert out["global_best_spec"] == []
    assert "swarm size 60 is not divisible by the 8 devices" in out["indivisible"]
    assert "56 or 64" in out["indivisible"]


def test_sharded_chunks_and_batches_equal_unsharded_bitwise():
    """Chunks (10 + 20 from an unsharded state), batches of seeds and batches of tasks, in
    both layouts, equal the unsharded vmapped runs bitwise."""
    out = _run_with_devices(_BATCHES_CODE, fast_compile=True)
    assert out["chunks_equal"]
    assert out["particles"] == {
        "init_equal": True, "run_equal": True, "devices": N_DEVICES,
        "spec": [None, "particles"],
    }
    assert out["batch"] == {
        "init_equal": True, "run_equal": True, "devices": N_DEVICES,
        "spec": ["particles"],
    }
    assert out["tasks_particles"] and out["tasks_batch"]


_FLEXJAX_CODE = """
from flexjax import experiments
from flexjax.io.config import load_config, with_overrides

# quick_a shrunk (D = 16). Its own dt = 4 ms is kept: at 10 ms most perturbed trajectories fail
# the Newton divergence check and score +inf, which would leave little to compare.
cfg = with_overrides(load_config("quick_a"), {
    "optimizer.swarm": 16, "optimizer.iterations": 3, "task.duration_s": 0.5,
    "simulation.settle_s": 0.1,
})
opt = experiments.make_optimisation(experiments.make_setup(cfg))
S, n = cfg.optimizer.swarm, cfg.optimizer.iterations
D = opt.params.lower.shape[0]
include = jnp.zeros((1, D))  # the initial trajectory, as run_pso does
key = jax.random.PRNGKey(cfg.optimizer.seed)
mesh = sharding.make_mesh()

def blockwise(x):
    # The unsharded fitness, evaluated in the blocks each device sees.
    return jax.lax.map(opt.fitness, x.reshape(8, -1, D)).reshape(-1)

def run(fitness):
    return jax.jit(lambda k, p: pso.run(p, pso.init(k, p, fitness, S, include=include),
                                        fitness, n))(key, opt.params)

reference = run(opt.fitness)
reference_blockwise = run(blockwise)
state0 = sharding.init_sharded(key, opt.params, opt.fitness, S, mesh, include=include)
final, history = sharding.run_sharded(opt.params, state0, opt.fitness, n, mesh)
out = {
    "bitwise_vs_blockwise": same(reference_blockwise, (final, history)),
    "bitwise_vs_plain": same(reference, (final, history)),
    "devices": n_devices(final),
    "finite_particles": int(np.isfinite(np.asarray(final.best_fitness)).sum()),
    "iterations": int(final.iteration),
}
for name, x, y in zip(pso.SwarmState._fields, reference[0], final):
    x, y = np.asarray(x), np.asarray(y)
    if not np.issubdtype(x.dtype, np.floating):
        out[name] = "equal" if np.array_equal(x, y) else "differ"
        continue
    if not np.array_equal(np.isfinite(x), np.isfinite(y)) or not np.array_equal(
            x[~np.isfinite(x)], y[~np.isfinite(y)]):
        out[name] = "differ"
        continue
    finite = np.isfinite(x)
    rel = np.abs(x[finite] - y[finite]) / np.maximum(np.abs(x[finite]), np.finfo(x.dtype).tiny)
    out[name] = float(rel.max()) if rel.size else 0.0
history_ref = np.asarray(reference[1])
out["history"] = float(np.max(np.abs(history_ref - np.asarray(history)) / np.abs(history_ref)))
print(json.dumps(out))
"""


def test_sharded_flexjax_fitness_equals_unsharded():
    """On 8 devices, CP-PSO on the real (tiny) flexjax fitness: bitwise equal to the unsharded
    run with the same blocks of 2 particles per fitness call, and within SIMULATOR_RTOL of the
    plain unsharded run (the simulator's own batch-size rounding, see SIMULATOR_RTOL)."""
    out = _run_with_devices(_FLEXJAX_CODE, fast_compile=True)
    assert out["bitwise_vs_blockwise"]
    assert out["devices"] == N_DEVICES
    assert out["iterations"] == 3
    assert out["finite_particles"] >= 4  # the comparison is not one of +inf against +inf
    for name in ("key", "iteration", "evaluations"):
        assert out[name] == "equal", name
    for name in ("position", "velocity", "best_position", "best_fitness",
                 "global_best_position", "global_best_fitness", "history"):
        assert out[name] != "differ" and out[name] <= SIMULATOR_RTOL, (name, out[name])


# -- one device, in process --------------------------------------------------------------------


def test_one_device_mesh_equals_run():
    """With a mesh of one device run_sharded is pso.run (the single-GPU path stays exact)."""
    mesh = sharding.make_mesh(jax.devices()[:1])
    assert mesh.axis_names == (sharding.AXIS,) and mesh.devices.shape == (1,)
    params = pso.make_params(jnp.full(3, -2.0), jnp.full(3, 2.0))
    state0 = jax.jit(lambda k, p: pso.init(k, p, sphere, 6))(jax.random.PRNGKey(1), params)
    reference = jax.jit(lambda p, s: pso.run(p, s, sphere, 5))(params, state0)
    result = sharding.run_sharded(params, state0, sphere, 5, mesh)
    for x, y in zip(jax.tree.leaves(reference), jax.tree.leaves(result), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_bad_layout_and_rank_raise():
    mesh = sharding.make_mesh(jax.devices()[:1])
    params = pso.make_params(jnp.full(3, -2.0), jnp.full(3, 2.0))
    state = pso.init(jax.random.PRNGKey(0), params, sphere, 4)
    with pytest.raises(ValueError, match="layout"):
        sharding.state_sharding(state, mesh, layout="tasks")
    with pytest.raises(ValueError, match="batched swarm"):
        sharding.state_sharding(state, mesh, layout="batch")
    flat = state._replace(position=state.position.reshape(-1))
    with pytest.raises(ValueError, match=r"\(S, D\)"):
        sharding.state_sharding(flat, mesh)


def test_initialize_multihost_environment():
    """Single process: nothing happens. A partial explicit launch: a clear error, no call."""
    assert sharding.initialize_multihost({}) is False
    assert sharding.initialize_multihost({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "1"}) is False
    with pytest.raises(ValueError, match="missing JAX_NUM_PROCESSES, JAX_PROCESS_ID"):
        sharding.initialize_multihost({"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234"})
    with pytest.raises(ValueError, match="must be integers"):
        sharding.initialize_multihost({"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234",
                                       "JAX_NUM_PROCESSES": "two", "JAX_PROCESS_ID": "0"})
