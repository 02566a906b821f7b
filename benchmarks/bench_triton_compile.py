"""Triton compile time of the lane-major Pallas kernel, measured on a machine without a GPU.

The 10-s compile target (issue 5, target 3) ruled the Pallas kernel out in session 4: on an H100
its Triton compile had not finished after 2 minutes. GPU time is scarce, so this script measures
the same compile here: it lowers ``lanes.simulate_batch_pallas`` for CUDA (``jax.jit(...).trace()
.lower(lowering_platforms=("cuda",))``, which runs Pallas's Triton lowering without a device),
takes the Triton module that lowering builds, and compiles it with the upstream ``triton``
package for sm_90 (H100/H200) to PTX and a cubin, timing each part. ``ptxas -v`` on the PTX gives
the registers and spills per thread (spills cost local-memory traffic at run time).

The jaxlib GPU plugin embeds its own Triton, so the absolute seconds on a GPU host differ; the
ratios between variants measured here, in one run, are what this script is for. Each variant runs
in its own process (a compile is single-threaded; isolation keeps one variant's caches out of
the next), variants in turn.

Variants: ``stages`` = ``loop`` (the stages and Newton iterations as loops in the step, the
kernel's default), ``unrolled`` (stages unrolled, one tensor load and one store per program) or
``session4`` (the kernel as session 4 left it, the named baseline: stages unrolled and a tensor
load or store per waypoint row and output, ``flexjax/lanes.py`` read from git at
``SESSION4_COMMIT``); dtype float32 or float64. lbr4, experiment A's 20-s move, gl3 at 12.5 ms,
one Newton iteration, block 32.

Needs ``pip install triton`` (Linux x86-64; no GPU or CUDA install needed).

Usage::

    python benchmarks/bench_triton_compile.py [--variants loop:float32,unrolled:float32,...]
        [--json OUT.json] [--record]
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

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402

SETTING = {"model": "lbr4", "dt": 0.0125, "integrator": "gl3", "newton": 1, "block": 32}
DEFAULT_VARIANTS = "session4:float32,unrolled:float32,loop:float32,loop:float64"
SESSION4_COMMIT = "da8a4e9"  # the last commit with session 4's kernel
STAGES = ("session4", "unrolled", "loop", "stages")
#: Lanes per program of the stages layout: 8 lanes × 4 stage threads (gl3 padded) = one warp,
#: the program size experiment A's 64 particles would use (8 programs).
STAGES_BLOCK = 8


def _session4_lanes():
    """``flexjax.lanes`` as of SESSION4_COMMIT, imported from git as a module of its own."""
    import importlib.util

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    text = subprocess.run(["git", "-C", root, "show", f"{SESSION4_COMMIT}:flexjax/lanes.py"],
                          capture_output=True, text=True, check=True).stdout
    spec = importlib.util.spec_from_loader("lanes_session4", loader=None)
    module = importlib.util.module_from_spec(spec)
    exec(compile(text, f"lanes.py@{SESSION4_COMMIT}", "exec"), module.__dict__)
    return module


def _problem(dtype):
    """Experiment A's move at SETTING."""
    import peers

    return peers.move_problem(*peers.experiment_a(), dt=SETTING["dt"], newton=SETTING["newton"],
                              integrator=SETTING["integrator"], dtype=dtype)


def _child(stages: str, dtype_name: str, workdir: str) -> dict:
    """Lower and compile one variant (run in a fresh process); returns its figures."""
    import jax

    if dtype_name == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from jax._src.pallas.triton import pallas_call_registration as registration

    from flexjax import lanes

    dtype = jnp.float64 if dtype_name == "float64" else jnp.float32
    problem = _problem(dtype)
    x = jnp.zeros((SETTING["block"], problem.n_waypoints, problem.n_joints), dtype)
    threads = SETTING["block"]  # one lane per thread
    modules = []
    lower = registration.lowering.lower_jaxpr_to_triton_module

    def grab(*args, **kwargs):  # keep the Triton module the lowering builds
        result = lower(*args, **kwargs)
        modules.append(result.module.operation.get_asm())
        return result

    registration.lowering.lower_jaxpr_to_triton_module = grab
    if stages == "session4":
        old = _session4_lanes()
        fn = jax.jit(lambda v: old.simulate_batch_pallas(
            problem, v, tip=False, block=SETTING["block"], interpret=False))
    elif stages == "stages":
        block = STAGES_BLOCK
        fn = jax.jit(lambda v: lanes.simulate_batch_pallas(
            problem, v, tip=False, block=block, interpret=False, layout="stages"))
        threads = block * lanes._pow2(problem.stages)
    else:
        fn = jax.jit(lambda v: lanes.simulate_batch_pallas(
            problem, v, tip=False, block=SETTING["block"], interpret=False,
            loop=stages == "loop"))
    t0 = time.perf_counter()
    fn.trace(x).lower(lowering_platforms=("cuda",))
    lower_s = time.perf_counter() - t0
    [ttir] = modules
    path = os.path.join(workdir, f"kernel_{stages}_{dtype_name}.ttir")
    with open(path, "w") as f:
        f.write(ttir)

    import triton
    from triton.backends.compiler import GPUTarget

    t0 = time.perf_counter()
    kernel = triton.compile(path, target=GPUTarget("cuda", 90, 32),
                            options={"num_warps": max(1, threads // 32),
                                     "num_stages": 3})
    compile_s = time.perf_counter() - t0
    ptx = kernel.asm["ptx"]
    out = {"stages": stages, "dtype": dtype_name, "lower_s": lower_s, "compile_s": compile_s,
           "ttir_ops": sum(1 for line in ttir.splitlines() if " = " in line),
           "tensor_memory_ops": len(re.findall(r"tt\.(?:load|store) [^\n]*tensor<", ttir)),
           "steps": int(problem.basis_pos.shape[0])}
    out["threads_per_program"] = threads
    out.update(_ptxas(ptx, workdir, f"{stages}_{dtype_name}"))
    out.update(_sass_count(kernel.asm["cubin"], workdir, f"{stages}_{dtype_name}"))
    return out


def _sass_count(cubin: bytes, workdir: str, tag: str) -> dict:
    """Machine instructions in the kernel (``cuobjdump -sass``, the one Triton ships): all of
    them and the float64 arithmetic ones (DFMA, DADD, DMUL), static counts. With the stages
    unrolled (``unrolled``, ``stages``) nearly all of them sit in the time loop's body, so the
    count is close to what one thread issues per step (for ``loop`` the stage body is counted
    once but runs s times)."""
    import triton

    exe = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin",
                       "cuobjdump")
    path = os.path.join(workdir, f"{tag}.cubin")
    with open(path, "wb") as f:
        f.write(cubin)
    run = subprocess.run([exe, "-sass", path], capture_output=True, text=True)
    ops = re.findall(r"/\*[0-9a-f]{4,}\*/\s+(?:@!?U?P\w+\s+)?([A-Z][A-Z0-9_.]*)", run.stdout)
    if not ops:
        return {"sass_error": (run.stderr.strip().splitlines() or ["no output"])[-1]}
    return {"sass_instructions": len(ops),
            "sass_fp64": sum(1 for o in ops if o.split(".")[0] in ("DFMA", "DADD", "DMUL")),
            "sass_fp32": sum(1 for o in ops if o.split(".")[0] in ("FFMA", "FADD", "FMUL")),
            "sass_local": sum(1 for o in ops if o.split(".")[0] in ("LDL", "STL"))}


def _ptxas(ptx: str, workdir: str, tag: str) -> dict:
    """Registers, spill bytes and stack per thread from ``ptxas -v`` (the one Triton ships)."""
    import triton

    exe = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", "ptxas")
    path = os.path.join(workdir, f"{tag}.ptx")

    def assemble(text):
        with open(path, "w") as f:
            f.write(text)
        run = subprocess.run([exe, "-v", "-arch=sm_90a", path, "-o", path + ".cubin"],
                             capture_output=True, text=True)
        return run.stderr + run.stdout

    info = assemble(ptx)
    # Triton writes the newest PTX ISA version; the ptxas it ships may know an older one only,
    # and says which: assemble again at that version (the kernel uses no newer instruction).
    older = re.search(r"current version is '(\d+\.\d+)'", info)
    if older:
        info = assemble(re.sub(r"^\.version \d+\.\d+", f".version {older[1]}", ptx, count=1,
                               flags=re.M))
    regs = re.search(r"Used (\d+) registers", info)
    spill = re.search(r"(\d+) bytes spill stores, (\d+) bytes spill loads", info)
    stack = re.search(r"(\d+) bytes stack frame", info)
    if not regs:
        return {"ptxas_error": info.strip().splitlines()[-1] if info.strip() else "no output"}
    return {"registers": int(regs[1]), "spill_store_bytes": int(spill[1]) if spill else 0,
            "spill_load_bytes": int(spill[2]) if spill else 0,
            "stack_bytes": int(stack[1]) if stack else 0}


def step_account() -> dict:
    """Arithmetic of one lane-step of the kernel's program (float64, stages unrolled, so each
    operation is counted once per step): operations by kind and the critical path, the longest
    chain of dependent operations from the step's carry in to its carry out (sin, cos, div and
    sqrt weighted 20, their rough instruction count in float64). An account, not a timing."""
    import collections

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from flexjax import lanes

    problem = _problem(jnp.float64)
    x = jnp.zeros((8, problem.n_waypoints, problem.n_joints))
    arith = ("mul", "add", "sub", "neg", "div", "max", "min", "abs", "sin", "cos", "sqrt",
             "select_n", "reduce_sum", "reduce_max")
    heavy = {"sin": 20, "cos": 20, "div": 20, "sqrt": 20}

    # The step's parts, named while tracing: the chain's residual (eq. (10) at the thread's
    # stage), the Newton matrix's factorisation and solve (every stage thread of a lane repeats
    # them in the stages layout), and the rest (predictor, tableau mixing, stage picks, selects).
    parts = {"residual": "_residual", "factor": "newton_factor_lanes",
             "solve": "newton_solve_lanes"}
    saved = {name: getattr(lanes, name) for name in parts.values()}

    def scoped(part, fn):
        def wrapped(*args, **kwargs):
            with jax.named_scope(f"part_{part}"):
                return fn(*args, **kwargs)
        return wrapped

    def part_of(e, stack):
        where = stack + "/" + str(e.source_info.name_stack)
        return next((p for p in parts if f"part_{p}" in where), "other")

    def flat(jaxpr, stack=""):  # jnp.where and friends are nested jaxprs: count what they hold
        """(equation, part) of every equation, inner jaxprs' equations in place of their call."""
        for e in jaxpr.eqns:
            inner = e.params.get("jaxpr")
            if e.primitive.name in ("pjit", "jit", "closed_call") and inner is not None:
                yield from flat(getattr(inner, "jaxpr", inner),
                                stack + "/" + str(e.source_info.name_stack))
            else:
                yield e, part_of(e, stack)

    out = {}
    for layout in ("lanes", "stages"):
        try:
            for part, name in parts.items():
                setattr(lanes, name, scoped(part, saved[name]))
            jaxpr = jax.make_jaxpr(lambda v, lo=layout: lanes.simulate_batch(
                problem, v, tip=False, loop=False, layout=lo))(x)
        finally:
            for name, fn in saved.items():
                setattr(lanes, name, fn)
        [scan] = [e for e in jaxpr.eqns if e.primitive.name == "scan"]
        body = scan.params["jaxpr"].jaxpr
        kinds = collections.Counter(e.primitive.name for e, _ in flat(body))
        by_part = collections.Counter(p for e, p in flat(body) if e.primitive.name in arith)
        depth = {}  # through the top-level equations; a nested call passes its inputs' depth
        for e in body.eqns:
            d_in = max([depth.get(id(v), 0) for v in e.invars if type(v).__name__ != "Literal"]
                       + [0])
            cost = heavy.get(e.primitive.name, 1 if e.primitive.name in arith else 0)
            for o in e.outvars:
                depth[id(o)] = d_in + cost
        row = {"ops_per_lane_step": {k: kinds[k] for k in arith if kinds[k]},
               "arith_per_lane_step": sum(kinds[k] for k in arith),
               "arith_by_part": {p: by_part[p] for p in (*parts, "other")},
               "critical_path": max(depth.get(id(v), 0) for v in body.outvars)}
        if layout == "lanes":
            out.update(row, steps=int(scan.params["length"]))
        else:
            out["stages_layout"] = {**row, "stages": problem.stages,
                                    "width": lanes._pow2(problem.stages)}
    return out


def run_variant(variant: str, timeout: float) -> dict:
    stages, dtype_name = variant.split(":")
    with tempfile.TemporaryDirectory() as workdir:
        cmd = [sys.executable, os.path.abspath(__file__), "--child", variant, "--workdir",
               workdir]
        # A cache of its own: Triton would otherwise reuse an earlier run's kernel.
        env = dict(os.environ, TRITON_DEFAULT_FP_FUSION="1",
                   TRITON_CACHE_DIR=os.path.join(workdir, "cache"))
        t0 = time.perf_counter()
        try:
            run = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
        except subprocess.TimeoutExpired:
            return {"stages": stages, "dtype": dtype_name,
                    "error": f"not finished after {timeout:.0f} s"}
        wall = time.perf_counter() - t0
        lines = [line for line in run.stdout.splitlines() if line.startswith("{")]
        if run.returncode or not lines:
            tail = (run.stderr.strip().splitlines() or ["no output"])[-1]
            return {"stages": stages, "dtype": dtype_name, "error": tail}
        out = json.loads(lines[-1])
        out["process_s"] = wall
        return out


def section(out: dict) -> str:
    rows = out["rows"]
    base = next((r for r in rows if r["stages"] == "session4" and "compile_s" in r), None)

    def ratio(r):
        if base is None or "compile_s" not in r or r is base:
            return ""
        return f"{base['compile_s'] / r['compile_s']:.1f}× faster"

    def sass(r):
        if "sass_instructions" not in r:
            return ""
        wide = r["sass_fp64"] if r["dtype"] == "float64" else r["sass_fp32"]
        return f"{r['sass_instructions']:,} ({wide:,}; {r.get('sass_local', '?')})"

    table = common.md_table(
        ["stages", "dtype", "threads a program", "Triton ops", "tensor loads/stores",
         "lower [s]", "Triton compile [s]", "vs session 4", "registers",
         "spills (store/load B)", "SASS instructions (FP arithmetic; local LDL/STL)", "run"],
        [[r["stages"], r["dtype"], r.get("threads_per_program", SETTING["block"]),
          f"{r['ttir_ops']:,}", r["tensor_memory_ops"], f"{r['lower_s']:.1f}",
          f"{r['compile_s']:.1f}", ratio(r), r.get("registers", "?"),
          f"{r.get('spill_store_bytes', '?')}/{r.get('spill_load_bytes', '?')}", sass(r),
          r.get("date", out["date"])[:16].replace("T", " ")]
         if "compile_s" in r else [r["stages"], r["dtype"], "", "", "", "", r["error"], "", "",
                                   "", "", r.get("date", out["date"])[:16].replace("T", " ")]
         for r in rows])
    s = SETTING
    acc = out.get("account")
    account = ""
    if acc:
        flop = acc["arith_per_lane_step"] * acc["steps"]
        kinds = ", ".join(f"{k} {v:,}" for k, v in acc["ops_per_lane_step"].items())
        account = f"""
What one lane-step of the kernel computes (`step_account()`, counted in its float64 program with
the stages unrolled, selects inside `jnp.where` included):
**{acc['arith_per_lane_step']:,} arithmetic operations** ({kinds}), so
{flop / 1e6:.1f} Mflop per 20-s simulation of {acc['steps']:,} steps; the longest chain of
dependent operations through one step is {acc['critical_path']} (sin, cos, div, sqrt counted 20).
At the H100's 34 TFLOP/s float64 vector peak that is {34e12 / flop:,.0f} simulations/s, so 10⁵/s
needs {1e5 * flop / 34e12:.1%} of peak (estimates from counts, not measurements).
"""
        st = acc.get("stages_layout")
        if st:
            account += f"""
In the stages layout (`layout="stages"`, a thread per lane and stage, {s['integrator']}'s
{st['stages']} stages padded to {st['width']}) one thread's step is
**{st['arith_per_lane_step']:,} operations**
({', '.join(f"{k} {v:,}" for k, v in st['ops_per_lane_step'].items())}):
{acc['arith_per_lane_step'] / st['arith_per_lane_step']:.1f}× fewer in series per thread, for
{st['width'] * st['arith_per_lane_step'] / acc['arith_per_lane_step']:.1f}× the operations per lane in all
(the padding stage, the solve done by every stage thread). The dependent chain is the same
({st['critical_path']}): the stages were independent in the lanes layout too, but one thread issued
them all. So it is the layout for swarms too small to fill the GPU (experiment A's 64 particles are
{64 // STAGES_BLOCK} programs of {STAGES_BLOCK} lanes), and the lanes layout for throughput.
"""
            bp = st.get("arith_by_part")
            if bp:
                total = sum(bp.values())
                account += f"""
By part of one thread's step in the stages layout (named while tracing): the chain's residual at
the thread's stage (eq. (10)) {bp['residual']:,} ({bp['residual'] / total:.0%}), the Newton
matrix's factorisation {bp['factor']:,} ({bp['factor'] / total:.0%}) and solve {bp['solve']:,}
({bp['solve'] / total:.0%}), which every stage thread of a lane repeats, and the rest (predictor,
tableau mixing, stage picks and selects) {bp['other']:,} ({bp['other'] / total:.0%}).
"""
    return f"""## Pallas kernel: Triton compile time, measured without a GPU (`bench_triton_compile.py`)

{out['device']}, jax {out['versions'].get('jax', '?')}, triton {out['triton']}, {out['date']}.
`lanes.simulate_batch_pallas` ({s['model']}, experiment A's 20-s move, {s['integrator']} at
{s['dt'] * 1e3:g} ms, {s['newton']} Newton iteration, block {s['block']}) lowered for CUDA on this
machine and compiled by upstream Triton for sm_90 (PTX, then cubin), one process per variant;
registers and spills per thread from `ptxas -v`, machine instructions from `cuobjdump -sass`
(static counts; with the stages unrolled, `unrolled` and `stages`, nearly all sit in the time
loop, so they are about what one thread issues per step; `loop` holds its stage body once and
runs it s times). The GPU plugin's embedded Triton differs, so the ratios between variants of
one run are the finding, not the absolute seconds; rows from different runs (the last column)
compare only roughly, this 2-core machine being noisy.

{table}
{account}"""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variants",
                   help="comma-separated stages:dtype, stages = " + " | ".join(STAGES)
                        + f" (default {DEFAULT_VARIANTS}; none with --rows-from)")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per variant")
    p.add_argument("--rows-from", metavar="PATH",
                   help="start from this script's earlier JSON: keep its rows, re-run only the "
                        "--variants given (their rows replace the old ones), recompute the step "
                        "account")
    p.add_argument("--json", metavar="PATH")
    p.add_argument("--record", action="store_true", help="write the RESULTS.md section")
    p.add_argument("--child", help=argparse.SUPPRESS)
    p.add_argument("--workdir", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(_child(*args.child.split(":"), args.workdir)))
        return 0
    given = args.variants or ("" if args.rows_from else DEFAULT_VARIANTS)
    variants = [v for v in given.split(",") if v]
    for v in variants:
        stages, _, dtype_name = v.partition(":")
        if stages not in STAGES or dtype_name not in ("float32", "float64"):
            p.error(f"--variants: {v!r} is not stages:dtype with stages "
                    f"{'|'.join(STAGES)} and dtype float32|float64")
    try:
        import triton
    except ImportError:
        p.error("needs the triton package: pip install triton")
    out = {"device": common.device(), "versions": common.versions(), "date": common.now(),
           "triton": triton.__version__, "setting": SETTING, "rows": []}
    if args.rows_from:
        with open(args.rows_from) as f:
            old = json.load(f)
        if variants:  # a re-run: this run's device, versions and date; each old row keeps its own
            out["rows"] = [{"date": old["date"], **r} for r in old["rows"]]
        else:
            out = old
    out["account"] = step_account()
    print(json.dumps(out["account"]), flush=True)
    for v in variants:
        row = run_variant(v, args.timeout)
        print(json.dumps(row), flush=True)
        key = (row["stages"], row["dtype"])
        row["date"] = common.now()
        out["rows"] = [r for r in out["rows"] if (r["stages"], r["dtype"]) != key] + [row]
    common.finish(out, args.json, "bench_triton_compile", section(out), args.record)
    return 0


if __name__ == "__main__":
    sys.exit(main())
