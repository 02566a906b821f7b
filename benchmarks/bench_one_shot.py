"""The start-up measures of ``flexjax optimize`` on a CPU against what they replace.

``flexjax optimize`` (the README's first command) on an empty compilation cache (or, with
``--warm``, on one the same side's run has just filled), in fresh processes, alternating: as
shipped, and with one of these measures removed (``--without``):

- ``one_shot`` (session 15): the one-shot programs (the recorded simulations, the static
  deflection, the mass matrix; ``rollout.one_shot_options``) compiled with
  ``xla_backend_optimization_level = 0``; removed, the optimising back end compiles them (the
  loop emitters stay where XLA has them).
- ``kernel_host`` (session 16): CP-PSO's program around the CPU kernel at ``-O1`` with the loop
  emitters where XLA has them (``rollout.kernel_host_options``); removed, XLA's defaults.
- ``unbatched`` (session 16): with one seed, CP-PSO's loop traced without ``vmap`` over seeds
  (``experiments.pso_programs(n_seeds=1)``); removed, vmapped over a batch of one.
- ``background`` (session 17): the baselines (``experiments.evaluate_baselines``: the recorded
  initial, quintic, cycloid and ZVD runs) simulated on a second thread while CP-PSO runs;
  removed, after it (``run_optimize(background=False)``).
- ``lax_trace`` (session 18): the lane program's arithmetic traced by binding ``lax``
  primitives directly (``lanes.LAX_FAST_PATH``); removed, through ``jnp``'s operators (the same
  jaxpr, traced more slowly).

Each run's wall time, the XLA compile time it logs (``jax_log_compiles``), and a hash of the
printed table of trajectories, which must be the same for both. Medians of the pairs and their
ratio.

Usage::

    python benchmarks/bench_one_shot.py [--without one_shot|kernel_host|unbatched|background|
        lax_trace] [--warm] [--repeats 3] [--json PATH] [--no-record]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402

# One run, in its own process: argv[1] is "shipped" or the measure removed ("one_shot",
# "kernel_host", "unbatched", "background", "lax_trace"), argv[2] a directory for its cache and output.
_CHILD = r"""
import contextlib, hashlib, io, json, logging, os, re, sys, time
d = sys.argv[2]
os.environ["FLEXJAX_CACHE_DIR"] = os.path.join(d, "cache")
import jax
jax.config.update("jax_log_compiles", True)
from flexjax import cli, rollout
if sys.argv[1] == "one_shot":
    rollout._ONE_SHOT_LEVEL = {}
elif sys.argv[1] == "kernel_host":
    rollout.kernel_host_options = lambda: None
elif sys.argv[1] == "unbatched":
    from flexjax import experiments
    batched = experiments.pso_programs
    experiments.pso_programs = lambda opt, task_axis=None, length=1, n_seeds=None: batched(
        opt, task_axis, length)
elif sys.argv[1] == "background":
    import functools
    from flexjax import experiments
    experiments.run_optimize = functools.partial(experiments.run_optimize, background=False)
elif sys.argv[1] == "lax_trace":
    from flexjax import lanes
    lanes.LAX_FAST_PATH = False
log = io.StringIO()
logging.getLogger("jax").addHandler(logging.StreamHandler(log))
out = io.StringIO()
t = time.perf_counter()
with contextlib.redirect_stdout(out):
    rc = cli.main(["optimize", "--out", os.path.join(d, "out")])
wall = time.perf_counter() - t
compile_s = sum(map(float, re.findall(r"Finished XLA compilation of \S+ in ([0-9.]+) s",
                                      log.getvalue())))
table = [l for l in out.getvalue().splitlines()
         if re.match(r"^(initial|quintic|cycloid|optimi[sz]ed|ZVD)\b", l)]
print(json.dumps({"rc": rc, "wall_s": wall, "compile_s": compile_s,
                  "table": hashlib.sha256("\n".join(table).encode()).hexdigest()[:12],
                  "rows": len(table)}))
"""

#: --without → (RESULTS.md section, heading, the baseline's row label).
_MEASURES = {
    "one_shot": ("bench_one_shot", "One-shot programs at -O0", "optimised"),
    "kernel_host": ("bench_one_shot_kernel_host", "CP-PSO's program around the CPU kernel at -O1",
                    "XLA defaults"),
    "unbatched": ("bench_one_shot_unbatched", "One seed's CP-PSO loop traced without vmap",
                  "vmapped over one seed"),
    "background": ("bench_one_shot_background", "Baselines simulated beside CP-PSO",
                   "baselines after CP-PSO"),
    "lax_trace": ("bench_one_shot_lax_trace", "Lane arithmetic traced through lax",
                  "traced through jnp"),
}


def timed_run(side: str, warm: bool = False) -> dict:
    """One ``flexjax optimize`` of ``side`` on an empty cache, or with ``warm`` on the cache an
    untimed run of the same side has just filled (each run a fresh process)."""
    with tempfile.TemporaryDirectory() as d:
        for _ in range(2 if warm else 1):
            res = subprocess.run([sys.executable, "-c", _CHILD, side, d], capture_output=True,
                                 text=True, check=False)
            if res.returncode:
                break
    lines = [line for line in res.stdout.splitlines() if line.startswith("{")]
    if res.returncode or not lines:
        raise SystemExit(f"bench_one_shot: the {side} run failed (exit {res.returncode}):\n"
                         f"{res.stderr[-2000:]}")
    out = json.loads(lines[-1])
    if out["rc"] or not out["rows"]:
        raise SystemExit(f"bench_one_shot: flexjax optimize ({side}) exited {out['rc']} "
                         f"with {out['rows']} table rows")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--without", choices=tuple(_MEASURES), default="one_shot",
                    help="the measure the baseline runs without (default one_shot)")
    ap.add_argument("--warm", action="store_true",
                    help="time runs on a filled cache (each side's own) instead of cold ones")
    ap.add_argument("--repeats", type=int, default=3, help="pairs of runs (default 3)")
    ap.add_argument("--json", help="write the raw figures here")
    ap.add_argument("--no-record", action="store_true", help="leave RESULTS.md as it is")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        print("bench_one_shot: --repeats must be at least 1", file=sys.stderr)
        return 2
    section, heading, label = _MEASURES[args.without]
    if args.warm:
        section, heading = f"{section}_warm", f"{heading}, warm"
    sides = ("shipped", args.without)
    runs = {side: [] for side in sides}
    loads = [common.load_average()]
    for i in range(args.repeats):
        for side in (sides if i % 2 == 0 else sides[::-1]):  # alternate who goes first
            runs[side].append(timed_run(side, args.warm))
            r = runs[side][-1]
            print(f"  {side:11s} wall {r['wall_s']:5.1f} s  compile {r['compile_s']:5.1f} s",
                  flush=True)
    loads.append(common.load_average())
    same = len({r["table"] for side in sides for r in runs[side]}) == 1
    med = {side: {k: common.median([r[k] for r in runs[side]]) for k in ("wall_s", "compile_s")}
           for side in sides}
    wall_ratio = common.median([o["wall_s"] / s["wall_s"]
                                for s, o in zip(runs["shipped"], runs[args.without])])
    out = {"device": common.device(), "versions": common.versions(), "date": common.now(),
           "load_averages": loads, "without": args.without, "runs": runs, "median": med,
           "wall_ratio_baseline_over_shipped": wall_ratio, "same_table": same}
    rows = [[side if side == "shipped" else label, f"{med[side]['wall_s']:.1f}",
             f"{med[side]['compile_s']:.1f}", ", ".join(f"{r['wall_s']:.1f}" for r in runs[side])]
            for side in sides]
    text = [
        f"## {heading} (`bench_one_shot.py --without {args.without}"
        f"{' --warm' if args.warm else ''}`)",
        "",
        common.context_line(loads),
        "",
        f"`flexjax optimize` on {'a filled' if args.warm else 'an empty'} cache, "
        f"{args.repeats} pairs of fresh processes, alternating:",
        "",
        common.md_table(["programs", "wall [s] (median)", "XLA compile [s] (median)",
                         "wall of each run [s]"], rows),
        "",
        f"{label[0].upper() + label[1:]} over shipped, median of the pairs' wall-time ratios: "
        f"**{wall_ratio:.2f}×**; the printed table of trajectories "
        f"{'identical in every run' if same else 'DIFFERS between runs'}.",
    ]
    common.finish(out, args.json, section, "\n".join(text), not args.no_record)
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
