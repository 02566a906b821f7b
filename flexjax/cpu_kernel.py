"""The lane-major simulation compiled for this CPU by LLVM (``simulation.kernel = "llvm"``).

Why a second compilation of the same step on a CPU: XLA runs the vmapped scan (the CPU default
before this kernel) as a loop over fused array kernels, each sweeping the batch for a handful of
operations, so a lane-step of about 6,000 scalar operations costs several microseconds of loads,
stores and loop overhead: 143 simulations/s of experiment A's 20-s move on one core of a Zen 3
CPU, about 1.4·10⁹ of the step's operations per second, a few percent of the core's float64
peak (``benchmarks/bench_cpu_two_cores.py``). Here the lane
program that the Pallas kernel compiles for GPUs (:func:`flexjax.lanes._step`, lanes layout,
stages and Newton iterations unrolled) is traced once with scalar lanes to a jaxpr of scalar
operations and written out as LLVM IR, one instruction per operation (a jaxpr is already in SSA
form): a function whose loop over the steps carries a lane's state in registers (phi nodes),
each instruction acting on a vector of adjacent lanes (4 float64 by default, one SIMD
instruction with AVX2). llvmlite (Numba's LLVM binding) compiles it for the host CPU in about
half a second; lanes are independent, so they are split over threads (a ctypes call releases
the GIL), which does not change a lane's result.

The arithmetic is the jaxpr's, operation for operation, with no fast-math flags (no
reassociation, no contraction into FMAs), so a lane agrees with ``rollout.simulate`` to rounding
(``tests/test_cpu_kernel.py``). The model's constants are folded into the IR; K, D, the
deflections, the basis tables and the step counts are inputs, so the kernel runs under ``jit``
with the problem traced, and one compiled function serves every horizon of a setting.

sin and cos (the joints' rotations, 24 of a gl3 step's 6,147 operations) call glibc's libmvec
vector functions where the host has them (:func:`vector_math`), all lanes at once; LLVM's own
intrinsics would scalarise them into one libm call per lane, 35% of the kernel's time.

Numerical failure is a value: max and min are LLVM's NaN-propagating ``llvm.maximum`` and
``llvm.minimum`` (``lax.max``'s semantics), so a NaN reaches ``Metrics.ok`` as in the scan.
"""

from __future__ import annotations

import concurrent.futures
import copy
import ctypes
import functools
import hashlib
import os
import struct
import threading

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jax_core

from flexjax import integrate, lanes, rollout

#: jaxpr primitives → LLVM instructions (float, int).
_BINARY = {"add": ("fadd", "add"), "sub": ("fsub", "sub"), "mul": ("fmul", "mul"),
           "div": ("fdiv", None)}
_COMPARE = {"eq": ("oeq", "eq"), "ne": ("une", "ne"), "ge": ("oge", "sge"), "gt": ("ogt", "sgt"),
            "le": ("ole", "sle"), "lt": ("olt", "slt")}  # lax's: a NaN compares unequal
_INTRINSIC = {"abs": ("fabs", 1), "sin": ("sin", 1), "cos": ("cos", 1), "sqrt": ("sqrt", 1),
              "max": ("maximum", 2), "min": ("minimum", 2)}
_PASS = ("squeeze", "reshape", "broadcast_in_dim", "copy", "copy_p")


class _Program:
    """The lane program of one setting: its jaxpr, carry structure and input counts."""

    def __init__(self, st: lanes._Setup, dtype):
        n, P, s = st.n, st.P, st.s
        self.n_lane = P * n + (3 if st.tip else 0)  # waypoints, then the tip's static target
        self.n_params = 3 * n  # K, D, static deflections
        self.n_basis = 3 * s * P

        def full(x):
            return jnp.asarray(x, dtype)

        zero = jnp.zeros((), dtype)
        carry0 = lanes._initial_carry(st, [[zero] * n for _ in range(P)], [zero] * n, full)
        leaves, self.tree = jax.tree_util.tree_flatten(carry0)
        self.n_carry = len(leaves)

        # The arrival step is an input (one compiled function serves every horizon): _step reads it
        # from the setup, so the setup is copied with a traced one.
        st = copy.copy(st)
        motion = jax.ShapeDtypeStruct((), jnp.int32)

        def step(*a):
            st.n_motion = a[-1]
            a = a[:-1]
            i = self.n_carry
            carry = jax.tree_util.tree_unflatten(self.tree, a[:i])
            wl = [[a[i + r * n + j] for j in range(n)] for r in range(P)]
            tip_star = tuple(a[i + P * n: i + P * n + 3]) if st.tip else None
            i += self.n_lane
            k, damping, static = a[i: i + n], a[i + n: i + 2 * n], a[i + 2 * n: i + 3 * n]
            index, table = a[i + 3 * n], a[i + 3 * n + 1:]

            def basis(which, stage, r):
                return table[(which * s + stage) * P + r]

            out = lanes._step(st, list(k), list(damping), list(static), wl, tip_star, index,
                              lanes._drive(st, wl, basis), carry, full)
            return jax.tree_util.tree_leaves(out)

        args = leaves + [zero] * (self.n_lane + self.n_params) + [jnp.int32(0)]
        args += [zero] * self.n_basis + [motion]
        self.jaxpr = jax.make_jaxpr(step)(*args)
        self.dtype = np.dtype(dtype)


#: glibc libmvec's vector sin and cos by (float32, lanes): the x86-64 vector ABI's ISA letters
#: it may use, widest first (b SSE4, c AVX, d AVX2, e AVX-512) and the host feature each needs.
_LIBMVEC_ISA = {(False, 2): (("b", "sse4.1"),), (False, 4): (("d", "avx2"), ("c", "avx")),
                (False, 8): (("e", "avx512f"),), (True, 4): (("b", "sse4.1"),),
                (True, 8): (("d", "avx2"), ("c", "avx")), (True, 16): (("e", "avx512f"),)}


def vector_math(width: int, dtype) -> dict[str, str]:
    """{"sin": symbol, "cos": symbol} of glibc's libmvec for a ``width``-lane vector of
    ``dtype`` on this host, or {} where there is none (not glibc, no such ISA, or
    ``FLEXJAX_CPU_LIBMVEC=0``), and LLVM's ``llvm.sin``/``llvm.cos`` stay, which it scalarises
    into ``width`` libm calls. Why: those calls were 35% of experiment A's kernel time with 4
    float64 lanes (24 of a gl3 step's 6,147 operations); libmvec computes all lanes at once,
    within 4 ulp (glibc's documented bound; libm's are within 1)."""
    f32 = np.dtype(dtype) == np.float32
    if os.environ.get("FLEXJAX_CPU_LIBMVEC", "1") == "0" or (f32, width) not in _LIBMVEC_ISA:
        return {}
    return dict(_libmvec(f32, width))


@functools.cache
def _libmvec(f32: bool, width: int) -> tuple[tuple[str, str], ...]:
    """:func:`vector_math`'s lookup, once per process (``find_library`` runs ``ldconfig``)."""
    import ctypes.util

    import llvmlite.binding as llvm

    path = ctypes.util.find_library("mvec")
    if path is None:
        return ()
    try:
        llvm.load_library_permanently(path)
        features = llvm.get_host_cpu_features()
    except RuntimeError:
        return ()
    for letter, feature in _LIBMVEC_ISA[f32, width]:
        if not features.get(feature, False):
            continue
        names = {fn: f"_ZGV{letter}N{width}v_{fn}{'f' if f32 else ''}" for fn in ("sin", "cos")}
        if all(llvm.address_of_symbol(x) for x in names.values()):
            return tuple(names.items())
    return ()


def _ir(prog: _Program, width: int = 1, math: dict[str, str] | None = None,
        gpu: bool = False) -> str:
    """LLVM IR of ``void kernel(i64 lo, i64 hi, i64 nb, T* carry_in, T* lane_in, T* params,
    T* basis, i64 n_motion, i64 n_total, T* out)``: lanes lo..hi-1 (a multiple of ``width``
    apart) of carry_in (C, nb) run n_total steps (arriving after n_motion), basis (n_total,
    3·s·P); the final carries go to out (C, nb). With ``width`` > 1 each operation acts on
    ``width`` adjacent lanes at once (LLVM vectors: one SIMD instruction where the CPU has it);
    the step counter and its comparisons stay scalar, shared by the lanes. ``math`` maps sin
    and cos to vector functions to call instead of LLVM's intrinsics (:func:`vector_math`).

    With ``gpu`` (NVPTX, ``width`` 1) the function is a CUDA kernel ``kernel(i64 nb,
    T* carry_in, T* lane_in, T* params, T* basis, i32* steps, i64 n_total, T* out)``: thread
    ``blockIdx.x·blockDim.x + threadIdx.x`` runs that lane (none past ``nb``) and the arrival
    step is read from device memory (``steps[0]``), so launching it needs no copy to the host.
    The step body is the same text as the CPU's."""
    math = math or {}
    if gpu and width != 1:
        raise ValueError(f"the gpu kernel runs one lane per thread (width 1), got {width}")
    f32 = prog.dtype == np.float32
    S, sfx = ("float", "f32") if f32 else ("double", "f64")
    V = S if width == 1 else f"<{width} x {S}>"  # a lane value
    VB = "i1" if width == 1 else f"<{width} x i1>"
    vsfx = sfx if width == 1 else f"v{width}{sfx}"
    names, kinds, body, used = {}, {}, [], set()
    count = [0]

    def fresh():
        count[0] += 1
        return f"%t{count[0]}"

    def kind(aval):  # f: lane float; i, b: scalar int, bool; v: lane bool (from fcmp)
        return {"f": "f", "i": "i", "u": "i", "b": "b"}[np.dtype(aval.dtype).kind]

    def scalar_literal(v):
        x = float(np.float32(v)) if f32 else float(v)  # LLVM writes float constants as doubles
        return f"0x{struct.unpack('<Q', struct.pack('<d', x))[0]:016X}"

    def literal(v, k):
        v = np.asarray(v)
        if k == "b":
            return "true" if bool(v) else "false"
        if k == "i":
            return str(int(v))
        x = scalar_literal(v)
        return x if width == 1 else "<" + ", ".join([f"{S} {x}"] * width) + ">"

    lazy: dict = {}  # gpu: input → the lines loading it, emitted at its first use in a step

    def ref(v):
        if isinstance(v, jax_core.Literal):
            k = kind(v.aval)
            return literal(v.val, k), k
        if v in lazy:
            lines, name = lazy.pop(v)
            body.extend(lines)
            bind(v, name, "f")
        return names[v], kinds[v]

    def bind(v, name, k):
        names[v], kinds[v] = name, k

    def emit(jaxpr, consts):
        for cv, c in zip(jaxpr.constvars, consts):
            bind(cv, literal(c, kind(cv.aval)), kind(cv.aval))
        for e in jaxpr.eqns:
            p = e.primitive.name
            ins = [ref(v) for v in e.invars]
            if p in ("pjit", "jit", "closed_call"):  # inlined: jnp.where and friends
                inner = e.params["jaxpr"]
                for iv, (x, k) in zip(inner.jaxpr.invars, ins):
                    bind(iv, x, k)
                emit(inner.jaxpr, inner.consts)
                for ov, iv in zip(e.outvars, inner.jaxpr.outvars):
                    bind(ov, *ref(iv))
                continue
            [o] = e.outvars
            if p in _PASS:
                bind(o, *ins[0])
                continue
            (a, ka), r, ko = ins[0], fresh(), kind(o.aval)
            if p in _BINARY and (ka == "f" or _BINARY[p][1]):
                op = _BINARY[p][0] if ka == "f" else _BINARY[p][1]
                line = f"{r} = {op} {V if ka == 'f' else 'i64'} {a}, {ins[1][0]}"
            elif p in _COMPARE and ka in "fi":
                if ka == "f":
                    line, ko = f"{r} = fcmp {_COMPARE[p][0]} {V} {a}, {ins[1][0]}", "v"
                else:
                    line = f"{r} = icmp {_COMPARE[p][1]} i64 {a}, {ins[1][0]}"
            elif p == "neg" and ka == "f":
                line = f"{r} = fneg {V} {a}"
            elif p in math and ka == "f":
                used.add((math[p], 1))
                line = f"{r} = call {V} @{math[p]}({V} {a})"
            elif p in _INTRINSIC and ka == "f":
                fn, arity = _INTRINSIC[p]
                used.add((f"llvm.{fn}.{vsfx}", arity))
                line = f"{r} = call {V} @llvm.{fn}.{vsfx}({', '.join(f'{V} {x}' for x, _ in ins)})"
            elif p == "select_n" and len(ins) == 3 and ka in "bv" and ins[1][1] == "f":
                cond = "i1" if ka == "b" else VB
                line = f"{r} = select {cond} {a}, {V} {ins[2][0]}, {V} {ins[1][0]}"
            elif p == "integer_pow" and e.params["y"] > 0 and ka == "f":
                cur = a
                for _ in range(e.params["y"] - 1):
                    nxt = fresh()
                    body.append(f"  {nxt} = fmul {V} {cur}, {a}")
                    cur = nxt
                bind(o, cur, "f")
                continue
            else:
                raise NotImplementedError(f"cpu kernel: no LLVM instruction for primitive {p!r}"
                                          f" on {kind(e.invars[0].aval)} operands")
            body.append("  " + line)
            bind(o, r, ko)

    jaxpr = prog.jaxpr.jaxpr
    inv = jaxpr.invars
    c, w, q = prog.n_carry, prog.n_lane, prog.n_params
    lane = []  # per lane group: its carry's initial values, its inputs, the parameters

    def load_lanes(ptr, row, name, out):  # row `row` of a (rows, nb) array at lanes b..
        out.append(f"  %{name}.r = mul i64 {row}, %nb")
        out.append(f"  %{name}.o = add i64 %{name}.r, %b")
        out.append(f"  %{name}.p = getelementptr {S}, ptr %{ptr}, i64 %{name}.o")
        out.append(f"  %{name} = load {V}, ptr %{name}.p, align {4 if f32 else 8}")

    def load_splat(ptr, offset, name, out):  # one value for all lanes
        out.append(f"  %{name}.p = getelementptr {S}, ptr %{ptr}, i64 {offset}")
        if width == 1:
            out.append(f"  %{name} = load {S}, ptr %{name}.p")
            return
        out.append(f"  %{name}.s = load {S}, ptr %{name}.p")
        out.append(f"  %{name}.i = insertelement {V} poison, {S} %{name}.s, i64 0")
        out.append(f"  %{name} = shufflevector {V} %{name}.i, {V} poison, "
                   f"<{width} x i32> zeroinitializer")

    for i in range(c):
        load_lanes("carry_in", i, f"ci{i}", lane)
        bind(inv[i], f"%c{i}", "f")
    step = []
    if gpu:
        # A GPU thread has at most 255 registers, and ptxas spills what does not fit. So the
        # inputs are not held across the step loop: the waypoints and parameters are loaded
        # again in every step, and every input where the step first uses it (the NVPTX back
        # end at level 0 keeps this order), from base pointers laundered through an opaque
        # move (LLVM would hoist a load of an unchanged address out of the loop). A lane's
        # waypoints lie together (lane_in is (nb, rows) here): immediate offsets from one base.
        # For experiment A's float64 kernel: 375 spill loads and 319 stores in the SASS instead
        # of 485 and 373 (benchmarks/bench_gpu_kernel_static.py).
        lane.append(f"  %w.row = mul i64 %b, {w}")
        for base in ("lane_in", "params"):
            step.append(f'  %{base}.s = call ptr asm sideeffect "mov.b64 $0, $1;", "=l,l"'
                        f"(ptr %{base})")
        step.append(f"  %w.base = getelementptr {S}, ptr %lane_in.s, i64 %w.row")
        for i in range(w):
            lines = []
            load_splat("w.base", str(i), f"w{i}", lines)
            lazy[inv[c + i]] = (lines, f"%w{i}")
        for i in range(q):
            lines = []
            load_splat("params.s", str(i), f"k{i}", lines)
            lazy[inv[c + w + i]] = (lines, f"%k{i}")
    else:
        for i in range(w):
            load_lanes("lane_in", i, f"w{i}", lane)
            bind(inv[c + i], f"%w{i}", "f")
        for i in range(q):
            load_splat("params", str(i), f"k{i}", lane)
            bind(inv[c + w + i], f"%k{i}", "f")
    bind(inv[c + w + q], "%index", "i")
    bind(inv[-1], "%n_motion", "i")
    for i in range(prog.n_basis):
        lines = [] if gpu else step
        lines.append(f"  %xo{i} = add i64 %xbase, {i}")
        load_splat("basis", f"%xo{i}", f"x{i}", lines)
        if gpu:
            lazy[inv[c + w + q + 1 + i]] = (lines, f"%x{i}")
        else:
            bind(inv[c + w + q + 1 + i], f"%x{i}", "f")
    emit(jaxpr, prog.jaxpr.consts)
    outs = [ref(v)[0] for v in jaxpr.outvars]
    phis = [f"  %c{i} = phi {V} [%ci{i}, %lane_body], [{outs[i]}, %step_body]" for i in range(c)]
    store = []
    for i in range(c):
        store.append(f"  %o{i}.p = getelementptr {S}, ptr %out, i64 %ci{i}.o")
        store.append(f"  store {V} %c{i}, ptr %o{i}.p, align {4 if f32 else 8}")
    decls = [f"declare {V} @{name}({', '.join([V] * arity)})" for name, arity in sorted(used)]
    if gpu:
        return "\n".join([*decls, *_GPU_DECLS, "", f"define void @kernel({_GPU_ARGS}) {{",
                          *_GPU_ENTRY, "lane_body:", *lane, "  br label %step_check",
                          "step_check:",
                          "  %index = phi i64 [0, %lane_body], [%index_next, %step_body]", *phis,
                          "  %more_steps = icmp slt i64 %index, %n_total",
                          "  br i1 %more_steps, label %step_body, label %lane_end",
                          "step_body:", f"  %xbase = mul i64 %index, {prog.n_basis}", *step,
                          *body, "  %index_next = add i64 %index, 1", "  br label %step_check",
                          "lane_end:", *store, "  br label %exit", "exit:", "  ret void", "}",
                          *_GPU_METADATA, ""])
    args = ("i64 %lo, i64 %hi, i64 %nb, ptr noalias %carry_in, ptr noalias %lane_in, "
            "ptr noalias %params, ptr noalias %basis, i64 %n_motion, i64 %n_total, "
            "ptr noalias %out")
    return "\n".join([
        *decls, "", f"define void @kernel({args}) {{",
        "entry:", "  br label %lane_loop",
        "lane_loop:", "  %b = phi i64 [%lo, %entry], [%b_next, %lane_end]",
        "  %more_lanes = icmp slt i64 %b, %hi",
        "  br i1 %more_lanes, label %lane_body, label %exit",
        "lane_body:", *lane,
        "  br label %step_check",
        "step_check:", "  %index = phi i64 [0, %lane_body], [%index_next, %step_body]", *phis,
        "  %more_steps = icmp slt i64 %index, %n_total",
        "  br i1 %more_steps, label %step_body, label %lane_end",
        "step_body:", f"  %xbase = mul i64 %index, {prog.n_basis}", *step, *body,
        "  %index_next = add i64 %index, 1", "  br label %step_check",
        "lane_end:", *store, f"  %b_next = add i64 %b, {width}", "  br label %lane_loop",
        "exit:", "  ret void", "}", ""])


#: The CUDA kernel's frame (:func:`_ir` with ``gpu``): the lane is the thread's global index,
#: the inputs are only read (``readonly``: NVPTX may load them through the read-only cache),
#: and the metadata marks ``kernel`` as an entry point (LLVM before 20 reads only this; later
#: versions turn it into the ``ptx_kernel`` calling convention).
_GPU_ARGS = ("i64 %nb, ptr noalias readonly %carry_in, ptr noalias readonly %lane_in, "
             "ptr noalias readonly %params, ptr noalias readonly %basis, "
             "ptr noalias readonly %steps, i64 %n_total, ptr noalias %out")
_GPU_DECLS = ("declare i32 @llvm.nvvm.read.ptx.sreg.tid.x()",
              "declare i32 @llvm.nvvm.read.ptx.sreg.ctaid.x()",
              "declare i32 @llvm.nvvm.read.ptx.sreg.ntid.x()")
_GPU_ENTRY = ("entry:", "  %tid32 = call i32 @llvm.nvvm.read.ptx.sreg.tid.x()",
              "  %ctaid32 = call i32 @llvm.nvvm.read.ptx.sreg.ctaid.x()",
              "  %ntid32 = call i32 @llvm.nvvm.read.ptx.sreg.ntid.x()",
              "  %tid = zext i32 %tid32 to i64", "  %ctaid = zext i32 %ctaid32 to i64",
              "  %ntid = zext i32 %ntid32 to i64", "  %first = mul i64 %ctaid, %ntid",
              "  %b = add i64 %first, %tid", "  %n_motion32 = load i32, ptr %steps, align 4",
              "  %n_motion = sext i32 %n_motion32 to i64", "  %in_range = icmp slt i64 %b, %nb",
              "  br i1 %in_range, label %lane_body, label %exit")
_GPU_METADATA = ("!nvvm.annotations = !{!0}", '!0 = !{ptr @kernel, !"kernel", i32 1}')


_COMPILED: dict[str, object] = {}  # IR hash → llvmlite execution engine
_LOCK = threading.Lock()
_SIGNATURE = ctypes.CFUNCTYPE(None, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64,
                              *[ctypes.c_void_p] * 4, ctypes.c_int64, ctypes.c_int64,
                              ctypes.c_void_p)


def compile_ir(ir: str):
    """An LLVM execution engine holding ``ir`` compiled for the host CPU (its name and
    features), optimised at LLVM's -O2 with IEEE arithmetic; memoised by the IR's hash (the
    engine owns the code: it stays alive here). ``engine.get_function_address(name)`` gives a
    function's address."""
    digest = hashlib.sha256(ir.encode()).hexdigest()
    with _LOCK:
        if digest not in _COMPILED:
            import llvmlite.binding as llvm

            llvm.initialize_native_target()
            llvm.initialize_native_asmprinter()
            module = llvm.parse_assembly(ir)
            module.verify()
            machine = llvm.Target.from_default_triple().create_target_machine(
                cpu=llvm.get_host_cpu_name(), features=llvm.get_host_cpu_features().flatten(),
                opt=2)
            builder = llvm.create_pass_builder(machine,
                                               llvm.create_pipeline_tuning_options(speed_level=2))
            builder.getModulePassManager().run(module, builder)
            engine = llvm.create_mcjit_compiler(module, machine)
            engine.finalize_object()
            _COMPILED[digest] = engine
        return _COMPILED[digest]


@functools.cache
def _kernel(ir: str):
    """The compiled ``kernel`` function of ``ir`` (:func:`compile_ir`), callable via ctypes;
    one per IR (its engine stays alive in ``_COMPILED``)."""
    return _SIGNATURE(compile_ir(ir).get_function_address("kernel"))


def threads() -> int:
    """Threads the lanes are split over: ``FLEXJAX_CPU_THREADS``, else the usable cores."""
    env = os.environ.get("FLEXJAX_CPU_THREADS")
    if env:
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


_POOL: concurrent.futures.ThreadPoolExecutor | None = None
_POOL_SIZE = 0


def _launch(kernel, width, n_motion, batch, n_total, ptrs, out):
    """Runs ``kernel`` over ``batch`` lanes (a multiple of ``width``) of the row-major arrays at
    ``ptrs`` (carry_in (C, batch), lane_in (·, batch), params, basis (n_total, ·)), writing the
    final carries to ``out`` (C, batch): the lanes in contiguous chunks of whole vectors, one
    chunk per thread (each ctypes call releases the GIL)."""
    global _POOL, _POOL_SIZE
    groups = batch // width
    n_threads = min(threads(), groups)
    if n_threads <= 1:
        kernel(0, batch, batch, *ptrs, n_motion, n_total, out)
        return
    with _LOCK:
        if _POOL_SIZE < n_threads:
            if _POOL is not None:
                _POOL.shutdown(wait=False)  # its threads end once idle
            _POOL = concurrent.futures.ThreadPoolExecutor(n_threads, "flexjax-cpu-kernel")
            _POOL_SIZE = n_threads
        pool = _POOL
    edges = width * np.linspace(0, groups, n_threads + 1).astype(int)
    jobs = [pool.submit(kernel, int(lo), int(hi), batch, *ptrs, n_motion, n_total, out)
            for lo, hi in zip(edges[:-1], edges[1:]) if hi > lo]
    for job in jobs:
        job.result()


# XLA's typed FFI (xla/ffi/api/c_api.h, API 0.x): the kernel is called from the compiled
# program as a custom call, not a host callback, because JAX does not write programs with host
# callbacks to its persistent compilation cache (the whole CP-PSO program would recompile in
# every process), and a callback copies its arguments through NumPy. The handler is a ctypes
# function that reads the call frame: these are the frame's leading fields, which minor
# versions only append to.
class _Extension(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("type", ctypes.c_int),
                ("next", ctypes.c_void_p)]


class _ApiVersion(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("major", ctypes.c_int), ("minor", ctypes.c_int)]


class _Metadata(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("api_version", _ApiVersion),
                ("traits", ctypes.c_uint32), ("state_type_id", ctypes.c_int64)]


class _MetadataExtension(ctypes.Structure):
    _fields_ = [("base", _Extension), ("metadata", ctypes.POINTER(_Metadata))]


class _Buffer(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("dtype", ctypes.c_int), ("data", ctypes.c_void_p), ("rank", ctypes.c_int64),
                ("dims", ctypes.POINTER(ctypes.c_int64))]


class _Buffers(ctypes.Structure):  # XLA_FFI_Args and XLA_FFI_Rets
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("size", ctypes.c_int64), ("types", ctypes.c_void_p),
                ("items", ctypes.POINTER(ctypes.POINTER(_Buffer)))]


class _Api(ctypes.Structure):  # XLA_FFI_Api up to XLA_FFI_Error_Create
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("api_version", _ApiVersion), ("internal_api", ctypes.c_void_p),
                ("error_create", ctypes.c_void_p)]


class _ErrorArgs(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("message", ctypes.c_char_p), ("errc", ctypes.c_int)]


class _CallFrame(ctypes.Structure):
    _fields_ = [("struct_size", ctypes.c_size_t),
                ("extension_start", ctypes.POINTER(_Extension)),
                ("api", ctypes.POINTER(_Api)), ("ctx", ctypes.c_void_p), ("stage", ctypes.c_int),
                ("args", _Buffers), ("rets", _Buffers)]


_HANDLER = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.POINTER(_CallFrame))
_ERROR_CREATE = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.POINTER(_ErrorArgs))
_EXTENSION_METADATA, _STAGE_EXECUTE, _ERROR_INTERNAL = 1, 3, 13
_TARGETS: dict[str, object] = {}  # FFI target name → its handler (kept alive here)


def _ffi_handler(execute, label: str):
    """An XLA FFI handler (ctypes) around ``execute(frame, args, out)``: it answers XLA's
    metadata query (API 0.1, no traits), ignores every stage but execution, and hands the
    call's buffers to ``execute``, which returns None or an XLA error it already has; an
    exception becomes the call's error (``flexjax {label} kernel: ...``), not a number."""

    def handle(frame_ptr):
        frame = frame_ptr.contents
        if frame.extension_start:  # XLA asking which FFI version the handler speaks
            ext = frame.extension_start.contents
            if ext.type == _EXTENSION_METADATA:
                meta = ctypes.cast(frame.extension_start,
                                   ctypes.POINTER(_MetadataExtension)).contents.metadata.contents
                meta.api_version.major, meta.api_version.minor = 0, 1
                meta.traits = 0
            return None
        if frame.stage != _STAGE_EXECUTE:
            return None
        try:
            args = [frame.args.items[i].contents for i in range(frame.args.size)]
            return execute(frame, args, frame.rets.items[0].contents)
        except Exception as err:  # reported through XLA as the call's error, not swallowed
            message = ctypes.create_string_buffer(f"flexjax {label} kernel: {err!r}".encode())
            error = _ErrorArgs(ctypes.sizeof(_ErrorArgs), None,
                               ctypes.cast(message, ctypes.c_char_p), _ERROR_INTERNAL)
            return _ERROR_CREATE(frame.api.contents.error_create)(ctypes.byref(error))

    return _HANDLER(handle)


def _handler(kernel, width):
    """The FFI handler of ``kernel``: args carry_in (C, B), lane_in (·, B), params, basis
    (n_total, ·), steps (1,) int32 = the arrival step; ret (C, B), the final carries."""

    def execute(frame, args, out):
        carry_in, lane_in, params, basis, steps = args
        n_motion = ctypes.cast(steps.data, ctypes.POINTER(ctypes.c_int32))[0]
        _launch(kernel, width, int(n_motion), int(carry_in.dims[1]), int(basis.dims[0]),
                [carry_in.data, lane_in.data, params.data, basis.data], out.data)

    return _ffi_handler(execute, "cpu")


def register_target(name: str, platform: str, make_handler) -> str:
    """Registers the FFI target ``name`` for ``platform`` once per process, its handler from
    ``make_handler()`` (called outside the lock: it may compile) and kept alive here."""
    with _LOCK:
        if name in _TARGETS:
            return name
    handler = make_handler()
    with _LOCK:
        if name not in _TARGETS:
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(handler), platform=platform)
            _TARGETS[name] = handler
    return name


def _target(ir: str, width: int) -> str:
    """The FFI target running :func:`_kernel` of ``ir``, registered once per process; its name
    is the IR's hash, so a program read back from JAX's persistent cache calls the same code."""
    name = f"flexjax_cpu_kernel_{hashlib.sha256(ir.encode()).hexdigest()[:32]}_w{width}"
    return register_target(name, "cpu", lambda: _handler(_kernel(ir), width))


_PROGRAMS: dict[tuple, tuple] = {}
#: Bytes of lanes per vector instruction by default: 1, 2, 4, 8 float64 lanes ran 901, 1,561,
#: 2,483, 2,121 sims/s on a 2-core AMD EPYC (Zen 3, AVX2), experiment A's move at batch 61, one
#: run; 32 bytes is also AVX2's register. (Fused multiply-adds, LLVM's "contract" flag, gained
#: 3-8% there and would round differently from the scan: not used.)
VECTOR_BYTES = 32


def compiled_program(st: lanes._Setup, problem: rollout.Problem, dtype, variant: tuple,
                     make_target):
    """(program, FFI target name) of a setting, memoised on what the IR depends on: the model,
    the step's settings, the dtype and ``variant`` (what else the caller's IR depends on);
    ``make_target(program)`` builds and registers the target on a miss."""
    key = (id(problem.dynamics.chain), st.h, st.s, st.iterations, st.tip, st.P,
           integrate.NEWTON_SOLVER, np.dtype(dtype).name, *variant)
    hit = _PROGRAMS.get(key)
    if hit is None or hit[0] is not problem.dynamics.chain:
        prog = _Program(st, dtype)
        hit = (problem.dynamics.chain, prog, make_target(prog))
        _PROGRAMS[key] = hit
    return hit[1], hit[2]


def _compiled_program(st: lanes._Setup, problem: rollout.Problem, dtype, width: int):
    """:func:`compiled_program` of this CPU kernel at ``width`` lanes per instruction."""
    math = vector_math(width, dtype) if width > 1 else {}
    return compiled_program(st, problem, dtype, ("cpu", width, tuple(sorted(math.items()))),
                            lambda prog: _target(_ir(prog, width, math), width))


def supports(problem: rollout.Problem, tip: bool = False) -> bool:
    """Whether this kernel can run ``problem`` (chain dynamics, a concrete model, and a lane
    program of primitives it has instructions for); compiles and memoises the program, so a
    later :func:`simulate_batch_cpu` of the setting reuses it."""
    if not lanes.model_is_concrete(problem):
        return False
    st = lanes._Setup(problem, tip, loop=False, layout="lanes")
    dtype = problem.stiffness.dtype
    try:
        _compiled_program(st, problem, dtype, default_width(dtype))
    except NotImplementedError:
        return False
    return True


def default_width(dtype) -> int:
    """Lanes per vector instruction: ``FLEXJAX_CPU_WIDTH``, else 32 bytes' worth (AVX2's
    register: 4 float64 or 8 float32 lanes; LLVM splits or scalarises wider or narrower)."""
    env = os.environ.get("FLEXJAX_CPU_WIDTH")
    return max(1, int(env)) if env else VECTOR_BYTES // np.dtype(dtype).itemsize


def simulate_batch_cpu(problem: rollout.Problem, increments: jax.Array, tip: bool = True,
                       width: int | None = None):
    """``jax.vmap(lambda x: simulate(problem, x, tip=tip))(increments)`` on the CPU through the
    LLVM-compiled lane program (an XLA FFI custom call, so it runs under ``jit`` and the
    program that calls it can be read back from JAX's persistent compilation cache).

    Args:
      problem: a ``Problem`` with the ``chain`` backend and a concrete robot model (its
        constants are folded into the IR); K, D, deflections and basis may be traced.
      increments: (B, N, n) waypoint increments [rad].
      tip: compute the tip amplitude over the settle window (static).
      width: lanes per vector instruction (a power of two; default :func:`default_width`); B
        is padded to a multiple of it with copies of the last lane, whose results are dropped.

    Returns:
      ``Metrics`` with (B,) fields.
    """
    width = default_width(problem.stiffness.dtype) if width is None else width
    if width < 1 or width & (width - 1):
        raise ValueError(f"width must be a power of two, got {width}")
    if not lanes.model_is_concrete(problem):
        raise ValueError("the cpu kernel needs the chain backend and a concrete robot model "
                         "(not a jit argument nor batched over problems)")
    st = lanes._Setup(problem, tip, loop=False, layout="lanes")
    prog, target = _compiled_program(st, problem, problem.stiffness.dtype, width)
    return run_program(problem, increments, tip, st, prog, target, width)


def run_program(problem: rollout.Problem, increments: jax.Array, tip: bool, st: lanes._Setup,
                prog: _Program, target: str, width: int, gpu: bool = False):
    """The FFI call of a compiled lane program (``target``, CPU or GPU: the same arguments, but
    a GPU kernel reads lane_in as (B, rows)) on (B, N, n) ``increments``, B padded to a multiple
    of ``width``; ``Metrics`` with (B,) fields."""
    n, P = st.n, st.P
    dtype = problem.stiffness.dtype
    w, w_in = lanes.lane_waypoints(problem, increments, width)  # (B, P, n), (padded, P, n)
    size, batch = w.shape[0], w_in.shape[:1]

    def full(x):
        return jnp.broadcast_to(jnp.asarray(x, dtype), batch)

    wl = [[w_in[:, r, j] for j in range(n)] for r in range(P)]
    static = [problem.target_deflection[j] for j in range(n)]
    start = [problem.start_deflection[j] for j in range(n)]
    carry0 = lanes._initial_carry(st, wl, start, full)
    carry_in = lanes.stack_lane_rows([full(x) for x in jax.tree_util.tree_leaves(carry0)],
                                     gpu)  # (C, B)
    lane_rows = [x for row in wl for x in row]
    if tip:
        lane_rows += [full(x) for x in lanes._tip_star(st, wl, static)]
    lane_in = jnp.stack(lane_rows, axis=-1 if gpu else 0)  # (P·n [+ 3], B), gpu (B, ·)
    params = jnp.concatenate([problem.stiffness, problem.damping,
                              problem.target_deflection]).astype(dtype)
    basis = jnp.stack([problem.basis_pos, problem.basis_vel, problem.basis_acc], axis=1)
    basis = basis.reshape(st.n_total, prog.n_basis).astype(dtype)
    steps = jnp.asarray([st.n_motion], jnp.int32)
    out = jax.ffi.ffi_call(target, jax.ShapeDtypeStruct(carry_in.shape, dtype),
                           vmap_method="sequential")(
        carry_in, lane_in, params, basis, steps)[:, :size]
    carry = jax.tree_util.tree_unflatten(prog.tree, list(out))
    _, at_t, torque_max, tip_max, res_max = carry
    return lanes._metrics(problem, w, jnp.stack(at_t[0], axis=-1), jnp.stack(at_t[1], axis=-1),
                          torque_max, tip_max, res_max)
