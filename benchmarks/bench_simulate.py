"""Full 20-s simulations per second on CPU at batch 1, 64 and 1024, against SciPy Radau.

Issue 2, item 8. The simulation is experiment A's move (lbr4, A → B in T = 20 s, 10 interior
waypoints) over [0, T] (no settle window, no tip kinematics: what every peer computes), at the
library's default setting (``paper_a``'s ``[simulation]``: dt, Newton iterations, dtype) unless
overridden. The batch holds the initial trajectory (lane 0) and CP-PSO-like random increments
(uniform in ±4°); accuracy is V_d and E_vib of lanes 0 and 1 against SciPy Radau at rtol 1e-11
(cached by exact key in ``benchmarks/.reference_cache.json``).

Measured, in one process: AOT compile time per batch size; the median of repeats of the compiled
batch (``block_until_ready``); SciPy Radau at rtol 1e-8 (M and bias from MuJoCo C) for the same
simulation as lane 0, its repeats interleaved with flexjax's batch-1 repeats. Ratios are
flexjax simulations per second over Radau's, from the same run.

Usage::

    python benchmarks/bench_simulate.py [--quick] [--json PATH] [--dt S --newton K --dtype D]
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402
import peers  # noqa: E402

from flexjax import load_config  # noqa: E402


def _provenance(r: dict) -> str:
    return f"cached, {r['date']}" if r["cached"] else f"{r['wall_s']:.1f} s"


def _parse(argv=None):
    default = load_config("paper_a").simulation
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true",
                   help="batches 1, 64, 256; fewer repeats (about 2 minutes)")
    p.add_argument("--json", metavar="PATH", help="also write every measurement here")
    p.add_argument("--dt", type=float, default=default.dt, help=f"step [s] (default {default.dt})")
    p.add_argument("--newton", type=int, default=default.newton_iterations)
    p.add_argument("--dtype", default=default.dtype, choices=common.DTYPES)
    p.add_argument("--duration", type=float, default=peers.PAPER_DURATION)
    p.add_argument("--batches", type=int, nargs="+", help="override the batch sizes")
    p.add_argument("--fresh-reference", action="store_true", help="ignore the reference cache")
    p.add_argument("--no-record", action="store_true", help="do not touch results.json / .md")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = _parse(argv)
    batches = args.batches or ([1, 64, 256] if args.quick else [1, 64, 1024])
    repeats = {b: (2 if args.quick else (5 if b <= 64 else 2)) for b in batches}
    radau_repeats = 1 if args.quick else 2
    loads = [common.load_average()]
    T = args.duration
    robot, waypoints = peers.experiment_a()
    increments = peers.swarm_increments(max(batches))
    setting = f"dt {args.dt * 1e3:g} ms, {args.newton} Newton, {args.dtype}"
    print(f"bench_simulate: lbr4, experiment A, T = {T} s; flexjax {setting}", flush=True)
    print(f"  {common.device()}; load average {loads[0]}", flush=True)

    # References (lanes 0 and 1).
    refs = []
    for lane in (0, 1):
        w = peers.with_increments(waypoints, increments[lane])
        r = peers.tight_reference(robot, w, T, use_cache=not args.fresh_reference)
        refs.append(r)
        print(f"  reference lane {lane}: Radau rtol {peers.REFERENCE_RTOL:g}: "
              f"V_d {r['energies'].residual_elastic_energy:.10e} J, "
              f"E_vib {r['energies'].residual_vibration_energy:.10e} J "
              f"({_provenance(r)})", flush=True)

    # flexjax at each batch size.
    sim = common.FlexjaxBatch(robot, waypoints, T, args.dt, args.newton, args.dtype)
    rows, out = [], {"setting": setting, "duration_s": T, "step_s": sim.step, "batches": {}}
    accuracy = None
    radau_times: list[float] = []
    radau_result = None
    energetics = peers._Energetics(robot)

    def radau_run():
        nonlocal radau_result
        radau_result = peers.scipy_peer(robot, waypoints, T, "Radau", energetics=energetics)
        radau_times.append(radau_result.wall_s)
        return 0

    for b in batches:
        inc = sim.increments(increments[:b])
        sim.compile(inc)
        compile_s = sim.compile_s
        # Warm-up run (also the accuracy check); skipped for big batches, whose first timed
        # run already follows AOT compilation and a warm-up at a smaller batch.
        if b <= 64 or accuracy is None:
            metrics = jax.block_until_ready(sim(inc))
        if b >= 2 and accuracy is None:
            errs = []
            for lane, e in enumerate(peers.lane_energies(metrics, 2)):
                errs.append(peers.relative_error(e, refs[lane]["energies"]))
            accuracy = {"max_rel_err_lane0": errs[0], "max_rel_err_lane1": errs[1],
                        "newton_residual_Nm": float(np.max(metrics.newton_residual)),
                        "all_ok": bool(np.all(metrics.ok))}
        if b == 1:
            # flexjax batch 1 and Radau, interleaved.
            flex_times = []
            for _ in range(max(repeats[b], radau_repeats)):
                flex_times.append(common.timed(lambda: sim(inc)))  # noqa: B023
                if len(radau_times) < radau_repeats:
                    radau_run()
            flex_times = flex_times[: repeats[b]]
        else:
            flex_times = [common.timed(lambda: sim(inc)) for _ in range(repeats[b])]  # noqa: B023
        t = common.median(flex_times)
        out["batches"][b] = {"compile_s": compile_s, "run_s": flex_times, "sims_per_s": b / t}
        rows.append([b, f"{compile_s:.1f}", common.spread(flex_times), f"{b / t:.3g}",
                     f"{1e3 * t / b:.3g}"])
        print(f"  batch {b:5d}: compile {compile_s:5.1f} s, run {common.spread(flex_times)}, "
              f"{b / t:.3g} sims/s", flush=True)
    loads.append(common.load_average())

    radau_t = common.median(radau_times)
    radau_err = peers.relative_error(radau_result.energies, refs[0]["energies"])
    radau_rate = 1.0 / radau_t
    for row, b in zip(rows, batches):
        row.append(f"{out['batches'][b]['sims_per_s'] / radau_rate:.3g}×")
    header = ["batch", "compile [s]", "run: median [min–max]", "sims/s", "ms/sim",
              "vs Radau"]
    print()
    print(common.text_table(header, rows))
    print(f"\n  SciPy Radau rtol {peers.PEER_RTOL:g} (M, bias from MuJoCo C), one simulation: "
          f"{common.spread(radau_times)} ({radau_rate:.3g} sims/s, {radau_result.rhs_evaluations} "
          f"rhs evaluations), max rel err {radau_err:.1e}")
    print(f"  flexjax accuracy ({setting}): lane 0 {accuracy['max_rel_err_lane0']:.1e}, "
          f"lane 1 {accuracy['max_rel_err_lane1']:.1e} (target {peers.ACCURACY:g})")
    print(f"  load average start/end: {loads}")

    out.update({
        "device": common.device(), "versions": common.versions(), "date": common.now(),
        "load_average": loads, "accuracy": accuracy,
        "radau": {"rtol": peers.PEER_RTOL, "atol": peers.PEER_ATOL, "run_s": radau_times,
                  "max_rel_err": radau_err, "rhs_evaluations": radau_result.rhs_evaluations},
        "reference": [{"V_d": r["energies"].residual_elastic_energy,
                       "E_vib": r["energies"].residual_vibration_energy,
                       "wall_s": r["wall_s"], "cached": r["cached"]} for r in refs],
    })
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    if args.no_record:
        return 0

    extra = {"setting": setting, "duration_s": T, "load_average": loads,
             "versions": common.versions(), "quick": args.quick}
    acc = dict(accuracy, target=peers.ACCURACY, reference="scipy Radau rtol 1e-11")
    records = []
    for b in batches:
        rate = out["batches"][b]["sims_per_s"]
        records.append(common.record(
            f"simulate_cpu_sims_per_s_batch{b}", rate, "simulations/s",
            peer="scipy Radau rtol 1e-8 (one simulation)", peer_value=radau_rate,
            ratio=rate / radau_rate, accuracy=acc, **extra))
    big = max(batches)
    records.append(common.record(
        "compile_s", out["batches"][big]["compile_s"], "s", accuracy=acc,
        notes=f"AOT compile of jit(vmap(simulate)) at batch {big}, CPU", **extra))
    common.update_results_json(records)

    md = [f"## CPU: simulations per second (`bench_simulate.py`{' --quick' if args.quick else ''})",
          "",
          f"Experiment A's move, lbr4, T = {T:g} s, simulated over [0, T]; flexjax at {setting} "
          f"(h = {sim.step * 1e3:.4g} ms); batch = the initial trajectory plus random increments "
          "in ±4°. Ratios against SciPy Radau (rtol 1e-8, M and bias from MuJoCo C) for one "
          "simulation of the initial trajectory, measured in the same run.",
          "",
          common.md_table(header, rows),
          "",
          f"SciPy Radau: {common.spread(radau_times)} per simulation ({radau_rate:.3g} sims/s), "
          f"max relative error {radau_err:.1e}. flexjax max relative error of V_d and E_vib "
          f"against Radau rtol 1e-11: lane 0 {accuracy['max_rel_err_lane0']:.1e}, lane 1 "
          f"{accuracy['max_rel_err_lane1']:.1e} (target {peers.ACCURACY:g}).",
          "",
          common.context_line(loads)]
    common.update_results_md("bench_simulate", "\n".join(md))
    print(f"\n  updated {common.RESULTS_JSON} and {common.RESULTS_MD}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
