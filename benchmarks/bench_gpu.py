"""GPU throughput of flexjax: simulations per second against batch size, compile time, peak
memory, and experiment A at paper scale (issue 5 targets 2-4). Runs on CPU too (small sizes).

    python benchmarks/bench_gpu.py --json OUT.json [--max-batch 65536] [--dtype float32]

Every timing compiles first, blocks until ready and takes the median of repeats.
"""

from __future__ import annotations

import argparse
import datetime
import json
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import flexjax as fj  # noqa: E402
from flexjax import experiments  # noqa: E402
from flexjax.io import config as cfgmod  # noqa: E402

A = np.deg2rad([-48.2, -20.4, 42.8, 66.9])
B = np.deg2rad([-40.7, -33.1, 70.1, 62.5])


def _median_time(fn, *args, repeats=3):
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), ts


def _peak_bytes():
    try:
        stats = jax.devices()[0].memory_stats()
        return int(stats.get("peak_bytes_in_use", 0))
    except Exception:
        return None


def throughput(dtype, batches, duration=20.0, dt=0.002, newton=1, settle=1.0, sink=None):
    robot = fj.load_robot("lbr4")
    problem = fj.make_problem(robot, fj.initial_waypoints(A, B, 10), duration, dt=dt,
                              settle=settle, newton_iterations=newton, dtype=dtype)
    fn = jax.jit(jax.vmap(lambda x: fj.simulate(problem, x, tip=False)))
    rows = []
    rng = np.random.default_rng(0)
    for b in batches:
        inc = jnp.asarray(rng.uniform(-0.03, 0.03, (b, 10, 4)), dtype)
        t0 = time.perf_counter()
        compiled = fn.lower(inc).compile()
        compile_s = time.perf_counter() - t0
        t, ts = _median_time(compiled, inc, repeats=3 if b <= 16384 else 2)
        m = compiled(inc)
        rows.append({
            "batch": b, "sims_per_s": b / t, "median_s": t, "times_s": ts,
            "compile_s": compile_s, "peak_bytes": _peak_bytes(),
            "E_vib_first": float(m.residual_vibration_energy[0]),
            "all_ok": bool(np.all(np.asarray(m.ok))),
        })
        print(f"batch {b:6d}: {b / t:10.1f} sims/s  ({t:.3f} s, compile {compile_s:.1f} s)",
              flush=True)
        if sink is not None:
            sink(rows)
    return rows


def experiment_a(name, iterations=200, swarm=64, seeds=(0,), extra=None, kernel="scan"):
    cfg = cfgmod.load_config(name)
    over = {"optimizer.iterations": iterations, "optimizer.swarm": swarm,
            "optimizer.chunk": iterations, "simulation.kernel": kernel}
    over.update(extra or {})
    cfg = cfgmod.with_overrides(cfg, over)
    setup = experiments.make_setup(cfg)
    opt = experiments.make_optimisation(setup)
    run = experiments.run_pso(opt, list(seeds), None, progress=False)  # compile, then run
    return {"config": name, "iterations": iterations, "swarm": swarm, "seeds": list(seeds),
            "wall_s": run["wall_time_s"], "compile_s": run["compile_time_s"],
            "run_s": run["run_time_s"],
            "best_fitness": [float(f) for f in np.asarray(run["state"].global_best_fitness)]}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--json", default=None)
    p.add_argument("--max-batch", type=int, default=65536)
    p.add_argument("--dtype", default="float32")
    p.add_argument("--skip-pso", action="store_true")
    p.add_argument("--batches", default="1,64,1024,4096,16384,65536")
    p.add_argument("--swarms", default="1,64,1024,4096")
    p.add_argument("--skip-throughput", action="store_true")
    p.add_argument("--skip-shipped", action="store_true",
                   help="skip experiment A with paper_a as shipped (only the --expa-dts runs)")
    p.add_argument("--expa-iterations", type=int, default=20,
                   help="CP-PSO iterations of the paper-scale experiment A runs")
    p.add_argument("--expa-dts", default="",
                   help="comma-separated dt overrides (gl3) for extra experiment A runs, e.g. "
                        "0.0125, the fastest setting meeting the accuracy target")
    p.add_argument("--small-dots", default=None, choices=("dot", "elementwise", "auto"),
                   help="flexjax._small.SMALL_DOTS for every run of this process")
    p.add_argument("--kernel", default="scan", choices=("scan", "pallas", "pallas-stages", "llvm"),
                   help="simulation.kernel of the experiment A runs: the vmapped scan or the "
                        "lane-major Pallas kernel")
    p.add_argument("--windows", default="1",
                   help="comma-separated simulation.windows of the experiment A runs (1: serial; "
                        "W > 1: flexjax.windows, the horizon in W windows side by side)")
    p.add_argument("--pallas-block", type=int, default=None,
                   help="lanes per program of the Pallas fitness (experiments.PALLAS_BLOCK)")
    p.add_argument("--pallas-warps", type=int, default=None,
                   help="Triton warps per program of the Pallas fitness "
                        "(experiments.PALLAS_NUM_WARPS)")
    args = p.parse_args()
    if args.pallas_warps:
        experiments.PALLAS_NUM_WARPS = args.pallas_warps
    if args.pallas_block:
        experiments.PALLAS_BLOCK = args.pallas_block
    if args.small_dots:
        from flexjax import _small

        _small.SMALL_DOTS = args.small_dots
    dtype = jnp.float32 if args.dtype == "float32" else jnp.float64
    dev = jax.devices()[0]
    out = {"device": f"{dev.platform}:{dev.device_kind}", "jax": jax.__version__,
           "small_dots": args.small_dots, "kernel": args.kernel,
           "pallas_block": experiments.PALLAS_BLOCK, "pallas_warps": experiments.PALLAS_NUM_WARPS,
           "date": datetime.date.today().isoformat(), "dtype": args.dtype}
    batches = [int(b) for b in args.batches.split(",") if int(b) <= args.max_batch]

    def save(rows=None):
        if args.json:
            with open(args.json, "w") as f:
                json.dump(out, f, indent=2)

    def sink(rows):
        out["throughput_paper_a"] = rows
        save()

    if not args.skip_throughput:
        out["throughput_paper_a"] = throughput(dtype, batches, sink=sink)
    if not args.skip_pso:
        if not args.skip_shipped:
            out["expA_paper_scale"] = experiment_a("paper_a", iterations=args.expa_iterations,
                                                   extra={"simulation.newton_iterations": 1},
                                                   kernel=args.kernel)
            print("exp A paper scale:", out["expA_paper_scale"], flush=True)
            save()
        for windows in [int(x) for x in args.windows.split(",")]:
            for dt in [float(x) for x in args.expa_dts.split(",") if x]:
                r = experiment_a("paper_a", iterations=args.expa_iterations, extra={
                    "simulation.newton_iterations": 1, "simulation.dt": dt,
                    "simulation.integrator": "gl3", "simulation.windows": windows},
                    kernel=args.kernel)
                r["dt"], r["windows"] = dt, windows
                out.setdefault("expA_paper_scale_dt", []).append(r)
                print(f"exp A paper scale, gl3 dt {dt}, windows {windows}:", r, flush=True)
                save()
            flat = []
            for s in [int(x) for x in args.swarms.split(",") if x]:
                r = experiment_a("fast_a", iterations=10, swarm=s,
                                 extra={"simulation.newton_iterations": 1,
                                        "simulation.windows": windows}, kernel=args.kernel)
                flat.append({"swarm": s, "s_per_iteration": r["run_s"] / 10, "windows": windows})
                print("swarm", s, flat[-1], flush=True)
                key = "per_iteration_vs_swarm_fast_a" + (f"_w{windows}" if windows > 1 else "")
                out[key] = flat
                save()
    save()


if __name__ == "__main__":
    main()
