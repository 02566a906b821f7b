"""One-shot programs compile on every supported jax: XLA's CPU loop-emitter option is asked for
only where XLA has it (jax 0.11 removed it and rejects the program that names it)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexjax import rollout


@pytest.fixture
def fresh_probe():
    rollout._loop_emitters_available.cache_clear()
    yield
    rollout._loop_emitters_available.cache_clear()


def _jit_rejecting(message):
    """``jax.jit`` as an XLA without the option: a program naming it fails when lowered or
    called."""
    real = jax.jit

    def jit(fn, compiler_options=None, **kw):
        if compiler_options and "xla_cpu_use_fusion_emitters" in compiler_options:
            def rejected(*args, **kwargs):
                raise RuntimeError(message)

            return real(rejected, **kw)
        return real(fn, compiler_options=compiler_options, **kw)

    return jit


def test_one_shot_program_runs_where_xla_lacks_the_option(monkeypatch, fresh_probe):
    monkeypatch.setattr(jax, "jit", _jit_rejecting(
        "INVALID_ARGUMENT: No such compile option: 'xla_cpu_use_fusion_emitters'"))
    assert rollout._loop_emitters_available() is False
    f = rollout.one_shot_jit(lambda x: jnp.sin(x) * 2.0)
    np.testing.assert_allclose(f(jnp.asarray(0.5)), 2.0 * np.sin(0.5), rtol=1e-6)


def test_other_compile_errors_are_not_swallowed(monkeypatch, fresh_probe):
    monkeypatch.setattr(jax, "jit", _jit_rejecting("RESOURCE_EXHAUSTED: out of memory"))
    with pytest.raises(RuntimeError, match="out of memory"):
        rollout._loop_emitters_available()


def test_probe_agrees_with_this_xla(fresh_probe):
    """Where the probe says yes, a program naming the option compiles; where no, it fails."""
    opts = rollout._LOOP_EMITTERS
    try:
        jax.jit(lambda x: x * 3.0, compiler_options=opts).lower(2.0).compile()
        accepted = True
    except Exception as err:  # noqa: BLE001 - XLA's error type differs between releases
        assert "compile option" in str(err)
        accepted = False
    assert rollout._loop_emitters_available() is (accepted and jax.default_backend() == "cpu")


def test_one_shot_program_at_o0_equals_the_optimised_program():
    """On a CPU the one-shot programs are compiled at ``-O0`` (and with the loop emitters where
    XLA has them): a recorded simulation so compiled gives the plain ``jax.jit``'s metrics to
    round-off."""
    from test_lanes import _assert_same, _increments, _problem

    opts = rollout.one_shot_options()
    if jax.default_backend() == "cpu":
        assert opts["xla_backend_optimization_level"] == 0
    p = _problem("gl3")
    x = _increments(p, 1)[0]
    sim = lambda prob, inc: rollout.simulate(prob, inc, record=True)  # noqa: E731
    m_once, r_once = rollout.one_shot_jit(sim)(p, x)
    m_ref, r_ref = jax.jit(sim)(p, x)
    _assert_same(m_ref, m_once)
    np.testing.assert_allclose(r_once.deflection, r_ref.deflection, rtol=1e-12, atol=1e-15)


def test_cp_pso_program_around_the_cpu_kernel_equals_xlas_default(monkeypatch):
    """CP-PSO's program around the CPU kernel is compiled at ``-O1`` (with the loop emitters
    where XLA has them): the same few iterations compiled with XLA's defaults give the same
    best-fitness history to round-off, from the same swarm."""
    from flexjax import experiments
    from flexjax.io.config import load_config, with_overrides

    setup = experiments.make_setup(with_overrides(
        load_config("quick_a"), {"simulation.kernel": "llvm", "optimizer.swarm": 8}))
    opt = experiments.make_optimisation(setup)
    opts = rollout.kernel_host_options()
    if jax.default_backend() == "cpu":
        assert opts["xla_backend_optimization_level"] == 1

    def history():
        init, advance = experiments.pso_programs(opt, length=4)
        state = init(jnp.stack([jax.random.PRNGKey(3)]))
        state, hist = advance(state, opt.problem, jnp.int32(4))
        return np.asarray(hist), np.asarray(state.position)

    h, x = history()
    monkeypatch.setattr(rollout, "kernel_host_options", lambda: None)  # XLA's defaults
    h_ref, x_ref = history()
    assert np.all(np.isfinite(h)) and h[0, -1] < h[0, 0]
    np.testing.assert_allclose(h, h_ref, rtol=1e-12, atol=0)
    np.testing.assert_allclose(x, x_ref, rtol=1e-12, atol=1e-15)
