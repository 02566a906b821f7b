"""Issue 6, acceptance 1–2 (and the memory of the backward pass), on experiment A's move at a
small scale that runs on a CPU: ``fast_a`` (lbr4, T = 2 s, 10 waypoints × 4 joints, 2° bound)
with dt = 4 ms and a swarm of 16.

Sections (``--sections``, default all three):

* ``hybrid``: CP-PSO alone against the hybrid (CP-PSO for ``--hybrid-pso-iterations``, then
  projected Adam on the best ``--top-k`` personal bests) at the same number of simulations, 8
  seeds batched, median over seeds. The hybrid's PSO stage *is* the first chunk of the CP-PSO-
  alone run (same seeds, same initial swarm; ``pso.run`` in chunks gives the same state as at
  once), so the two share it. Simulations are counted per seed: CP-PSO S per iteration (plus S
  for the initial swarm); a gradient step is charged its measured cost in simulations, the wall
  time of one gradient of one point divided by that of one CP-PSO fitness simulation, both
  taken from these runs (compiled first; the gradient's from the polish run, which includes the
  final loss and the re-scoring, so it errs high). The number of Adam steps is fixed beforehand
  from ``--planned-step-cost``; the comparison then uses the measured cost, and CP-PSO alone is
  read off its history at the hybrid's simulation count.
* ``robust``: the hybrid (CP-PSO, then Adam from each swarm's best and from the initial
  trajectory) on the robust objective, the worst E_vib over 9 stiffness samples within ±20 % per
  joint (nominal + the 8 half-fraction corners, ``robust.stiffness_samples``), against the nominal
  optimum (the best hybrid trajectory of the first section, or a CP-PSO run), the initial spline
  and the point-to-point baselines (quintic, cycloid; no input shaping). Each trajectory's E_vib
  is evaluated over the full-factorial grid of 3⁴ stiffness levels {0.8, 1, 1.2} per joint plus
  64 independent uniform samples in the box (seed 12345, not the optimised set).
* ``memory``: peak temporary memory (XLA's buffer assignment, ``memory_analysis()`` of the
  compiled function, one trajectory; the inputs, e.g. the basis arrays of S·0.6 kB, are the same
  for all and not counted) of the forward simulation and of the gradient, plain and with L = 1,
  2, 3 levels of checkpointing, at S = 500 motion steps (this move) and S = 5000 (T = 20 s).

Usage::

    python benchmarks/bench_hybrid.py [--json PATH] [--sections hybrid,robust,memory] [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402

from flexjax import baselines, rollout  # noqa: E402
from flexjax.experiments import make_optimisation, make_problem, make_setup  # noqa: E402
from flexjax.io import config as cfgmod  # noqa: E402
from flexjax.optim import gradient, pso, robust  # noqa: E402

EVAL_SEED = 12345
EVAL_RANDOM = 64


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def small_a(swarm: int, dt: float = 0.004, duration: float | None = None, **over):
    """fast_a at the benchmark's scale (10 waypoints, dt 4 ms, the given swarm)."""
    o = {"simulation.dt": dt, "optimizer.swarm": swarm, "task.waypoints": 10, **over}
    if duration is not None:
        o["task.duration_s"] = duration
    return cfgmod.with_overrides(cfgmod.load_config("fast_a"), o)


class Swarms:
    """CP-PSO for B seeds at once, compiled per chunk length, timed per iteration."""

    def __init__(self, opt, seeds, fitness=None):
        self.opt = opt
        self.fitness = opt.fitness if fitness is None else fitness
        S, D = opt.setup.cfg.optimizer.swarm, opt.params.lower.shape[0]
        include = jnp.zeros((1, D), opt.setup.dtype)
        keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
        init = jax.jit(jax.vmap(lambda k: pso.init(k, opt.params, self.fitness, S, include)))
        t0 = time.perf_counter()
        init_c = init.lower(keys).compile()
        self.compile_s = time.perf_counter() - t0
        self.state = init_c(keys)
        self.history = [np.asarray(self.state.global_best_fitness)[:, None]]
        self._run = {}
        self.run_s, self.iterations = 0.0, 0

    def advance(self, n: int):
        if n not in self._run:
            t0 = time.perf_counter()
            fn = jax.jit(jax.vmap(lambda st: pso.run(self.opt.params, st, self.fitness, n)))
            self._run[n] = fn.lower(self.state).compile()
            self.compile_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        self.state, hist = self._run[n](self.state)
        hist = np.asarray(hist)
        self.run_s += time.perf_counter() - t0
        self.iterations += n
        self.history.append(hist)
        return self.state

    def best_after(self, iterations: int) -> np.ndarray:
        """(B,) global best fitness after that many iterations (0: the initial swarm)."""
        return np.concatenate(self.history, axis=1)[:, iterations]


def _stats(x) -> dict:
    x = np.asarray(x, dtype=np.float64)
    return {"median": float(np.median(x)), "min": float(x.min()), "max": float(x.max())}


# ---------------------------------------------------------------------------------------------
# Hybrid vs CP-PSO alone.


def section_hybrid(args) -> dict:
    cfg = small_a(args.swarm)
    opt = make_optimisation(make_setup(cfg))
    S = args.swarm
    seeds = list(range(args.seeds))
    B, k, Ih = len(seeds), args.top_k, args.hybrid_pso_iterations
    D = opt.params.lower.shape[0]
    budget = S * (1 + args.pso_iterations)
    steps = int((budget - S * (1 + Ih) - 2 * k) // (k * args.planned_step_cost))
    log(f"hybrid: budget {budget} simulations/seed; PSO stage {Ih} it, then {k} × {steps} "
        f"Adam steps (lr {args.lr:g} rad)")

    swarms = Swarms(opt, seeds)
    stage = swarms.advance(Ih)  # the hybrid's PSO stage, shared
    log(f"PSO stage done ({swarms.compile_s:.0f} s compile, {swarms.run_s:.1f} s run)")

    starts, start_fit = gradient.top_personal_bests(stage, k)
    starts = starts.reshape(B * k, D)
    zero = jnp.zeros((1, D), opt.setup.dtype)  # the gradient path alone from the initial one
    all_starts = jnp.concatenate([starts, zero], axis=0)
    polisher = gradient.make_polisher(opt, steps, args.lr)
    t0 = time.perf_counter()
    polisher_c = polisher.lower(opt.problem, all_starts).compile()
    polish_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = polisher_c(opt.problem, all_starts)
    polished_fit = np.asarray(out.fitness)
    polish_run = time.perf_counter() - t0
    log(f"polish done ({polish_compile:.0f} s compile, {polish_run:.1f} s run)")

    lbfgs = None
    if args.lbfgs:
        it_l = max(1, int(round(steps / args.lbfgs_evals_per_iteration)))
        pl = gradient.make_polisher(opt, it_l, solver="lbfgs")
        t0 = time.perf_counter()
        pl_c = pl.lower(opt.problem, starts).compile()
        l_compile = time.perf_counter() - t0
        t0 = time.perf_counter()
        out_l = pl_c(opt.problem, starts)
        l_fit = np.asarray(out_l.fitness).reshape(B, k)
        l_run = time.perf_counter() - t0
        l_evals = np.asarray(out_l.history.gradient_evaluations).sum(axis=-1).reshape(B, k)
        lbfgs = {"iterations": it_l, "fit": l_fit, "evals": l_evals, "compile_s": l_compile,
                 "run_s": l_run}
        log(f"L-BFGS polish done ({l_compile:.0f} s compile, {l_run:.1f} s run; gradient "
            f"evaluations per point {l_evals.min()}–{l_evals.max()})")

    # CP-PSO alone: continue the same swarms to the budget (+ margin for the measured cost).
    remaining = args.pso_iterations - Ih
    more = int(math.ceil(1.5 * remaining))
    done = 0
    while done < more:
        n = min(Ih, more - done)
        swarms.advance(n)
        done += n
    log(f"CP-PSO alone done: {swarms.iterations} it ({swarms.run_s:.1f} s run in all)")

    per_sim = swarms.run_s / (swarms.iterations * S * B)
    P = B * k + 1
    per_step = polish_run / (steps * P)
    cost = per_step / per_sim
    sims = gradient.hybrid_simulations(S, Ih, k, steps, cost)
    sims_planned = gradient.hybrid_simulations(S, Ih, k, steps, args.planned_step_cost)
    it_equal = min(int(math.ceil(sims / S)) - 1, swarms.iterations)

    pf = polished_fit[: B * k].reshape(B, k)
    stage_best = np.asarray(stage.global_best_fitness)
    hybrid_fit = np.minimum(stage_best, pf.min(axis=1))
    pso_equal = swarms.best_after(it_equal)
    pso_budget = swarms.best_after(args.pso_iterations)
    use = pf.min(axis=1) < stage_best
    positions = np.asarray(out.position)[: B * k].reshape(B, k, D)
    best_pos = np.where(use[:, None], positions[np.arange(B), pf.argmin(axis=1)],
                        np.asarray(stage.global_best_position))
    margins = np.asarray(opt.margins(jnp.asarray(best_pos).reshape(B, 10, 4)))
    bound = gradient.increment_bound(opt)
    grad_only = float(polished_fit[-1])
    if lbfgs is not None:
        l_sims = S * (1 + Ih) + (lbfgs["evals"] * cost + 2).sum(axis=1)  # (B,)
        l_hybrid = np.minimum(stage_best, lbfgs["fit"].min(axis=1))
        l_it = np.minimum(np.ceil(l_sims / S).astype(int) - 1, swarms.iterations)
        l_pso = np.array([swarms.best_after(int(i))[b] for b, i in enumerate(l_it)])
        lbfgs_result = {
            "iterations": lbfgs["iterations"],
            "max_linesearch_steps": gradient.LBFGS_MAX_LINESEARCH_STEPS,
            "gradient_evaluations_per_point": _stats(lbfgs["evals"]),
            "simulations_per_seed": _stats(l_sims),
            "hybrid": _stats(l_hybrid),
            "pso_alone_equal_simulations": _stats(l_pso),
            "hybrid_over_pso_equal": _stats(l_hybrid / l_pso),
            "hybrid_wins": int(np.sum(l_hybrid < l_pso)),
            "wall_time_per_gradient_evaluation_s": lbfgs["run_s"] / lbfgs["evals"].sum(),
            "per_seed": {"hybrid": l_hybrid.tolist(), "simulations": l_sims.tolist(),
                         "pso_alone_equal_simulations": l_pso.tolist()},
            "timing_s": {"compile": lbfgs["compile_s"], "run": lbfgs["run_s"]},
        }
    hist = out.history
    initial = float(np.asarray(hist.loss)[-1, 0])  # the zero start's loss: E_vib, no penalty
    result = {
        "config": "fast_a, dt 4 ms, 10 waypoints × 4 joints, 2° bound, sign penalty",
        "seeds": seeds,
        "swarm": S,
        "pso_iterations_budget": args.pso_iterations,
        "hybrid_pso_iterations": Ih,
        "top_k": k,
        "gradient_steps": steps,
        "learning_rate_rad": args.lr,
        "planned_step_cost": args.planned_step_cost,
        "measured_step_cost": cost,
        "time_per_simulation_s": per_sim,
        "time_per_gradient_step_s": per_step,
        "hybrid_simulations_per_seed": sims,
        "hybrid_simulations_per_seed_planned": sims_planned,
        "pso_iterations_at_equal_simulations": it_equal,
        "pso_simulations_at_equal": S * (1 + it_equal),
        "initial_E_vib_J": initial,
        "pso_stage": _stats(stage_best),
        "pso_alone_equal_simulations": _stats(pso_equal),
        "pso_alone_budget": _stats(pso_budget),
        "hybrid": _stats(hybrid_fit),
        "hybrid_over_pso_equal": _stats(hybrid_fit / pso_equal),
        "hybrid_wins": int(np.sum(hybrid_fit < pso_equal)),
        "gradient_alone_from_initial_J": grad_only,
        "gradient_alone_simulations": gradient.polish_simulations(steps, cost),
        "hybrid_from_gradient": use.tolist(),
        "hybrid_constraints_satisfied": bool(np.all(margins >= 0)),
        "hybrid_max_abs_increment_deg": float(np.degrees(np.abs(best_pos).max())),
        "bound_deg": float(np.degrees(bound)),
        "polished_status": np.asarray(hist.status).tolist(),
        "per_seed": {
            "pso_stage": stage_best.tolist(),
            "pso_alone_equal_simulations": pso_equal.tolist(),
            "pso_alone_budget": pso_budget.tolist(),
            "hybrid": hybrid_fit.tolist(),
            "polished_from": np.asarray(start_fit).tolist(),
            "polished": pf.tolist(),
        },
        "best_position": best_pos[int(np.argmin(hybrid_fit))].tolist(),
        "pso_best_position": np.asarray(swarms.state.global_best_position)[
            int(np.argmin(np.asarray(swarms.state.global_best_fitness)))].tolist(),
        "timing_s": {"pso_compile": swarms.compile_s, "pso_run": swarms.run_s,
                     "polish_compile": polish_compile, "polish_run": polish_run},
    }
    if lbfgs is not None:
        result["lbfgs"] = lbfgs_result
    return result


def print_hybrid(r: dict) -> None:
    rows = [
        ["initial (zero increments)", 1, common.fmt(r["initial_E_vib_J"]), "", ""],
        ["CP-PSO stage (hybrid's first part)", r["swarm"] * (1 + r["hybrid_pso_iterations"]),
         common.fmt(r["pso_stage"]["median"]), common.fmt(r["pso_stage"]["min"]),
         common.fmt(r["pso_stage"]["max"])],
        [f"CP-PSO alone, equal sims ({r['pso_iterations_at_equal_simulations']} it)",
         r["pso_simulations_at_equal"], common.fmt(r["pso_alone_equal_simulations"]["median"]),
         common.fmt(r["pso_alone_equal_simulations"]["min"]),
         common.fmt(r["pso_alone_equal_simulations"]["max"])],
        [f"hybrid (PSO {r['hybrid_pso_iterations']} it + {r['top_k']}×{r['gradient_steps']} "
         "Adam)", f"{r['hybrid_simulations_per_seed']:.0f}", common.fmt(r["hybrid"]["median"]),
         common.fmt(r["hybrid"]["min"]), common.fmt(r["hybrid"]["max"])],
        [f"gradient alone from initial ({r['gradient_steps']} steps)",
         f"{r['gradient_alone_simulations']:.0f}", common.fmt(r["gradient_alone_from_initial_J"]),
         "", ""],
    ]
    if "lbfgs" in r:
        q = r["lbfgs"]
        rows.append([f"hybrid with L-BFGS ({q['iterations']} it, "
                     f"{q['gradient_evaluations_per_point']['median']:.0f} gradients/point)",
                     f"{q['simulations_per_seed']['median']:.0f}",
                     common.fmt(q["hybrid"]["median"]), common.fmt(q["hybrid"]["min"]),
                     common.fmt(q["hybrid"]["max"])])
        rows.append(["  CP-PSO alone at the L-BFGS hybrid's simulations",
                     f"{q['simulations_per_seed']['median']:.0f}",
                     common.fmt(q["pso_alone_equal_simulations"]["median"]),
                     common.fmt(q["pso_alone_equal_simulations"]["min"]),
                     common.fmt(q["pso_alone_equal_simulations"]["max"])])
    print(f"\nHybrid vs CP-PSO alone, {r['config']}, swarm {r['swarm']}, "
          f"{len(r['seeds'])} seeds (E_vib + penalty [J]; all results feasible: "
          f"{r['hybrid_constraints_satisfied']})")
    print(common.text_table(["method", "sims/seed", "median", "min", "max"], rows))
    print(f"gradient step = {r['measured_step_cost']:.2f} simulations (measured: "
          f"{r['time_per_gradient_step_s'] * 1e3:.2f} ms per step per point vs "
          f"{r['time_per_simulation_s'] * 1e3:.2f} ms per CP-PSO simulation); planned "
          f"{r['planned_step_cost']}")
    print(f"hybrid / CP-PSO alone at equal simulations: median "
          f"{r['hybrid_over_pso_equal']['median']:.3g} "
          f"(range {r['hybrid_over_pso_equal']['min']:.3g}–{r['hybrid_over_pso_equal']['max']:.3g}"
          f"), hybrid lower on {r['hybrid_wins']}/{len(r['seeds'])} seeds; max |Δθ| of the "
          f"hybrid results {r['hybrid_max_abs_increment_deg']:.6f}° (bound "
          f"{r['bound_deg']:.6f}°)")


# ---------------------------------------------------------------------------------------------
# Robust vs nominal.


def _hybrid_run(args, opt, seeds, fitness, loss, timing, tag):
    """CP-PSO (``--robust-iterations``) for each seed, then ``--robust-gradient-steps`` Adam
    steps from each swarm's best and from the initial trajectory; the best point found."""
    D = opt.params.lower.shape[0]
    sw = Swarms(opt, seeds, fitness)
    sw.advance(args.robust_iterations)
    timing[f"{tag}_pso_compile"], timing[f"{tag}_pso_run"] = sw.compile_s, sw.run_s
    pso_fit = np.asarray(sw.state.global_best_fitness)
    position = np.asarray(sw.state.global_best_position)[int(np.argmin(pso_fit))]
    best_fit, polished = float(pso_fit.min()), None
    if args.robust_gradient_steps > 0:
        starts, _ = gradient.top_personal_bests(sw.state, 1)
        starts = jnp.concatenate([starts.reshape(-1, D), jnp.zeros((1, D), opt.setup.dtype)])
        polisher = gradient.make_polisher(opt, args.robust_gradient_steps, args.lr, fitness, loss)
        t0 = time.perf_counter()
        c = polisher.lower(opt.problem, starts).compile()
        timing[f"{tag}_polish_compile"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = c(opt.problem, starts)
        pf = np.asarray(out.fitness)
        timing[f"{tag}_polish_run"] = time.perf_counter() - t0
        polished = pf.tolist()
        if pf.min() < best_fit:
            position = np.asarray(out.position)[int(np.argmin(pf))]
            best_fit = float(pf.min())
        log(f"{tag}: swarms {pso_fit}; polished (swarm bests, initial) {pf}")
    return position, best_fit, pso_fit.tolist(), polished


def section_robust(args, nominal_position=None) -> dict:
    rel, M, mode = args.rel, args.robust_samples, "worst"
    cfg = small_a(args.swarm, **{"optimizer.robust_stiffness_rel": rel,
                                 "optimizer.robust_samples": M,
                                 "optimizer.robust_mode": mode})
    setup = make_setup(cfg)
    opt = make_optimisation(setup)
    seeds = list(range(args.robust_seeds))
    timing = {}
    method = (f"{len(seeds)} seeds × {args.swarm} particles × {args.robust_iterations} it, then "
              f"{args.robust_gradient_steps} Adam steps from each swarm's best and from the "
              "initial trajectory")
    nominal_from = "the hybrid section's best"
    if nominal_position is None:
        nominal_from = "the same hybrid procedure on the nominal objective"
        log(f"robust: nominal optimum by the hybrid on the nominal objective, {method}")
        nominal_position, _, _, _ = _hybrid_run(
            args, opt, seeds, opt.fitness, gradient.optimisation_loss(opt), timing, "nominal")
    fitness = robust.robust_fitness(opt, rel, M, mode)
    loss = robust.optimisation_robust_loss(opt, rel, M, mode)
    log(f"robust: hybrid on the worst of {M} samples (±{rel:.0%}, "
        f"{robust.default_scheme(opt.problem.n_joints, M)}), {method}")
    robust_position, best_fit, rfit, robust_polished_fit = _hybrid_run(
        args, opt, seeds, fitness, loss, timing, "robust")
    sims = (args.swarm * (1 + args.robust_iterations) * M
            + (2 + gradient.GRADIENT_STEP_COST * args.robust_gradient_steps) * M
            * (len(seeds) + 1) / len(seeds))

    rng = np.random.default_rng(EVAL_SEED)
    k0 = np.asarray(opt.problem.stiffness, dtype=np.float64)
    extra = k0[None, :] * (1.0 + rng.uniform(-rel, rel, (EVAL_RANDOM, k0.shape[0])))
    shape = (opt.problem.n_waypoints, opt.problem.n_joints)
    zero = np.zeros(shape)
    trajectories = {
        "initial spline": (opt.problem, zero),
        "quintic": (make_problem(setup, "quintic"), zero),
        "cycloid": (make_problem(setup, "cycloid"), zero),
        "nominal-optimised": (opt.problem, np.asarray(nominal_position).reshape(shape)),
        "robust-optimised": (opt.problem, robust_position.reshape(shape)),
    }
    trajectories.update({name: (p, zero) for name, p in baselines.shaped_problems(
        setup.robot, setup.waypoints, setup.duration, opt.problem, cfg.simulation
    ).problems.items()})
    table = {}
    for name, (p, x) in trajectories.items():
        table[name] = robust.stiffness_report(p, x, rel, levels=3, extra=extra)
    margins = np.asarray(opt.margins(jnp.asarray(robust_position.reshape(shape))))
    nom_worst = table["nominal-optimised"]["worst_J"]
    rob_worst = table["robust-optimised"]["worst_J"]
    return {
        "config": "fast_a, dt 4 ms, 10 waypoints × 4 joints, 2° bound",
        "rel": rel, "samples": M, "mode": mode, "seeds": seeds,
        "iterations": args.robust_iterations, "swarm": args.swarm,
        "gradient_steps": args.robust_gradient_steps,
        "evaluation": f"3^4 grid + {EVAL_RANDOM} uniform samples (seed {EVAL_SEED}) + nominal",
        "table": table,
        "sample_scheme": robust.default_scheme(opt.problem.n_joints, M),
        "training_samples": robust.stiffness_samples(
            np.asarray(opt.problem.stiffness), rel, M).tolist(),
        "simulations_per_seed": sims,
        "robust_objective": best_fit,
        "robust_pso_fitness": rfit,
        "robust_polished_fitness": robust_polished_fit,
        "robust_constraints_satisfied": bool(np.all(margins >= 0)),
        "robust_worst_over_nominal_worst": rob_worst / nom_worst,
        "acceptance_2_met": bool(rob_worst <= 0.5 * nom_worst),
        "robust_position": robust_position.tolist(),
        "nominal_from": nominal_from,
        "shaped_arrival_s": {name: p.duration for name, (p, _) in trajectories.items()
                             if name.startswith("ZVD")},
        "timing_s": timing,
    }


def print_robust(r: dict) -> None:
    t = r["table"]
    nom = t["nominal-optimised"]["worst_J"]
    rows = [[k, common.fmt(v["nominal_J"]), common.fmt(v["worst_J"]), common.fmt(v["mean_J"]),
             common.fmt(v["worst_J"] / nom)] for k, v in t.items()]
    print(f"\nE_vib [J] across stiffness ±{r['rel']:.0%} per joint ({r['evaluation']}); robust "
          f"objective: {r['mode']} of {r['samples']} samples")
    print(common.text_table(["trajectory", "nominal K", "worst", "mean", "worst / nominal-opt"],
                            rows))
    print(f"robust worst / nominal-optimised worst = {r['robust_worst_over_nominal_worst']:.3g} "
          f"(acceptance: ≤ 0.5 → {r['acceptance_2_met']}); robust trajectory feasible: "
          f"{r['robust_constraints_satisfied']}")


# ---------------------------------------------------------------------------------------------
# Memory of the backward pass.


def _temp_bytes(fn, *args) -> tuple[int, float]:
    t0 = time.perf_counter()
    c = jax.jit(fn).lower(*args).compile()
    ma = c.memory_analysis()
    return int(ma.temp_size_in_bytes), time.perf_counter() - t0


def section_memory(args) -> dict:
    out = {}
    for duration in args.memory_durations:
        cfg = small_a(args.swarm, duration=duration)
        opt = make_optimisation(make_setup(cfg))
        p = opt.problem
        x = jnp.zeros((p.n_waypoints, p.n_joints), opt.setup.dtype) + 1e-3
        S = p.n_steps
        def grad(checkpoint):
            return jax.grad(lambda x: gradient.arrival_energies(
                p, x, checkpoint).residual_vibration_energy)

        variants = {
            "forward (rollout.simulate, CP-PSO's)": lambda x: rollout.simulate(
                p, x, tip=False).residual_vibration_energy,
            "forward (motion only)": lambda x: gradient.arrival_energies(
                p, x, None).residual_vibration_energy,
            "gradient, plain": grad(None),
            "gradient, checkpoint every step (L = 1)": grad(gradient.Checkpoint(1)),
            "gradient, checkpoint L = 2 (default)": grad(gradient.Checkpoint(2)),
            "gradient, checkpoint L = 3": grad(gradient.Checkpoint(3)),
        }
        rows = {}
        for name, fn in variants.items():
            b, ct = _temp_bytes(fn, x)
            rows[name] = b
            log(f"memory S={S}: {name}: {b / 1e6:.3f} MB (compile {ct:.0f} s)")
        out[str(S)] = rows
    return out


def print_memory(r: dict) -> None:
    print("\nPeak temporary memory of one trajectory (XLA buffer assignment) [MB]")
    names = list(next(iter(r.values())).keys())
    for rows in r.values():
        for n in rows:
            if n not in names:
                names.append(n)
    header = ["variant"] + [f"S = {s}" for s in r] + [f"/ forward (S = {s})" for s in r]
    table = []
    for n in names:
        vals = [r[s].get(n) for s in r]
        fwd = [r[s]["forward (motion only)"] for s in r]
        table.append([n] + [common.fmt(v / 1e6) if v is not None else "–" for v in vals]
                     + [common.fmt(v / f, 3) if v is not None else "–"
                        for v, f in zip(vals, fwd)])
    print(common.text_table(header, table))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the results to this file")
    ap.add_argument("--sections", default="hybrid,robust,memory")
    ap.add_argument("--quick", action="store_true", help="2 seeds, few iterations (smoke test)")
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--swarm", type=int, default=16)
    ap.add_argument("--pso-iterations", type=int, default=60,
                    help="CP-PSO alone: iterations of the simulation budget")
    ap.add_argument("--hybrid-pso-iterations", type=int, default=15)
    ap.add_argument("--top-k", type=int, default=2)
    ap.add_argument("--lr", type=float, default=3e-4, help="Adam step [rad]")
    ap.add_argument("--planned-step-cost", type=float, default=4.0,
                    help="simulations per gradient step used to size the polish")
    ap.add_argument("--no-lbfgs", dest="lbfgs", action="store_false",
                    help="skip the L-BFGS variant of the polish")
    ap.add_argument("--lbfgs-evals-per-iteration", type=float, default=2.5,
                    help="expected gradients per L-BFGS iteration, to size it like Adam")
    ap.add_argument("--rel", type=float, default=0.2)
    ap.add_argument("--robust-samples", type=int, default=9)
    ap.add_argument("--robust-seeds", type=int, default=2)
    ap.add_argument("--robust-iterations", type=int, default=10)
    ap.add_argument("--robust-gradient-steps", type=int, default=150)
    ap.add_argument("--memory-durations", type=float, nargs="+", default=[2.0, 20.0])
    args = ap.parse_args(argv)
    if args.quick:
        args.seeds, args.pso_iterations, args.hybrid_pso_iterations = 2, 8, 2
        args.robust_seeds, args.robust_iterations, args.robust_gradient_steps = 1, 2, 2
        args.robust_samples, args.memory_durations = 3, [2.0]
    sections = args.sections.split(",")
    loads = [common.load_average()]
    results: dict = {"device": common.device(), "versions": common.versions(),
                     "date": common.now(), "argv": vars(args)}
    nominal = None
    if "hybrid" in sections:
        results["hybrid"] = section_hybrid(args)
        print_hybrid(results["hybrid"])
        nominal = np.asarray(results["hybrid"]["best_position"])
        _dump(args, results, loads)
    if "robust" in sections:
        results["robust"] = section_robust(args, nominal)
        print_robust(results["robust"])
        _dump(args, results, loads)
    if "memory" in sections:
        results["memory_bytes"] = section_memory(args)
        print_memory(results["memory_bytes"])
    loads.append(common.load_average())
    _dump(args, results, loads)
    return 0


def _dump(args, results, loads):
    results["load_average"] = loads + [common.load_average()]
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1, default=float)


if __name__ == "__main__":
    sys.exit(main())
