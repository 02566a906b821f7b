"""Records the session-6 device calls (``gpu_s5_run.sh`` stages, raw files in ``--dir``) into
results.json and RESULTS.md. Nothing is typed by hand: every value is read from the JSON.

* ``newton_solver.json``: step variants (SOLVER:DOTS[:UNROLL]) against batch; the best batch of
  ``--variant`` (the variant the GPU runs by default) is ``gpu_sims_per_s_lbr4`` on this card;
  its RESULTS.md section via ``bench_newton_solver.py --from-json``;
* ``newton_solver_cb.json``: the same with the scan's loop in the CUDA graph (XLA_FLAGS);
* ``compile.json``: CP-PSO's programs, two fitness call sites against one
  (``bench_compile.py --from-json``: its section and the record ``pso_trace_compile_s``);
* ``pso_elementwise.json`` / ``pso_cb.json``: experiment A at paper scale and per-iteration
  time against swarm size.

Usage::

    python benchmarks/record_gpu_s6.py --dir benchmarks/gpu_h200_s6 --variant eigen:elementwise
"""

from __future__ import annotations

import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import record_gpu_s5  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dir", required=True)
    p.add_argument("--variant", default="eigen:dot")
    p.add_argument("--pso", default="pso_elementwise.json",
                   help="experiment-A JSON of the shipped GPU setting")
    p.add_argument("--small-dots", default="elementwise")
    args = p.parse_args(argv)
    import bench_compile
    import bench_newton_solver

    rel = os.path.relpath
    recs = record_gpu_s5.records(args.dir, args.variant, pso_files=(args.pso,),
                                 kernel=f"vmapped scan, eigenbasis Newton solve, "
                                        f"{args.small_dots} small contractions",
                                 small_dots=args.small_dots)
    for name, script in (("newton_solver.json", bench_newton_solver),
                         ("compile.json", bench_compile)):
        path = os.path.join(args.dir, name)
        if os.path.exists(path):
            script.main(["--from-json", rel(path)])
    record_gpu_s5.publish(recs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
