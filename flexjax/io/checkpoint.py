"""Checkpoints of any pytree (e.g. a CP-PSO `SwarmState`) with JSON metadata, via orbax.

Each step is one directory ``<directory>/<step>/`` holding the pytree (orbax ``StandardSave``,
item ``state``) and a JSON document (item ``metadata``), written together by one orbax
``CheckpointManager.save``. Orbax writes into a temporary directory and renames it into place
only once everything is on disk, so a process killed mid-save leaves the previous checkpoints
intact and restorable; leftover temporary directories are ignored and removed on the next open.
Saving is synchronous: `Checkpointer.save` returns only when the checkpoint is committed and old
ones are pruned, so nothing is left running at exit.

PRNG keys must be raw uint32 arrays (``jax.random.PRNGKey`` style, as in `SwarmState`); typed
keys (``jax.random.key``) are not saved by orbax.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
from collections.abc import Iterator
from typing import Any

import jax
import orbax.checkpoint as ocp

_STATE = "state"
_METADATA = "metadata"


@contextlib.contextmanager
def _quiet_orbax(least: int = logging.WARNING) -> Iterator[None]:
    # Orbax logs every save/restore at INFO through absl; keep only warnings and errors (or
    # messages from `least` up) while we call it, and leave the caller's logging as it was.
    logger = logging.getLogger("absl")
    level = logger.level
    if logger.getEffectiveLevel() < least:
        logger.setLevel(least)
    try:
        yield
    finally:
        logger.setLevel(level)


class Checkpointer:
    """Keeps the latest `keep` checkpoints of a pytree under `directory`.

    Use as a context manager, or call `close` when done::

        with Checkpointer("runs/pso", keep=2) as checkpointer:
            checkpointer.save(20, state, {"task": "fast_a"})
            state, metadata = checkpointer.restore(checkpointer.latest_step(), like=state)

    Not safe for two processes writing the same directory at once.
    """

    def __init__(self, directory: str | os.PathLike, keep: int | None = 2):
        """Open (creating if needed) a checkpoint directory.

        Args:
          directory: directory holding one sub-directory per saved step.
          keep: number of most recent checkpoints kept (≥ 1), or None to keep all.

        Raises:
          ValueError: if keep < 1.
        """
        if keep is not None and keep < 1:
            raise ValueError(f"checkpoint.keep: must be >= 1 or None, got {keep}")
        self.directory = os.path.abspath(os.fspath(directory))
        self.keep = keep
        options = ocp.CheckpointManagerOptions(
            preservation_policy=ocp.checkpoint_managers.LatestN(keep),
            enable_async_checkpointing=False,
            cleanup_tmp_directories=True,
            create=True,
        )
        with _quiet_orbax():
            self._manager = ocp.CheckpointManager(self.directory, options=options)

    def save(self, step: int, pytree: Any, metadata: dict[str, Any] | None = None) -> None:
        """Write checkpoint `step` atomically and wait until it is committed.

        Args:
          step: checkpoint number (an int ≥ 0, larger than every saved step; e.g. the PSO
            iteration).
          pytree: any pytree of arrays (jax or numpy) and scalars.
          metadata: JSON-serialisable dict stored alongside (config, seed, progress...).

        Raises:
          ValueError: if `step` is not larger than the latest saved step.
          TypeError: if `metadata` is not JSON-serialisable (checked before anything is written).
        """
        step = int(step)
        metadata = {} if metadata is None else dict(metadata)
        json.dumps(metadata)  # Fail before writing anything.
        latest = self.latest_step()
        if step < 0 or (latest is not None and step <= latest):
            raise ValueError(
                f"checkpoint.step: must be >= 0 and larger than the latest saved step "
                f"{latest}, got {step}"
            )
        args = ocp.args.Composite(
            **{_STATE: ocp.args.StandardSave(pytree), _METADATA: ocp.args.JsonSave(metadata)}
        )
        with _quiet_orbax():
            saved = self._manager.save(step, args=args)
            self._manager.wait_until_finished()
        if not saved:
            raise RuntimeError(f"checkpoint: orbax declined to save step {step}")

    def latest_step(self) -> int | None:
        """The largest committed step on disk, or None if there is none."""
        with _quiet_orbax():
            self._manager.reload()
            return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        """Committed steps on disk, ascending."""
        with _quiet_orbax():
            self._manager.reload()
            return sorted(self._manager.all_steps())

    def _resolve(self, step: int | None) -> int:
        """`step`, or the latest for None; FileNotFoundError where there is no such step."""
        if step is None:
            step = self.latest_step()
            if step is None:
                raise FileNotFoundError(f"checkpoint: no checkpoint in {self.directory}")
        elif int(step) not in self.all_steps():
            raise FileNotFoundError(f"checkpoint: no step {step} in {self.directory}")
        return int(step)

    def restore(self, step: int | None, like: Any) -> tuple[Any, dict[str, Any]]:
        """Read checkpoint `step` back into the structure of `like`.

        Args:
          step: step to read, or None for the latest.
          like: pytree with the structure, shapes and dtypes to restore into (concrete arrays or
            ``jax.ShapeDtypeStruct``); e.g. a freshly initialised state.

        Returns:
          (pytree, metadata): the saved pytree as jax arrays in the structure of `like`, and the
          saved metadata dict.

        Raises:
          FileNotFoundError: if `step` is None and nothing was saved, or `step` does not exist.
          ValueError: if a stored array's shape is not `like`'s (named, before reading).
        """
        step = self._resolve(step)
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        self._check_shapes(step, abstract)
        args = ocp.args.Composite(
            **{_STATE: ocp.args.StandardRestore(abstract), _METADATA: ocp.args.JsonRestore()}
        )
        with _quiet_orbax():
            restored = self._manager.restore(step, args=args)
        return restored[_STATE], dict(restored[_METADATA])

    def _check_shapes(self, step: int, abstract: Any) -> None:
        """Raises ValueError where a stored array's shape differs from `abstract`'s.

        Checked from the stored tree's metadata before orbax reads anything: a restore into the
        wrong shapes fails inside orbax's asynchronous reads, whose other failures are then
        reported (as "exception ignored") when the process exits."""
        path = os.path.join(self.directory, str(step), _STATE)
        with _quiet_orbax(logging.ERROR), ocp.StandardCheckpointer() as reader:
            stored = reader.metadata(path)
        stored = getattr(getattr(stored, "item_metadata", stored), "tree", None)
        if not isinstance(stored, dict):
            return  # a layout this check does not know: orbax's own checks remain
        for key_path, leaf in jax.tree_util.tree_flatten_with_path(abstract)[0]:
            name = key_path[0]
            name = getattr(name, "name", getattr(name, "key", None))
            have = getattr(stored.get(name), "shape", None) if len(key_path) == 1 else None
            if have is not None and tuple(have) != tuple(leaf.shape):
                raise ValueError(f"checkpoint: {name} has shape {tuple(have)} in step {step}, "
                                 f"this run needs {tuple(leaf.shape)}")

    def read_metadata(self, step: int | None = None) -> dict[str, Any]:
        """The metadata dict of checkpoint `step` (None: the latest), without reading the pytree.

        Raises:
          FileNotFoundError: as `restore`.
        """
        step = self._resolve(step)
        args = ocp.args.Composite(**{_METADATA: ocp.args.JsonRestore()})
        with _quiet_orbax():
            restored = self._manager.restore(step, args=args)
        return dict(restored[_METADATA])

    def close(self) -> None:
        """Finish pending work and release orbax's resources."""
        with _quiet_orbax():
            self._manager.wait_until_finished()
            self._manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
