"""The lane-major simulator (``flexjax.lanes``) against the vmapped reference path.

The reference ``rollout.simulate`` is itself tested against SciPy Radau and MuJoCo C
(tests/test_reference.py); here the lane-scalar rewrite of the same arithmetic must give the same
numbers to round-off, and its Pallas kernel (run by Pallas's interpreter on this CPU) the same
again. Small arms and short horizons: the interpreter compiles the kernel body as XLA.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flexjax as fj
from flexjax import lanes
from flexjax.dynamics import chain_terms
from flexjax.integrate import GAUSS_LEGENDRE_2, GAUSS_LEGENDRE_3, GAUSS_LEGENDRE_4

ROUNDOFF = 1e-11  # relative; float64 sums of a few thousand terms in a different order
FIELDS = ("residual_elastic_energy", "residual_vibration_energy", "peak_residual_torque",
          "tip_amplitude")


@pytest.mark.parametrize("model, joints", [("lbr4", None), ("iiwa7dof", None), ("single", None),
                                           ("lbr4", ("joint1", "joint3"))])
def test_lane_terms_equal_chain_terms(model, joints):
    """M(q) and the bias per lane equal ``chain_terms`` (which is tested against MuJoCo C)."""
    robot = fj.load_robot(model, joints=joints)
    cm = fj.make_dynamics(robot).chain
    n = cm.n_joints
    rng = np.random.default_rng(1)
    q = jnp.asarray(rng.uniform(-2, 2, (16, n)))
    qd = jnp.asarray(rng.uniform(-3, 3, (16, n)))
    mass_ref, bias_ref = jax.vmap(lambda a, b: chain_terms(cm, a, b))(q, qd)
    mass, bias = lanes.LaneChain(cm).terms([q[:, j] for j in range(n)],
                                           [qd[:, j] for j in range(n)])
    mass = np.stack([np.stack([np.broadcast_to(mass[j][k], (16,)) for k in range(n)], -1)
                     for j in range(n)], -2)
    np.testing.assert_allclose(mass, mass_ref, rtol=1e-12, atol=1e-13)
    bias = np.stack([np.broadcast_to(b, (16,)) for b in bias], -1)
    np.testing.assert_allclose(bias, bias_ref, rtol=1e-12, atol=1e-12)


def _newton_system(tab, stiff, seed, n=4):
    """A random SPD M̄ (n × n) with K = stiff · diag(M̄) · U(0.5, 2) and D up to 0.1 √K (h = 1
    folded in), the Newton matrix I⊗M̄ + A²⊗K + A⊗D, and the generator for the right side."""
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(n, n))
    mbar = g @ g.T + n * np.eye(n)
    k = stiff * np.diag(mbar) * rng.uniform(0.5, 2.0, n)
    d = 0.1 * np.sqrt(k) * rng.uniform(0, 1, n)
    big = (np.kron(np.eye(tab.b.size), mbar) + np.kron(tab.a @ tab.a, np.diag(k))
           + np.kron(tab.a, np.diag(d)))
    return mbar, k, d, big, rng


@pytest.mark.parametrize("tab", [GAUSS_LEGENDRE_2, GAUSS_LEGENDRE_3])
@pytest.mark.parametrize("stiff", [0.01, 1.0, 20.0])
def test_unpivoted_lu_solves_the_newton_matrix(tab, stiff):
    """I⊗M̄ + h²A²⊗K + hA⊗D solved without pivoting equals the pivoted solve, from a mass-
    dominated matrix to one where h²K/M = 20 (far beyond the steps flexjax takes, ~2)."""
    _, _, _, big, rng = _newton_system(tab, stiff, seed=2)
    rhs = rng.normal(size=big.shape[0])
    nested = [[float(x) for x in row] for row in big]
    x = lanes.lu_solve(lanes.lu_factor(nested), [float(v) for v in rhs])
    np.testing.assert_allclose(x, np.linalg.solve(big, rhs), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("tab", [GAUSS_LEGENDRE_2, GAUSS_LEGENDRE_3, GAUSS_LEGENDRE_4])
@pytest.mark.parametrize("stiff", [0.01, 1.0, 20.0])
def test_eigenbasis_lane_solve_solves_the_newton_matrix(tab, stiff):
    """The lane-scalar eigenbasis solve (a real and a complex n × n LU per eigenvalue block of
    A, the complex one on (re, im) pairs) equals numpy's solve of I⊗M̄ + h²A²⊗K + hA⊗D."""
    mbar, k, d, big, rng = _newton_system(tab, stiff, seed=3)
    h = 0.7  # any h: K and D above are scaled for h = 1, so fold h back out of them
    rhs = rng.normal(size=(tab.b.size, mbar.shape[0]))
    factors = lanes.newton_factor_lanes(tab, h, [[float(x) for x in row] for row in mbar],
                                        [float(x) for x in k / h**2], [float(x) for x in d / h])
    x = lanes.newton_solve_lanes(tab, factors, [[float(v) for v in row] for row in rhs])
    np.testing.assert_allclose(np.asarray(x, float).ravel(), np.linalg.solve(big, rhs.ravel()),
                               rtol=1e-10, atol=1e-12)


def _problem(integrator, joints=("joint1", "joint2"), dtype=jnp.float64, dt=0.01,
             move_deg=(10.0, 20.0), duration=0.5, newton=2, settle=0.05):
    robot = fj.load_robot("lbr4", joints=joints)
    n = robot.n_joints
    w = fj.initial_waypoints(np.zeros(n), np.radians(np.linspace(*move_deg, n)), 3)
    return fj.make_problem(robot, w, duration, dt=dt, settle=settle, newton_iterations=newton,
                           integrator=integrator, dtype=dtype)


def _increments(problem, batch, scale=0.03, seed=0):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.uniform(-scale, scale, (batch, problem.n_waypoints,
                                                   problem.n_joints)),
                       problem.stiffness.dtype)


def _assert_same(ref, out, rtol=ROUNDOFF):
    for f in FIELDS:
        np.testing.assert_allclose(getattr(out, f), getattr(ref, f), rtol=rtol, err_msg=f)
    # the Newton residual is itself round-off sized after two iterations: compare absolutely
    np.testing.assert_allclose(out.newton_residual, ref.newton_residual, rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(out.ok, ref.ok)


@pytest.mark.parametrize("integrator", ["gl2", "gl3"])
def test_lane_scan_and_pallas_kernel_equal_vmapped_simulate(integrator):
    p = _problem(integrator)
    x = _increments(p, 5)  # not a multiple of the block: padded lanes must not leak
    ref = jax.jit(jax.vmap(lambda v: fj.simulate(p, v)))(x)
    # stages looped (the kernel's default) and, for gl3, unrolled
    for loop in (True, False) if integrator == "gl3" else (True,):
        scan = jax.jit(lambda v, lp=loop: lanes.simulate_batch(p, v, loop=lp))(x)
        kernel = jax.jit(lambda v, lp=loop: lanes.simulate_batch_pallas(p, v, block=4,
                                                                        loop=lp))(x)
        _assert_same(ref, scan)
        _assert_same(ref, kernel)
    assert np.all(ref.ok) and np.all(np.asarray(ref.tip_amplitude) > 0)


@pytest.mark.parametrize("integrator", ["gl2", "gl3"])
def test_stages_layout_equals_vmapped_simulate(integrator):
    """A lane's stage evaluations side by side (gl3's 3 stages padded to 4, gl2's 2 not): the
    same step as the vmapped scan, as an XLA scan and as the Pallas kernel."""
    p = _problem(integrator)
    x = _increments(p, 5)
    ref = jax.jit(jax.vmap(lambda v: fj.simulate(p, v)))(x)
    for loop in (True, False) if integrator == "gl3" else (True,):
        _assert_same(ref, jax.jit(lambda v, lp=loop: lanes.simulate_batch(
            p, v, loop=lp, layout="stages"))(x))
    if integrator == "gl3":  # the kernel (interpreted here) with the padding stage
        _assert_same(ref, jax.jit(lambda v: lanes.simulate_batch_pallas(p, v, block=4,
                                                                        layout="stages"))(x))


def test_stages_layout_refuses_the_lu_solver_and_bad_layouts(monkeypatch):
    p = _problem("gl2")
    x = _increments(p, 4)
    with pytest.raises(ValueError, match="layout must be one of"):
        lanes.simulate_batch(p, x, layout="rows")
    monkeypatch.setattr(fj.integrate, "NEWTON_SOLVER", "lu")
    with pytest.raises(ValueError, match="eigenbasis"):
        lanes.simulate_batch(p, x, layout="stages")


def test_pallas_kernel_follows_the_lu_newton_solver(monkeypatch):
    """With ``integrate.NEWTON_SOLVER = "lu"`` both paths solve the whole (sn, sn) system."""
    monkeypatch.setattr(fj.integrate, "NEWTON_SOLVER", "lu")
    p = _problem("gl3")
    x = _increments(p, 4)
    ref = jax.jit(jax.vmap(lambda v: fj.simulate(p, v)))(x)
    _assert_same(ref, jax.jit(lambda v: lanes.simulate_batch_pallas(p, v, block=4))(x))


def test_pallas_kernel_without_tip_and_refusing_a_traced_model():
    """Without the tip; and a problem passed as a jit argument (its robot model traced, so
    nothing to fold into the kernel) is refused with a clear error."""
    p = _problem("gl3")
    x = _increments(p, 4)
    ref = jax.jit(jax.vmap(lambda v: fj.simulate(p, v, tip=False)))(x)
    out = jax.jit(lambda v: lanes.simulate_batch_pallas(p, v, tip=False, block=4))(x)
    _assert_same(ref, out)
    assert np.all(np.asarray(out.tip_amplitude) == 0)
    with pytest.raises(ValueError, match="concrete robot model"):
        jax.jit(lambda q, v: lanes.simulate_batch_pallas(q, v, block=4))(p, x)


def test_pallas_kernel_in_float32():
    p32 = _problem("gl3", dtype=jnp.float32)
    p64 = _problem("gl3")
    x = _increments(p64, 4)
    ref = jax.jit(jax.vmap(lambda v: fj.simulate(p64, v)))(x)
    out = jax.jit(lambda v: lanes.simulate_batch_pallas(p32, v, block=4))(x.astype(jnp.float32))
    assert out.residual_vibration_energy.dtype == jnp.float32
    np.testing.assert_allclose(out.residual_elastic_energy, ref.residual_elastic_energy,
                               rtol=1e-3)
    assert np.all(out.ok)


def test_pallas_kernel_reports_divergence_as_not_ok():
    """A step far too large for a fast move: the Newton residual exceeds the tolerance and the
    lanes are not ok, as in simulate; a NaN increment spoils its own lane only."""
    fast = _problem("gl2", dt=0.05, move_deg=(60.0, 60.0), duration=0.3, newton=1)
    x = _increments(fast, 4)
    ref = jax.jit(jax.vmap(lambda v: fj.simulate(fast, v)))(x)
    out = jax.jit(lambda v: lanes.simulate_batch_pallas(fast, v, block=4))(x)
    assert not np.any(ref.ok)
    np.testing.assert_array_equal(out.ok, ref.ok)
    np.testing.assert_allclose(out.newton_residual, ref.newton_residual, rtol=1e-9)
    p = _problem("gl2")
    x = _increments(p, 4)
    ref = jax.jit(jax.vmap(lambda v: fj.simulate(p, v)))(x)
    x = x.at[1, 0, 0].set(jnp.nan)
    out = jax.jit(lambda v: lanes.simulate_batch_pallas(p, v, block=4))(x)
    assert not bool(out.ok[1]) and bool(out.ok[0]) == bool(ref.ok[0])


# What may stand between a kernel's lane-input array and the barrier: moves of data, no arithmetic.
_DATA_MOVES = {"pjit", "jit", "stack", "concatenate", "pad", "reshape", "broadcast_in_dim",
               "squeeze", "expand_dims", "convert_element_type", "transpose"}


def _input_origins(fn, x, kernel_primitive, operand=0):
    """The primitives whose results reach input ``operand`` of the ``kernel_primitive``
    equation of ``jax.make_jaxpr(fn)(x)`` through data moves alone (into inner jaxprs too)."""
    from jax.extend import core

    def origins(jaxpr, var, outer):
        """``outer(i)``: the origins of the caller's value bound to ``jaxpr``'s input i."""
        if isinstance(var, core.Literal):
            return set()
        if var in jaxpr.invars:
            return outer(jaxpr.invars.index(var))
        eqn = next(e for e in jaxpr.eqns if var in e.outvars)
        name = eqn.primitive.name
        if name not in _DATA_MOVES:
            return {name}
        if name in ("pjit", "jit"):
            inner = eqn.params["jaxpr"].jaxpr
            return origins(inner, inner.outvars[eqn.outvars.index(var)],
                           lambda i: origins(jaxpr, eqn.invars[i], outer))
        return set().union(*(origins(jaxpr, v, outer) for v in eqn.invars))

    jaxpr = jax.make_jaxpr(fn)(x).jaxpr
    kernel = [e for e in jaxpr.eqns if e.primitive.name == kernel_primitive]
    assert len(kernel) == 1, [e.primitive.name for e in jaxpr.eqns]
    return origins(jaxpr, kernel[0].invars[operand], lambda i: {"input"})


def test_kernels_lane_inputs_are_stacked_after_a_barrier():
    """On a GPU the Pallas kernel's and the LLVM GPU kernel's per-lane inputs (waypoints, M̄ of
    the first step) reach the kernel through an optimisation barrier and data moves only: fused
    into the stack, M̄'s expressions were emitted once per entry (6.6 MB of PTX for lbr4, 472 s
    of compile in a deviceless H100 compile; benchmarks/bench_gpu_compile_parts.py)."""
    from flexjax import cpu_kernel

    p = _problem("gl3")
    x = _increments(p, 4)
    got = _input_origins(lambda v: lanes.simulate_batch_pallas(p, v, block=4, interpret=False),
                         x, "pallas_call")
    assert got == {"optimization_barrier"}
    if cpu_kernel.supports(p):  # the GPU kernel's call (traced only), which shares the stack
        st = lanes._Setup(p, True, loop=False, layout="lanes")
        prog, target = cpu_kernel._compiled_program(st, p, p.stiffness.dtype, 1)
        got = _input_origins(lambda v: cpu_kernel.run_program(p, v, True, st, prog, target, 1,
                                                              gpu=True), x, "ffi_call")
        assert got == {"optimization_barrier"}


def test_bad_block_is_refused():
    p = _problem("gl2")
    for block in (6, 0, -4):
        with pytest.raises(ValueError, match="power of two"):
            lanes.simulate_batch_pallas(p, _increments(p, 4), block=block)


@pytest.mark.parametrize("integrator, layout, block", [
    ("gl3", "stages", 8), ("gl2", "stages", 16), ("gl3", "lanes", 32)])
def test_default_block_is_one_warp_a_program(integrator, layout, block):
    """Without ``block`` a program holds one warp of threads: 32 lanes in the lanes layout,
    32 / S in the stages layout (experiment A on an H100: 2.13 s at block 8 against 2.59 s at
    32, benchmarks/RESULTS.md). Read from the traced kernel's block shape and grid."""
    p = _problem(integrator)
    x = _increments(p, 40)
    jaxpr = jax.make_jaxpr(lambda v: lanes.simulate_batch_pallas(p, v, layout=layout))(x).jaxpr
    [call] = [e for e in jaxpr.eqns if e.primitive.name == "pallas_call"]
    mapping = call.params["grid_mapping"]
    lanes_in = mapping.block_mappings[0].block_shape[-1]
    assert getattr(lanes_in, "block_size", lanes_in) == block  # pallas.Blocked in newer JAX
    assert mapping.grid == (-(-40 // block),)


def test_pallas_kernel_under_vmap_over_seeds():
    """``run_pso`` vmaps the fitness over seeds: the kernel's batching rule must hold."""
    p = _problem("gl3")
    x = jnp.stack([_increments(p, 4), _increments(p, 4, 0.01)])
    ref = jax.jit(jax.vmap(jax.vmap(lambda v: fj.simulate(p, v))))(x)
    out = jax.jit(jax.vmap(lambda v: lanes.simulate_batch_pallas(p, v, block=4)))(x)
    _assert_same(ref, out)


def _fitness_and_runs(kernel):
    """CP-PSO on quick_a (8 particles, 2 iterations, 0.5 s) with ``simulation.kernel`` =
    ``kernel`` and = "scan": the swarm fitness of a batch of two tasks (two stiffnesses, as
    run_optimize_tasks vmaps fitness_of over them) at the same points, and a run of each from
    seed 0. Returns (fitness {kernel: (2, 4)}, jitted fitness fns, tasks, points, runs)."""
    from flexjax import experiments
    from flexjax.io.config import load_config, with_overrides

    over = {"optimizer.swarm": 8, "optimizer.iterations": 2, "optimizer.chunk": 2,
            "task.duration_s": 0.5, "simulation.settle_s": 0.1}
    opts = {k: experiments.make_optimisation(experiments.make_setup(
        with_overrides(load_config("quick_a"), {**over, "simulation.kernel": k})))
        for k in ("scan", kernel)}
    d = opts["scan"].params.lower.shape[0]
    x = jnp.asarray(np.random.default_rng(4).uniform(-0.01, 0.01, (2, 4, d)))
    p0 = opts["scan"].problem
    tasks = experiments.stack_problems([p0, dataclasses.replace(p0, stiffness=1.3 * p0.stiffness)])
    fns = {k: jax.jit(jax.vmap(o.fitness_of)) for k, o in opts.items()}
    f = {k: np.asarray(fn(tasks, x)) for k, fn in fns.items()}
    runs = {k: experiments.run_pso(o, [0], None, progress=False) for k, o in opts.items()}
    return f, fns, tasks, x, runs


def test_cp_pso_fitness_and_run_with_the_pallas_kernel():
    """``simulation.kernel = "pallas"``: the swarm's fitness for a batch of tasks, and a short
    CP-PSO run from the same seed, equal those of the vmapped scan (the kernel interpreted on
    this CPU)."""
    f, fns, tasks, x, runs = _fitness_and_runs("pallas")
    assert np.sum(np.isfinite(f["scan"])) >= 6  # (a diverged lane scores +inf in both)
    np.testing.assert_allclose(f["pallas"], f["scan"], rtol=ROUNDOFF)
    same_x = np.asarray(fns["scan"](tasks, x[:1].repeat(2, 0)))
    assert not np.allclose(same_x[0], same_x[1])  # the second task's K was used
    np.testing.assert_allclose(np.asarray(runs["pallas"]["state"].global_best_fitness),
                               np.asarray(runs["scan"]["state"].global_best_fitness),
                               rtol=ROUNDOFF)


def test_pallas_stages_config_runs_the_kernel_in_the_stages_layout(monkeypatch):
    """``simulation.kernel = "pallas-stages"`` reaches a kernel in the stages layout: for the
    energies at arrival (the objectives the config admits) the segment kernel, one window
    of the whole motion, where its drive table fits (experiments.SERIAL_SEGMENT_TABLE_BYTES), else
    ``simulate_batch_pallas`` (the layouts' numbers are checked against the vmapped scan above
    and in test_windows.py; here the calls are recorded while tracing the fitness, and answered
    by the scan)."""
    from flexjax import experiments, rollout, windows
    from flexjax.io.config import load_config, with_overrides

    calls = []

    def kernel(prob, inc, tip=True, layout="lanes", **kw):
        calls.append(("batch", layout, tip))
        return jax.vmap(lambda v: rollout.simulate(prob, v, tip=tip))(inc)

    def segments(prob, w, state, starts, lengths, steps, layout="stages", **kw):
        calls.append(("segments", layout, len(starts), int(lengths[0]) == prob.n_steps))
        return windows.segment_scan(prob, w, state, starts, lengths, steps)

    monkeypatch.setattr(lanes, "simulate_batch_pallas", kernel)
    monkeypatch.setattr(lanes, "simulate_segments_pallas", segments)
    over = {"optimizer.swarm": 4, "task.duration_s": 0.5, "simulation.settle_s": 0.1,
            "simulation.kernel": "pallas-stages"}

    def traced(**more):
        calls.clear()
        opt = experiments.make_optimisation(experiments.make_setup(
            with_overrides(load_config("quick_a"), {**over, **more})))
        d = opt.params.lower.shape[0]
        out = jax.eval_shape(opt.fitness, jax.ShapeDtypeStruct((4, d), opt.params.lower.dtype))
        assert out.shape == (4,)  # traced, not compiled: the call is what is checked
        return list(calls)

    assert traced() == [("segments", "stages", 1, True)]
    monkeypatch.setattr(experiments, "SERIAL_SEGMENT_TABLE_BYTES", 0)  # the table too large
    assert traced() == [("batch", "stages", False)]


def test_bad_kernel_name_is_a_config_error():
    from flexjax.errors import ConfigError
    from flexjax.io.config import load_config, with_overrides

    with pytest.raises(ConfigError, match="simulation.kernel"):
        with_overrides(load_config("quick_a"), {"simulation.kernel": "cuda"})
