"""CP-PSO compile time (issue 5, target 3: at most 10 s) for experiment A (200 iterations × 64
particles).

- ``two``: the sessions 1-5 design, two programs each holding the fitness: the initial swarm
  (``pso.init``) and a chunk of iterations (``pso.run``), compiled in turn;
- ``one``: ``experiments.pso_programs`` as ``run_pso`` uses it now: an initial swarm without the
  fitness (``pso.init_unevaluated``) and one loop (``pso.advance``) whose first step evaluates
  it, so XLA compiles the fitness once.

(Compiling ``two``'s programs at once on two threads gained nothing on this 2-core CPU, 10.5
against 10.1 s, session 5.) Each measurement runs in a fresh subprocess (no in-process
compilation cache; the persistent cache is off), the modes alternating, ``--repeats`` rounds;
medians reported. Tracing (``lower``) is timed apart from XLA's compile.

Usage::

    python benchmarks/bench_compile.py [--json PATH] [--repeats 2] [--dt 0.0125] [--record]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import _common as common  # noqa: E402

CHILD = r"""
import json, sys, time
import jax
jax.config.update("jax_enable_x64", True)
from flexjax import experiments
from flexjax.io import config as cfgmod
from flexjax.optim import pso
mode, dt = sys.argv[1], float(sys.argv[2])
cfg = cfgmod.with_overrides(cfgmod.load_config("paper_a"), {
    "optimizer.iterations": 200, "optimizer.swarm": 64, "optimizer.chunk": 200,
    "simulation.newton_iterations": 1, "simulation.dt": dt, "simulation.integrator": "gl3"})
opt = experiments.make_optimisation(experiments.make_setup(cfg))
keys = jax.numpy.stack([jax.random.PRNGKey(0)])
include = jax.numpy.zeros((1, opt.params.lower.shape[0]), opt.setup.dtype)
t0 = time.perf_counter()
if mode == "two":
    init_j = jax.jit(jax.vmap(lambda k: pso.init(k, opt.params, opt.fitness, 64, include)))
    run_j = jax.jit(jax.vmap(lambda st: pso.run(opt.params, st, opt.fitness, 200)))
    lowered = [init_j.lower(keys), run_j.lower(jax.eval_shape(init_j, keys))]
else:
    init_j, advance_j = experiments.pso_programs(opt, length=201)
    lowered = [init_j.lower(keys),
               advance_j.lower(jax.eval_shape(init_j, keys), opt.problem, jax.numpy.int32(0))]
lower_s = time.perf_counter() - t0
t0 = time.perf_counter()
for low in lowered:
    low.compile()
compile_s = time.perf_counter() - t0
print(json.dumps({"mode": mode, "lower_s": lower_s, "compile_s": compile_s,
                  "device": jax.devices()[0].device_kind}))
"""

MODES = ("two", "one")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", metavar="PATH")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--dt", type=float, default=0.0125)
    p.add_argument("--record", action="store_true")
    p.add_argument("--from-json", metavar="PATH", help="record a saved run, measure nothing")
    args = p.parse_args(argv)
    if args.from_json:
        with open(args.from_json) as f:
            result = json.load(f)
        _record(result, os.path.relpath(args.from_json))
        return 0
    env = dict(os.environ, FLEXJAX_CACHE_DIR="", JAX_ENABLE_COMPILATION_CACHE="false")
    rows = []
    for _ in range(args.repeats):
        for mode in MODES:
            out = subprocess.run([sys.executable, "-c", CHILD, mode, str(args.dt)], env=env,
                                 capture_output=True, text=True, check=True)
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
            r = rows[-1]
            print(f"{mode:10s}: trace {r['lower_s']:.2f} s, compile {r['compile_s']:.2f} s, "
                  f"total {r['lower_s'] + r['compile_s']:.2f} s ({r['device']})", flush=True)
    summary = {}
    for mode in MODES:
        rs = [r for r in rows if r["mode"] == mode]
        summary[mode] = {k: float(np.median([r[k] for r in rs])) for k in ("lower_s", "compile_s")}
    kind = rows[0]["device"]
    result = {"device": common.device() if kind == "cpu" else f"gpu: {kind}",
              "jax": common.versions()["jax"], "dt": args.dt, "rows": rows, "median": summary,
              "repeats": args.repeats, "date": common.now()}
    print("median:", json.dumps(summary))
    total = {m: summary[m]["lower_s"] + summary[m]["compile_s"] for m in MODES}
    print(f"trace + compile: two programs {total['two']:.2f} s, one {total['one']:.2f} s "
          f"({total['two'] / total['one']:.2f}x)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    if args.record:
        _record(result, args.json and os.path.relpath(args.json))
    return 0


def _record(result, raw=None):
    """The RESULTS.md section (CPU or GPU) and the results.json record ``pso_trace_compile_s``."""
    summary = result["median"]
    total = {m: summary[m]["lower_s"] + summary[m]["compile_s"] for m in MODES}
    cpu = result["device"].startswith("cpu")
    device = result["device"] if cpu else f"{result['device']} (jax {result.get('jax', '?')})"
    common.update_results_json([common.record(
        "pso_trace_compile_s", total["one"], "s", "two fitness call sites (sessions 1-5)",
        total["two"], total["two"] / total["one"], device=device,
        date=result.get("date", "?"),
        note="experiment A's CP-PSO programs (200 x 64), trace + compile, gl3 "
             f"{result['dt'] * 1e3:g} ms, median of {result.get('repeats', '?')} fresh processes; "
             "issue 5 target 3: 10 s")])
    common.update_results_md("bench_compile" if cpu else "bench_compile_gpu", f"""## CP-PSO compile time on {result['device']} (`bench_compile.py`)

{result['device']}, {result.get('date', '?')}; experiment A's programs (200 iterations × 64
particles), gl3 dt {result['dt'] * 1e3:g} ms, a fresh process per measurement, median of
{result.get('repeats', '?')}; raw `{raw or '-'}`.

| programs | trace [s] | compile [s] | total [s] |
|---|---|---|---|
| two, each with the fitness (`pso.init`, `pso.run`; sessions 1-5) | {summary['two']['lower_s']:.2f} | {summary['two']['compile_s']:.2f} | {total['two']:.2f} |
| one fitness (`pso.init_unevaluated`, `pso.advance`; `run_pso` now) | {summary['one']['lower_s']:.2f} | {summary['one']['compile_s']:.2f} | {total['one']:.2f} |

The single fitness call site takes {total['two'] / total['one']:.2f}× less time to trace and
compile. (Session 5: compiling the two programs at once on two threads gained nothing on the
2-core CPU, 10.5 against 10.1 s.)
""")


if __name__ == "__main__":
    sys.exit(main())
