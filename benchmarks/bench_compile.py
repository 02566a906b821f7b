"""CP-PSO compile time (issue 5, target 3: at most 10 s): experiment A's two programs (the
initial swarm and a chunk of iterations) compiled one after the other, as
``experiments.run_pso`` does, against both at once on two threads (XLA releases the GIL while
it compiles). On this 2-core CPU the two threads gained nothing (10.5 against 10.1 s), so
``run_pso`` stays sequential; the GPU machine's 16 cores are untested.

Each measurement runs in a fresh subprocess (no in-process compilation cache; the persistent
cache is off), the two modes alternating, ``--repeats`` rounds; medians reported. Tracing
(``lower``) is timed apart from XLA's compile.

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

CHILD = r"""
import concurrent.futures, json, sys, time
import jax
jax.config.update("jax_enable_x64", True)
from flexjax import experiments
from flexjax.io import config as cfgmod

mode, dt = sys.argv[1], float(sys.argv[2])
cfg = cfgmod.with_overrides(cfgmod.load_config("paper_a"), {
    "optimizer.iterations": 200, "optimizer.swarm": 64, "optimizer.chunk": 200,
    "simulation.newton_iterations": 1, "simulation.dt": dt, "simulation.integrator": "gl3"})
opt = experiments.make_optimisation(experiments.make_setup(cfg))
init_j, run_j = experiments.pso_programs(opt)
keys = jax.numpy.stack([jax.random.PRNGKey(0)])
t0 = time.perf_counter()
li = init_j.lower(keys, opt.problem)
lr = run_j(200).lower(jax.eval_shape(init_j, keys, opt.problem), opt.problem)
lower_s = time.perf_counter() - t0
t0 = time.perf_counter()
if mode == "sequential":
    li.compile(); lr.compile()
else:
    with concurrent.futures.ThreadPoolExecutor(2) as ex:
        for f in [ex.submit(li.compile), ex.submit(lr.compile)]:
            f.result()
compile_s = time.perf_counter() - t0
print(json.dumps({"mode": mode, "lower_s": lower_s, "compile_s": compile_s,
                  "device": jax.devices()[0].device_kind}))
"""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", metavar="PATH")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--dt", type=float, default=0.0125)
    p.add_argument("--record", action="store_true")
    args = p.parse_args(argv)
    env = dict(os.environ, FLEXJAX_CACHE_DIR="", JAX_ENABLE_COMPILATION_CACHE="false")
    rows = []
    for _ in range(args.repeats):
        for mode in ("sequential", "parallel"):
            out = subprocess.run([sys.executable, "-c", CHILD, mode, str(args.dt)], env=env,
                                 capture_output=True, text=True, check=True)
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
            r = rows[-1]
            print(f"{mode:10s}: trace {r['lower_s']:.2f} s, compile {r['compile_s']:.2f} s, "
                  f"total {r['lower_s'] + r['compile_s']:.2f} s ({r['device']})", flush=True)
    summary = {}
    for mode in ("sequential", "parallel"):
        rs = [r for r in rows if r["mode"] == mode]
        summary[mode] = {k: float(np.median([r[k] for r in rs])) for k in ("lower_s", "compile_s")}
    result = {"device": rows[0]["device"], "dt": args.dt, "rows": rows, "median": summary}
    print("median:", json.dumps(summary))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    if args.record:
        import _common as common

        m = summary
        common.update_results_md("bench_compile", f"""## CP-PSO compile time (`bench_compile.py`)

{result['device']}, {common.now()}; experiment A's programs (initial swarm; 200 iterations × 64
particles), gl3 dt {args.dt * 1e3:g} ms, a fresh process per measurement, median of
{args.repeats}. Sequential: trace {m['sequential']['lower_s']:.2f} s + compile
{m['sequential']['compile_s']:.2f} s (what `run_pso` does); both programs compiled at once on
two threads: trace {m['parallel']['lower_s']:.2f} s + compile {m['parallel']['compile_s']:.2f} s.
""")
    return 0


if __name__ == "__main__":
    sys.exit(main())
