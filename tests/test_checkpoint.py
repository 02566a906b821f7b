"""Checkpoints (flexjax.io.checkpoint): bitwise round trips, resumed PSO runs, atomicity."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexjax.io.checkpoint import Checkpointer
from flexjax.optim import pso

DIM, SWARM = 6, 10
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def sphere(x):
    return jnp.sum(x * x, axis=-1)


def _params():
    return pso.make_params(jnp.full(DIM, -3.0), jnp.full(DIM, 3.0))


def _assert_trees_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


def test_round_trip_swarm_state_is_bitwise(tmp_path):
    params = _params()
    state = pso.init(jax.random.PRNGKey(0), params, sphere, SWARM)
    state, _ = jax.jit(pso.run, static_argnums=(2, 3))(params, state, sphere, 7)
    metadata = {"task": "sphere", "seed": 0, "iteration": 7, "box": [-3.0, 3.0]}
    with Checkpointer(tmp_path / "ckpt") as checkpointer:
        assert checkpointer.latest_step() is None
        checkpointer.save(7, state, metadata)
        assert checkpointer.latest_step() == 7
        like = pso.init(jax.random.PRNGKey(99), params, sphere, SWARM)
        restored, restored_metadata = checkpointer.restore(7, like)
    assert isinstance(restored, pso.SwarmState)
    _assert_trees_equal(restored, state)
    assert restored_metadata == metadata
    # Params (another pytree) round-trip too; `like` may be abstract.
    with Checkpointer(tmp_path / "params") as checkpointer:
        checkpointer.save(0, params)
        abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params)
        restored_params, empty = checkpointer.restore(None, abstract)
    _assert_trees_equal(restored_params, params)
    assert empty == {}


def test_restore_into_other_shapes_names_the_array_and_metadata_reads_alone(tmp_path):
    params = _params()
    state = pso.init(jax.random.PRNGKey(0), params, sphere, SWARM)
    with Checkpointer(tmp_path / "ckpt") as checkpointer:
        checkpointer.save(3, state, {"seeds": [0]})
        assert checkpointer.read_metadata() == checkpointer.read_metadata(3) == {"seeds": [0]}
        wider = pso.init(jax.random.PRNGKey(0), params, sphere, SWARM + 2)
        with pytest.raises(ValueError, match=r"position has shape \(10, 6\) in step 3, this "
                                             r"run needs \(12, 6\)"):
            checkpointer.restore(3, wider)
        with pytest.raises(FileNotFoundError):
            checkpointer.read_metadata(4)


def test_keep_and_step_order(tmp_path):
    tree = {"a": jnp.arange(3.0), "b": jnp.zeros((), jnp.int32)}
    with Checkpointer(tmp_path, keep=2) as checkpointer:
        for step in (1, 2, 3):
            checkpointer.save(step, jax.tree.map(lambda x, s=step: x + s, tree), {"step": step})
        assert checkpointer.all_steps() == [2, 3]
        assert checkpointer.latest_step() == 3
        restored, metadata = checkpointer.restore(None, tree)
        assert metadata == {"step": 3}
        np.testing.assert_array_equal(restored["a"], np.arange(3.0) + 3)
        with pytest.raises(ValueError):
            checkpointer.save(3, tree)
        with pytest.raises(TypeError):
            checkpointer.save(4, tree, {"bad": object()})
        assert checkpointer.latest_step() == 3
        with pytest.raises(FileNotFoundError):
            checkpointer.restore(1, tree)
    with pytest.raises(ValueError):
        Checkpointer(tmp_path / "other", keep=0)


def test_resumed_pso_run_equals_uninterrupted(tmp_path):
    """run(40) == run(20) → save → restore in a fresh Checkpointer → run(20), bitwise."""
    params = _params()
    run = jax.jit(pso.run, static_argnums=(2, 3))
    state0 = pso.init(jax.random.PRNGKey(5), params, sphere, SWARM)
    whole, history_whole = run(params, state0, sphere, 40)

    first, history_a = run(params, state0, sphere, 20)
    with Checkpointer(tmp_path) as checkpointer:
        checkpointer.save(20, first, {"history": np.asarray(history_a).tolist()})
    del first

    # A "new process": nothing but the directory and a freshly built template survives.
    with Checkpointer(tmp_path) as checkpointer:
        step = checkpointer.latest_step()
        template = pso.init(jax.random.PRNGKey(123), params, sphere, SWARM)
        resumed, metadata = checkpointer.restore(step, template)
    assert step == 20 and int(resumed.iteration) == 20
    resumed, history_b = run(params, resumed, sphere, 20)
    _assert_trees_equal(resumed, whole)
    history = np.concatenate([np.asarray(metadata["history"]), np.asarray(history_b)])
    np.testing.assert_array_equal(history, history_whole)


_KILLED_WRITER = textwrap.dedent(
    """
    import os, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from flexjax.io.checkpoint import Checkpointer
    directory, mode = sys.argv[1], sys.argv[2]
    checkpointer = Checkpointer(directory, keep=2)
    checkpointer.save(1, {"x": jnp.arange(4.0)}, {"step": 1})
    if mode == "before_commit":
        # Everything written, the rename into place never happens: the worst moment to die.
        from orbax.checkpoint._src.path import atomicity
        async def die(self, *args, **kwargs):
            os._exit(137)
        atomicity.AtomicRenameTemporaryPath.finalize = die
        checkpointer.save(2, {"x": jnp.arange(4.0) + 1.0}, {"step": 2})
    else:
        print("ready", flush=True)
        big = jnp.ones((4_000_000,))  # 32 MB a save, so the parent's kill lands mid-save.
        step = 2
        while True:
            checkpointer.save(step, {"x": big * step}, {"step": step})
            step += 1
    """
)


def _spawn_writer(directory, mode):
    env = dict(os.environ, PYTHONPATH=REPO_ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen(
        [sys.executable, "-c", _KILLED_WRITER, str(directory), mode],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_kill_before_commit_keeps_previous_checkpoint(tmp_path):
    """A process dying after writing a checkpoint but before committing it loses only that one."""
    writer = _spawn_writer(tmp_path, "before_commit")
    _, stderr = writer.communicate(timeout=120)
    assert writer.returncode == 137, stderr
    leftovers = [name for name in os.listdir(tmp_path) if name not in ("1",)]
    assert any("tmp" in name for name in leftovers), os.listdir(tmp_path)
    with Checkpointer(tmp_path) as checkpointer:
        assert checkpointer.latest_step() == 1
        restored, metadata = checkpointer.restore(None, {"x": jnp.zeros(4)})
        assert not any("tmp" in name for name in os.listdir(tmp_path)), "leftover not cleaned"
        # The interrupted step can be written again.
        checkpointer.save(2, {"x": jnp.ones(4)}, {"step": 2})
        assert checkpointer.all_steps() == [1, 2]
    np.testing.assert_array_equal(restored["x"], np.arange(4.0))
    assert metadata == {"step": 1}


def test_sigkill_mid_save_leaves_latest_committed_restorable(tmp_path):
    """SIGKILL while saving in a loop: the latest committed step restores intact."""
    writer = _spawn_writer(tmp_path, "loop")
    try:
        assert writer.stdout.readline().strip() == "ready"
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            names = os.listdir(tmp_path)
            if "2" in names and any("tmp" in name for name in names):
                break
            time.sleep(0.005)
        else:
            pytest.fail(f"writer never reached a second save: {os.listdir(tmp_path)}")
    finally:
        writer.send_signal(signal.SIGKILL)
        writer.communicate(timeout=30)
    with Checkpointer(tmp_path) as checkpointer:
        step = checkpointer.latest_step()
        assert step is not None and step >= 2
        like = {"x": jnp.zeros((4_000_000,))}
        restored, metadata = checkpointer.restore(step, like)
    assert metadata == {"step": step}
    np.testing.assert_array_equal(restored["x"], np.full(4_000_000, float(step)))
