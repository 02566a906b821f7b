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
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402
from record_gpu_pallas import _expa_part, _load  # noqa: E402


def records(folder: str, variant: str | None = None,
            pso_files=("pso.json", "pso_dot.json"), kernel="vmapped scan, eigenbasis Newton solve",
            small_dots="dot") -> list[dict]:
    """Records of one device call's folder; ``variant`` is the step variant whose best batch is
    ``gpu_sims_per_s_lbr4`` (default eigen:dot), ``pso_files`` the experiment-A JSON to use."""
    from bench_newton_solver import _normalise

    out = []
    solver = _load(folder, "newton_solver.json")
    if solver:
        solver = _normalise(solver)
        device = f"gpu: {solver['device'].split(':', 1)[1]} (jax {solver['versions']['jax']})"
        date = solver["date"][:10]
        if variant is None:
            variant = "eigen:dot" if "eigen:dot" in solver["variants"] else solver["variants"][-1]
        best = max(solver["throughput"], key=lambda r: r[variant]["sims_per_s"])
        st = solver["setting"]
        setting = (f"{st['integrator']} dt {st['dt'] * 1e3:g} ms, 1 Newton, {st['dtype']}, 20 s, "
                   f"settle 0, Newton solve {variant}")
        out.append(common.record(
            "gpu_sims_per_s_lbr4", best[variant]["sims_per_s"], "sims/s", "target 1e5 (issue 5)",
            1e5, best[variant]["sims_per_s"] / 1e5,
            accuracy=solver["accuracy"][variant]["accuracy"], date=date, device=device,
            batch=best["batch"], setting=setting))
        base = solver["variants"][0]
        if base != variant:
            out.append(common.record(
                "gpu_speedup_eigen_solve_vs_lu", best[variant]["speedup"], "x", base,
                best[base]["sims_per_s"], best[variant]["speedup"],
                accuracy=solver["accuracy"][variant]["accuracy"], date=date, device=device,
                batch=best["batch"],
                rows=[{"batch": r["batch"], "speedup": r[variant]["speedup"]}
                      for r in solver["throughput"]]))
    pso = _load(folder, *pso_files)
    if pso:
        device = f"gpu: {pso['device'].split(':', 1)[1]} (jax {pso['jax']})"
        out += _expa_part(pso, device, pso["date"], kernel=kernel,
                          command="bench_gpu.py --skip-throughput --skip-shipped "
                                  f"--expa-iterations 200 --expa-dts 0.0125 --small-dots "
                                  f"{small_dots}")[1]
    return out


def publish(recs: list[dict]) -> None:
    """Prints the records and writes them into results.json."""
    for r in recs:
        print(f"{r['name']:32s} {r['device']:40s} {r['value']:.4g} {r['unit']}")
    common.update_results_json(recs)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dir", required=True)
    args = p.parse_args(argv)
    publish(records(args.dir))
    return 0


if __name__ == "__main__":
    sys.exit(main())
