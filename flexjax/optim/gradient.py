"""Gradient optimisation of waypoint increments through the simulator, and the CP-PSO → gradient
hybrid.

The simulator is differentiable, so the residual energy at arrival can be minimised by gradient
descent on the waypoint increments Δθ (N, n). Three pieces:

* ``arrival_energies``: the motion-only simulation (the settle window after T does not affect
  the energies at T, so it is not run), differentiable with bounded memory by ``jax.checkpoint``
  (``Checkpoint``). Plain reverse mode stores the residuals of every step (≈ 25 kB per step on
  lbr4, measured), O(S). Checkpointed, the step scan is split recursively into ⌈S^(1/L)⌉
  segments per level, L levels, every step checkpointed at the last: the backward pass holds
  about L·S^(1/L) carries (δ, δ̇, stage accelerations, M̄) and one step's residuals, for L
  recomputations of the motion. Default L = 2: measured peak 4.1× the forward pass's at
  S = 500, 6.4× at S = 5000, against 560× and 5600× without (benchmarks/bench_hybrid.py).
* ``optimize_gradient``: projected Adam (optax) under ``lax.scan``: after every step the
  increments are clipped onto the box |Δθ| ≤ bound, so the result meets the increment bound
  exactly; a non-finite loss or gradient freezes the iterate (status ``NONFINITE``), never
  propagates NaN, and the best finite iterate is returned.
* ``hybrid``: CP-PSO for a few iterations, then the best k personal bests of each swarm polished
  by ``optimize_gradient`` (vmapped), re-scored with the swarm's own fitness; the result is the
  better of the polished points and the swarm's global best, so it is never worse than its PSO
  stage.

Counting simulations. CP-PSO costs one simulation (motion + settle window, as its fitness runs it)
per particle and iteration. A gradient step costs one forward and one backward pass of the motion
(plus the recomputation inside checkpointed segments); ``benchmarks/bench_hybrid.py`` measures its
wall time against the CP-PSO fitness simulation at the same batch size, and the hybrid is charged
``gradient_step_cost`` simulations per gradient (default ``GRADIENT_STEP_COST`` = 7: measured
6.60 against the settle-free fitness), plus one forward per polished point for the final loss
and one for re-scoring. (The rule "forward + backward ≈ 3 forwards" would undercount: the
backward pass of the implicit step is dearer than its forward, and checkpointing recomputes the
motion twice.)

References: Cao et al. 2019, eq. (15) (penalised objective); Kingma & Ba 2015 (Adam); Griewank &
Walther 2000 (checkpointing, O(√S) memory); flexjax DESIGN §5–6, issue 6.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from flexjax import objective as obj
from flexjax import rollout
from flexjax.energy import elastic_energy, vibration_energy
from flexjax.integrate import StageDrive, gauss_step, initial_state
from flexjax.optim import pso

#: Simulation-equivalents charged per gradient evaluation (forward + backward through the
#: motion, two levels of checkpointing). Measured by benchmarks/bench_hybrid.py on experiment
#: A's move (lbr4, 10 waypoints × 4 joints, dt 4 ms, 2-core CPU): 13.5 ms per gradient and
#: point (17 points vmapped, the final loss and re-scoring included) against 2.04 ms per CP-PSO
#: fitness simulation (motion only, 128 particles vmapped), 6.60; rounded up.
GRADIENT_STEP_COST = 7.0

#: ``GradientHistory.status`` codes.
OK = 0
NONFINITE = 1  # a non-finite loss or gradient: iterate frozen from ``stopped_at`` on

LossFn = Callable[[rollout.Problem, jax.Array], jax.Array]
"""(problem, increments (N, n) [rad]) → scalar loss; pure JAX, differentiable in increments."""


class ArrivalEnergies(NamedTuple):
    """What the motion leaves at T (field names as in ``rollout.Metrics``)."""

    residual_elastic_energy: jax.Array  # V_d = ½ δ(T)ᵀ K δ(T) [J], paper eq. 12
    residual_vibration_energy: jax.Array  # E_vib at T [J], DESIGN §5
    newton_residual: jax.Array  # max over motion steps of the last Newton residual [Nm]
    ok: jax.Array  # bool: every quantity finite and Newton converged (as rollout.Metrics.ok)


class GradientHistory(NamedTuple):
    """Trace of one ``optimize_gradient`` run (leading batch axes under vmap)."""

    loss: jax.Array  # (steps + 1,) loss at x_0 … x_steps (after projection) [J]; NaN if frozen
    grad_norm: jax.Array  # (steps,) ‖∇loss‖₂ at x_0 … x_{steps−1} [J/rad]
    gradient_evaluations: jax.Array  # (steps,) int32 gradients per step (Adam 1; L-BFGS 1 + line
    #   search); 0 once frozen
    best_loss: jax.Array  # () lowest finite loss seen [J] (+inf if none)
    best_step: jax.Array  # () int32, index of the iterate returned
    status: jax.Array  # () int32, OK or NONFINITE
    stopped_at: jax.Array  # () int32, first step with a non-finite loss/gradient (steps if none)


# ----------------------------------------------------------------------------------------------
# The motion, differentiable with bounded memory.


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """How the backward pass through the motion scan bounds its memory (static, hashable).

    ``levels`` = L: the S steps are split into b = ⌈S^(1/L)⌉ segments, each segment (under
    ``jax.checkpoint``) again into b, and so on; at the last level every step is checkpointed.
    The backward pass then holds about L·b carries and one step's residuals, peak
    ≈ L·⌈S^(1/L)⌉·C + R, against S·R for the plain scan (C the carry, R the residuals of a
    step, R ≫ C), and recomputes the motion L times (L extra forward passes). L = 1
    checkpoints every step (S·C + R); L = 2 (default) gives O(√S·C).
    """

    levels: int = 2

    def __post_init__(self):
        if self.levels < 1:
            raise ValueError(f"checkpoint levels must be >= 1, got {self.levels}")

    def branching(self, n_steps: int) -> int:
        """b = ⌈S^(1/L)⌉, the segments per level."""
        return max(1, int(math.ceil(n_steps ** (1.0 / self.levels) - 1e-9)))


#: The default: two levels, ⌈√S⌉ segments of checkpointed steps.
DEFAULT_CHECKPOINT = Checkpoint()


def _checkpointed_scan(step, carry, index, levels: int):
    """``lax.scan(step, carry, index)`` (final carry only) with ``levels`` of checkpointing.

    The scan runs over step indices, and ``step`` reads its inputs (the basis rows) by index:
    the saved inputs of a checkpointed segment are then its few int32 indices, not a copy of
    its slice of the (S, s, N+2) basis arrays."""
    n = index.shape[0]
    if levels == 1 or n <= 1:
        inner = jax.checkpoint(step, prevent_cse=False)
        return jax.lax.scan(lambda c, i: (inner(c, i), None), carry, index)[0]
    b = Checkpoint(levels).branching(n)
    seg = -(-n // b)  # ⌈n / b⌉ steps per segment
    n_full = n // seg

    # Inside a scan the recomputation cannot be merged with the forward pass, so common
    # subexpression elimination need not be prevented (JAX docs on jax.checkpoint).
    @functools.partial(jax.checkpoint, prevent_cse=False)
    def segment(c, seg_index):
        return _checkpointed_scan(step, c, seg_index, levels - 1)

    head = index[: n_full * seg].reshape(n_full, seg)
    carry = jax.lax.scan(lambda c, i: (segment(c, i), None), carry, head)[0]
    if n_full * seg < n:
        carry = segment(carry, index[n_full * seg:])
    return carry


def arrival_energies(
    problem: rollout.Problem, increments: jax.Array,
    checkpoint: Checkpoint | None = DEFAULT_CHECKPOINT,
) -> ArrivalEnergies:
    """Simulates the motion only (no settle window) and returns the energies at T.

    The same steps as ``rollout.simulate`` (``gauss_step`` from rest at the start), so the values
    equal its ``residual_elastic_energy`` / ``residual_vibration_energy`` and its ``ok`` (Newton
    divergence detector included); only the bookkeeping of the settle window is dropped.

    Args:
      problem: the setup (its ``stiffness``, ``start_deflection``, ``target_deflection`` may be
        replaced, e.g. for a stiffness sample).
      increments: (N, n) waypoint increments [rad].
      checkpoint: static; ``None`` for one plain scan (reverse mode stores every step), else a
        ``Checkpoint``. Forward values do not depend on it.

    Returns:
      ``ArrivalEnergies``.
    """
    dyn = problem.dynamics
    w = rollout.waypoints(problem, increments)
    target = w[-1]
    state0 = initial_state(dyn, problem.start_deflection, w[0], problem.stages)
    carry0 = (state0, jnp.zeros((), target.dtype))

    def step(carry, i):
        state, res_max = carry
        drive = StageDrive(problem.basis_pos[i] @ w, problem.basis_vel[i] @ w,
                           problem.basis_acc[i] @ w)
        state, res = gauss_step(
            dyn, problem.stiffness, problem.damping, problem.step, state, drive,
            problem.newton_iterations,
        )
        return state, jnp.maximum(res_max, res)

    index = jnp.arange(problem.n_steps, dtype=jnp.int32)  # motion steps only: no settle window
    if checkpoint is None:
        carry = jax.lax.scan(lambda c, i: (step(c, i), None), carry0, index)[0]
    else:
        carry = _checkpointed_scan(step, carry0, index, checkpoint.levels)
    state_T, newton_residual = carry
    d_T, v_T = state_T.deflection, state_T.deflection_rate
    k = problem.stiffness
    v_d = elastic_energy(k, d_T)
    e_vib = vibration_energy(dyn, k, target, d_T, v_T, problem.target_deflection)
    finite = jnp.isfinite(v_d) & jnp.isfinite(e_vib) & jnp.isfinite(newton_residual)
    # The same divergence detector as rollout.simulate's ``ok``.
    ok = finite & (newton_residual <= rollout.newton_tolerance(problem))
    return ArrivalEnergies(v_d, e_vib, newton_residual, ok)


def energy_loss(
    objective: str = "residual_vibration_energy",
    margins: Callable[[jax.Array], jax.Array] | None = None,
    penalty_weight: float = obj.PAPER_PENALTY_WEIGHT,
    penalty_scale: Any = 1.0,
    checkpoint: Checkpoint | None = DEFAULT_CHECKPOINT,
) -> LossFn:
    """Loss F = f + smooth penalty (paper eq. 15 with squared violations), for gradients.

    Args:
      objective: an ``ArrivalEnergies`` field (``residual_vibration_energy`` or
        ``residual_elastic_energy``).
      margins: increments (N, n) → (m,) constraint margins (≥ 0 satisfied), or None.
      penalty_weight: K_penalty.
      penalty_scale: scalar or (m,) violation that costs K_penalty (e.g. the limits).
      checkpoint: of the motion scan (see ``arrival_energies``).

    Returns:
      loss_fn(problem, increments) → scalar [J]; NaN where the simulation failed.
    """
    if objective not in ("residual_vibration_energy", "residual_elastic_energy"):
        raise ValueError(f"gradient objective must be an energy at arrival, got {objective!r}")

    def loss(problem, increments):
        m = arrival_energies(problem, increments, checkpoint)
        f = getattr(m, objective)
        if margins is not None:
            f = f + obj.smooth_penalty(margins(increments), penalty_weight, penalty_scale)
        return jnp.where(m.ok, f, jnp.nan)

    return loss


# ----------------------------------------------------------------------------------------------
# Projected Adam.


def _project(x, bound):
    if bound is None:
        return x
    b = jnp.asarray(bound, x.dtype)
    b = jnp.reshape(b, (1,) * (x.ndim - b.ndim) + b.shape)
    return jnp.clip(x, -b, b)


SOLVERS = ("adam", "lbfgs")
#: L-BFGS: zoom line-search steps per iteration at most (each costs one gradient).
LBFGS_MAX_LINESEARCH_STEPS = 10


def optimize_gradient(
    problem: rollout.Problem,
    x0: jax.Array,
    loss_fn: LossFn,
    steps: int,
    learning_rate,
    bound=None,
    projection: bool = True,
    optimizer: optax.GradientTransformation | None = None,
    solver: str = "adam",
) -> tuple[jax.Array, GradientHistory]:
    """Minimises ``loss_fn(problem, x)`` over increments x (N, n) by projected Adam (or L-BFGS).

    Pure (jit and vmap it at the entry point; ``steps``, ``loss_fn`` and ``solver`` static). x0
    is projected first; after every step x ← clip(x, −bound, bound), so every iterate, and the
    result, satisfies |Δθ| ≤ bound exactly. A non-finite loss or gradient stops the progress: the
    iterate and the solver's state are frozen from there on, the status says ``NONFINITE`` and
    the best finite iterate seen is returned (x0 itself if even its loss is not finite).

    Args:
      problem: the setup, passed to ``loss_fn`` (a pytree: may be batched under vmap).
      x0: (N, n) starting increments [rad].
      loss_fn: (problem, x) → scalar loss.
      steps: number of iterations (static); Adam costs ``steps`` gradients + 1 forward.
      learning_rate: Adam's step size [rad] (≈ the largest change of one increment per step);
        a scalar or an optax schedule. Ignored by L-BFGS (its line search sets the step).
      bound: scalar, (n,) or (N, n) bound [rad] on |Δθ|, or None (no box).
      projection: clip onto the box after every step (False: leave bounds to the penalty).
      optimizer: another optax transformation (called as ``update(g, state, x)``) instead of
        ``optax.adam(learning_rate)``.
      solver: ``adam`` or ``lbfgs`` (``optax.lbfgs`` with a zoom line search of at most
        ``LBFGS_MAX_LINESEARCH_STEPS`` steps, each one more gradient; the clipping is applied to
        its accepted step, a heuristic: L-BFGS does not know the box).

    Returns:
      (x, history): the best iterate (N, n) and a ``GradientHistory``.

    References: Kingma & Ba 2015; Liu & Nocedal 1989 (L-BFGS); projected gradient, e.g.
    Bertsekas, Nonlinear Programming §2.3.
    """
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    lbfgs = solver == "lbfgs" and optimizer is None
    if lbfgs:
        opt = optax.lbfgs(linesearch=optax.scale_by_zoom_linesearch(
            max_linesearch_steps=LBFGS_MAX_LINESEARCH_STEPS))
    else:
        opt = optimizer if optimizer is not None else optax.adam(learning_rate)
    box = bound if projection else None
    x0 = _project(jnp.asarray(x0), box)
    dtype = x0.dtype
    inf = jnp.asarray(jnp.inf, dtype)
    value_and_grad = jax.value_and_grad(loss_fn, argnums=1)

    def value_fn(x):
        return loss_fn(problem, x)

    def body(carry, index):
        x, opt_state, best_x, best_loss, best_step, alive, stopped_at = carry
        loss, g = value_and_grad(problem, x)
        finite = jnp.isfinite(loss) & jnp.all(jnp.isfinite(g))
        better = finite & alive & (loss < best_loss)
        best_x = jnp.where(better, x, best_x)
        best_loss = jnp.where(better, loss, best_loss)
        best_step = jnp.where(better, index, best_step)
        g = jnp.where(finite, g, jnp.zeros_like(g))
        if lbfgs:
            safe_loss = jnp.where(finite, loss, 0.0)
            updates, new_state = opt.update(g, opt_state, x, value=safe_loss, grad=g,
                                            value_fn=value_fn)
            evaluations = 1 + optax.tree_utils.tree_get(new_state, "num_linesearch_steps")
        else:
            updates, new_state = opt.update(g, opt_state, x)
            evaluations = 1
        new_x = _project(optax.apply_updates(x, updates), box)
        keep = alive & finite
        x = jnp.where(keep, new_x, x)
        opt_state = jax.tree_util.tree_map(
            lambda new, old: jnp.where(keep, new, old), new_state, opt_state
        )
        stopped_at = jnp.where(alive & ~finite, index, stopped_at)
        record = (jnp.where(alive, loss, jnp.nan), jnp.where(alive, jnp.linalg.norm(g), jnp.nan),
                  jnp.where(alive, evaluations, 0).astype(jnp.int32))
        return (x, opt_state, best_x, best_loss, best_step, keep, stopped_at), record

    carry0 = (x0, opt.init(x0), x0, inf, jnp.zeros((), jnp.int32), jnp.asarray(True),
              jnp.asarray(steps, jnp.int32))
    carry, (losses, grad_norms, evaluations) = jax.lax.scan(
        body, carry0, jnp.arange(steps, dtype=jnp.int32)
    )
    x, _, best_x, best_loss, best_step, alive, stopped_at = carry
    final = loss_fn(problem, x)
    better = alive & jnp.isfinite(final) & (final < best_loss)
    best_x = jnp.where(better, x, best_x)
    best_loss = jnp.where(better, final, best_loss)
    best_step = jnp.where(better, jnp.asarray(steps, jnp.int32), best_step)
    history = GradientHistory(
        loss=jnp.concatenate([losses, jnp.where(alive, final, jnp.nan)[None]]),
        grad_norm=grad_norms,
        gradient_evaluations=evaluations,
        best_loss=best_loss,
        best_step=best_step,
        status=jnp.where(alive, OK, NONFINITE).astype(jnp.int32),
        stopped_at=stopped_at,
    )
    return best_x, history


# ----------------------------------------------------------------------------------------------
# Losses and penalties of a configured experiment.


def increment_bound(opt) -> float:
    """The box of the gradient path [rad]: the increment bound, else the PSO search box."""
    c = opt.setup.cfg.constraints
    if c.max_increment_deg is not None:
        return float(np.asarray(jnp.asarray(math.radians(c.max_increment_deg), opt.setup.dtype)))
    return float(np.max(np.asarray(opt.params.upper)))


def penalty_fn(opt, kind: str | None = None) -> Callable[[jax.Array], jax.Array]:
    """The constraint penalty of ``opt`` (an ``experiments.Optimisation``) as a function of the
    (..., m) margins, as ``make_optimisation`` builds it: ``sign`` (paper) or ``smooth`` with the
    limits as scales (default: the config's ``penalty_kind``)."""
    cfg = opt.setup.cfg
    o, c = cfg.optimizer, cfg.constraints
    kind = kind or o.penalty_kind
    dtype = opt.setup.dtype
    scale = []
    if c.max_increment_deg is not None:
        scale.append(np.full(opt.n_increment_constraints, math.radians(c.max_increment_deg)))
    if c.max_endpoint_error_mm is not None:
        scale.append(np.full(opt.setup.control_points.shape[0], 1e-3 * c.max_endpoint_error_mm))
    scale = jnp.asarray(np.concatenate(scale), dtype) if scale else None

    def penalty(m):
        if m.shape[-1] == 0:
            return jnp.zeros(m.shape[:-1], dtype)
        if kind == "sign":
            return obj.sign_penalty(m, o.penalty)
        return obj.smooth_penalty(m, o.penalty, scale)

    return penalty


def optimisation_loss(opt, checkpoint: Checkpoint | None = DEFAULT_CHECKPOINT) -> LossFn:
    """``energy_loss`` of a configured experiment: its objective plus the smooth penalty of its
    constraints (increment and Cartesian margins, K_penalty from the config)."""
    penalty = penalty_fn(opt, "smooth")
    objective = opt.setup.cfg.optimizer.objective

    def loss(problem, increments):
        m = arrival_energies(problem, increments, checkpoint)
        f = getattr(m, objective) + penalty(opt.margins(increments))
        return jnp.where(m.ok, f, jnp.nan)

    return loss


# ----------------------------------------------------------------------------------------------
# The hybrid.


class Polished(NamedTuple):
    """Outcome of ``polish`` for P starting points (leading axis P)."""

    position: jax.Array  # (P, D) polished increments, flattened like the swarm [rad]
    fitness: jax.Array  # (P,) their fitness under the swarm's fitness (+inf for NaN)
    history: GradientHistory  # leading axis P


class HybridResult(NamedTuple):
    """Outcome of ``hybrid`` for B seeds (leading axis B; none for a single seed)."""

    position: jax.Array  # (B, D) best increments, flattened point-major like the swarm [rad]
    fitness: jax.Array  # (B,) fitness of ``position`` under the swarm's fitness
    pso_fitness: jax.Array  # (B,) global best fitness after the PSO stage
    polished_fitness: jax.Array  # (B, k) swarm fitness of each polished point
    polished_from: jax.Array  # (B, k) that point's fitness before polishing
    from_gradient: jax.Array  # (B,) bool: the result is a polished point (not the PSO best)
    history: GradientHistory  # leading axes (B, k)
    pso_state: pso.SwarmState  # leading axis B, after the PSO stage
    pso_history: jax.Array  # (B, 1 + pso_iterations) global best fitness, initial swarm first
    simulations: Any  # (B,) numpy, simulation-equivalents per seed (see module docstring)
    pso_simulations: int  # of which the PSO stage


def hybrid_simulations(swarm: int, pso_iterations: int, polish_top_k: int, gradient_steps: int,
                       gradient_step_cost: float = GRADIENT_STEP_COST) -> float:
    """Simulation-equivalents per seed of ``hybrid``: the swarm's S (1 + iterations), then per
    polished point ``gradient_steps × cost`` + 1 (final loss) + 1 (re-scoring)."""
    return swarm * (1 + pso_iterations) + polish_top_k * polish_simulations(
        gradient_steps, gradient_step_cost)


def polish_simulations(gradient_steps: int,
                       gradient_step_cost: float = GRADIENT_STEP_COST) -> float:
    """Simulation-equivalents of polishing one point: the steps, the final loss, the re-score."""
    return gradient_steps * gradient_step_cost + 2


def pso_stage(opt, seeds: Sequence[int], iterations: int,
              fitness=None) -> tuple[pso.SwarmState, jax.Array]:
    """CP-PSO from the same initial swarm as ``experiments.run_pso`` (uniform in the box, the
    zero increment as particle 0), ``iterations`` steps, all seeds batched (leading axis B).

    Returns:
      (state, history (B, 1 + iterations)): the swarms and their global best fitness after the
      initial swarm and after each iteration.
    """
    fitness = opt.fitness if fitness is None else fitness
    S, D = opt.setup.cfg.optimizer.swarm, opt.params.lower.shape[0]
    include = jnp.zeros((1, D), opt.setup.dtype)

    def swarm(key):
        state = pso.init(key, opt.params, fitness, S, include=include)
        first = state.global_best_fitness
        state, history = pso.run(opt.params, state, fitness, iterations)
        return state, jnp.concatenate([first[None], history])

    keys = jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])
    return jax.jit(jax.vmap(swarm))(keys)


def top_personal_bests(state: pso.SwarmState, k: int) -> tuple[jax.Array, jax.Array]:
    """The k best personal bests of each swarm: positions (B, k, D) and fitness (B, k)."""
    order = jnp.argsort(state.best_fitness, axis=-1)[..., :k]
    positions = jnp.take_along_axis(state.best_position, order[..., None], axis=-2)
    return positions, jnp.take_along_axis(state.best_fitness, order, axis=-1)


def make_polisher(opt, gradient_steps: int, learning_rate: float | None = None, fitness=None,
                  loss_fn: LossFn | None = None,
                  checkpoint: Checkpoint | None = DEFAULT_CHECKPOINT, solver: str = "adam"):
    """A jitted ``polisher(problem, starts (P, D)) -> Polished``: projected Adam from each of P
    starting points at once (vmapped), every result then re-scored by the swarm's fitness (one
    vmapped call) so it compares with PSO results. Lower and compile it once to time runs.

    Args: as ``hybrid``.
    """
    o = opt.setup.cfg.optimizer
    fitness = opt.fitness if fitness is None else fitness
    loss_fn = optimisation_loss(opt, checkpoint) if loss_fn is None else loss_fn
    lr = o.learning_rate if learning_rate is None else float(learning_rate)
    N, n = opt.problem.n_waypoints, opt.problem.n_joints
    D = N * n
    bound = increment_bound(opt)

    def one(prob, x0):
        x, hist = optimize_gradient(prob, x0.reshape(N, n), loss_fn, gradient_steps, lr, bound,
                                    solver=solver)
        return x.reshape(D), hist

    def polisher(problem, starts):
        x, hist = jax.vmap(one, in_axes=(None, 0))(problem, starts.reshape(-1, D))
        scored = fitness(x)
        return Polished(x, jnp.where(jnp.isnan(scored), jnp.inf, scored), hist)

    return jax.jit(polisher)


def polish(opt, starts, gradient_steps: int, learning_rate: float | None = None,
           fitness=None, loss_fn: LossFn | None = None, problem: rollout.Problem | None = None,
           checkpoint: Checkpoint | None = DEFAULT_CHECKPOINT, solver: str = "adam") -> Polished:
    """``make_polisher(...)(problem, starts)``: polishes P points (P, D) [rad] at once."""
    problem = opt.problem if problem is None else problem
    fn = make_polisher(opt, gradient_steps, learning_rate, fitness, loss_fn, checkpoint, solver)
    return fn(problem, jnp.asarray(starts, opt.setup.dtype))


def hybrid(
    opt,
    seeds: int | Sequence[int],
    pso_iterations: int,
    gradient_steps: int,
    polish_top_k: int = 1,
    learning_rate: float | None = None,
    fitness=None,
    loss_fn: LossFn | None = None,
    problem: rollout.Problem | None = None,
    checkpoint: Checkpoint | None = DEFAULT_CHECKPOINT,
    gradient_step_cost: float = GRADIENT_STEP_COST,
    solver: str = "adam",
    simulations_per_evaluation: int = 1,
) -> HybridResult:
    """CP-PSO for ``pso_iterations``, then projected Adam on the best ``polish_top_k`` personal
    bests of each swarm, all seeds and points at once (vmapped).

    Args:
      opt: an ``experiments.Optimisation`` (swarm size, PSO parameters, fitness, margins).
      seeds: one PRNG seed or a sequence of B seeds (independent swarms, batched).
      pso_iterations: CP-PSO iterations of the first stage (config ``hybrid_pso_iterations``).
      gradient_steps: Adam steps per polished point (``gradient_steps``).
      polish_top_k: personal bests polished per swarm (1 ≤ k ≤ swarm size).
      learning_rate: Adam step [rad] (default the config's ``optimizer.learning_rate``).
      fitness: the swarm's (S, D) → (S,) fitness (default ``opt.fitness``; e.g. a robust one).
      loss_fn: the gradient loss (default ``optimisation_loss(opt)``; pass the matching robust
        loss with a robust fitness).
      problem: the problem passed to ``loss_fn`` (default ``opt.problem``).
      checkpoint: of the default loss's motion scan (see ``arrival_energies``).
      gradient_step_cost: simulation-equivalents charged per gradient evaluation.
      solver: ``adam`` or ``lbfgs`` (see ``optimize_gradient``; L-BFGS is charged for every
        line-search gradient too).
      simulations_per_evaluation: simulations per fitness or loss evaluation, for the count
        (M for a robust objective over M stiffness samples).

    Returns:
      ``HybridResult``; per seed the better of the PSO global best and the polished points,
      scored by ``fitness`` (so never worse than the PSO stage).
    """
    batched = not isinstance(seeds, (int, np.integer))
    seed_list = [int(s) for s in (seeds if batched else [seeds])]
    S = opt.setup.cfg.optimizer.swarm
    if not 1 <= polish_top_k <= S:
        raise ValueError(f"polish_top_k must be in 1..{S}, got {polish_top_k}")
    fitness = opt.fitness if fitness is None else fitness
    state, pso_history = pso_stage(opt, seed_list, pso_iterations, fitness)
    starts, start_fitness = top_personal_bests(state, polish_top_k)  # (B, k, D), (B, k)
    B, D = len(seed_list), starts.shape[-1]
    out = polish(opt, starts.reshape(B * polish_top_k, D), gradient_steps, learning_rate,
                 fitness, loss_fn, problem, checkpoint, solver)
    scored = out.fitness.reshape(B, polish_top_k)
    polished = out.position.reshape(B, polish_top_k, D)
    hist = jax.tree_util.tree_map(lambda a: a.reshape((B, polish_top_k) + a.shape[1:]),
                                  out.history)
    best_k = jnp.argmin(scored, axis=1)
    best_polished = jnp.take_along_axis(scored, best_k[:, None], axis=1)[:, 0]
    use = best_polished < state.global_best_fitness
    pos = jnp.where(use[:, None], polished[jnp.arange(B), best_k], state.global_best_position)
    fit = jnp.where(use, best_polished, state.global_best_fitness)
    evaluations = np.asarray(hist.gradient_evaluations).sum(axis=(1, 2))  # (B,)
    sims = simulations_per_evaluation * (
        S * (1 + pso_iterations) + polish_top_k * 2 + gradient_step_cost * evaluations)
    result = HybridResult(
        position=pos, fitness=fit, pso_fitness=state.global_best_fitness,
        polished_fitness=scored, polished_from=start_fitness, from_gradient=use,
        history=hist, pso_state=state, pso_history=pso_history, simulations=sims,
        pso_simulations=simulations_per_evaluation * S * (1 + pso_iterations),
    )
    if batched:
        return result
    return result._replace(**{
        f: jax.tree_util.tree_map(lambda a: a[0], getattr(result, f))
        for f in ("position", "fitness", "pso_fitness", "polished_fitness", "polished_from",
                  "from_gradient", "history", "pso_state", "pso_history", "simulations")
    })


def run_gradient(opt, x0=None, steps: int | None = None, learning_rate: float | None = None,
                 checkpoint: Checkpoint | None = DEFAULT_CHECKPOINT,
                 loss_fn: LossFn | None = None, solver: str = "adam") -> Polished:
    """The gradient path alone on a configured experiment (method ``gradient``): projected Adam
    from x0 (N, n) (default zero increments, the initial trajectory) for ``steps`` (default the
    config's ``gradient_steps``). Returns ``Polished`` with P = 1."""
    o = opt.setup.cfg.optimizer
    N, n = opt.problem.n_waypoints, opt.problem.n_joints
    x0 = jnp.zeros((N, n), opt.setup.dtype) if x0 is None else jnp.asarray(x0, opt.setup.dtype)
    steps = o.gradient_steps if steps is None else int(steps)
    return polish(opt, x0.reshape(1, N * n), steps, learning_rate, None, loss_fn, None,
                  checkpoint, solver)


class BestState(NamedTuple):
    """The fields of ``pso.SwarmState`` that ``experiments.evaluate_and_write`` reads, for the
    gradient and hybrid methods (leading axis B, one per seed)."""

    global_best_position: jax.Array  # (B, D) [rad]
    global_best_fitness: jax.Array  # (B,)
    iteration: jax.Array  # (B,) int32: PSO iterations + gradient steps
    evaluations: jax.Array  # (B,) int32: simulation-equivalents, rounded up


def run_method(opt, seeds: Sequence[int], fitness=None, loss_fn: LossFn | None = None,
               checkpoint: Checkpoint | None = DEFAULT_CHECKPOINT, solver: str = "adam") -> dict:
    """``optimizer.method`` = ``gradient`` or ``hybrid`` on a configured experiment, returning
    the same dict as ``experiments.run_pso`` (``state`` a ``BestState``), so that
    ``evaluate_and_write`` publishes it unchanged.

    ``gradient``: projected Adam from the initial trajectory (zero increments) for
    ``gradient_steps`` (deterministic: every seed gives the same result, run once).
    ``hybrid``: ``hybrid(opt, seeds, hybrid_pso_iterations, gradient_steps, polish_top_k=1)``.
    With ``robust_stiffness_rel > 0`` and ``robust_samples > 1`` the gradient loss is the robust
    one (``robust.optimisation_robust_loss``); pass ``robust.configured(opt)`` so that the swarm's
    fitness is robust too.

    ``history`` per seed: the PSO stage's global best per iteration (hybrid), then per gradient
    step the best of it and the polished points' loss so far (smooth penalty; equal to the
    fitness for feasible points). ``evaluations`` counts simulation-equivalents
    (``GRADIENT_STEP_COST`` per gradient step; × ``robust_samples`` for a robust objective).
    """
    o = opt.setup.cfg.optimizer
    seeds = [int(s) for s in seeds]
    per_evaluation = o.robust_samples if o.robust else 1
    if loss_fn is None and o.robust:
        from flexjax.optim import robust  # robust builds on this module

        loss_fn = robust.optimisation_robust_loss(
            opt, o.robust_stiffness_rel, o.robust_samples, o.robust_mode, checkpoint=checkpoint)
    t0 = time.perf_counter()
    B = len(seeds)
    if o.method == "gradient":
        out = run_gradient(opt, steps=o.gradient_steps, checkpoint=checkpoint, loss_fn=loss_fn,
                           solver=solver)
        loss = np.asarray(out.history.loss)[0]
        best = np.minimum.accumulate(np.where(np.isfinite(loss), loss, np.inf))
        position = jnp.broadcast_to(out.position[0], (B,) + out.position.shape[1:])
        fit = jnp.broadcast_to(out.fitness[0], (B,))
        iters = o.gradient_steps
        sims = per_evaluation * (
            2 + GRADIENT_STEP_COST * float(np.asarray(out.history.gradient_evaluations).sum()))
        history = [best.tolist() for _ in seeds]
    elif o.method == "hybrid":
        r = hybrid(opt, seeds, o.hybrid_pso_iterations, o.gradient_steps, 1, fitness=fitness,
                   loss_fn=loss_fn, checkpoint=checkpoint, solver=solver,
                   simulations_per_evaluation=per_evaluation)
        position, fit = r.position, r.fitness
        pso_hist = np.asarray(r.pso_history)  # (B, 1 + iters)
        loss = np.asarray(r.history.loss)[:, 0]  # (B, steps + 1)
        loss = np.minimum.accumulate(np.where(np.isfinite(loss), loss, np.inf), axis=1)
        tail = np.minimum(pso_hist[:, -1:], loss[:, 1:])
        history = [np.concatenate([pso_hist[b], tail[b]]).tolist() for b in range(B)]
        iters = o.hybrid_pso_iterations + o.gradient_steps
        sims = float(np.max(r.simulations))
    else:
        raise ValueError(f"run_method: method must be 'gradient' or 'hybrid', got {o.method!r}")
    wall = time.perf_counter() - t0
    state = BestState(
        global_best_position=jnp.asarray(position),
        global_best_fitness=jnp.asarray(fit),
        iteration=jnp.full((B,), iters, jnp.int32),
        evaluations=jnp.full((B,), int(math.ceil(sims)), jnp.int32),
    )
    return {
        "state": state,
        "seeds": seeds,
        "history": history,
        "evaluations": int(math.ceil(sims)) * B,
        "wall_time_s": wall,
        "run_time_s": wall,
        "compile_time_s": None,  # included in wall_time_s (compiled and run in one call)
        "iterations_done": iters,
        "resumed_from_iteration": 0,
        "method": o.method,
        "simulations_per_gradient_step": GRADIENT_STEP_COST,
    }
