"""The NVPTX-compiled lane program (``flexjax.gpu_kernel``), on a machine without a GPU.

What can be checked here: the kernel's step is the CPU kernel's IR text (whose arithmetic
tests/test_cpu_kernel.py compares with the vmapped scan), the PTX builds with libdevice and
assembles for Hopper (``ptxas``, from the CUDA toolkit or the nvidia-cuda-nvcc wheel of the test
extra), the FFI handler hands XLA's buffers to the launch in the right order and the kernel's
own frame (thread → lane, bounds, in-kernel arrival step) is right (the launch replaced by the
kernel's IR compiled for the host, called once per thread, on the same buffers), and CP-PSO
picks this kernel for ``simulation.kernel = "llvm"`` where JAX runs on a GPU. The launch on a
real GPU is measured by ``benchmarks/bench_gpu_peers.py`` (``--pallas-blocks llvm:64``), which
also compares it with the scan there.
"""

from __future__ import annotations

import ctypes
import re

import jax
import numpy as np
import pytest
from test_lanes import _assert_same, _increments
from test_lanes import _problem as _lanes_problem

import flexjax as fj
from flexjax import cpu_kernel as ck
from flexjax import gpu_kernel as gk
from flexjax import lanes


def _program(integrator="gl3", dtype=np.float64, tip=True):
    import jax.numpy as jnp

    p = _lanes_problem(integrator, dtype=jnp.float32 if dtype == np.float32 else jnp.float64)
    st = lanes._Setup(p, tip, loop=False, layout="lanes")
    return p, st, ck._Program(st, p.stiffness.dtype)


def _section(text, start, end):
    return text[text.index(f"\n{start}:\n"):text.index(f"\n{end}:\n")]


def test_gpu_step_is_the_cpu_kernels_step():
    """The step loop's arithmetic is the same text in both kernels, in the same order; only the
    frame around it (which lane, where n_motion comes from) and where inputs are loaded
    differ."""
    p, st, prog = _program()
    gpu = gk.ir(prog, p.stiffness.dtype)
    cpu = ck._ir(prog, 1, gk._math(p.stiffness.dtype))
    def arithmetic(text):  # the step's operations in order (the GPU loads inputs where used)
        return [line for line in text.splitlines()
                if line.strip() and not re.search(r"= (load|getelementptr|call ptr asm)|%xo", line)]

    for start, end in (("step_check", "step_body"), ("step_body", "lane_end")):
        assert arithmetic(_section(gpu, start, end)) == arithmetic(_section(cpu, start, end))
    assert "@llvm.nvvm.read.ptx.sreg.tid.x" in gpu and '!"kernel"' in gpu
    assert "@__nv_sin" in gpu and "@llvm.sin" not in gpu
    with pytest.raises(ValueError, match="width 1"):
        ck._ir(prog, 4, gpu=True)


@pytest.mark.parametrize("integrator, dtype", [("gl2", np.float32), ("gl3", np.float64)])
def test_ptx_builds_with_libdevice_and_assembles_for_hopper(integrator, dtype):
    p, st, prog = _program(integrator, dtype)
    ptx = gk.compile_ptx(gk.ir(prog, dtype), "sm_90")
    assert ".visible .entry kernel(" in ptx and ".target sm_90" in ptx
    assert ".extern" not in ptx and "__nvvm_reflect" not in ptx  # libdevice linked, resolved
    assert "sin.approx" not in ptx and "cos.approx" not in ptx  # libdevice, not fast math
    report = gk.ptxas_report(ptx, "sm_90")
    if report is None:
        pytest.skip("no ptxas here (the test extra's nvidia-cuda-nvcc-cu12 provides one)")
    assert 0 < report["registers"] <= 255


def test_ptxas_failure_and_missing_libdevice_are_clear_errors(monkeypatch, tmp_path):
    if gk.ptxas_report(".version 7.8\n.target sm_90\n.address_size 64\n", "sm_90") is None:
        pytest.skip("no ptxas here")
    with pytest.raises(RuntimeError, match="ptxas"):
        gk.ptxas_report(".version 7.8\n.target sm_90\n.address_size 64\nnot ptx\n", "sm_90")
    monkeypatch.setenv("FLEXJAX_LIBDEVICE", str(tmp_path / "missing.bc"))
    with pytest.raises(FileNotFoundError, match="FLEXJAX_LIBDEVICE"):
        gk.libdevice_path()


def test_off_a_gpu_the_kernel_is_not_offered():
    p, _, _ = _program()
    assert not gk.supports(p)
    with pytest.raises(ValueError, match="not a CUDA device"):
        gk.device_arch(jax.devices("cpu")[0])


_SREG = ("tid", "ctaid", "ntid")


def _gpu_kernel_on_the_cpu(prog, dtype):
    """The CUDA kernel's IR compiled for the host instead: the thread-index registers read from
    globals set before each call, libdevice's sin and cos replaced by LLVM's. Returns
    ``run(block, nb, *args)``, which calls the kernel once per thread of every block of the
    grid a launch of ``nb`` lanes has, so the kernel's own frame (which lane a thread takes,
    the bounds check, the arrival step read from ``steps``, where it stores) runs as on a GPU."""
    text = gk.ir(prog, dtype)
    # the PTX move that hides the base pointers from LLVM's loop hoisting: a plain copy here
    text = re.sub(r'call ptr asm sideeffect "mov.b64 \$0, \$1;", "=l,l"\(ptr (%[\w.]+)\)',
                  r"getelementptr i8, ptr \1, i64 0", text)
    sfx = "f32" if dtype == np.float32 else "f64"
    for name in ("sin", "cos"):
        text = text.replace(f"@{gk._math(dtype)[name]}(", f"@llvm.{name}.{sfx}(")
    defs = []
    for reg in _SREG:
        text = text.replace(f"declare i32 @llvm.nvvm.read.ptx.sreg.{reg}.x()", "")
        text = text.replace(f"@llvm.nvvm.read.ptx.sreg.{reg}.x()", f"@sreg_{reg}()")
        defs += [f"@g_{reg} = global i32 0",
                 f"define i32 @sreg_{reg}() {{\n  %v = load i32, ptr @g_{reg}\n  ret i32 %v\n}}"]
    engine = ck.compile_ir("\n".join(defs) + "\n" + text)
    kernel = ctypes.CFUNCTYPE(None, ctypes.c_int64, *[ctypes.c_void_p] * 5, ctypes.c_int64,
                              ctypes.c_void_p)(engine.get_function_address("kernel"))
    regs = {r: ctypes.c_int32.from_address(engine.get_global_value_address(f"g_{r}"))
            for r in _SREG}

    def run(block, nb, *args):
        regs["ntid"].value = block
        for b in range(-(-nb // block)):
            regs["ctaid"].value = b
            for t in range(block):
                regs["tid"].value = t
                kernel(nb, *args)

    run.engine = engine  # keeps the code alive
    return run


def test_handler_passes_xlas_buffers_in_order(monkeypatch):
    """The CUDA handler registered for the CPU platform, its stream query and launch replaced:
    the launch runs the GPU kernel's own IR (compiled for the host: _gpu_kernel_on_the_cpu) on
    the very buffers the handler was given (host memory here), 3 lanes in blocks of 2 threads,
    so the result equals the scan's only if every pointer, the lane count, the step count and
    the arrival step (read from ``steps``) reach the launch in order and each thread runs and
    stores its own lane (the fourth thread none)."""
    p, st, prog = _program("gl2")
    seen = {}

    def fake_stream_get(_address):
        def get(args_ptr):
            args_ptr._obj.stream = 1234
            return None
        return get

    gpu = _gpu_kernel_on_the_cpu(prog, np.float64)

    def fake_launch(loaded, stream, nb, n_total, ptrs, out):
        seen.update(stream=stream, nb=nb, ptx=loaded.ptx[:7])
        gpu(2, nb, *ptrs, n_total, out)

    monkeypatch.setattr(gk, "_STREAM_GET", fake_stream_get)
    monkeypatch.setattr(gk, "_launch", fake_launch)
    name = ck.register_target("flexjax_test_gpu_handler_on_cpu", "cpu",
                              lambda: gk._handler(gk._Loaded("// ptx")))
    x = _increments(p, 3)
    out = jax.jit(lambda v: ck.run_program(p, v, True, st, prog, name, 1, gpu=True))(x)
    ref = jax.jit(jax.vmap(lambda v: fj.simulate(p, v)))(x)
    _assert_same(ref, out)
    assert seen == {"stream": 1234, "nb": 3, "ptx": b"// ptx\0"}


def test_cp_pso_on_a_gpu_backend_calls_the_gpu_kernel(monkeypatch):
    """``simulation.kernel = "llvm"`` where JAX runs on a GPU: the swarm's fitness goes through
    ``gpu_kernel.simulate_batch_gpu`` (replaced here by the CPU kernel, which it equals); a GPU
    that is not a CUDA device is a config error naming the field."""
    from flexjax import experiments
    from flexjax.errors import ConfigError
    from flexjax.io.config import load_config, with_overrides

    calls = []

    def fake_gpu(prob, inc, tip=True):
        calls.append(inc.shape)
        return ck.simulate_batch_cpu(prob, inc, tip=tip)

    setup = experiments.make_setup(with_overrides(load_config("quick_a"),
                                                  {"simulation.kernel": "llvm"}))
    monkeypatch.setattr(gk, "simulate_batch_gpu", fake_gpu)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    with pytest.raises(ConfigError, match="simulation.kernel.*NVIDIA"):  # JAX's CPU device
        experiments.make_optimisation(setup)
    monkeypatch.setattr(gk, "device_arch", lambda device=None: "sm_90")
    opt = experiments.make_optimisation(setup)
    monkeypatch.undo()
    x = np.zeros((4, opt.problem.n_waypoints * opt.problem.n_joints))
    f = np.asarray(jax.jit(opt.fitness)(x))
    assert calls and calls[0][0] == 4 and np.all(np.isfinite(f))
