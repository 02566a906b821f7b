"""Robust trajectory optimisation: the objective over a sampled set of joint stiffnesses.

The stiffness K of a real arm is known to perhaps ±20 % per joint; a trajectory tuned to the
nominal K cancels vibration at the nominal mode frequencies and may leave much more at others.
The robust objective is the mean or the worst case of the residual energy over M stiffness
samples K_i = K ⊙ (1 + r_i), r_i ∈ [−rel, rel]ⁿ, each with its own static deflections at start
and target (they depend on K), evaluated for the whole swarm in one call: a vmap over samples of
a vmap over particles, (M, S) simulations.

Samples (``stiffness_samples``), fixed and seeded so the objective is deterministic, the
nominal K first: the box's corners (M = 2ⁿ + 1), the half-fraction of them in which every pair
of joints takes all four extreme combinations (M = 2ⁿ⁻¹ + 1: 9 for four joints; for n = 2 only
the two diagonal corners), or a Latin
hypercube whose levels include every joint's extremes (other M). The worst case of a
trajectory tuned to fewer, interior samples is easily elsewhere: on experiment A a worst-of-9
Latin-hypercube optimum left 2.8× the nominal optimum's worst E_vib over the 3⁴ grid.

``stiffness_grid`` gives a full-factorial grid (levelsⁿ points) for reporting E_vib across the
range (``stiffness_report``), independent of the samples optimised over.

References: Cao et al. 2019, eq. (15) (penalised objective); McKay, Beckman & Conover 1979
(Latin hypercube sampling); flexjax DESIGN §5, issue 6.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from flexjax import objective as obj
from flexjax import rollout
from flexjax.energy import static_deflection
from flexjax.optim import gradient

SCHEMES = ("auto", "lhs", "corners", "half-corners")
MODES = ("mean", "worst")


class StiffnessSet(NamedTuple):
    """M stiffness samples with the static deflections belonging to each."""

    stiffness: jax.Array  # (M, n) K [Nm/rad]
    start_deflection: jax.Array  # (M, n) static δ at the start [rad]
    target_deflection: jax.Array  # (M, n) static δ* at the target [rad]


def _half_fraction(n: int) -> np.ndarray:
    """(2ⁿ⁻¹, n) ±1 rows of the half-fraction two-level design: the full design of the first
    n − 1 joints, the last joint the product of the others (resolution n)."""
    if n == 1:
        return np.array([[-1.0], [1.0]])
    base = np.array(list(itertools.product((-1.0, 1.0), repeat=n - 1)))
    return np.concatenate([base, np.prod(base, axis=1, keepdims=True)], axis=1)


def default_scheme(n_joints: int, count: int) -> str:
    """``auto``'s choice: the corner design of M = count samples if there is one, else ``lhs``."""
    if count == 2 ** n_joints + 1:
        return "corners"
    if n_joints > 1 and count == 2 ** (n_joints - 1) + 1:
        return "half-corners"
    return "lhs"


def stiffness_samples(stiffness, rel: float, count: int, seed: int = 0,
                      scheme: str = "auto") -> np.ndarray:
    """(M, n) stiffness samples [Nm/rad] about the nominal ``stiffness`` (n,), row 0 nominal.

    Args:
      stiffness: (n,) nominal K [Nm/rad].
      rel: relative half-width of the box, K ⊙ (1 ± rel).
      count: M ≥ 1 (1 gives the nominal K alone); ignored by ``corners`` / ``half-corners``.
      seed: numpy seed of the Latin hypercube's pairing.
      scheme: ``corners`` (nominal + the 2ⁿ corners), ``half-corners`` (nominal + the 2ⁿ⁻¹ corners
        of the half-fraction design, in which every pair of joints takes all four extreme
        combinations where n ≥ 3; for n = 2 only the two diagonal corners), ``lhs`` (nominal + a
        Latin hypercube of M − 1 points on the levels linspace(−rel, rel, M − 1) of every joint, the
        pairing seeded), or ``auto``: the corner design whose size is M (M = 2ⁿ + 1 or 2ⁿ⁻¹ + 1),
        else ``lhs``.

    Returns:
      (M, n) numpy float64.
    """
    k = np.asarray(stiffness, dtype=np.float64)
    n = k.shape[0]
    if rel < 0:
        raise ValueError(f"rel must be >= 0, got {rel}")
    if scheme == "auto":
        scheme = default_scheme(n, count)
    if scheme == "corners":
        offsets = np.array(list(itertools.product((-1.0, 1.0), repeat=n)))
    elif scheme == "half-corners":
        offsets = _half_fraction(n)
    elif scheme == "lhs":
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        m = count - 1
        levels = np.linspace(-1.0, 1.0, m) if m > 1 else -np.ones(m)
        rng = np.random.default_rng(seed)
        offsets = np.stack([rng.permutation(levels) for _ in range(n)], axis=1).reshape(m, n)
    else:
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    rows = np.concatenate([np.zeros((1, n)), offsets], axis=0)
    return k[None, :] * (1.0 + rel * rows)


def stiffness_grid(stiffness, rel: float, levels: int = 3) -> np.ndarray:
    """(levelsⁿ, n) full-factorial grid K ⊙ (1 + r), r_j ∈ linspace(−rel, rel, levels)."""
    k = np.asarray(stiffness, dtype=np.float64)
    axis = np.linspace(-rel, rel, levels) if levels > 1 else np.zeros(1)
    rows = np.array(list(itertools.product(axis, repeat=k.shape[0])))
    return k[None, :] * (1.0 + rows)


def _deflections(problem: rollout.Problem, stiffness: jax.Array) -> StiffnessSet:
    dyn = problem.dynamics
    start, target = problem.base_waypoints[0], problem.base_waypoints[-1]
    d0 = jax.vmap(lambda k: static_deflection(dyn, k, start))(stiffness)
    dt = jax.vmap(lambda k: static_deflection(dyn, k, target))(stiffness)
    return StiffnessSet(stiffness, d0, dt)


_deflections_jit = jax.jit(_deflections)


def make_stiffness_set(problem: rollout.Problem, stiffness) -> StiffnessSet:
    """The samples (M, n) [Nm/rad] as device arrays, with their static deflections (start and
    target of ``problem``), computed once."""
    k = jnp.asarray(stiffness, problem.stiffness.dtype)
    if k.ndim != 2 or k.shape[1] != problem.n_joints:
        raise ValueError(f"stiffness must be (M, {problem.n_joints}), got {k.shape}")
    return _deflections_jit(problem, k)


def with_sample(problem: rollout.Problem, stiffness, start_deflection, target_deflection):
    """``problem`` with one stiffness sample K (n,) [Nm/rad] and its static deflections at start
    and target (n,) [rad]."""
    return dataclasses.replace(problem, stiffness=stiffness, start_deflection=start_deflection,
                               target_deflection=target_deflection)


def _aggregate(values: jax.Array, mode: str) -> jax.Array:
    if mode == "mean":
        return jnp.mean(values, axis=0)
    if mode == "worst":
        return jnp.max(values, axis=0)
    raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def sampled_metrics(problem: rollout.Problem, samples: StiffnessSet, increments: jax.Array,
                    tip: bool = False) -> rollout.Metrics:
    """``rollout.simulate`` of increments (..., N, n) under every sample: Metrics (M, ...)."""
    lead = increments.shape[:-2]
    flat = increments.reshape((-1,) + increments.shape[-2:])

    def one(k, d0, dt):
        p = with_sample(problem, k, d0, dt)
        return jax.vmap(lambda x: rollout.simulate(p, x, tip=tip))(flat)

    m = jax.vmap(one)(*samples)
    return jax.tree_util.tree_map(lambda a: a.reshape(a.shape[:1] + lead), m)


def relative_offsets(n: int, rel: float, count: int, seed: int = 0,
                     scheme: str = "auto") -> np.ndarray:
    """(M, n) relative stiffness offsets r_i (K_i = K ⊙ (1 + r_i)), row 0 zero: the
    ``stiffness_samples`` of a unit stiffness, minus one."""
    return stiffness_samples(np.ones(n), rel, count, seed, scheme) - 1.0


def robust_fitness_of(opt, rel: float, samples: int, mode: str = "mean", seed: int = 0,
                      scheme: str = "auto"):
    """``robust_fitness`` as a function of the problem too: fitness_of(problem, x (S, D)) →
    (S,), the samples taken relative to ``problem.stiffness`` and their static deflections
    solved inside (2M small Newton solves per call), so it vmaps over a batch of tasks like
    ``Optimisation.fitness_of``."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    n, N = opt.problem.n_joints, opt.problem.n_waypoints
    offsets = relative_offsets(n, rel, samples, seed, scheme)
    penalty = gradient.penalty_fn(opt)
    field = opt.setup.cfg.optimizer.objective

    def fitness_of(problem, x):
        k = problem.stiffness[None, :] * (1.0 + jnp.asarray(offsets, problem.stiffness.dtype))
        sset = _deflections(problem, k)
        inc = x.reshape(x.shape[0], N, n)
        if field in rollout.AT_ARRIVAL:  # energies at T: no settle window needed
            problem = rollout.motion_only(problem)
        m = sampled_metrics(problem, sset, inc)
        f = jnp.where(m.ok, getattr(m, field), jnp.inf)
        return _aggregate(f, mode) + penalty(opt.margins(inc))

    return fitness_of


def robust_fitness(opt, rel: float, samples: int, mode: str = "mean", seed: int = 0,
                   scheme: str = "auto"):
    """CP-PSO fitness (S, D) → (S,) of the robust objective: the mean or worst over the stiffness
    samples of the configured energy, plus the configured constraint penalty (once: the
    constraints do not depend on K). A failed simulation under any sample gives +inf.

    Args:
      opt: an ``experiments.Optimisation``.
      rel: relative stiffness spread (config ``optimizer.robust_stiffness_rel``).
      samples: M (``robust_samples``).
      mode: ``mean`` or ``worst`` (``robust_mode``).
      seed, scheme: of ``stiffness_samples``.

    Returns:
      fitness(x); one call runs M × S simulations (vmap over samples of a vmap over particles).
    """
    fitness_of = robust_fitness_of(opt, rel, samples, mode, seed, scheme)
    problem = opt.problem

    def fitness(x):
        return fitness_of(problem, x)

    return fitness


def robust_loss(samples: StiffnessSet, mode: str = "mean",
                objective: str = "residual_vibration_energy", margins=None,
                penalty_weight: float = obj.PAPER_PENALTY_WEIGHT, penalty_scale=1.0,
                checkpoint: gradient.Checkpoint | None = gradient.DEFAULT_CHECKPOINT,
                ) -> gradient.LossFn:
    """Gradient loss of the robust objective: mean or max over samples of the energy at arrival
    (``gradient.arrival_energies``, checkpointed), plus the smooth penalty. The max has a
    subgradient (that of the worst sample). NaN if any sample fails."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")

    def loss(problem, increments):
        def one(k, d0, dt):
            return gradient.arrival_energies(with_sample(problem, k, d0, dt), increments,
                                             checkpoint)

        m = jax.vmap(one)(*samples)
        f = jnp.where(m.ok, getattr(m, objective), jnp.nan)
        total = _aggregate(f, mode)
        if margins is not None:
            total = total + obj.smooth_penalty(margins(increments), penalty_weight, penalty_scale)
        return total

    return loss


def optimisation_robust_loss(opt, rel: float, samples: int, mode: str = "mean", seed: int = 0,
                             scheme: str = "auto",
                             checkpoint: gradient.Checkpoint | None = gradient.DEFAULT_CHECKPOINT):
    """``robust_loss`` of a configured experiment (its objective, margins and K_penalty), on
    the same samples as ``robust_fitness(opt, rel, samples, mode, seed, scheme)``."""
    problem = opt.problem
    sset = make_stiffness_set(
        problem, stiffness_samples(np.asarray(problem.stiffness), rel, samples, seed, scheme)
    )
    smooth = gradient.penalty_fn(opt, "smooth")
    inner = robust_loss(sset, mode, opt.setup.cfg.optimizer.objective, None,
                        checkpoint=checkpoint)

    def loss(problem, increments):
        return inner(problem, increments) + smooth(opt.margins(increments))

    return loss


@jax.jit
def _grid_metrics(problem, samples, increments):
    return sampled_metrics(problem, samples, increments[None], tip=False)


def energies_over_stiffness(problem: rollout.Problem, increments, stiffness,
                            objective: str = "residual_vibration_energy") -> np.ndarray:
    """The energy (M,) [J] of one trajectory (increments (N, n)) under each stiffness (M, n);
    NaN where the simulation failed."""
    sset = make_stiffness_set(problem, stiffness)
    inc = jnp.asarray(increments, problem.stiffness.dtype)
    m = jax.device_get(_grid_metrics(problem, sset, inc))
    return np.where(np.asarray(m.ok)[:, 0], np.asarray(getattr(m, objective))[:, 0], np.nan)


def stiffness_report(problem: rollout.Problem, increments, rel: float = 0.2, levels: int = 3,
                     extra=None, objective: str = "residual_vibration_energy") -> dict:
    """E_vib of a trajectory across the stiffness box K ⊙ (1 ± rel): the nominal value and the
    worst, mean and median over the nominal K, the levelsⁿ grid and ``extra`` (M', n) stiffness
    rows: n_samples = 1 + levelsⁿ + M' (for odd ``levels`` the grid's centre is the nominal
    again, so it counts twice in the mean and median).

    Returns:
      dict with ``nominal_J``, ``worst_J``, ``mean_J``, ``median_J``, ``best_J``,
      ``worst_stiffness_rel`` (the worst sample's K / K_nominal − 1 per joint), ``n_samples`` and
      ``failed`` (count of non-finite samples, counted as worst).
    """
    k0 = np.asarray(problem.stiffness, dtype=np.float64)
    grid = stiffness_grid(k0, rel, levels)
    if extra is not None:
        grid = np.concatenate([grid, np.asarray(extra, dtype=np.float64)], axis=0)
    grid = np.concatenate([k0[None, :], grid], axis=0)
    e = energies_over_stiffness(problem, increments, grid, objective)
    failed = int(np.sum(~np.isfinite(e)))
    worst_i = int(np.argmax(np.where(np.isfinite(e), e, np.inf)))
    finite = e[np.isfinite(e)]
    return {
        "nominal_J": float(e[0]),
        "worst_J": float(np.inf) if failed else float(e[worst_i]),
        "mean_J": float(np.mean(finite)) if finite.size else float("nan"),
        "median_J": float(np.median(finite)) if finite.size else float("nan"),
        "best_J": float(np.min(finite)) if finite.size else float("nan"),
        "worst_stiffness_rel": (grid[worst_i] / k0 - 1.0).tolist(),
        "n_samples": int(grid.shape[0]),
        "failed": failed,
    }


def configured(opt):
    """``opt`` with its fitness made robust when the config asks for it
    (``optimizer.robust_stiffness_rel`` > 0 and ``robust_samples`` > 1: the ``robust_mode`` of
    E over ``robust_samples`` samples), else ``opt`` itself. Replaces ``fitness`` and, where the
    ``Optimisation`` has it, ``fitness_of`` (task batches)."""
    o = opt.setup.cfg.optimizer
    if not o.robust:
        return opt
    fitness_of = robust_fitness_of(opt, o.robust_stiffness_rel, o.robust_samples, o.robust_mode)
    problem = opt.problem
    fields = {"fitness": lambda x: fitness_of(problem, x)}
    if "fitness_of" in {f.name for f in dataclasses.fields(opt)}:
        fields["fitness_of"] = fitness_of
    return dataclasses.replace(opt, **fields)


def robustness_report(problems: dict, rel: float, levels: int = 3) -> dict:
    """``stiffness_report`` of several trajectories: name → (problem, increments (N, n)), e.g.
    the initial, quintic, cycloid and optimised ones of ``experiments.evaluate_and_write``."""
    return {name: stiffness_report(p, x, rel, levels) for name, (p, x) in problems.items()}
