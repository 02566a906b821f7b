"""The LLVM-compiled lane program (``flexjax.cpu_kernel``) against the vmapped reference.

``rollout.simulate`` is tested against SciPy Radau and MuJoCo C (tests/test_reference.py); the
generated IR runs the lane program's operations one for one, so it must give the same
numbers to round-off, with and without the tip, in float32, for diverging lanes, under ``jit``
and ``vmap``, and inside CP-PSO.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_lanes import (  # the same checks as the Pallas kernel's
    ROUNDOFF,
    _assert_same,
    _fitness_and_runs,
    _increments,
)
from test_lanes import _problem as _lanes_problem

import flexjax as fj
from flexjax import cpu_kernel as ck


def _problem(integrator="gl3", **kw):
    return _lanes_problem(integrator, **kw)


@pytest.mark.parametrize("integrator", ["gl2", "gl3"])
def test_cpu_kernel_equals_vmapped_simulate(integrator):
    p = _problem(integrator)
    x = _increments(p, 5)
    ref = jax.jit(jax.vmap(lambda v: fj.simulate(p, v)))(x)
    for width in (1, 2, 4):  # 5 lanes: padded to whole vectors, the copies dropped
        out = jax.jit(lambda v, wd=width: ck.simulate_batch_cpu(p, v, width=wd))(x)
        _assert_same(ref, out)
    assert np.all(ref.ok) and np.all(np.asarray(ref.tip_amplitude) > 0)
    with pytest.raises(ValueError, match="power of two"):
        ck.simulate_batch_cpu(p, x, width=3)


def test_cpu_kernel_without_tip_other_horizon_and_refusing_a_traced_model():
    """Without the tip; a longer settle window reuses the compiled source (the step counts are
    inputs); a problem passed as a jit argument (its model traced) is refused."""
    p = _problem()
    x = _increments(p, 4)
    ref = jax.jit(jax.vmap(lambda v: fj.simulate(p, v, tip=False)))(x)
    out = jax.jit(lambda v: fj.simulate_batch_cpu(p, v, tip=False))(x)  # the public name
    _assert_same(ref, out)
    assert np.all(np.asarray(out.tip_amplitude) == 0)
    compiled = len(ck._COMPILED)
    longer = _problem(settle=0.2)
    assert longer.step == p.step and longer.n_steps == p.n_steps
    ref = jax.jit(jax.vmap(lambda v: fj.simulate(longer, v, tip=False)))(x)
    _assert_same(ref, jax.jit(lambda v: ck.simulate_batch_cpu(longer, v, tip=False))(x))
    assert len(ck._COMPILED) == compiled
    with pytest.raises(ValueError, match="concrete robot model"):
        jax.jit(lambda q, v: ck.simulate_batch_cpu(q, v))(p, x)


def test_vector_sin_cos_and_their_fallback_agree(monkeypatch):
    """sin and cos of a lane vector through glibc's libmvec where the host has it, else (and
    with FLEXJAX_CPU_LIBMVEC=0) LLVM's scalarised intrinsics: the two kernels agree to
    round-off, and the IR calls what vector_math names."""
    p = _problem()
    x = _increments(p, 4)
    st = ck.lanes._Setup(p, True)
    prog = ck._Program(st, jnp.float64)
    math = ck.vector_math(4, jnp.float64)
    ir = ck._ir(prog, 4, math)
    for fn in ("sin", "cos"):
        assert (f"@{math[fn]}(" in ir) if math else (f"@llvm.{fn}.v4f64(" in ir)
    if math:
        assert "@llvm.sin." not in ir and "@llvm.cos." not in ir
    vec = jax.jit(lambda v: ck.simulate_batch_cpu(p, v, width=4))(x)
    monkeypatch.setenv("FLEXJAX_CPU_LIBMVEC", "0")
    assert ck.vector_math(4, jnp.float64) == {}
    scalar = jax.jit(lambda v: ck.simulate_batch_cpu(p, v, width=4))(x)
    _assert_same(scalar, vec)
    assert ck.vector_math(3, jnp.float64) == {}  # no such vector function: the intrinsics


def test_auto_kernel_falls_back_to_the_scan_where_a_primitive_has_no_instruction(monkeypatch):
    """simulation.kernel = "auto" picks the CPU kernel only where it can compile the lane
    program: a primitive it has no instruction for makes it the scan, not an error."""
    from flexjax import experiments

    p = _problem()
    assert experiments.resolve_kernel("auto", p) == "llvm"
    assert experiments.resolve_kernel("scan", p) == "scan"
    monkeypatch.setattr(ck, "_PROGRAMS", {})
    monkeypatch.setattr(ck, "_BINARY", {k: v for k, v in ck._BINARY.items() if k != "div"})
    with pytest.raises(NotImplementedError, match="'div'"):
        ck.simulate_batch_cpu(p, _increments(p, 4))
    assert not ck.supports(p)
    assert experiments.resolve_kernel("auto", p) == "scan"


def test_auto_kernel_on_a_gpu_is_the_pallas_stages_kernel(monkeypatch):
    """On a GPU, "auto" is the Pallas kernel's stages layout where the problem has the chain
    dynamics and a concrete model (experiments.resolve_kernel), else the scan; the CPU kernel is
    never picked off the CPU, and a kernel named is kept."""
    import dataclasses

    from flexjax import experiments

    p = _problem()
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert experiments.resolve_kernel("auto", p) == "pallas-stages"
    assert experiments.resolve_kernel("scan", p) == "scan"
    assert experiments.resolve_kernel("llvm", p) == "llvm"
    seen = []  # the model a jit argument: the kernel cannot fold it into its code

    def traced(q):
        seen.append(experiments.resolve_kernel("auto", q))
        return q.stiffness

    jax.jit(traced)(p)
    assert seen == ["scan"]
    mjx = dataclasses.replace(p, dynamics=fj.make_dynamics(fj.load_robot("lbr4", joints=(
        "joint1", "joint2")), "mjx", p.stiffness.dtype))
    assert experiments.resolve_kernel("auto", mjx) == "scan"


def test_llvm_kernel_by_name_off_cpu_and_cuda_is_a_config_error(monkeypatch):
    """The kernel's FFI targets are registered for the CPU and CUDA only: asking for it by name
    where JAX runs elsewhere names the field and what to use instead, before anything
    compiles."""
    from flexjax import experiments
    from flexjax.errors import ConfigError
    from flexjax.io.config import load_config, with_overrides

    setup = experiments.make_setup(with_overrides(load_config("quick_a"),
                                                  {"simulation.kernel": "llvm"}))
    monkeypatch.setattr(jax, "default_backend", lambda: "tpu")
    with pytest.raises(ConfigError, match="simulation.kernel.*'llvm' runs where JAX runs on"):
        experiments.make_optimisation(setup)


def test_cpu_kernel_in_float32():
    p32 = _problem(dtype=jnp.float32)
    p64 = _problem()
    x = _increments(p64, 4)
    ref = jax.jit(jax.vmap(lambda v: fj.simulate(p64, v)))(x)
    out = jax.jit(lambda v: ck.simulate_batch_cpu(p32, v))(x.astype(jnp.float32))
    assert out.residual_vibration_energy.dtype == jnp.float32
    np.testing.assert_allclose(out.residual_elastic_energy, ref.residual_elastic_energy,
                               rtol=1e-3)
    assert np.all(out.ok)
    for width in (1, 8):
        ir = ck._ir(ck._Program(ck.lanes._Setup(p32, True), jnp.float32), width)
        assert "double" not in ir  # no float64 promotion anywhere


def test_cpu_kernel_reports_divergence_as_not_ok():
    """A step far too large for a fast move: every lane's Newton residual is over the
    tolerance, as in simulate; a NaN increment spoils its own lane only (NaN propagates through
    the kernel's maxima)."""
    fast = _problem("gl2", dt=0.05, move_deg=(60.0, 60.0), duration=0.3, newton=1)
    x = _increments(fast, 4)
    ref = jax.jit(jax.vmap(lambda v: fj.simulate(fast, v)))(x)
    out = jax.jit(lambda v: ck.simulate_batch_cpu(fast, v))(x)
    assert not np.any(ref.ok)
    np.testing.assert_array_equal(out.ok, ref.ok)
    np.testing.assert_allclose(out.newton_residual, ref.newton_residual, rtol=1e-9)
    p = _problem("gl2")
    x = _increments(p, 4).at[1, 0, 0].set(jnp.nan)
    out = jax.jit(lambda v: ck.simulate_batch_cpu(p, v))(x)
    assert not bool(out.ok[1]) and bool(np.all(np.asarray(out.ok)[[0, 2, 3]]))
    assert np.isnan(float(out.newton_residual[1]))


def test_cpu_kernel_threads_and_vmap_give_the_same_lanes(monkeypatch):
    """The lanes split over 1 or 3 threads (in whole vectors), and the kernel under ``vmap``
    (``run_pso`` vmaps the fitness over seeds), give the reference's numbers."""
    p = _problem()
    x = jnp.stack([_increments(p, 5), _increments(p, 5, 0.01, seed=1)])
    ref = jax.jit(jax.vmap(jax.vmap(lambda v: fj.simulate(p, v))))(x)
    for n_threads in ("1", "3"):
        monkeypatch.setenv("FLEXJAX_CPU_THREADS", n_threads)
        for width in (1, 2):
            out = jax.jit(jax.vmap(lambda v, wd=width: ck.simulate_batch_cpu(p, v, width=wd)))(x)
            _assert_same(ref, out)


def test_compiled_once_per_ir_and_unknown_primitives_refused():
    p = _problem()
    prog = ck._Program(ck.lanes._Setup(p, False), jnp.float64)
    ir = ck._ir(prog)
    assert ck._kernel(ir) is ck._kernel(ir)
    prog.jaxpr = jax.make_jaxpr(lambda a: jnp.exp(a))(1.0)
    prog.n_carry, prog.n_lane, prog.n_params, prog.n_basis = 0, 0, 0, 0
    with pytest.raises(NotImplementedError, match="'exp'"):
        ck._ir(prog)


def test_cp_pso_fitness_and_run_with_the_cpu_kernel():
    """``simulation.kernel = "llvm"``: the swarm's fitness for a batch of two tasks and a
    short CP-PSO run from the same seed equal those of the vmapped scan."""
    f, _, _, _, runs = _fitness_and_runs("llvm")
    assert np.sum(np.isfinite(f["scan"])) >= 6
    np.testing.assert_allclose(f["llvm"], f["scan"], rtol=ROUNDOFF)
    np.testing.assert_allclose(np.asarray(runs["llvm"]["state"].global_best_fitness),
                               np.asarray(runs["scan"]["state"].global_best_fitness),
                               rtol=ROUNDOFF)


def test_kernel_is_an_ffi_call_and_its_errors_reach_the_caller(monkeypatch):
    """The kernel enters the program as an XLA FFI custom call (no host callback, which would
    keep the program out of JAX's persistent cache), and an exception on the host side is
    raised to the caller, not turned into numbers."""
    p = _problem()
    x = _increments(p, 4)
    text = jax.jit(lambda v: ck.simulate_batch_cpu(p, v, tip=False)).lower(x).as_text()
    assert "flexjax_cpu_kernel_" in text and "callback" not in text

    def broken(*args):
        raise RuntimeError("lanes lost")

    monkeypatch.setattr(ck, "_launch", broken)
    with pytest.raises(Exception, match="flexjax cpu kernel: RuntimeError.*lanes lost"):
        jax.block_until_ready(jax.jit(lambda v: ck.simulate_batch_cpu(p, v))(x + 1e-3))


_CACHED_RUN = """
import sys, jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
from test_lanes import _increments, _problem
from flexjax import cpu_kernel as ck
p = _problem("gl3")
x = _increments(p, 4)
out = jax.jit(lambda v: ck.simulate_batch_cpu(p, v, tip=False))(x)
print(repr(out.residual_vibration_energy.tolist()))
"""


def test_a_program_with_the_kernel_is_read_back_from_the_persistent_cache(tmp_path):
    """A second process finds the first one's compiled program in the cache (JAX's log says
    so) and computes the same numbers with it."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, JAX_LOG_COMPILES="1", JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([os.path.dirname(__file__),
                                           os.environ.get("PYTHONPATH", "")]))
    runs = [subprocess.run([sys.executable, "-c", _CACHED_RUN, str(tmp_path / "cache")],
                           env=env, capture_output=True, text=True, timeout=600)
            for _ in range(2)]
    for run in runs:
        assert run.returncode == 0, run.stderr[-2000:]
    hit = "Persistent compilation cache hit for 'jit__lambda'"
    assert hit not in runs[0].stderr and hit in runs[1].stderr
    assert runs[0].stdout == runs[1].stdout


def test_lane_arithmetic_through_lax_traces_the_program_jnp_traces(monkeypatch):
    """``lanes.add``/``sub``/``mul`` bind ``lax`` primitives directly (faster to trace) only
    where ``jnp`` binds the same one: the kernel's IR (float64 and float32) and the lane scan's
    jaxpr in both layouts are identical with the fast path turned off."""
    p = _problem("gl2")
    x = _increments(p, 2)

    def programs():
        out = []
        for dtype in (jnp.float64, jnp.float32):
            prog = ck._Program(ck.lanes._Setup(p, True), dtype)
            out.append(ck._ir(prog, 4, ck.vector_math(4, dtype)))
        for layout in ("lanes", "stages"):
            out.append(str(jax.make_jaxpr(
                lambda v, lo=layout: ck.lanes.simulate_batch(p, v, layout=lo))(x)))
        return out

    fast = programs()
    monkeypatch.setattr(ck.lanes, "LAX_FAST_PATH", False)
    assert programs() == fast
