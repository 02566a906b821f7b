"""Shared helpers of flexjax's CPU benchmarks: device and version strings, timing, the flexjax
side of each comparison, and the result files (``results.json`` records, ``RESULTS.md`` sections).

Timing discipline (STYLE.md): compile first (AOT, timed separately), ``block_until_ready``, and
the median of repeats; when two implementations are compared, their repeats are interleaved
(A B A B ...) in the same process, so slow drift in the load of this shared machine hits both.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import platform
import resource
import statistics
import tempfile
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

import flexjax
from flexjax import rollout

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS_JSON = os.path.join(HERE, "results.json")
RESULTS_MD = os.path.join(HERE, "RESULTS.md")
_LOCK = os.path.join(tempfile.gettempdir(), "flexjax_benchmark_results.lock")


# ---------------------------------------------------------------------------------------------
# Where and with what.


def cpu_model() -> str:
    model, family, number = platform.processor() or "cpu", "?", "?"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key, value = key.strip(), value.strip()
                if key == "model name":
                    model = value
                elif key == "cpu family":
                    family = value
                elif key == "model" and number == "?":
                    number = value
                if key == "processor" and value == "1":
                    break
    except OSError:
        pass
    return f"{model} (family {family} model {number})"


def device() -> str:
    """The device field of every record: this CPU, its core count, JAX's backend."""
    return f"cpu: {cpu_model()}, {os.cpu_count()} cores"


def versions() -> dict[str, str]:
    import mujoco
    import scipy

    out = {
        "python": platform.python_version(),
        "flexjax": flexjax.__version__,
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
    }
    out["flexjax_commit"] = git_commit()
    from importlib import metadata

    for name in ("diffrax", "pyswarms", "evosax", "equinox"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:  # optional peers
            pass
    return out


def git_commit() -> str:
    """HEAD of the checkout being measured, '+dirty' if flexjax/ has uncommitted changes."""
    import subprocess

    root = os.path.dirname(HERE)
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, text=True,
                              capture_output=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "flexjax"], cwd=root,
                               text=True, capture_output=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def load_average() -> tuple[float, float, float]:
    return tuple(round(x, 2) for x in os.getloadavg())


def now() -> str:
    return datetime.datetime.now().astimezone().isoformat(timespec="seconds")


# ---------------------------------------------------------------------------------------------
# Timing.


def timed(fn: Callable[[], object]) -> float:
    """Wall seconds of fn() with its result blocked on."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t0


def _cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def interleaved(fns: dict[str, Callable[[], object]], repeats: int,
                warmup: bool = True, cores: dict | None = None) -> dict[str, list[float]]:
    """Runs each fn once untimed (warm-up, unless ``warmup`` is False: every fn already ran
    since it was compiled), then ``repeats`` rounds of all of them in turn.

    Args:
      cores: if given, filled with name -> process CPU seconds / wall seconds over the repeats
        (≈ 1: one core busy; ≈ 2: both; lower when other jobs take the cores).

    Returns name -> list of wall seconds.
    """
    if warmup:
        for fn in fns.values():
            jax.block_until_ready(fn())
    out: dict[str, list[float]] = {name: [] for name in fns}
    cpu = {name: 0.0 for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            c0 = _cpu_seconds()
            out[name].append(timed(fn))
            cpu[name] += _cpu_seconds() - c0
    if cores is not None:
        cores.update({name: cpu[name] / max(sum(out[name]), 1e-12) for name in fns})
    return out


def median(xs) -> float:
    return float(statistics.median(xs))


def spread(xs) -> str:
    """'median [min–max]' of a list of seconds, for tables."""
    return f"{median(xs):.3g} s [{min(xs):.3g}–{max(xs):.3g}]"


# ---------------------------------------------------------------------------------------------
# flexjax's side.


DTYPES = {"float64": jnp.float64, "float32": jnp.float32}


class FlexjaxBatch:
    """``jax.jit(jax.vmap(simulate))`` of experiment A at one (dt, Newton, dtype) setting.

    With ``kernel="scan"`` the problem (basis matrices, equilibria) is an argument, not a closure
    constant, so the compiled program does not embed the (S, s, N+2) basis arrays. With
    ``kernel="llvm"`` the batch runs through ``cpu_kernel.simulate_batch_cpu`` (the robot model
    must be concrete, so the problem is closed over).

    Args:
      dt: requested step [s] (flexjax uses T / round(T / dt)).
      settle: window after T [s]; 0 for the simulation alone (what the peers compute).
      integrator: ``gl2`` or ``gl3`` (``rollout.make_problem``).
      kernel: ``"scan"`` (the vmapped XLA scan), ``"llvm"`` (the CPU lane kernel),
        ``"pallas"`` / ``"pallas-stages"`` (the Pallas kernel's two layouts) or ``"auto"``
        (resolved as ``simulation.kernel``: ``experiments.resolve_kernel``, without a batch).
    """

    def __init__(self, robot, waypoints, duration: float, dt: float, newton: int, dtype: str,
                 settle: float = 0.0, integrator: str = "gl2", kernel: str = "scan"):
        self.dtype_name = dtype
        self.dtype = DTYPES[dtype]
        self.integrator = integrator
        self.problem = rollout.make_problem(
            robot, waypoints, duration, dt=dt, settle=settle, newton_iterations=newton,
            dtype=self.dtype, integrator=integrator,
        )
        self.newton = newton
        from flexjax import experiments

        self.kernel = kernel = experiments.resolve_kernel(kernel, self.problem)
        if kernel == "scan":
            self._fn = jax.jit(
                jax.vmap(lambda p, x: rollout.simulate(p, x, tip=False), in_axes=(None, 0))
            )
        elif kernel == "llvm":
            from flexjax import cpu_kernel

            problem = self.problem
            self._fn = jax.jit(
                lambda _p, x: cpu_kernel.simulate_batch_cpu(problem, x, tip=False))
        elif kernel in ("pallas", "pallas-stages"):  # "auto" on a GPU
            from flexjax import lanes

            problem = self.problem
            layout = "stages" if kernel == "pallas-stages" else "lanes"
            self._fn = jax.jit(lambda _p, x: lanes.simulate_batch_pallas(
                problem, x, tip=False, layout=layout))
        else:
            raise ValueError(f"kernel must be 'scan', 'llvm', 'pallas' or 'pallas-stages', "
                             f"got {kernel!r}")
        self.compiled = None
        self.compile_s = None

    @property
    def step(self) -> float:
        return self.problem.step

    def increments(self, increments) -> jax.Array:
        return jnp.asarray(np.asarray(increments), self.dtype)

    def compile(self, increments):
        t0 = time.perf_counter()
        self.compiled = self._fn.lower(self.problem, increments).compile()
        self.compile_s = time.perf_counter() - t0
        return self.compiled

    def __call__(self, increments):
        if self.compiled is None:
            self.compile(increments)
        return self.compiled(self.problem, increments)


# ---------------------------------------------------------------------------------------------
# Result files.


@contextlib.contextmanager
def _locked():
    with open(_LOCK, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def record(name: str, value: float, unit: str, peer: str | None = None,
           peer_value: float | None = None, ratio: float | None = None,
           accuracy: dict | None = None, **extra) -> dict:
    """One results.json record {name, device, value, unit, peer, peer_value, ratio, accuracy,
    date} (plus any ``extra`` fields: versions, load average, notes)."""
    return {
        "name": name,
        "device": device(),
        "value": value,
        "unit": unit,
        "peer": peer,
        "peer_value": peer_value,
        "ratio": ratio,
        "accuracy": accuracy,
        "date": now(),
        **extra,
    }


def update_results_json(records: list[dict], path: str = RESULTS_JSON) -> None:
    """Replaces records of the same (name, device) in the JSON list at ``path``; appends others."""
    with _locked():
        existing = []
        if os.path.exists(path):
            try:
                with open(path) as f:
                    existing = json.load(f)
            except (OSError, ValueError):
                existing = []
        keys = {(r["name"], r["device"]) for r in records}
        kept = [r for r in existing if (r.get("name"), r.get("device")) not in keys]
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            json.dump(kept + records, f, indent=2)
            f.write("\n")
        os.replace(tmp, path)


_MD_HEAD = "# flexjax benchmark results\n\nEach section is written by the script it names.\n"


def update_results_md(section: str, text: str, path: str = RESULTS_MD) -> None:
    """Replaces (or appends) the block between ``<!-- {section}:begin -->`` and ``:end``."""
    begin, end = f"<!-- {section}:begin -->", f"<!-- {section}:end -->"
    block = f"{begin}\n{text.rstrip()}\n{end}\n"
    with _locked():
        body = _MD_HEAD
        if os.path.exists(path):
            with open(path) as f:
                body = f.read()
        if begin in body and end in body:
            head, rest = body.split(begin, 1)
            _, tail = rest.split(end, 1)
            tail = tail.lstrip("\n")
            body = head + block + ("\n" + tail if tail else "")
        else:
            body = body.rstrip() + "\n\n" + block
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            f.write(body)
        os.replace(tmp, path)


def finish(out: dict, json_path: str | None, section: str, text: str, record: bool) -> None:
    """A benchmark's last steps: its raw figures to ``json_path`` (when given), its section
    printed and, with ``record``, written into RESULTS.md."""
    if json_path:
        with open(json_path, "w") as f:
            json.dump(out, f, indent=2)
    print(text)
    if record:
        update_results_md(section, text)


def md_table(header: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def text_table(header: list[str], rows: list[list]) -> str:
    cols = [[str(h)] + [str(r[i]) for r in rows] for i, h in enumerate(header)]
    widths = [max(len(c) for c in col) for col in cols]
    lines = ["  ".join(str(h).ljust(w) for h, w in zip(header, widths))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(str(c).ljust(w) for c, w in zip(row, widths)) for row in rows]
    return "\n".join(lines)


def context_line(loads: list[tuple[float, float, float]]) -> str:
    """Device, versions and the load averages seen during the run, for RESULTS.md."""
    v = versions()
    vs = ", ".join(f"{k} {val}" for k, val in v.items())
    la = "; ".join("/".join(f"{x:.2f}" for x in load) for load in loads)
    return (f"Device: {device()}. Versions: {vs}. Date: {now()}. "
            f"Load average (1/5/15 min) at start and end: {la}.")


def fmt(x: float, digits: int = 3) -> str:
    if x is None:
        return "–"
    return f"{x:.{digits}g}"
