"""Where the CPU kernel's time goes: its operations per step against this core's measured peak
(issue 5: the account of time and the roofline, for CP-PSO's CPU default).

On one thread, experiment A's 20-s move (lbr4, gl3 12.5 ms, 1 Newton, float64, batch 64):

1. The lane program's operations per step, by kind, counted in the jaxpr that
   ``flexjax.cpu_kernel`` writes out one LLVM instruction per operation.
2. The kernel's rate (interleaved repeats, medians) → vector instructions retired per second
   for the step's arithmetic.
3. This core's peak for the same instructions, measured: an LLVM loop (compiled by llvmlite
   for the host, like the kernel) of independent vector fadd and fmul chains, enough of them to
   hide their latency, on vectors of the kernel's width.
4. A profile by subtraction, timed in the same rounds: the kernel with sin and cos replaced by
   ``fabs`` (wrong numbers, only a timing) bounds what faster trigonometry could still give.

The kernel's arithmetic is a dependency graph (a Newton step of a 4-joint chain), not a
stream: the fraction of peak says how much of the core the scheduler keeps busy.

Usage::

    python benchmarks/bench_cpu_roofline.py [--repeats 9] [--batch 64] [--json PATH]
        [--no-record]
"""

from __future__ import annotations

import os

os.environ.setdefault("FLEXJAX_CPU_THREADS", "1")

import argparse  # noqa: E402
import collections  # noqa: E402
import ctypes  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402
import peers  # noqa: E402

import flexjax as fj  # noqa: E402
from flexjax import cpu_kernel, lanes  # noqa: E402

#: operation kinds of the table; the rest are "other"
KINDS = {"mul": "mul", "add": "add/sub", "sub": "add/sub", "neg": "neg", "div": "div",
         "sin": "sin/cos", "cos": "sin/cos", "sqrt": "sqrt"}
CHAINS = 6  # independent accumulators per instruction (latency 3-4 cycles, 2 pipes each)


def count_operations(jaxpr) -> collections.Counter:
    """Primitives of a jaxpr, nested jit bodies (inlined by the kernel) included; reshapes and
    other no-op primitives the kernel passes through are left out."""
    c: collections.Counter = collections.Counter()
    for e in jaxpr.eqns:
        name = e.primitive.name
        if name in ("jit", "pjit", "closed_call"):
            c.update(count_operations(e.params["jaxpr"].jaxpr))
        elif name not in cpu_kernel._PASS:
            c[name] += 1
    return c


def peak_ir(width: int) -> str:
    """``double peak(i64 n, double a, double m)``: n iterations of CHAINS fadd and CHAINS
    fmul chains on <width x double> (a, m arguments, so nothing folds); returns a lane sum."""
    V = f"<{width} x double>"
    lines = ["define double @peak(i64 %n, double %a, double %m) {", "entry:"]
    for name in ("a", "m"):
        lines += [f"  %{name}.i = insertelement {V} poison, double %{name}, i64 0",
                  f"  %{name}.v = shufflevector {V} %{name}.i, {V} poison, "
                  f"<{width} x i32> zeroinitializer"]
    lines += ["  br label %loop", "loop:", "  %i = phi i64 [0, %entry], [%i.next, %loop]"]
    for k in range(CHAINS):
        init = ", ".join(f"double {1.0 + k:.1f}" for _ in range(width))
        lines += [f"  %s{k} = phi {V} [<{init}>, %entry], [%s{k}.next, %loop]",
                  f"  %p{k} = phi {V} [<{init}>, %entry], [%p{k}.next, %loop]"]
    for k in range(CHAINS):
        lines += [f"  %s{k}.next = fadd {V} %s{k}, %a.v", f"  %p{k}.next = fmul {V} %p{k}, %m.v"]
    lines += ["  %i.next = add i64 %i, 1", "  %more = icmp slt i64 %i.next, %n",
              "  br i1 %more, label %loop, label %done", "done:"]
    acc = "%s0.next"
    for k, name in enumerate([f"%s{k}.next" for k in range(1, CHAINS)]
                             + [f"%p{k}.next" for k in range(CHAINS)]):
        lines.append(f"  %acc{k} = fadd {V} {acc}, {name}")
        acc = f"%acc{k}"
    lines += [f"  %lane = extractelement {V} {acc}, i64 0", "  ret double %lane", "}", ""]
    return "\n".join(lines)


def measure_peak(width: int, iterations: int, repeats: int) -> dict:
    """Vector fadd + fmul instructions per second on one thread (median of repeats)."""
    engine = cpu_kernel.compile_ir(peak_ir(width))  # as the kernel is compiled
    fn = ctypes.CFUNCTYPE(ctypes.c_double, ctypes.c_int64, ctypes.c_double, ctypes.c_double)(
        engine.get_function_address("peak"))
    fn(1000, 1e-300, 1.0)
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(iterations, 1e-300, 1.0)
        walls.append(time.perf_counter() - t0)
    per_s = 2 * CHAINS * iterations / common.median(walls)
    return {"vector_ops_per_s": per_s, "walls_s": walls, "iterations": iterations,
            "chains": CHAINS, "width": width}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--repeats", type=int, default=9)
    p.add_argument("--json", metavar="PATH")
    p.add_argument("--no-record", action="store_true")
    args = p.parse_args(argv)
    robot, w0 = peers.experiment_a()
    problem = fj.make_problem(robot, w0, peers.PAPER_DURATION, dt=0.0125, settle=0.0,
                              newton_iterations=1, dtype=jnp.float64, integrator="gl3")
    setting = f"gl3 h {problem.step * 1e3:.4g} ms, 1 Newton, float64, batch {args.batch}"
    width = cpu_kernel.default_width(jnp.float64)
    x = jnp.asarray(peers.swarm_increments(args.batch))
    st = lanes._Setup(problem, False, loop=False, layout="lanes")
    ops = count_operations(cpu_kernel._Program(st, jnp.float64).jaxpr.jaxpr)
    by_kind: collections.Counter = collections.Counter()
    for name, k in ops.items():
        by_kind[KINDS.get(name, "other")] += k
    total = sum(ops.values())
    arithmetic = by_kind["mul"] + by_kind["add/sub"]
    steps = problem.n_steps
    print(f"{common.device()}; {setting}; {width} lanes per vector; "
          f"FLEXJAX_CPU_THREADS={os.environ['FLEXJAX_CPU_THREADS']}", flush=True)
    print(f"operations per lane-step: {total} ({dict(by_kind.most_common())}); "
          f"{steps} steps", flush=True)

    real = jax.jit(lambda v: cpu_kernel.simulate_batch_cpu(problem, v, tip=False)).lower(
        x).compile()
    saved = dict(cpu_kernel._INTRINSIC)
    vector_math = cpu_kernel.vector_math
    try:  # trigonometry removed: a timing only, the numbers are wrong
        cpu_kernel._INTRINSIC.update(sin=("fabs", 1), cos=("fabs", 1))
        cpu_kernel.vector_math = lambda *_: {}
        cpu_kernel._PROGRAMS.clear()
        no_trig = jax.jit(lambda v: cpu_kernel.simulate_batch_cpu(problem, v, tip=False)).lower(
            x).compile()
    finally:
        cpu_kernel._INTRINSIC.clear()
        cpu_kernel._INTRINSIC.update(saved)
        cpu_kernel.vector_math = vector_math
        cpu_kernel._PROGRAMS.clear()
    m = real(x)
    assert bool(np.all(m.ok)), "the kernel's simulations failed"
    times = common.interleaved({"kernel": lambda: real(x), "kernel, sin/cos removed":
                                lambda: no_trig(x)}, args.repeats)
    rate = {k: args.batch / common.median(v) for k, v in times.items()}
    vector_steps = rate["kernel"] / width * steps  # vector lane-group steps per second
    achieved = vector_steps * arithmetic  # vector add/sub/mul instructions per second
    peak = measure_peak(width, 50_000_000, 5)
    fraction = achieved / peak["vector_ops_per_s"]
    trig_share = 1 - rate["kernel"] / rate["kernel, sin/cos removed"]
    ns_step = 1e9 / vector_steps
    print(f"kernel {common.spread(times['kernel'])} → {rate['kernel']:.4g} sims/s; "
          f"{ns_step:.0f} ns per {width}-lane step", flush=True)
    print(f"sin/cos removed: {rate['kernel, sin/cos removed']:.4g} sims/s → trigonometry "
          f"{trig_share:.1%} of the time", flush=True)
    print(f"add/sub/mul: {achieved:.3g} vector instructions/s achieved; peak (measured, "
          f"{CHAINS}+{CHAINS} chains) {peak['vector_ops_per_s']:.3g}/s → {fraction:.1%} of peak",
          flush=True)
    out = {"device": common.device(), "date": common.now(), "versions": common.versions(),
           "setting": setting, "width": width, "steps": steps, "operations": dict(ops),
           "by_kind": dict(by_kind), "times_s": times, "sims_per_s": rate,
           "ns_per_vector_step": ns_step, "achieved_vector_ops_per_s": achieved,
           "peak_vector_ops_per_s": peak["vector_ops_per_s"], "peak_walls_s": peak["walls_s"],
           "fraction_of_peak": fraction, "trig_share": trig_share,
           "vector_math": cpu_kernel.vector_math(width, jnp.float64)}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    if args.no_record:
        return 0
    common.update_results_json([common.record(
        "cpu_kernel_fraction_of_peak", fraction, "fraction", peer="measured vector fadd+fmul "
        "peak, one core", peer_value=peak["vector_ops_per_s"], ratio=fraction,
        achieved_vector_ops_per_s=achieved, trig_share=trig_share, setting=setting,
        sims_per_s=rate["kernel"], threads=1, width=width, load_average=common.load_average())])
    rows = [[k, str(v), f"{v / total:.1%}"] for k, v in by_kind.most_common()]
    text = (f"## CPU: where the kernel's time goes (`bench_cpu_roofline.py`)\n\n"
            f"{common.device()}, {common.now()[:10]}; one thread; experiment A's move, "
            f"{setting}; {width} float64 lanes per vector instruction; interleaved, median of "
            f"{args.repeats}.\n\n"
            f"Operations per lane-step of the kernel's program ({total} in all, {steps} steps "
            "per simulation):\n\n" + common.md_table(["kind", "count", "share"], rows) +
            f"\n\nKernel: {rate['kernel']:.4g} simulations/s = {ns_step:.0f} ns per "
            f"{width}-lane step → {achieved:.3g} vector add/sub/mul instructions per second. "
            f"This core's peak for them, measured (a loop of {CHAINS} fadd and {CHAINS} fmul "
            f"independent chains on the same vectors): {peak['vector_ops_per_s']:.3g}/s. "
            f"**{fraction:.0%} of peak**: the step is one Newton iteration of a coupled "
            "4-joint chain, a dependency graph rather than a stream, and the remainder is its "
            f"critical path. With sin and cos removed (a timing only) the kernel runs "
            f"{rate['kernel, sin/cos removed']:.4g} simulations/s: trigonometry (through "
            f"{', '.join(sorted(out['vector_math'].values())) or 'libm'}) is "
            f"{trig_share:.0%} of its time.")
    common.update_results_md("bench_cpu_roofline", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
