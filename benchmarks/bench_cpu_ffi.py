"""The CPU kernel as an XLA FFI custom call against the host callback it replaced (session 12).

Two measurements, in one run:

1. Cost per call: ``jit(simulate_batch_cpu)`` of ``fast_a``'s problem (its 2-s move and settle
   window, gl3 4 ms, 1 Newton iteration, float64) at small batches, where the call's fixed cost
   shows, the kernel entering the program as the FFI call (the shipped path) and as a
   ``jax.pure_callback`` running the same compiled kernel on NumPy copies of the same arrays
   (the path before); interleaved repeats, medians. Both give the same numbers (checked).
2. The persistent compilation cache: ``flexjax optimize`` (the README's first command) twice in
   fresh processes with an empty cache directory; the second reads the CP-PSO program back
   (with the callback it could not: JAX does not cache programs with host callbacks). The
   compile time it prints and the wall time of each run.

Usage::

    python benchmarks/bench_cpu_ffi.py [--batches 4,64] [--repeats 7] [--calls 50] [--json PATH]
        [--skip-optimize] [--no-record]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from unittest import mock

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402

from flexjax import cpu_kernel as ck  # noqa: E402
from flexjax import experiments  # noqa: E402
from flexjax.io import config as cfgmod  # noqa: E402


def _callback_path(problem):
    """``jax.ffi.ffi_call`` replaced by a ``pure_callback`` launching the same kernel."""
    st = ck.lanes._Setup(problem, False, loop=False, layout="lanes")
    dtype = problem.stiffness.dtype
    width = ck.default_width(dtype)
    prog = ck._Program(st, dtype)
    kernel = ck._kernel(ck._ir(prog, width, ck.vector_math(width, dtype)))

    def host(carry_in, lane_in, params, basis, steps):
        arrays = [np.ascontiguousarray(a) for a in (carry_in, lane_in, params, basis)]
        out = np.empty_like(arrays[0])
        ck._launch(kernel, width, int(steps[0]), arrays[0].shape[1], arrays[3].shape[0],
                   [a.ctypes.data for a in arrays], out.ctypes.data)
        return out

    def ffi_call(target, shape, vmap_method):
        return lambda *args: jax.pure_callback(host, shape, *args, vmap_method=vmap_method)

    return mock.patch.object(jax.ffi, "ffi_call", ffi_call)


def per_call(problem, batch: int, repeats: int, calls: int) -> dict:
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(0.0, 0.01, (batch, problem.n_waypoints, problem.n_joints)))
    ffi = jax.jit(lambda v: ck.simulate_batch_cpu(problem, v, tip=False))
    with _callback_path(problem):
        callback = jax.jit(lambda v: ck.simulate_batch_cpu(problem, v, tip=False))
        assert "callback" in callback.lower(x).as_text()
        jax.block_until_ready(callback(x))
    assert "callback" not in ffi.lower(x).as_text()
    a, b = ffi(x), callback(x)
    same = all(np.array_equal(u, v, equal_nan=True) for u, v in zip(a, b))
    times = {"ffi": [], "callback": []}
    for _ in range(repeats):
        for name, f in (("ffi", ffi), ("callback", callback)):
            t0 = time.perf_counter()
            for _ in range(calls):
                jax.block_until_ready(f(x))
            times[name].append((time.perf_counter() - t0) / calls)
    med = {k: float(np.median(v)) for k, v in times.items()}
    return {"batch": batch, "steps": problem.n_steps + problem.n_settle, "same_numbers": same,
            "ffi_us": 1e6 * med["ffi"], "callback_us": 1e6 * med["callback"],
            "ratio": med["callback"] / med["ffi"]}


def optimize_twice() -> list[dict]:
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, FLEXJAX_CACHE_DIR=os.path.join(tmp, "cache"))
        for i in range(2):
            out = os.path.join(tmp, f"run{i}")
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-m", "flexjax.cli", "optimize", "--out", out,
                                   "--quiet"], env=env, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if proc.returncode != 0:
                raise SystemExit(f"flexjax optimize failed:\n{proc.stderr[-2000:]}")
            m = re.search(r"in ([0-9.]+) s \(compile ([0-9.]+) s\)", proc.stdout)
            with open(os.path.join(out, "result.json")) as f:
                best = json.load(f)["trajectories"]["optimized"]["residual_vibration_energy_J"]
            runs.append({"cache": "empty" if i == 0 else "filled by the first run",
                         "wall_s": wall, "simulations_s": float(m.group(1)),
                         "compile_s": float(m.group(2)), "optimised_E_vib": best})
    return runs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", default="4,64")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--calls", type=int, default=50)
    p.add_argument("--skip-optimize", action="store_true")
    p.add_argument("--json", metavar="PATH")
    p.add_argument("--no-record", action="store_true")
    args = p.parse_args(argv)

    setup = experiments.make_setup(cfgmod.load_config("fast_a"))
    problem = experiments.make_problem(setup, "spline")
    loads = [common.load_average()]
    rows = [per_call(problem, int(b), args.repeats, args.calls)
            for b in args.batches.split(",")]
    runs = [] if args.skip_optimize else optimize_twice()
    loads.append(common.load_average())
    table = common.md_table(
        ["batch", "steps", "FFI call [µs]", "host callback [µs]", "callback / FFI",
         "same numbers"],
        [[r["batch"], r["steps"], f"{r['ffi_us']:,.0f}", f"{r['callback_us']:,.0f}",
          f"{r['ratio']:.2f}×", r["same_numbers"]] for r in rows])
    text = ["## CPU: the kernel as an FFI call (`bench_cpu_ffi.py`)", "",
            common.context_line(loads), "",
            f"`jit(simulate_batch_cpu)` of `fast_a`'s problem (gl3 {problem.step * 1e3:.3g} ms, "
            f"1 Newton, float64), {args.calls} calls × {args.repeats} interleaved repeats, "
            "medians; the host callback runs the same compiled kernel on NumPy copies:", "",
            table]
    if runs:
        text += ["", "`flexjax optimize` (the README's first command) twice, in fresh processes "
                 "sharing an empty cache directory:", "",
                 common.md_table(["cache", "wall [s]", "compile [s]", "simulations [s]",
                                  "optimised E_vib [J]"],
                                 [[r["cache"], f"{r['wall_s']:.1f}", f"{r['compile_s']:.1f}",
                                   f"{r['simulations_s']:.1f}", f"{r['optimised_E_vib']:.4g}"]
                                  for r in runs])]
    out = {"device": common.device(), "versions": common.versions(), "date": common.now(),
           "per_call": rows, "optimize": runs}
    common.finish(out, args.json, "bench_cpu_ffi", "\n".join(text), not args.no_record)
    return 0


if __name__ == "__main__":
    sys.exit(main())
