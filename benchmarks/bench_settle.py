"""The CP-PSO fitness with and without the settle window after T (``rollout.motion_only``).

Seconds per swarm evaluation (the vmapped scan, batch 64, float64) of E_vib at T, with the
simulation running on through the settle window and stopping at T, interleaved in one process
(compiled first, blocked until ready, median of the repeats), and the largest relative
difference of E_vib between the two (0: bitwise equal).

Usage::

    python benchmarks/bench_settle.py [--configs fast_a,paper_a] [--repeats 3] [--json PATH]
        [--no-record]
"""

from __future__ import annotations

import argparse
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402

from flexjax import rollout  # noqa: E402
from flexjax.experiments import make_problem, make_setup  # noqa: E402
from flexjax.io import config as cfgmod  # noqa: E402


def measure(name: str, repeats: int, batch: int = 64) -> dict:
    p = make_problem(make_setup(cfgmod.load_config(name)))
    x = jnp.asarray(np.random.default_rng(0).uniform(-0.03, 0.03, (batch, p.n_waypoints,
                                                                    p.n_joints)))
    fns = {}
    for key, q in (("with settle", p), ("motion only", rollout.motion_only(p))):
        fn = jax.jit(jax.vmap(lambda xi, q=q: rollout.simulate(q, xi, tip=False)
                              .residual_vibration_energy)).lower(x).compile()
        fns[key] = fn
    times = common.interleaved({k: (lambda f=f: f(x)) for k, f in fns.items()}, repeats)
    e_full, e_motion = (np.asarray(fns[k](x)) for k in ("with settle", "motion only"))
    med = {k: common.median(v) for k, v in times.items()}
    return {"config": name, "batch": batch, "steps": p.n_steps, "settle_steps": p.n_settle,
            "seconds": times, "median_s": med,
            "speedup": med["with settle"] / med["motion only"],
            "max_rel_diff": float(np.max(np.abs(e_full / e_motion - 1.0)))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="fast_a,paper_a", help="built-in configs, comma-separated")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved rounds (default 3)")
    ap.add_argument("--json", help="write the raw figures here")
    ap.add_argument("--no-record", action="store_true", help="leave RESULTS.md as it is")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        print("bench_settle: --repeats must be at least 1", file=sys.stderr)
        return 2
    loads = [common.load_average()]
    runs = [measure(name, args.repeats) for name in args.configs.split(",")]
    loads.append(common.load_average())
    rows = [[r["config"], f"{r['steps']:,} + {r['settle_steps']:,}",
             f"{r['median_s']['with settle']:.3f}", f"{r['median_s']['motion only']:.3f}",
             f"{r['speedup']:.2f}×", f"{r['max_rel_diff']:.1e}"] for r in runs]
    text = "\n".join([
        "## Fitness without the settle window (`bench_settle.py`)",
        "",
        common.context_line(loads),
        "",
        f"E_vib at T of a swarm of 64 (the vmapped scan, float64), median of {args.repeats} "
        "interleaved rounds:",
        "",
        common.md_table(["config", "steps (motion + settle)", "with settle [s]",
                         "motion only [s]", "speedup", "max rel. diff of E_vib"], rows),
    ])
    out = {"device": common.device(), "versions": common.versions(), "date": common.now(),
           "load_averages": loads, "runs": runs}
    common.finish(out, args.json, "bench_settle", text, not args.no_record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
