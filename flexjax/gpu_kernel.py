"""The lane-major simulation compiled for an NVIDIA GPU by LLVM (``simulation.kernel = "llvm"``
where JAX runs on CUDA): one simulation per GPU thread, its whole horizon in one kernel launch.

Why: the vmapped scan launches several XLA kernels per time step, so at experiment A's 1,600
steps a swarm's evaluation costs thousands of launches and global-memory round trips whatever
the swarm's size (issue 5: 40 s for experiment A on an H100 against a 1-s target, and per
iteration time that is flat in the swarm only because launches, not arithmetic, dominate).
Here the CPU kernel's lane program (:mod:`flexjax.cpu_kernel`: :func:`flexjax.lanes._step`
traced to a jaxpr of scalar operations, written out as LLVM IR one instruction per operation)
is compiled by LLVM's NVPTX back end instead of the host's: each thread carries its lane's state
in registers through a loop over the steps, reading only the waypoint basis (the same row for
every thread of a step: a broadcast from cache) and writing its final carry once. XLA calls it
as a typed-FFI custom call on the computation's CUDA stream, so it runs under ``jit`` and inside
the CP-PSO program like the scan.

The arithmetic is the jaxpr's, operation for operation, without fast-math flags; sin and cos are
libdevice's ``__nv_sin`` and ``__nv_cos`` (what XLA's GPU back end calls), linked into the module
from the CUDA toolkit's ``libdevice.10.bc`` (:func:`libdevice_path`). LLVM's NVPTX back end may
contract a multiply and an add into an FMA (PTX's default, as XLA's GPU code does), so a lane
agrees with the scan on the same GPU to rounding, not bit for bit.

Needs llvmlite with the NVPTX target (its wheels have it), libdevice, and the CUDA driver
(``libcuda.so.1``); no CUDA runtime or compiler beyond those. The driver JIT-compiles the PTX for
the card at the first call of each process (the CPU side builds the PTX once per setting).
"""

from __future__ import annotations

import ctypes
import functools
import glob
import hashlib
import os
import threading

import jax
import numpy as np

from flexjax import cpu_kernel, lanes, rollout

#: Threads per block (``FLEXJAX_GPU_BLOCK`` overrides): the kernel uses many registers per
#: thread, so small blocks let the scheduler fill every multiprocessor at small batches.
BLOCK = 64
#: PTX ISA of the emitted code: 7.8 is the oldest with sm_90 (H100, H200); CUDA 11.8 drivers on.
PTX_FEATURES = "+ptx78"

#: The NVPTX back end's optimisation level (``FLEXJAX_GPU_OPT`` overrides): 0, its fast
#: instruction selection, which keeps the IR's order of operations. At -O2 its scheduler
#: interleaves the step's operations so that more values are live at once, and ptxas, already
#: at 255 registers a thread, spills them: for experiment A's program for sm_90, the SASS of
#: the float64 kernel had 1,589 spill loads and 1,042 spill stores (LDL, STL) among 10,960
#: instructions at -O2, 375 and 319 among 9,360 at 0; float32: 545 and 387 among 8,576, 45 and 45
#: among 8,472 (with the inputs loaded where used: cpu_kernel._ir; measured by
#: benchmarks/bench_gpu_kernel_static.py with ptxas and cuobjdump of CUDA 13: counts of the
#: code, not timings; the GPU speed of either is not measured yet). The IR itself goes through
#: LLVM's -O2 pipeline.
CODEGEN_OPT = 0

_LOCK = threading.Lock()


def block_size() -> int:
    env = os.environ.get("FLEXJAX_GPU_BLOCK")
    return max(1, int(env)) if env else BLOCK


def max_registers() -> int:
    """Registers per thread the driver's JIT may use (``FLEXJAX_GPU_MAXREG``; 0: its choice,
    up to 255). Fewer let more threads share a multiprocessor, at the cost of spills."""
    return max(0, int(os.environ.get("FLEXJAX_GPU_MAXREG", "0")))


def _toolkit_roots() -> list[str]:
    """Folders a CUDA toolkit's files may lie under, in order: ``CUDA_HOME``, ``CUDA_PATH``,
    /usr/local/cuda*, then the nvidia-cuda-nvcc wheel's and Triton's copies in site-packages."""
    import site

    roots = [os.environ.get("CUDA_HOME"), os.environ.get("CUDA_PATH"), "/usr/local/cuda",
             *sorted(glob.glob("/usr/local/cuda-*"), reverse=True)]
    for sp in [*site.getsitepackages(), site.getusersitepackages()]:
        roots += [os.path.join(sp, "nvidia", "cuda_nvcc"),
                  *sorted(glob.glob(os.path.join(sp, "nvidia", "cu1*"))),
                  os.path.join(sp, "triton", "backends", "nvidia")]
    return [r for r in roots if r]


def libdevice_path() -> str:
    """The CUDA toolkit's libdevice bitcode: ``FLEXJAX_LIBDEVICE``, else the first found under
    :func:`_toolkit_roots`. Raises FileNotFoundError saying how to provide one."""
    env = os.environ.get("FLEXJAX_LIBDEVICE")
    if env:
        if not os.path.isfile(env):
            raise FileNotFoundError(f"FLEXJAX_LIBDEVICE={env}: no such file")
        return env
    for root in _toolkit_roots():
        for rel in (("nvvm", "libdevice"), ("lib",)):  # a toolkit's, Triton's
            found = sorted(glob.glob(os.path.join(root, *rel, "libdevice*.bc")))
            if found:
                return found[-1]
    raise FileNotFoundError("libdevice.10.bc not found (set FLEXJAX_LIBDEVICE, or install the "
                            "CUDA toolkit or the nvidia-cuda-nvcc wheel)")


def cuda_tool(name: str) -> str | None:
    """A CUDA command-line tool (``ptxas``, ``cuobjdump``): ``FLEXJAX_<NAME>``, else ``PATH``,
    else ``bin/`` under :func:`_toolkit_roots`; None where there is none."""
    import shutil

    path = os.environ.get(f"FLEXJAX_{name.upper()}") or shutil.which(name)
    if path:
        return path
    for root in _toolkit_roots():
        candidate = os.path.join(root, "bin", name)
        if os.path.isfile(candidate):
            return candidate
    return None


def _math(dtype) -> dict[str, str]:
    f = "f" if np.dtype(dtype) == np.float32 else ""
    return {"sin": f"__nv_sin{f}", "cos": f"__nv_cos{f}"}


def ir(prog, dtype) -> str:
    """The CUDA kernel's LLVM IR (:func:`flexjax.cpu_kernel._ir` with ``gpu``)."""
    return cpu_kernel._ir(prog, 1, _math(dtype), gpu=True)


def codegen_opt() -> int:
    env = os.environ.get("FLEXJAX_GPU_OPT")
    return min(3, max(0, int(env))) if env else CODEGEN_OPT


@functools.cache
def compile_ptx(ir_text: str, arch: str = "sm_90", codegen_opt: int = CODEGEN_OPT) -> str:
    """PTX of ``ir_text`` for ``arch`` (``sm_XY``): libdevice linked in and internalised (only
    what the kernel calls stays), NVVM's reflection of ``__CUDA_FTZ`` answered 0 (no flush of
    subnormals), LLVM's -O2 IR pipeline, then the NVPTX back end at ``codegen_opt``
    (:data:`CODEGEN_OPT`; it contracts multiplies and adds into FMAs at any level). Memoised
    per process."""
    import llvmlite.binding as llvm

    with _LOCK:
        try:
            llvm.initialize_all_targets()
            llvm.initialize_all_asmprinters()
        except RuntimeError:  # llvmlite >= 0.45 initialises them itself
            pass
        target = llvm.Target.from_triple("nvptx64-nvidia-cuda")
        machine = target.create_target_machine(cpu=arch, features=PTX_FEATURES, opt=codegen_opt)
        text = ir_text + ("\n!llvm.module.flags = !{!90}\n"
                          '!90 = !{i32 4, !"nvvm-reflect-ftz", i32 0}\n')
        module = llvm.parse_assembly(text)
        module.triple = "nvptx64-nvidia-cuda"
        module.data_layout = str(machine.target_data)
        if "@__nv_" in ir_text:
            with open(libdevice_path(), "rb") as f:
                lib = llvm.parse_bitcode(f.read())
            lib.triple = module.triple
            lib.data_layout = module.data_layout
            module.link_in(lib)
            for fn in module.functions:
                if not fn.is_declaration and fn.name != "kernel":
                    fn.linkage = "internal"
        module.verify()
        builder = llvm.create_pass_builder(
            machine, llvm.create_pipeline_tuning_options(speed_level=2))
        builder.getModulePassManager().run(module, builder)
        return machine.emit_assembly(module)


def ptxas_report(ptx: str, arch: str = "sm_90") -> dict | None:
    """Registers, spill stores/loads and stack bytes per thread of ``ptx``'s ``kernel`` from
    ``ptxas -v`` (:func:`cuda_tool`), or None without ptxas.
    Raises RuntimeError with ptxas's message when the PTX does not assemble."""
    import re
    import subprocess
    import tempfile

    exe = cuda_tool("ptxas")
    if exe is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        src = os.path.join(tmp, "kernel.ptx")
        with open(src, "w") as f:
            f.write(ptx)
        done = subprocess.run([exe, "-v", f"-arch={arch}", src, "-o",
                               os.path.join(tmp, "kernel.cubin")],
                              capture_output=True, text=True)
    log = done.stdout + done.stderr
    if done.returncode != 0:
        raise RuntimeError(f"ptxas: {log.strip()}")

    def grab(pattern):
        m = re.search(pattern, log)
        return int(m.group(1)) if m else 0

    return {"registers": grab(r"Used (\d+) registers"),
            "spill_stores_bytes": grab(r"(\d+) bytes spill stores"),
            "spill_loads_bytes": grab(r"(\d+) bytes spill loads"),
            "stack_bytes": grab(r"(\d+) bytes stack frame"), "log": log.strip()}


# ----------------------------------------------------------------------------------------------
# The CUDA driver, through ctypes: loading the PTX and launching the kernel on XLA's stream.


class _Driver:
    """The few CUDA driver calls the kernel needs (``libcuda.so.1``, loaded on first use)."""

    def __init__(self):
        self.lib = ctypes.CDLL("libcuda.so.1")
        for name in ("cuInit", "cuStreamGetCtx", "cuCtxPushCurrent_v2", "cuCtxPopCurrent_v2",
                     "cuModuleLoadDataEx", "cuModuleGetFunction", "cuLaunchKernel",
                     "cuGetErrorString"):
            setattr(self, name, getattr(self.lib, name))
        self.check(self.cuInit(0), "cuInit")

    def check(self, code: int, what: str) -> None:
        if code:
            text = ctypes.c_char_p()
            self.cuGetErrorString(code, ctypes.byref(text))
            raise RuntimeError(f"{what}: CUDA error {code} "
                               f"({(text.value or b'?').decode()})")


@functools.cache
def _driver() -> _Driver:
    return _Driver()


class _Loaded:
    """``kernel`` of one PTX, loaded once per CUDA context (the driver JIT-compiles it then)."""

    def __init__(self, ptx: str):
        self.ptx = ptx.encode() + b"\0"
        self.functions: dict[tuple[int, int], ctypes.c_void_p] = {}
        self.lock = threading.Lock()

    def function(self, drv: _Driver, ctx: int) -> ctypes.c_void_p:
        maxreg = max_registers()
        with self.lock:
            fn = self.functions.get((ctx, maxreg))
            if fn is None:
                module, fn = ctypes.c_void_p(), ctypes.c_void_p()
                log = ctypes.create_string_buffer(1 << 14)
                # CU_JIT_ERROR_LOG_BUFFER (5) and its size (6), so a failed JIT says why;
                # CU_JIT_MAX_REGISTERS (0) where set.
                keys = [5, 6] + ([0] if maxreg else [])
                values = [ctypes.cast(log, ctypes.c_void_p).value, len(log)] + (
                    [maxreg] if maxreg else [])
                opts = (ctypes.c_int * len(keys))(*keys)
                vals = (ctypes.c_void_p * len(values))(*values)
                code = drv.cuModuleLoadDataEx(ctypes.byref(module), self.ptx, len(keys), opts,
                                              vals)
                if code:
                    drv.check(code, f"cuModuleLoadDataEx ({log.value.decode(errors='replace')})")
                drv.check(drv.cuModuleGetFunction(ctypes.byref(fn), module, b"kernel"),
                          "cuModuleGetFunction")
                self.functions[ctx, maxreg] = fn
            return fn


class _StreamArgs(ctypes.Structure):  # XLA_FFI_Stream_Get_Args
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("ctx", ctypes.c_void_p), ("stream", ctypes.c_void_p)]


class _GpuApi(ctypes.Structure):  # XLA_FFI_Api up to XLA_FFI_Stream_Get
    _fields_ = [("struct_size", ctypes.c_size_t), ("extension_start", ctypes.c_void_p),
                ("api_version", cpu_kernel._ApiVersion), ("internal_api", ctypes.c_void_p),
                ("error_create", ctypes.c_void_p), ("error_get_message", ctypes.c_void_p),
                ("error_destroy", ctypes.c_void_p), ("handler_register", ctypes.c_void_p),
                ("stream_get", ctypes.c_void_p)]


_STREAM_GET = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.POINTER(_StreamArgs))


def _launch(loaded: _Loaded, stream: int, nb: int, n_total: int, ptrs, out) -> None:
    """Enqueues ``kernel`` on ``stream`` for ``nb`` lanes: ``ptrs`` = device addresses of
    carry_in, lane_in, params, basis, steps; ``out`` the result's."""
    drv = _driver()
    ctx = ctypes.c_void_p()
    drv.check(drv.cuStreamGetCtx(ctypes.c_void_p(stream), ctypes.byref(ctx)), "cuStreamGetCtx")
    drv.check(drv.cuCtxPushCurrent_v2(ctx), "cuCtxPushCurrent")
    try:
        fn = loaded.function(drv, ctx.value)
        values = [ctypes.c_int64(nb), *[ctypes.c_void_p(p) for p in ptrs],
                  ctypes.c_int64(n_total), ctypes.c_void_p(out)]
        params = (ctypes.c_void_p * len(values))(
            *[ctypes.cast(ctypes.byref(v), ctypes.c_void_p) for v in values])
        block = block_size()
        grid = max(1, -(-nb // block))
        drv.check(drv.cuLaunchKernel(fn, grid, 1, 1, block, 1, 1, 0, ctypes.c_void_p(stream),
                                     params, None), "cuLaunchKernel")
    finally:
        drv.cuCtxPopCurrent_v2(ctypes.byref(ctypes.c_void_p()))


def _handler(loaded: _Loaded):
    """The FFI handler: args carry_in (C, B), lane_in (B, ·), params, basis (n_total, ·), steps
    (1,) int32; ret (C, B). XLA's stream comes from the frame (``XLA_FFI_Stream_Get``)."""

    def execute(frame, args, out):
        carry_in, lane_in, params, basis, steps = args
        api = ctypes.cast(frame.api, ctypes.POINTER(_GpuApi)).contents
        sargs = _StreamArgs(ctypes.sizeof(_StreamArgs), None, frame.ctx, None)
        failed = _STREAM_GET(api.stream_get)(ctypes.byref(sargs))
        if failed:
            return failed
        _launch(loaded, sargs.stream, int(carry_in.dims[1]), int(basis.dims[0]),
                [carry_in.data, lane_in.data, params.data, basis.data, steps.data], out.data)
        return None

    return cpu_kernel._ffi_handler(execute, "gpu")


def _target(ir_text: str, arch: str) -> str:
    """The FFI target (platform CUDA) running ``ir_text``'s kernel, registered once per process
    under the IR's hash, the architecture and the back end's level."""
    level = codegen_opt()
    name = (f"flexjax_gpu_kernel_{hashlib.sha256(ir_text.encode()).hexdigest()[:32]}_{arch}"
            f"_o{level}")
    return cpu_kernel.register_target(
        name, "CUDA", lambda: _handler(_Loaded(compile_ptx(ir_text, arch, level))))


def device_arch(device=None) -> str:
    """``sm_XY`` of a CUDA device (default: JAX's first), ``FLEXJAX_GPU_ARCH`` overriding."""
    env = os.environ.get("FLEXJAX_GPU_ARCH")
    if env:
        return env
    device = device or jax.devices()[0]
    cc = getattr(device, "compute_capability", None)
    if not cc:
        raise ValueError(f"{device}: not a CUDA device")
    return "sm_" + str(cc).replace(".", "")


def _compiled_program(st: lanes._Setup, problem: rollout.Problem, dtype, arch: str):
    """:func:`flexjax.cpu_kernel.compiled_program` of this kernel for ``arch``."""
    return cpu_kernel.compiled_program(st, problem, dtype, ("gpu", arch, codegen_opt()),
                                       lambda prog: _target(ir(prog, dtype), arch))


def supports(problem: rollout.Problem, tip: bool = False) -> bool:
    """Whether this kernel can run ``problem`` here: JAX on CUDA, the chain dynamics with a
    concrete model, a lane program of primitives it has instructions for, and the PTX built
    (memoised, so a later :func:`simulate_batch_gpu` reuses it)."""
    if jax.default_backend() != "gpu" or not lanes.model_is_concrete(problem):
        return False
    st = lanes._Setup(problem, tip, loop=False, layout="lanes")
    try:
        _compiled_program(st, problem, problem.stiffness.dtype, device_arch())
    except (NotImplementedError, FileNotFoundError, ImportError, ValueError):
        return False
    return True


def simulate_batch_gpu(problem: rollout.Problem, increments: jax.Array, tip: bool = True):
    """``jax.vmap(lambda x: simulate(problem, x, tip=tip))(increments)`` on a CUDA GPU through
    the NVPTX-compiled lane program, one simulation per thread (an XLA FFI custom call).

    Args:
      problem: a ``Problem`` with the ``chain`` backend and a concrete robot model; K, D,
        deflections and basis may be traced.
      increments: (B, N, n) waypoint increments [rad].
      tip: compute the tip amplitude over the settle window (static).

    Returns:
      ``Metrics`` with (B,) fields.
    """
    if not lanes.model_is_concrete(problem):
        raise ValueError("the gpu kernel needs the chain backend and a concrete robot model "
                         "(not a jit argument nor batched over problems)")
    st = lanes._Setup(problem, tip, loop=False, layout="lanes")
    dtype = problem.stiffness.dtype
    prog, target = _compiled_program(st, problem, dtype, device_arch())
    return cpu_kernel.run_program(problem, increments, tip, st, prog, target, 1, gpu=True)
