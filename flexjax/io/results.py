"""Output directories that are complete or absent, and the files written into them.

A run writes into ``DIR/.partial`` and moves the files into ``DIR`` only when it succeeds,
``result.json`` last; a failed run leaves no ``result.json`` (and removes ``DIR`` if it made it
and nothing else is there), so nothing half-written looks like a finished result.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import math
import os
import platform
import shutil
from collections.abc import Iterator, Sequence

import numpy as np

from flexjax.errors import ConfigError


def versions() -> dict[str, str]:
    """Versions of the software that produced a result, and the device it ran on."""
    import jax
    import jaxlib
    import mujoco

    from flexjax import __version__

    devices = jax.devices()
    return {
        "flexjax": __version__,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "device": f"{devices[0].platform}:{devices[0].device_kind} x{len(devices)}",
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray) or hasattr(x, "__array__") and not isinstance(x, (str, bytes)):
        arr = np.asarray(x)
        return _jsonable(arr.tolist()) if arr.ndim else _jsonable(arr.item())
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None  # JSON has no NaN/inf: null, with a message beside
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


def write_json(path: str, data: dict) -> None:
    with open(path, "w") as f:
        json.dump(_jsonable(data), f, indent=2, allow_nan=False)
        f.write("\n")


def write_trajectory_csv(path: str, times, pos, vel, acc) -> None:
    """``t, theta_1..n, dtheta_1..n, ddtheta_1..n`` [s, rad, rad/s, rad/s²], one row per sample."""
    pos, vel, acc = (np.asarray(a, dtype=np.float64) for a in (pos, vel, acc))
    n = pos.shape[1]
    header = ["t"] + [f"theta_{i + 1}" for i in range(n)]
    header += [f"dtheta_{i + 1}" for i in range(n)] + [f"ddtheta_{i + 1}" for i in range(n)]
    table = np.column_stack([np.asarray(times, dtype=np.float64), pos, vel, acc])
    np.savetxt(path, table, delimiter=",", header=",".join(header), comments="", fmt="%.17g")


def read_trajectory_csv(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of `write_trajectory_csv`: (t (S,), θ (S, n), θ̇ (S, n), θ̈ (S, n))."""
    table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    n = (table.shape[1] - 1) // 3
    return table[:, 0], table[:, 1 : 1 + n], table[:, 1 + n : 1 + 2 * n], table[:, 1 + 2 * n :]


class OutputDir:
    """Staging area for one run's outputs. Use `output_dir`."""

    def __init__(self, final: str):
        self.final = os.path.abspath(final)
        self.staging = os.path.join(self.final, ".partial")

    def path(self, name: str) -> str:
        """Where to write ``name`` now (inside the staging area)."""
        return os.path.join(self.staging, name)

    @property
    def persistent(self) -> str:
        """A folder in DIR that survives failures (checkpoints live here)."""
        return self.final


def make_out_dir(path: str, named: str | None = None) -> None:
    """Creates folder `path` (and its parents), or a ConfigError ``--out`` naming `named`
    (default `path`): a file in the way, no permission, a read-only file system."""
    named = path if named is None else named
    if os.path.exists(named) and not os.path.isdir(named):
        raise ConfigError("--out", f"{named} is a file, not a folder")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as err:
        raise ConfigError("--out", f"cannot create {named}: {err.strerror}") from None


@contextlib.contextmanager
def output_dir(final: str, keep: Sequence[str] = ("checkpoints",)) -> Iterator[OutputDir]:
    """Stages outputs and publishes them atomically-enough on success.

    Args:
      final: DIR. It may exist (a resumed run); an existing ``result.json`` is replaced only on
        success.
      keep: entries of DIR left alone on failure (e.g. checkpoints for ``--resume``).
    """
    out = OutputDir(final)
    created = not os.path.exists(out.final)
    if os.path.exists(out.staging):
        shutil.rmtree(out.staging)
    make_out_dir(out.staging, final)
    try:
        yield out
    except BaseException:
        shutil.rmtree(out.staging, ignore_errors=True)
        leftover = [e for e in os.listdir(out.final) if e not in keep] if os.path.isdir(
            out.final
        ) else []
        if created and not leftover and not any(
            os.path.exists(os.path.join(out.final, k)) for k in keep
        ):
            shutil.rmtree(out.final, ignore_errors=True)
        raise
    names = sorted(os.listdir(out.staging), key=lambda n: n == "result.json")
    for name in names:  # result.json last: its presence means the rest is there
        dst = os.path.join(out.final, name)
        if os.path.isdir(dst):
            shutil.rmtree(dst)
        os.replace(os.path.join(out.staging, name), dst)
    os.rmdir(out.staging)
