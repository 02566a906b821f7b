"""Wall time of paper experiment A (200 iterations × 64 particles, T = 20 s) on CPU.

Issue 3, item 6. Three optimisers, one run, one process:

* **flexjax CP-PSO** through ``flexjax.experiments.run_pso`` on the ``paper_a`` config as
  shipped (its dt, Newton iterations, dtype and 1-s settle window). By default only the first
  ``--iterations`` iterations are run (in chunks of ``--chunk``) and the paper-scale wall time
  is *extrapolated*: initial swarm evaluation + 200 × the measured time per iteration
  (compilation reported separately). ``--full`` runs all 200 iterations instead (measured).
* **pyswarms** ``GlobalBestPSO`` (w = 0.729, c1 = c2 = 1.494, bounds ±4°, 64 particles, 40
  dimensions) with the same objective F = E_vib + 100 · #(|Δθ| > 2°) evaluated particle by
  particle by SciPy Radau (rtol 1e-8, M and bias from MuJoCo C). One pyswarms iteration is run
  with the real objective, of which only the first ``--radau-evals`` particles are simulated
  (the rest return NaN); pyswarms' own per-iteration cost is measured by 200 iterations on a
  free objective. *Extrapolated* paper-scale wall time = 200 × 64 × median Radau evaluation
  + 200 × pyswarms' own per-iteration time.
* **evosax** ``PSO`` (inertia 0.729, cognitive = social 1.494) driving flexjax's own jitted
  swarm fitness under ``lax.scan``, to separate optimiser overhead from simulation: its time
  per iteration against flexjax's CP-PSO (``pso.run``) per iteration and the bare fitness call,
  the three interleaved.

Usage::

    python benchmarks/bench_pso.py [--quick] [--json PATH] [--full] [--radau-evals K]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402
import peers  # noqa: E402

from flexjax import load_config  # noqa: E402
from flexjax.experiments import make_optimisation, make_setup, run_pso  # noqa: E402
from flexjax.optim import pso  # noqa: E402

PAPER_ITERATIONS = 200
PAPER_SWARM = 64
PYSWARMS_OPTIONS = {"c1": 1.494, "c2": 1.494, "w": 0.729}


def paper_optimisation(config: str = "paper_a", iterations: int | None = None,
                       chunk: int | None = None, simulation: dict | None = None):
    """The ``paper_a`` Optimisation (optionally with fewer iterations, another chunk, or
    ``simulation`` fields such as dt, newton_iterations, dtype replaced)."""
    cfg = load_config(config)
    o = cfg.optimizer
    o = dataclasses.replace(o, iterations=iterations or o.iterations, chunk=chunk or o.chunk)
    sim = dataclasses.replace(cfg.simulation, **(simulation or {}))
    cfg = dataclasses.replace(cfg, optimizer=o, simulation=sim)
    return make_optimisation(make_setup(cfg))


def flexjax_experiment_a(iterations: int, chunk: int, full: bool,
                         simulation: dict | None = None) -> dict:
    """CP-PSO on paper_a via run_pso; paper-scale wall time measured (full) or extrapolated.

    ``simulation``: overrides of paper_a's [simulation] (default: the config as shipped)."""
    n = PAPER_ITERATIONS if full else iterations
    opt = paper_optimisation(iterations=n, chunk=chunk, simulation=simulation)
    cfg = opt.setup.cfg
    assert cfg.optimizer.swarm == PAPER_SWARM, cfg.optimizer.swarm
    run = run_pso(opt, seeds=[0], checkpoint_dir=None, progress=False)
    done = run["iterations_done"]
    first_chunk = None
    per_iteration = run["run_time_s"] / done
    init_eval = run["wall_time_s"] - run["run_time_s"] - run["compile_time_s"]
    total = init_eval + PAPER_ITERATIONS * per_iteration
    return {
        "measured_iterations": done,
        "extrapolated": not full,
        "wall_time_s": run["wall_time_s"],
        "run_time_s": run["run_time_s"],
        "compile_time_s": run["compile_time_s"],
        "init_evaluation_s": init_eval,
        "per_iteration_s": per_iteration,
        "first_chunk_s": first_chunk,
        "paper_scale_s": run["run_time_s"] + init_eval if full else total,
        "evaluations": run["evaluations"],
        "best_fitness": float(np.min(np.asarray(run["state"].global_best_fitness))),
        "setting": (f"{cfg.simulation.integrator} dt {cfg.simulation.dt * 1e3:g} ms, "
                    f"{cfg.simulation.newton_iterations} "
                    f"Newton, {cfg.simulation.dtype}, settle {cfg.simulation.settle_s:g} s, "
                    f"kernel {opt.kernel}"),
        "opt": opt,
    }


def pyswarms_experiment_a(radau_evals: int, seed: int = 0, skip: int = 0) -> dict:
    """pyswarms GlobalBestPSO + SciPy Radau: a few real evaluations, extrapolated to 200 × 64.

    ``skip``: pass over the first particles of the (seeded) initial swarm, so that timed
    evaluations can be split into groups before and after flexjax's run (``merge_pyswarms``)."""
    import pyswarms

    robot, waypoints = peers.experiment_a()
    D = peers.N_WAYPOINTS * len(peers.START_DEG)
    half = np.deg2rad(peers.SEARCH_DEG)
    bounds = (-half * np.ones(D), half * np.ones(D))
    vmax = np.deg2rad(load_config("paper_a").optimizer.velocity_clamp_deg)
    objective = peers.RadauObjective(robot, waypoints, peers.PAPER_DURATION)
    objective.limit = radau_evals
    objective.skip = skip

    def make():
        np.random.seed(seed)  # pyswarms draws its swarm from numpy's global generator
        return pyswarms.single.GlobalBestPSO(
            n_particles=PAPER_SWARM, dimensions=D, options=dict(PYSWARMS_OPTIONS),
            bounds=bounds, velocity_clamp=(-vmax, vmax),
        )

    # One real iteration (its first `radau_evals` particles simulated).
    t0 = time.perf_counter()
    make().optimize(objective, iters=1, verbose=False)
    real_iteration_s = time.perf_counter() - t0
    eval_s = common.median(objective.times)

    # pyswarms' own cost per iteration: 200 iterations on a free objective.
    def free(x):
        return np.zeros(x.shape[0])

    t0 = time.perf_counter()
    make().optimize(free, iters=PAPER_ITERATIONS, verbose=False)
    overhead = (time.perf_counter() - t0) / PAPER_ITERATIONS
    total = PAPER_ITERATIONS * PAPER_SWARM * eval_s + PAPER_ITERATIONS * overhead
    return {
        "extrapolated": True,
        "radau_evaluations_timed": len(objective.times),
        "radau_eval_s": objective.times,
        "radau_eval_median_s": eval_s,
        "objective_values": objective.values,
        "real_iteration_s": real_iteration_s,
        "pyswarms_overhead_per_iteration_s": overhead,
        "paper_scale_s": total,
        "options": PYSWARMS_OPTIONS,
        "rtol": peers.PEER_RTOL,
    }


def merge_pyswarms(parts: list[dict]) -> dict:
    """One pyswarms result from groups of evaluations timed at different moments of a run."""
    times = [t for p in parts for t in p["radau_eval_s"]]
    eval_s = common.median(times)
    overhead = common.median([p["pyswarms_overhead_per_iteration_s"] for p in parts])
    out = dict(parts[-1])
    out.update({
        "radau_evaluations_timed": len(times),
        "radau_eval_s": times,
        "radau_eval_median_s": eval_s,
        "objective_values": [v for p in parts for v in p["objective_values"]],
        "pyswarms_overhead_per_iteration_s": overhead,
        "paper_scale_s": PAPER_ITERATIONS * PAPER_SWARM * eval_s + PAPER_ITERATIONS * overhead,
        "groups": [len(p["radau_eval_s"]) for p in parts],
    })
    return out


def expa_interleaved(radau_evals: int, flexjax_runs) -> tuple[list, dict]:
    """Radau evaluations before, between and after the flexjax runs (callables), so that the
    load of this shared machine changes both sides alike. Returns (flexjax results, pyswarms)."""
    groups = np.array_split(np.arange(radau_evals), len(flexjax_runs) + 1)
    parts, results = [], []
    for i, g in enumerate(groups):
        if len(g):
            parts.append(pyswarms_experiment_a(len(g), skip=int(g[0])))
        if i < len(flexjax_runs):
            results.append(flexjax_runs[i]())
    return results, merge_pyswarms(parts)


def optimiser_overhead(opt, iterations: int, repeats: int) -> dict:
    """Per-iteration time of flexjax's pso.run, evosax's PSO and the bare fitness, interleaved.

    All three call the same jitted swarm fitness (S = 64); every function is AOT-compiled first.
    """
    from evosax.algorithms import PSO

    S, D = PAPER_SWARM, opt.params.lower.shape[0]
    dtype = opt.setup.dtype
    key = jax.random.PRNGKey(0)
    state0 = jax.jit(lambda k: pso.init(k, opt.params, opt.fitness, S))(key)

    flex = jax.jit(lambda st: pso.run(opt.params, st, opt.fitness, iterations))

    es = PSO(population_size=S, solution=jnp.zeros(D, dtype))
    params = es.default_params.replace(
        inertia_coeff=PYSWARMS_OPTIONS["w"], cognitive_coeff=PYSWARMS_OPTIONS["c1"],
        social_coeff=PYSWARMS_OPTIONS["c2"],
    )

    def evosax_init(k):
        k1, k2 = jax.random.split(k)
        x = jax.random.uniform(k1, (S, D), dtype, opt.params.lower, opt.params.upper)
        return es.init(k2, x, opt.fitness(x), params)

    def evosax_run(state, k):
        def body(st, kk):
            k_ask, k_tell = jax.random.split(kk)
            x, st = es.ask(k_ask, st, params)
            f = opt.fitness(x)
            st, _ = es.tell(k_tell, x, f, st, params)
            return st, jnp.min(f)

        return jax.lax.scan(body, state, jax.random.split(k, iterations))

    es_state0 = jax.jit(evosax_init)(key)
    evo = jax.jit(evosax_run)
    x0 = state0.position
    fit = jax.jit(opt.fitness)

    compile_s = {}
    t0 = time.perf_counter()
    flex_c = flex.lower(state0).compile()
    compile_s["flexjax_pso_run"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    evo_c = evo.lower(es_state0, key).compile()
    compile_s["evosax_pso"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    fit_c = fit.lower(x0).compile()
    compile_s["fitness"] = time.perf_counter() - t0

    times = common.interleaved(
        {
            "flexjax CP-PSO (pso.run)": lambda: flex_c(state0),
            "evosax PSO": lambda: evo_c(es_state0, key),
            "fitness alone": lambda: fit_c(x0),
        },
        repeats,
        warmup=False,  # AOT-compiled above; a warm-up would cost another full swarm each
    )
    per_iter = {
        "flexjax CP-PSO (pso.run)": common.median(times["flexjax CP-PSO (pso.run)"]) / iterations,
        "evosax PSO": common.median(times["evosax PSO"]) / iterations,
        "fitness alone": common.median(times["fitness alone"]),
    }
    return {"iterations_per_call": iterations, "times_s": times, "per_iteration_s": per_iter,
            "compile_s": compile_s}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer timed iterations and evaluations")
    p.add_argument("--json", metavar="PATH", help="also write every measurement here")
    p.add_argument("--full", action="store_true", help="run all 200 flexjax iterations")
    p.add_argument("--iterations", type=int, help="flexjax iterations timed (default 4; quick 2)")
    p.add_argument("--chunk", type=int, default=2, help="flexjax iterations per device call")
    p.add_argument("--radau-evals", type=int, help="Radau evaluations timed (default 3; quick 1)")
    p.add_argument("--no-evosax", action="store_true")
    p.add_argument("--overhead-iterations", type=int, default=10,
                   help="iterations per timed call in the optimiser-overhead comparison "
                        "(enough that a call's fixed cost is small against the CPU kernel's "
                        "fitness)")
    p.add_argument("--dt", type=float, help="override paper_a's simulation.dt [s]")
    p.add_argument("--newton", type=int, help="override simulation.newton_iterations")
    p.add_argument("--dtype", choices=common.DTYPES, help="override simulation.dtype")
    p.add_argument("--integrator", choices=("gl2", "gl3"), help="override simulation.integrator")
    p.add_argument("--kernel", choices=("auto", "scan", "llvm"),
                   help="override simulation.kernel (default: the config's, auto)")
    p.add_argument("--no-record", action="store_true", help="do not touch results.json / .md")
    args = p.parse_args(argv)
    iterations = args.iterations or (2 if args.quick else 4)
    radau_evals = args.radau_evals or (1 if args.quick else 3)
    loads = [common.load_average()]
    print(f"bench_pso: experiment A at paper scale ({PAPER_ITERATIONS} iterations × "
          f"{PAPER_SWARM} particles, T = 20 s); {common.device()}; load average {loads[0]}",
          flush=True)

    overrides = {k: v for k, v in (("dt", args.dt), ("newton_iterations", args.newton),
                                   ("dtype", args.dtype), ("integrator", args.integrator),
                                   ("kernel", args.kernel))
                 if v is not None}
    ps_before = pyswarms_experiment_a(1) if radau_evals > 1 else None
    flex = flexjax_experiment_a(iterations, args.chunk, args.full, overrides or None)
    label = "measured" if not flex["extrapolated"] else (
        f"extrapolated from {flex['measured_iterations']} iterations")
    print(f"  flexjax CP-PSO ({flex['setting']}): compile {flex['compile_time_s']:.1f} s, "
          f"initial swarm {flex['init_evaluation_s']:.2f} s, {flex['per_iteration_s']:.3f} s per "
          f"iteration → paper scale {flex['paper_scale_s']:.1f} s ({label})", flush=True)

    evo = None
    if not args.no_evosax:
        try:
            evo = optimiser_overhead(flex["opt"], iterations=args.overhead_iterations,
                                     repeats=2 if args.quick else 3)
            for k, v in evo["per_iteration_s"].items():
                print(f"  {k:28s} {v * 1e3:.2f} ms per iteration", flush=True)
        except Exception as err:  # noqa: BLE001 - the peer is optional; say why it is missing
            evo = {"error": f"{type(err).__name__}: {err}"}
            print(f"  evosax PSO: not measured ({evo['error']})", flush=True)

    if ps_before is None:
        ps = pyswarms_experiment_a(radau_evals)
    else:  # one evaluation before flexjax's run, the rest after it
        ps = merge_pyswarms([ps_before, pyswarms_experiment_a(radau_evals - 1, skip=1)])
    print(f"  pyswarms + SciPy Radau: {ps['radau_evaluations_timed']} evaluations, median "
          f"{ps['radau_eval_median_s']:.1f} s each; pyswarms overhead "
          f"{ps['pyswarms_overhead_per_iteration_s'] * 1e3:.2f} ms per iteration → paper scale "
          f"{ps['paper_scale_s']:.0f} s = {ps['paper_scale_s'] / 3600:.1f} h (extrapolated)",
          flush=True)
    loads.append(common.load_average())

    ratio = ps["paper_scale_s"] / flex["paper_scale_s"]
    rows = [
        ["flexjax CP-PSO (run_pso)", flex["setting"], f"{flex['per_iteration_s']:.3g}",
         f"{flex['paper_scale_s']:.4g}", label, "1×"],
        ["pyswarms GlobalBestPSO + SciPy Radau", "rtol 1e-8, per particle",
         f"{PAPER_SWARM * ps['radau_eval_median_s'] + ps['pyswarms_overhead_per_iteration_s']:.4g}",
         f"{ps['paper_scale_s']:.4g}",
         f"extrapolated from {ps['radau_evaluations_timed']} Radau evaluations", f"{ratio:.3g}×"],
    ]
    if evo and "error" not in evo:
        fe = evo["per_iteration_s"]
        for k in ("flexjax CP-PSO (pso.run)", "evosax PSO", "fitness alone"):
            rows.append([k, "same flexjax fitness", f"{fe[k]:.3g}", "–",
                         f"median of {len(evo['times_s'][k])} interleaved calls", "–"])
    header = ["optimiser", "simulation", "s / iteration", "paper scale [s]", "how", "vs flexjax"]
    print()
    print(common.text_table(header, rows))
    print(f"\n  flexjax is {ratio:.3g}× faster than pyswarms + SciPy Radau "
          f"({flex['paper_scale_s']:.1f} s vs {ps['paper_scale_s'] / 3600:.1f} h)")

    out = {
        "device": common.device(), "versions": common.versions(), "date": common.now(),
        "load_average": loads,
        "flexjax": {k: v for k, v in flex.items() if k != "opt"},
        "pyswarms": ps, "evosax": evo, "ratio": ratio,
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2, default=float)
    if args.no_record:
        return 0

    extra = {"load_average": loads, "versions": common.versions(), "quick": args.quick,
             "flexjax_setting": flex["setting"], "flexjax_how": label,
             "peer_how": f"extrapolated from {ps['radau_evaluations_timed']} Radau evaluations "
                         "and 200 free pyswarms iterations"}
    suffix = "_setting_override" if overrides else ""
    records = [
        common.record("expA_cpu_wall_s" + suffix, flex["paper_scale_s"], "s", peer=None,
                      notes=f"flexjax CP-PSO, paper_a, 200 × 64, {label}; compile "
                            f"{flex['compile_time_s']:.1f} s excluded", **extra),
        common.record("expA_cpu_speedup_vs_pyswarms_radau" + suffix, flex["paper_scale_s"], "s",
                      peer="pyswarms GlobalBestPSO + SciPy Radau rtol 1e-8",
                      peer_value=ps["paper_scale_s"], ratio=ratio,
                      notes="value, peer_value: paper-scale wall times; ratio = peer / flexjax "
                            "(the speedup)", **extra),
    ]
    if evo and "error" not in evo:
        fe = evo["per_iteration_s"]
        records.append(common.record(
            "expA_cpu_pso_overhead_vs_evosax" + suffix, fe["flexjax CP-PSO (pso.run)"],
            "s/iteration",
            peer="evosax PSO driving the same flexjax fitness", peer_value=fe["evosax PSO"],
            ratio=fe["evosax PSO"] / fe["flexjax CP-PSO (pso.run)"],
            notes=f"bare fitness {fe['fitness alone']:.3f} s per swarm evaluation", **extra))
    common.update_results_json(records)

    shipped = "simulation overridden" if overrides else "as shipped"
    md = [f"## CPU: experiment A wall time (`bench_pso.py`{' --quick' if args.quick else ''})",
          "",
          "Paper scale: 200 iterations × 64 particles, T = 20 s, 40 decision variables. flexjax "
          f"runs `run_pso` on `paper_a` ({flex['setting']}; {shipped}); compilation "
          f"({flex['compile_time_s']:.1f} s) is excluded from the wall time. pyswarms' time is "
          "200 × 64 × the median SciPy Radau evaluation plus pyswarms' own per-iteration cost "
          "(measured over 200 iterations of a free objective). **Extrapolated** figures are "
          "labelled as such.",
          "",
          common.md_table(header, rows),
          "",
          f"**flexjax is {ratio:.3g}× faster than pyswarms + SciPy Radau** "
          f"({flex['paper_scale_s']:.1f} s against {ps['paper_scale_s'] / 3600:.1f} h).",
          ""]
    if evo and "error" not in evo:
        fe = evo["per_iteration_s"]
        flex_it, evo_it, bare = (fe["flexjax CP-PSO (pso.run)"], fe["evosax PSO"],
                                 fe["fitness alone"])
        md.append(f"Optimiser overhead, per iteration ({evo['iterations_per_call']} iterations "
                  f"per timed call): flexjax CP-PSO {flex_it * 1e3:.2f} ms, evosax "
                  f"PSO {evo_it * 1e3:.2f} ms, the bare 64-particle fitness {bare * 1e3:.2f} ms "
                  f"(so the optimisers' own share is {(flex_it - bare) * 1e3:+.2f} ms and "
                  f"{(evo_it - bare) * 1e3:+.2f} ms, within the noise of this shared machine "
                  "when smaller than a few per cent).")
        md.append("")
    elif evo:
        md.append(f"evosax PSO not measured: {evo['error']}")
        md.append("")
    md.append(common.context_line(loads))
    common.update_results_md("bench_pso" + suffix, "\n".join(md))
    print(f"\n  updated {common.RESULTS_JSON} and {common.RESULTS_MD}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
