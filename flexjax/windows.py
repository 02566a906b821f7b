"""Time-parallel simulation: the horizon cut into windows simulated side by side (multiple
shooting, corrected by a frozen-Jacobian Newton iteration).

A CP-PSO iteration simulates a swarm of 64 for 1,595 steps; on a GPU that is 64 lanes, far too
few to fill the device, so the step's latency, not its arithmetic, sets the iteration's time
(benchmarks/RESULTS.md: about 6.7 µs a step on an H100, most SMs idle). Here each lane's
horizon [0, T] is cut into W windows. Every window starts from a guess of the state at its
start (the quasi-static deflection along θ(t), which a slow move follows to within its small
vibration), and the windows run in parallel together with 2n perturbed copies of each, which
give the window's state-transition matrix Φ_w = ∂x_end/∂x_start by forward differences. A
serial sweep over the windows then corrects the guesses,

    x_{w+1} = F_w(g_w) + Φ_w (x_w − g_w),   x_0 = the exact start (at rest, static deflection),

and the end's stage accelerations likewise (their Jacobian Ψ_w from the same copies). A second
pass re-simulates every window and its copies from the corrected starts, with the corrected
stage accelerations for the Newton predictor and the previous window's M̄, and sweeps again with
the Φ and Ψ taken there (every pass runs the copies: one kernel shape, one segment kernel to
compile).
The state x is (δ, δ̇) (2n values); a step also carries the predictor's stage accelerations and
M̄, which Φ leaves out: with one Newton iteration a window's end depends on them to first order,
so the passes converge linearly, not quadratically (on experiment A's 8 accuracy lanes at 29
windows, pass 1 leaves ~4e-3 of E_vib and pass 2 3e-5; tests/test_windows.py). What this buys:
a window is ⌈S/W⌉ steps long, so a pass costs ⌈S/W⌉ steps of latency instead of S, at 2n + 1
times the lane-steps, which a GPU runs in parallel (experiment A on an H100: 0.61 s with 29
windows against 2.12 s serial, benchmarks/RESULTS.md).

Only the state at arrival comes out (the energies V_d and E_vib, ``rollout.AT_ARRIVAL``); the
peak torque and tip amplitude over a settle window need the serial simulation.
tests/test_windows.py checks the result against the serial simulation, the correction against an
affine segment map's exact answer, and the Pallas segment kernel against the scan.

References: Bock & Plitt 1984 (multiple shooting); Gander & Vandewalle 2007 (parareal as
multiple shooting); flexjax DESIGN §3, §5.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from flexjax import _small, integrate, rollout

#: Forward-difference steps of the state-transition matrix, per unit of (δ [rad], δ̇ [rad/s]).
#: The map is nearly linear over such steps (the arm's nonlinearity acts over radians), so the
#: truncation error is ~1e-8 relative and the rounding error ~1e-16 / 1e-8 = 1e-8 relative.
FD_STEP = (1e-8, 1e-6)


class Windows(NamedTuple):
    """The cut of a horizon of ``n_steps`` steps: window w is steps [start[w], start[w] +
    length[w]), every window ``steps`` long but the last (numpy int arrays (W,))."""

    start: np.ndarray
    length: np.ndarray
    steps: int


def cut(n_steps: int, windows: int) -> Windows:
    """``windows`` windows of ⌈n_steps / windows⌉ steps (fewer when that leaves one empty)."""
    if windows < 1:
        raise ValueError(f"windows must be >= 1, got {windows}")
    m = -(-n_steps // windows)
    w = -(-n_steps // m)
    start = np.arange(w) * m
    return Windows(start, np.minimum(m, n_steps - start), m)


class SegmentState(NamedTuple):
    """What a step carries, batched over lanes: δ (L, n) [rad], δ̇ (L, n) [rad/s], the stage
    accelerations of the previous step (L, s, n) [rad/s²] (the Newton predictor) and M̄ (L, n, n)
    [kg m²] (the frozen Newton matrix)."""

    deflection: jax.Array
    deflection_rate: jax.Array
    stage_accel: jax.Array
    frozen_mass: jax.Array


#: A segment simulator: (problem, waypoints (W, G, P, n) of G lane groups, start state
#: (W, L, ...), first steps (W,) and step counts (W,) (numpy ints), longest window ``steps``)
#: → (state after each window (W, L, ...), max Newton residual (W, L) [Nm]); L lanes per
#: window, lane l driven by waypoint group l mod G (G divides L).
Segment = Callable[..., tuple[SegmentState, jax.Array]]


def segment_scan(problem: rollout.Problem, w, state: SegmentState, starts, lengths, steps: int):
    """The reference segment simulator: ``rollout.simulate``'s step (``integrate.gauss_step``)
    from ``state`` at step ``starts[k]`` for ``lengths[k]`` steps, vmapped over lanes (a scan of
    ``steps`` steps, the steps past a window's length leaving the state as it is)."""
    dyn = problem.dynamics
    tables = [jnp.concatenate([t, jnp.repeat(t[-1:], steps, axis=0)])  # room past the end
              for t in (problem.basis_pos, problem.basis_vel, problem.basis_acc)]
    W, L = state.deflection.shape[:2]
    w = jnp.tile(w, (1, L // w.shape[1], 1, 1))  # lane l: group l mod G

    def one(w, st, k0, n):
        rows = [jax.lax.dynamic_slice_in_dim(t, k0, steps) for t in tables]

        def body(carry, xs):
            st, res_max = carry
            i, bp, bv, ba = xs
            mm = _small.matmul  # as rollout's scan forms the drive
            drive = integrate.StageDrive(mm(bp, w), mm(bv, w), mm(ba, w))
            new, res = integrate.gauss_step(dyn, problem.stiffness, problem.damping,
                                            problem.step, st, drive, problem.newton_iterations)
            live = i < n
            st = jax.tree.map(lambda a, b: jnp.where(live, a, b), new, st)
            return (st, jnp.where(live, jnp.maximum(res_max, res), res_max)), None

        zero = jnp.zeros((), w.dtype)
        (st, res), _ = jax.lax.scan(body, (st, zero), (jnp.arange(steps), *rows))
        return st, res

    lanes = lambda x: x.reshape((W * L,) + x.shape[2:])  # noqa: E731
    per_lane = lambda x: jnp.repeat(jnp.asarray(x), L)  # noqa: E731
    st = integrate.DeflectionState(*(lanes(x) for x in state))
    out, res = jax.vmap(one)(lanes(w), st, per_lane(starts), per_lane(lengths))
    back = lambda x: x.reshape((W, L) + x.shape[1:])  # noqa: E731
    return SegmentState(*(back(x) for x in out)), back(res)


def _elementwise(spec: str, *ops):
    """``jnp.einsum`` as a broadcast product and a sum (``_small.einsum``'s elementwise form):
    on a GPU these contractions of a few entries would each be a GEMM that XLA autotunes while
    compiling."""
    with _small.dots("elementwise"):
        return _small.einsum(spec, *ops)


def _boundary_drive(problem: rollout.Problem, w, starts: np.ndarray):
    """θ, θ̇, θ̈ at the step boundaries ``starts`` (W,), (B, W, n) each: the mean of the basis
    at the last stage of the step before and the first stage of the step after (equidistant
    from the boundary, c_1 = 1 − c_s: second-order accurate, ~1e-6 of a step's change)."""
    out = []
    for t in (problem.basis_pos, problem.basis_vel, problem.basis_acc):
        before = t[np.maximum(starts - 1, 0), -1]
        row = 0.5 * (before + t[starts, 0])  # (W, P)
        out.append(_elementwise("kp,bpj->bkj", row, w))
    return out


#: Time step [s] of the central difference that gives the quasi-static deflection's rate. Its
#: truncation error is (ε θ̇)²/6 · ∂³δ/∂θ³ and its rounding ~1e-18 rad / ε: at lbr4's random
#: rates of 0.3 rad/s, 1e-4 s leaves the rate within 4.8e-9 of the exact static deflection's
#: (forward mode through the iteration: 4.6e-9, the iteration's own limit), 1e-3 s 9.5e-8
#: (tests/test_windows.py).
QUASI_STATIC_RATE_STEP = 1e-4


def _quasi_static(problem: rollout.Problem, pos, vel, iterations: int = 4):
    """The deflection that holds the arm at θ(t) against gravity, K δ = g(θ − δ) (eq. (7) at
    rest), by fixed-point iteration (contraction ~|∂g/∂q|/K, ~1e-2: four iterations leave ~1e-8
    of it), and its rate δ̇ = dδ/dt along θ̇, by a central difference of the iteration at
    θ ± ε θ̇ (:data:`QUASI_STATIC_RATE_STEP`). The inertial and Coriolis terms of a move are
    left out (for the 20-s move ~1e-7 rad of δ; the corrections remove what a guess misses, to
    second order). g is the gradient of the kinematics-only potential: on a GPU the full M(q)
    and bias in the guess, vmapped, were 6.5 s of the windowed fitness's 9.7-s XLA compile
    (deviceless, H100); forward mode through the iteration in place of the difference took
    the CP-PSO program's HLO passes from 1.5-1.7 to 2.2 s and its compile from 6.2-6.4 to
    7.2 s (deviceless, H100, this 2-core CPU). Shapes (..., n) [rad], [rad/s]; the iteration is
    a loop over the three points at once, so the gravity is compiled once."""
    dyn, k = problem.dynamics, problem.stiffness

    def gravity(q):  # g(q) (L, n), the kinematics' small products elementwise (see above)
        with _small.dots("elementwise" if jax.default_backend() == "gpu" else _small.SMALL_DOTS):
            return jax.vmap(jax.grad(dyn.potential))(q)
    p, v = (x.reshape(-1, x.shape[-1]) for x in (pos, vel))
    eps = QUASI_STATIC_RATE_STEP
    points = jnp.concatenate([p, p + eps * v, p - eps * v])  # (3L, n)

    def body(_, d):
        return gravity(points - d) / k[None, :]

    d = jax.lax.fori_loop(0, iterations, body, jnp.zeros_like(points))
    d, ahead, behind = jnp.split(d, 3)
    return d.reshape(pos.shape), ((ahead - behind) / (2 * eps)).reshape(pos.shape)


def simulate_windows(problem: rollout.Problem, increments, windows: int, passes: int = 2,
                     segment: Segment = segment_scan) -> rollout.Metrics:
    """``jax.vmap(lambda x: rollout.simulate(problem, x, tip=False))(increments)``'s energies at
    arrival, the horizon simulated as ``windows`` windows side by side (module docstring).

    Args:
      problem: a ``Problem`` without a settle window (``rollout.motion_only``): only the state
        at T is computed.
      increments: (B, N, n) waypoint increments [rad].
      windows: W, windows the motion is cut into (1: the serial simulation, one pass).
      passes: simulations of every window (the first with the forward-difference copies);
        each pass after the first squares the error the previous left.
      segment: the segment simulator (``segment_scan``, or a kernel's).

    Returns:
      ``Metrics`` with (B,) fields; peak torque and tip amplitude are zero (no settle window);
      ``newton_residual`` is the largest over every lane of every pass.
    """
    if problem.n_settle:
        raise ValueError("simulate_windows computes the state at arrival only: pass "
                         "rollout.motion_only(problem)")
    if passes < 1:
        raise ValueError(f"passes must be >= 1, got {passes}")
    if windows > 1 and problem.stiffness.dtype != jnp.float64:
        # FD_STEP perturbs δ by 1e-8 rad: some ten float32 ulps of a 1e-2 rad deflection
        raise ValueError("simulate_windows needs float64 (its forward differences are below "
                         f"{problem.stiffness.dtype}'s resolution)")
    cw = cut(problem.n_steps, windows)
    W, n, s = cw.start.size, problem.n_joints, problem.stages
    dtype = problem.stiffness.dtype
    w = rollout.waypoints(problem, jnp.asarray(increments, dtype))  # (B, P, n)
    B = w.shape[0]
    dyn = problem.dynamics

    def mass(d, pos):  # M̄ = M(θ − δ) of an arm at rest (integrate.initial_state), (..., n, n)
        m = jax.vmap(lambda d, p: integrate.initial_state(dyn, d, p, s).frozen_mass)(
            d.reshape(-1, n), pos.reshape(-1, n))
        return m.reshape(d.shape + (n,))

    pos, vel, _ = _boundary_drive(problem, w, cw.start)  # (B, W, n)
    pos = pos.at[:, 0].set(w[:, 0])  # window 0 starts at t = 0 exactly, as the serial run does
    if W > 1:
        d_g, v_g = _quasi_static(problem, pos, vel)
    else:  # window 0 alone: set below, no guess to make
        d_g, v_g = jnp.zeros_like(pos), jnp.zeros_like(vel)
    # Window 0 starts where the serial simulation does: at rest in the static deflection.
    d_g = d_g.at[:, 0].set(problem.start_deflection)
    v_g = v_g.at[:, 0].set(0.0)
    x_g = jnp.concatenate([d_g, v_g], axis=-1)  # (B, W, 2n)
    a_g = jnp.zeros((B, W, s, n), dtype)
    m_g = mass(d_g, pos)

    # Pass 1's lanes: every (particle, window) and its 2n perturbed copies, (B, W, 1 + 2n).
    eps = jnp.asarray(np.repeat(np.asarray(FD_STEP), n), dtype)  # (2n,)
    dirs = jnp.concatenate([jnp.zeros((1, 2 * n), dtype), jnp.diag(eps)])  # (1 + 2n, 2n)

    # One jitted function for every pass: its later calls reuse the first's trace, so the
    # segment kernel is traced and lowered to Triton once, not once a pass (XLA inlines the
    # calls again; the program's lowering is the same either way).
    segment_call = jax.jit(lambda ww, st: segment(problem, ww, st, cw.start, cw.length,
                                                  cw.steps))

    def run(x0, a0, m0, copies):
        """Simulates every window of every particle from x0 (B, W, C, 2n) (C copies), the
        stage accelerations a0 (B, W, s, n) and M̄ m0 (B, W, n, n); lanes grouped by window."""
        # Lanes copy-major, lane c·B + b, so that lane l is driven by particle l mod B: the
        # segment simulator gets the B particles' waypoints once, not once a copy.
        def lanes(v, bcast=False):  # (B, W[, C], ...) → (W, C·B, ...)
            if bcast:
                v = jnp.broadcast_to(v[:, :, None], (B, W, copies) + v.shape[2:])
            v = jnp.moveaxis(v, (0, 1), (2, 0))
            return v.reshape((W, copies * B) + v.shape[3:])

        st = SegmentState(lanes(x0[..., :n]), lanes(x0[..., n:]), lanes(a0, True),
                          lanes(m0, True))
        out, res = segment_call(jnp.broadcast_to(w[None], (W,) + w.shape), st)

        def unl(v):  # (W, C·B, ...) → (B, W, C, ...)
            return jnp.moveaxis(v.reshape((W, copies, B) + v.shape[2:]), (0, 2), (1, 0))

        x1 = jnp.concatenate([unl(out.deflection), unl(out.deflection_rate)], axis=-1)
        return x1, unl(out.stage_accel), unl(out.frozen_mass), jnp.max(unl(res), axis=(1, 2))

    zero = jnp.zeros((B,), dtype)

    def metrics(x_T, res):
        return jax.vmap(lambda *a: rollout.metrics_at_arrival(problem, *a))(
            w[:, -1], x_T[:, :n], x_T[:, n:], zero, zero, res)

    if W == 1:  # the serial simulation: nothing to correct
        x1, _, _, res = run(x_g[:, :, None], a_g, m_g, 1)
        return metrics(x1[:, 0, 0], res)

    copies = 1 + 2 * n
    step = eps[None, None, :, None]

    def simulate(x0, a0, m0):
        """One pass: the windows from x0 (B, W, 2n), a0, m0 with their 2n copies → the base
        lanes' ends (x (B, W, 2n), stage accelerations (B, W, s·n), M̄), Φ (B, W, 2n, 2n),
        Ψ (B, W, s·n, 2n) and the max residual (B,)."""
        x1, a1, m1, res = run(x0[:, :, None] + dirs[None, None], a0, m0, copies)
        a1 = a1.reshape(B, W, copies, s * n)
        phi = jnp.swapaxes((x1[:, :, 1:] - x1[:, :, :1]) / step, -1, -2)
        psi = jnp.swapaxes((a1[:, :, 1:] - a1[:, :, :1]) / step, -1, -2)
        return x1[:, :, 0], a1[:, :, 0], m1[:, :, 0], phi, psi, res

    def sweep(carry, rows):
        """x_{w+1} = F_w(start_w) + Φ_w (x_w − start_w), likewise the stage accelerations (M̄
        is the Newton matrix only and goes uncorrected); emits window w's corrected start."""
        x, a = carry
        end_x, end_a, phi_k, psi_k, start_k = rows
        dx = x - start_k
        return (end_x + _elementwise("bij,bj->bi", phi_k, dx),
                end_a + _elementwise("bij,bj->bi", psi_k, dx)), (x, a)

    x_start, a_start, m_start = x_g, a_g, m_g
    for _ in range(passes):
        # Every pass runs the copies: one kernel shape for all passes, so the program holds
        # one segment kernel (a pass of the base lanes alone was a second one: 1.9 s more
        # compile, deviceless H100), and each pass's Φ is taken at its own starts. The
        # residual is the last pass's: pass 1 starts every window's predictor from zero stage
        # accelerations, a residual the serial run never sees (a divergence there shows as
        # non-finite values instead).
        base_x, base_a, base_m, phi, psi, res = simulate(x_start, a_start, m_start)
        rows = [jnp.swapaxes(v, 0, 1) for v in (base_x, base_a, phi, psi, x_start)]
        # A scan over the windows: one small program, whatever W.
        (x_T, _), (xs, accs) = jax.lax.scan(sweep, (x_g[:, 0], a_g[:, 0].reshape(B, s * n)),
                                            rows)
        x_start = jnp.swapaxes(xs, 0, 1)  # (B, W, 2n): each window's corrected start
        a_start = jnp.swapaxes(accs, 0, 1).reshape(B, W, s, n)
        m_start = jnp.concatenate([m_g[:, :1], base_m[:, :-1]], axis=1)
    return metrics(x_T, res)

