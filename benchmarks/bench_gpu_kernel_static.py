"""The LLVM CUDA kernel (``flexjax.gpu_kernel``) as code, measured on a machine without a GPU.

GPU time is scarce (no machine came in sessions 6-13), so what can be measured here is: how long
the CPU side takes to build the kernel (trace the lane program, write the IR, LLVM to PTX), how
long ``ptxas`` (the assembler the CUDA driver's JIT runs on first load) takes for sm_90, and what
comes out: registers per thread, spill bytes, and from the SASS (``cuobjdump -sass``) the
instruction count of the kernel, its floating-point instructions and its spill loads and stores
(LDL, STL: local memory, the costly part). Experiment A's program (lbr4, the paper's move, 20 s,
gl3 12.5 ms, one Newton iteration, no tip), float32 and float64, with the NVPTX back end at each
level in ``--levels`` (the kernel's default is ``gpu_kernel.CODEGEN_OPT``). These are counts of
code, not timings: what the GPU makes of them is measured by ``bench_gpu_peers.py``.

Needs ptxas and cuobjdump: the CUDA toolkit's, or the nvidia-cuda-nvcc wheel's ptxas and
Triton's cuobjdump (``FLEXJAX_PTXAS``, ``FLEXJAX_CUOBJDUMP`` override).

Usage::

    python benchmarks/bench_gpu_kernel_static.py [--levels 0,2] [--json OUT.json] [--record]
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import subprocess
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402

import flexjax as fj  # noqa: E402
from flexjax import cpu_kernel, gpu_kernel, lanes  # noqa: E402


def sass_counts(ptx: str, ptxas: str, cuobjdump: str, arch: str) -> tuple[dict, float]:
    """(counts of the kernel's SASS instructions by opcode, ptxas seconds)."""
    with tempfile.TemporaryDirectory() as tmp:
        with open(f"{tmp}/k.ptx", "w") as f:
            f.write(ptx)
        t0 = time.perf_counter()
        subprocess.run([ptxas, f"-arch={arch}", f"{tmp}/k.ptx", "-o", f"{tmp}/k.cubin"],
                       check=True, capture_output=True)
        seconds = time.perf_counter() - t0
        text = subprocess.run([cuobjdump, "-sass", f"{tmp}/k.cubin"], check=True,
                              capture_output=True, text=True).stdout
    ops = re.findall(r"/\*[0-9a-f]{4,}\*/\s+(?:@!?U?P\w+\s+)?([A-Z][A-Z0-9_]+)", text)
    return dict(collections.Counter(ops)), seconds


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--levels", default="0,2", help="NVPTX back-end levels to compare")
    p.add_argument("--arch", default="sm_90")
    p.add_argument("--json")
    p.add_argument("--record", action="store_true")
    args = p.parse_args(argv)
    ptxas, cuobjdump = gpu_kernel.cuda_tool("ptxas"), gpu_kernel.cuda_tool("cuobjdump")
    if ptxas is None or cuobjdump is None:
        print("bench_gpu_kernel_static: needs ptxas and cuobjdump (CUDA toolkit, or the "
              "nvidia-cuda-nvcc wheel and Triton)", file=sys.stderr)
        return 2
    robot = fj.load_robot("lbr4")
    n = robot.n_joints
    w = fj.initial_waypoints(np.zeros(n), np.radians([30.0, -40.0, 50.0, 20.0][:n]), 8)
    rows, out = [], {"device": common.device(), "versions": common.versions(),
                     "date": common.now(), "arch": args.arch, "ptxas": ptxas, "rows": []}
    for dtype in (jnp.float32, jnp.float64):
        problem = fj.make_problem(robot, w, 20.0, dt=0.0125, settle=0.0, newton_iterations=1,
                                  integrator="gl3", dtype=dtype)
        st = lanes._Setup(problem, False, loop=False, layout="lanes")
        t0 = time.perf_counter()
        prog = cpu_kernel._Program(st, problem.stiffness.dtype)
        trace_s = time.perf_counter() - t0
        text = gpu_kernel.ir(prog, problem.stiffness.dtype)
        for level in (int(x) for x in args.levels.split(",")):
            gpu_kernel.compile_ptx.cache_clear()
            t0 = time.perf_counter()
            ptx = gpu_kernel.compile_ptx(text, args.arch, level)
            ptx_s = time.perf_counter() - t0
            report = gpu_kernel.ptxas_report(ptx, args.arch)
            ops, ptxas_s = sass_counts(ptx, ptxas, cuobjdump, args.arch)
            floats = sum(v for k, v in ops.items()
                         if k in ("DFMA", "DADD", "DMUL", "FFMA", "FADD", "FMUL", "MUFU"))
            row = {"dtype": np.dtype(dtype).name, "level": level, "trace_s": trace_s,
                   "ptx_s": ptx_s, "ptxas_s": ptxas_s, "registers": report["registers"],
                   "spill_stores_bytes": report["spill_stores_bytes"],
                   "spill_loads_bytes": report["spill_loads_bytes"],
                   "sass": sum(ops.values()), "float_ops": floats, "ldl": ops.get("LDL", 0),
                   "stl": ops.get("STL", 0), "step_ops": len(prog.jaxpr.jaxpr.eqns)}
            out["rows"].append(row)
            rows.append([row["dtype"], f"-O{level}" + (" (default)" if level ==
                                                       gpu_kernel.CODEGEN_OPT else ""),
                         f"{trace_s:.2f}", f"{ptx_s:.2f}", f"{ptxas_s:.2f}", row["registers"],
                         f"{row['spill_stores_bytes']:,} / {row['spill_loads_bytes']:,}",
                         f"{row['sass']:,}", f"{floats:,}", f"{row['ldl']:,} / {row['stl']:,}"])
            print(" ".join(str(x) for x in rows[-1]), flush=True)
    header = ["dtype", "NVPTX back end", "trace [s]", "LLVM → PTX [s]", "ptxas [s]",
              "registers", "spill bytes st / ld", "SASS instructions", "float ops",
              "LDL / STL"]
    text = (f"Experiment A's program (lbr4, gl3 12.5 ms, one Newton iteration, 20 s) as the CUDA "
            f"kernel for {args.arch}, built on {out['device']} ({out['date']}; `python "
            f"benchmarks/bench_gpu_kernel_static.py --levels {args.levels}`). Counts of the "
            f"code from ptxas and `cuobjdump -sass`, not timings on a GPU. The whole build on "
            f"the CPU side (trace + LLVM) is under 2 s, and ptxas (what the driver's JIT runs) "
            f"about 1 s.\n\n" + common.md_table(header, rows))
    common.finish(out, args.json, "gpu_kernel_static", text, args.record)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
