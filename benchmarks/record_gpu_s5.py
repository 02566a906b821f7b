"""Records the session-5 device call (``gpu_s5_run.sh``, raw files in ``--dir``) into
results.json; the RESULTS.md sections come from ``bench_newton_solver.py --from-json`` and
``bench_scaling.py --from-json``. Nothing is typed by hand: every value is read from the JSON.

* ``newton_solver.json``: throughput of each step variant against batch (the best batch of the
  default variant is ``gpu_sims_per_s_lbr4`` on this card), accuracy of lanes 0-7;
* ``pso.json`` (or ``pso_dot.json``): experiment A at paper scale (200 iterations × 64, gl3
  12.5 ms), its compile time, per-iteration time against swarm size.

Usage::

    python benchmarks/record_gpu_s5.py --dir benchmarks/gpu_h200_s5
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402


def _load(folder, *names):
    for name in names:
        path = os.path.join(folder, name)
        if os.path.exists(path):
            with open(path) as f:
                return json.load(f)
    return None


def records(folder: str) -> list[dict]:
    from bench_newton_solver import _normalise

    out = []
    solver = _load(folder, "newton_solver.json")
    if solver:
        solver = _normalise(solver)
        device = f"gpu: {solver['device'].split(':', 1)[1]} (jax {solver['versions']['jax']})"
        date = solver["date"][:10]
        variant = "eigen:dot" if "eigen:dot" in solver["variants"] else solver["variants"][-1]
        best = max(solver["throughput"], key=lambda r: r[variant]["sims_per_s"])
        st = solver["setting"]
        setting = (f"{st['integrator']} dt {st['dt'] * 1e3:g} ms, 1 Newton, {st['dtype']}, 20 s, "
                   f"settle 0, Newton solve {variant}")
        out.append({"name": "gpu_sims_per_s_lbr4", "device": device,
                    "value": best[variant]["sims_per_s"], "unit": "sims/s",
                    "peer": "target 1e5 (issue 5)", "peer_value": 1e5,
                    "ratio": best[variant]["sims_per_s"] / 1e5,
                    "accuracy": solver["accuracy"][variant]["accuracy"], "date": date,
                    "batch": best["batch"], "setting": setting})
        base = solver["variants"][0]
        if base != variant:
            out.append({"name": "gpu_speedup_eigen_solve_vs_lu", "device": device,
                        "value": best[variant]["speedup"], "unit": "x", "peer": base,
                        "peer_value": best[base]["sims_per_s"], "ratio": best[variant]["speedup"],
                        "accuracy": solver["accuracy"][variant]["accuracy"], "date": date,
                        "batch": best["batch"],
                        "rows": [{"batch": r["batch"], "speedup": r[variant]["speedup"]}
                                 for r in solver["throughput"]]})
    pso = _load(folder, "pso.json", "pso_dot.json")
    if pso:
        device = f"gpu: {pso['device'].split(':', 1)[1]} (jax {pso['jax']})"
        for r in pso.get("expA_paper_scale_dt", []):
            out.append({"name": "expA_gpu_wall_s", "device": device, "value": r["run_s"],
                        "unit": "s", "peer": "target 1 s (issue 5)", "peer_value": 1.0,
                        "ratio": r["run_s"], "accuracy": None, "date": pso["date"],
                        "compile_s": r["compile_s"],
                        "setting": f"paper_a at gl3 {r['dt'] * 1e3:g} ms (fastest accurate step)",
                        "kernel": "vmapped scan, eigenbasis Newton solve",
                        "note": "200 iterations x 64 particles, run time after compilation"})
            out.append({"name": "gpu_pso_compile_s", "device": device, "value": r["compile_s"],
                        "unit": "s", "peer": "target 10 s (issue 5)", "peer_value": 10.0,
                        "ratio": r["compile_s"] / 10.0, "accuracy": None, "date": pso["date"],
                        "note": "the initial-swarm and 200-iteration programs"})
        rows = pso.get("per_iteration_vs_swarm_fast_a", [])
        if len(rows) > 1:
            one = rows[0]["s_per_iteration"]
            top = rows[-1]
            name = ("gpu_per_iteration_flatness" if top["swarm"] >= 4096
                    else f"gpu_per_iteration_flatness_to_{top['swarm']}")
            out.append({"name": name, "device": device, "value": top["s_per_iteration"] / one,
                        "unit": "x", "peer": "target 2x (to 4,096)", "peer_value": 2.0,
                        "ratio": top["s_per_iteration"] / one / 2.0, "accuracy": None,
                        "date": pso["date"], "rows": rows,
                        "note": "fast_a, s per iteration at the largest swarm over swarm 1"})
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dir", required=True)
    args = p.parse_args(argv)
    recs = records(args.dir)
    for r in recs:
        print(f"{r['name']:32s} {r['device']:40s} {r['value']:.4g} {r['unit']}")
    common.update_results_json(recs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
