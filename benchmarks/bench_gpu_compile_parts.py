"""Where CP-PSO's compile time goes with a lane kernel: the fitness alone, with the problem
closed over (as the throughput benchmarks compile it) or passed in as a jit argument (as
``pso_programs``' loop gets it), each compiled in a fresh process with the persistent cache off.

Session 21 (H200): the whole CP-PSO program with ``kernel = "pallas-stages"`` compiled in
72–81 s, the same simulation alone in 3.7–14 s and the program with the scan in 5.5 s; this
script splits the difference.

Usage::

    python benchmarks/bench_gpu_compile_parts.py [--config fast_a] [--kernel pallas-stages]
        [--parts closed,argument,simulate,peers] [--timeout 60] [--json OUT.json]

Parts: ``closed`` (``jax.jit(opt.fitness)``), ``argument`` (``jax.jit(opt.fitness_of)`` with the
problem as an argument), ``simulate`` (``lanes.simulate_batch_pallas`` alone on the fitness's
motion-only problem) and ``peers`` (the same on ``bench_gpu_peers.py``'s problem). Session 21, H100:
``closed`` and ``argument`` did not compile within 65 s; the other two were not yet run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, sys, time
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
from flexjax import experiments
from flexjax.io import config as cfgmod
config, kernel, part = sys.argv[1:4]
cfg = cfgmod.with_overrides(cfgmod.load_config(config), {"simulation.kernel": kernel})
opt = experiments.make_optimisation(experiments.make_setup(cfg))
x = jnp.zeros((cfg.optimizer.swarm, opt.params.lower.shape[0]), opt.setup.dtype)
t0 = time.perf_counter()
if part == "closed":
    low = jax.jit(opt.fitness).lower(x)
elif part == "argument":
    low = jax.jit(opt.fitness_of).lower(opt.problem, x)
elif part in ("simulate", "peers"):  # the kernel alone: the fitness's problem, or the peers'
    from flexjax import lanes, rollout
    prob = rollout.motion_only(opt.problem)
    if part == "peers":  # bench_gpu_peers.py's problem (experiment A, settle 0): its compile
        sys.path.insert(0, "benchmarks")  # was 8.6-14.1 s on the H200 (session 21)
        import peers
        cfgd = cfg.simulation
        prob = peers.move_problem(*peers.experiment_a(), dt=cfgd.dt, newton=cfgd.newton_iterations,
                                  integrator=cfgd.integrator, dtype=opt.setup.dtype)
    layout = "stages" if opt.kernel == "pallas-stages" else "lanes"
    inc = jnp.zeros((x.shape[0], prob.n_waypoints, prob.n_joints), opt.setup.dtype)
    low = jax.jit(lambda v: lanes.simulate_batch_pallas(prob, v, tip=False, layout=layout)
                  ).lower(inc)
else:
    raise SystemExit(f"part must be closed, argument, simulate or peers, got {part!r}")
lower_s = time.perf_counter() - t0
t0 = time.perf_counter()
low.compile()
print(json.dumps({"part": part, "kernel": opt.kernel, "lower_s": lower_s,
                  "compile_s": time.perf_counter() - t0,
                  "device": jax.devices()[0].device_kind}))
"""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="fast_a")
    p.add_argument("--kernel", default="pallas-stages")
    p.add_argument("--parts", default="closed,argument,simulate,peers")
    p.add_argument("--timeout", type=float, default=60.0)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    rows = []
    for part in args.parts.split(","):
        try:
            out = subprocess.run([sys.executable, "-c", CHILD, args.config, args.kernel, part],
                                 capture_output=True, text=True, timeout=args.timeout)
            row = (json.loads(out.stdout.strip().splitlines()[-1]) if out.returncode == 0
                   else {"part": part, "error": out.stderr.strip().splitlines()[-1:]})
        except subprocess.TimeoutExpired:
            row = {"part": part, "error": f"not compiled within {args.timeout:g} s"}
        print(row, flush=True)
        rows.append(row)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"config": args.config, "kernel": args.kernel, "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
