"""flexjax against every CPU peer at the same accuracy (issue 5, target 1).

One process, one run, on experiment A's move (lbr4, T = 20 s, 10 interior waypoints); a batch is
the initial trajectory (lane 0) plus CP-PSO-like random increments in ±4° (lane 1 onwards). The
accuracy target: V_d and E_vib of each of lanes 0-7 (``peers.ACCURACY_LANES``) within 0.5 % of
SciPy Radau at rtol 1e-11 (cached by exact key). Every figure below is measured in this run
unless labelled extrapolated. flexjax runs its ``--kernel`` (default: what ``simulation.kernel
= "auto"`` picks, the LLVM lane kernel on a CPU).

1. MuJoCo C (``export_mjcf``: position actuators kp = K, ctrl = θ at each step's midpoint, RK4):
   accuracy at steps 0.5, 1, 2, 3, 4 ms (serial ``mj_step``, lanes 0-7); the largest step
   meeting the target is the peer.
2. flexjax at several (integrator, dt, Newton iterations, dtype) settings, batch ``--batch``:
   accuracy of lanes 0-7, simulations per second (median of repeats, AOT-compiled first); the
   fastest setting meeting the target is reported (it informs the library's default).
3. Headline, interleaved repeats in one block: flexjax at its fastest accurate setting and at the
   shipped default against ``mujoco.rollout`` with a thread pool of 2 (both cores), the same batch,
   MuJoCo at its accuracy-meeting step, controls precomputed.
4. diffrax ``Kvaerno5`` (adaptive, jitted, vmapped over ``--diffrax-batch`` lanes) at the loosest
   of rtol 1e-7, 1e-8 meeting the target, interleaved with flexjax runs at the same batch.
5. Experiment A at paper scale (200 × 64): flexjax ``run_pso`` (a few iterations, extrapolated;
   at the shipped setting and at the fastest accurate one) against pyswarms + SciPy Radau (a few
   evaluations, extrapolated, timed before, between and after the flexjax runs), as in
   ``bench_pso.py``.

Usage::

    python benchmarks/bench_cpu_peers.py [--quick] [--json PATH] [--batch B]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402
import bench_pso  # noqa: E402
import peers  # noqa: E402

from flexjax import load_config  # noqa: E402

MUJOCO_STEPS_MS = (0.5, 1.0, 2.0, 3.0, 4.0)
_T = peers.PAPER_DURATION
_INTERVALS = peers.N_WAYPOINTS + 1


def _aligned(dt: float) -> float:
    """The step nearest dt that puts every spline knot on a step boundary."""
    per = max(1, round(_T / _INTERVALS / dt))
    return _T / (_INTERVALS * per)


def settings(quick: bool):
    """(label, dt [s], Newton, dtype, integrator) to try; the first is the shipped default."""
    d = load_config("paper_a").simulation
    default = (d.dt, d.newton_iterations, d.dtype, d.integrator)
    out = [("default", *default)]
    grid = [
        (0.002, 1, "float64", "gl2"),
        (0.003, 1, "float64", "gl2"),
        (0.004, 1, "float64", "gl2"),
        (0.004, 2, "float64", "gl2"),
        (_aligned(0.004), 1, "float64", "gl2"),
        (0.005, 1, "float64", "gl2"),
        (0.006, 1, "float64", "gl3"),
        (0.008, 1, "float64", "gl3"),
        (0.010, 1, "float64", "gl3"),
        (0.0125, 1, "float64", "gl3"),  # gl3 steps end on the spline's knots by construction
        (0.004, 1, "float32", "gl2"),
        (0.0125, 1, "float32", "gl3"),
    ]
    if quick:
        grid = [(0.004, 1, "float64", "gl2"), (0.0125, 1, "float64", "gl3"),
                (0.004, 1, "float32", "gl2")]
    for setting in grid:
        if setting != default:
            out.append(("", *setting))
    return out


def _label(dt, k, dtype, integrator, step=None) -> str:
    h = step if step is not None else dt
    aligned = abs(round(_T / h) % _INTERVALS) == 0
    return f"{integrator} h {h * 1e3:.4g} ms{' (knots)' if aligned else ''}, {k} Newton, {dtype}"


def lane_errors(values, refs) -> list[float]:
    return [peers.relative_error(v, r["energies"]) for v, r in zip(values, refs)]


def worst(errs) -> str:
    """'max (lane i)' of per-lane relative errors."""
    i = int(np.argmax(errs))
    return f"{errs[i]:.1e} (lane {i})"


def accuracy(errs) -> dict:
    """The accuracy field of a record: worst lane, lane count, per-lane errors, target."""
    return {"max_rel_err": float(max(errs)), "lanes": len(errs),
            "per_lane": [float(e) for e in errs], "target": peers.ACCURACY}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer settings, repeats and lanes")
    p.add_argument("--json", metavar="PATH", help="also write every measurement here")
    p.add_argument("--batch", type=int, help="flexjax / MuJoCo batch (default 64; quick 16)")
    p.add_argument("--diffrax-batch", type=int, help="diffrax batch (default 8; quick 2)")
    p.add_argument("--no-diffrax", action="store_true")
    p.add_argument("--no-expa", action="store_true", help="skip experiment A vs pyswarms")
    p.add_argument("--fresh-reference", action="store_true", help="ignore the reference cache")
    p.add_argument("--no-record", action="store_true", help="do not touch results.json / .md")
    p.add_argument("--kernel", choices=("auto", "scan", "llvm"), default="auto",
                   help="flexjax's simulation kernel (auto: llvm where JAX runs on the CPU, as "
                        "simulation.kernel = 'auto' resolves)")
    args = p.parse_args(argv)
    kernel = args.kernel  # resolved by the first FlexjaxBatch, as simulation.kernel = "auto" is
    B = args.batch or (16 if args.quick else 64)
    Bd = args.diffrax_batch or (2 if args.quick else 8)
    repeats = 1 if args.quick else 2
    head_repeats = 2 if args.quick else 3
    loads = [common.load_average()]
    t_start = time.perf_counter()
    robot, waypoints = peers.experiment_a()
    increments = peers.swarm_increments(max(B, Bd))
    lanes_w = np.stack([peers.with_increments(waypoints, i) for i in increments])
    energetics = peers._Energetics(robot)
    out: dict = {"batch": B, "diffrax_batch": Bd, "duration_s": _T, "kernel": kernel}
    print(f"bench_cpu_peers: lbr4, experiment A, T = {_T:g} s, batch {B}, kernel {kernel}; "
          f"{common.device()}; "
          f"load average {loads[0]}", flush=True)

    refs = [peers.tight_reference(robot, lanes_w[i], _T, use_cache=not args.fresh_reference)
            for i in range(peers.ACCURACY_LANES)]
    for i, r in enumerate(refs):
        e = r["energies"]
        print(f"  reference lane {i}: V_d {e.residual_elastic_energy:.10e} J, E_vib "
              f"{e.residual_vibration_energy:.10e} J", flush=True)
    out["reference"] = [r["energies"]._asdict() for r in refs]

    # 1. MuJoCo C step sweep (serial).
    print("\n[1] MuJoCo C RK4, serial mj_step, accuracy against step", flush=True)
    mj_rows, mj_sweep, mj_step = [], [], None
    for h_ms in MUJOCO_STEPS_MS:
        mp = peers.MujocoPeer(robot, _T, h_ms * 1e-3, energetics)
        vals, walls = [], []
        for lane in range(peers.ACCURACY_LANES):
            x, wall = mp.run_serial(lanes_w[lane][0], mp.controls(lanes_w[lane : lane + 1])[0])
            vals.append(mp.energies(lanes_w[lane][-1], x))
            walls.append(wall)
        errs = lane_errors(vals, refs)
        ok = max(errs) <= peers.ACCURACY
        if ok:
            mj_step = h_ms * 1e-3
        mj_sweep.append({"h_ms": h_ms, "errors": errs, "serial_s": walls, "meets": ok})
        mj_rows.append([f"{h_ms:g}", worst(errs), "yes" if ok else "no",
                        f"{common.median(walls):.3g}"])
        print(f"  h {h_ms:g} ms: rel err {worst(errs)} "
              f"{'meets' if ok else 'misses'}; serial {common.median(walls):.3f} s/sim", flush=True)
    out["mujoco_sweep"] = mj_sweep
    if mj_step is None:
        mj_step = MUJOCO_STEPS_MS[0] * 1e-3
        print("  no step met the target; using the smallest", flush=True)

    # 2. flexjax settings: compile and check each, then time them all in interleaved rounds.
    print(f"\n[2] flexjax settings at batch {B}", flush=True)
    sims, fx_rows, fx_sweep = {}, [], []
    for label, dt, k, dtype, integrator in settings(args.quick):
        sim = common.FlexjaxBatch(robot, waypoints, _T, dt, k, dtype, integrator=integrator,
                                  kernel=args.kernel)
        kernel = out["kernel"] = sim.kernel
        name = (_label(dt, k, dtype, integrator, sim.step)
                + (" [default]" if label == "default" else ""))
        inc = sim.increments(increments[:B])
        sim.compile(inc)
        m = jax.block_until_ready(sim(inc))  # warm-up and accuracy
        vals = peers.lane_energies(m, peers.ACCURACY_LANES)
        errs = lane_errors(vals, refs)
        ok = max(errs) <= peers.ACCURACY and bool(np.all(m.ok))
        sims[name] = (sim, inc)
        fx_sweep.append({"setting": name, "step_s": sim.step, "newton": k, "dtype": dtype,
                         "integrator": integrator,
                         "errors": errs, "meets": ok, "compile_s": sim.compile_s,
                         "newton_residual_Nm": float(np.max(m.newton_residual)),
                         "default": label == "default"})
        print(f"  {name}: rel err {worst(errs)} {'meets' if ok else 'misses'}; "
              f"compile {sim.compile_s:.1f} s", flush=True)
    sweep_times = common.interleaved(
        {e["setting"]: (lambda s=sims[e["setting"]]: s[0](s[1])) for e in fx_sweep}, repeats,
        warmup=False)
    for e in fx_sweep:
        e["run_s"] = sweep_times[e["setting"]]
        e["sims_per_s"] = B / common.median(e["run_s"])
        fx_rows.append([e["setting"], worst(e["errors"]),
                        "yes" if e["meets"] else "no", f"{e['compile_s']:.1f}",
                        f"{e['sims_per_s']:.3g}"])
        print(f"  {e['setting']}: {common.spread(e['run_s'])} → {e['sims_per_s']:.3g} sims/s",
              flush=True)
    out["flexjax_sweep"] = fx_sweep
    accurate = [e for e in fx_sweep if e["meets"]]
    best = max(accurate, key=lambda e: e["sims_per_s"]) if accurate else None
    default = fx_sweep[0]
    if best is None:
        print("  no flexjax setting met the target", flush=True)
        best = default
    print(f"  fastest setting meeting the target: {best['setting']}", flush=True)

    # 3. Headline: flexjax (best, default) vs mujoco.rollout, interleaved.
    print(f"\n[3] batch {B}: flexjax vs mujoco.rollout (2 threads, h {mj_step * 1e3:g} ms), "
          "interleaved", flush=True)
    mp = peers.MujocoPeer(robot, _T, mj_step, energetics)
    best_sim, best_inc = sims[best["setting"]]
    def_sim, def_inc = sims[default["setting"]]
    with peers.MujocoBatch(mp, nthread=2) as mb:
        prepared = mb.prepare(lanes_w[:B])
        final = mb.run(prepared)
        mj_vals = [mp.energies(lanes_w[i][-1], final[i]) for i in range(peers.ACCURACY_LANES)]
        mj_batch_errs = lane_errors(mj_vals, refs)
        fns = {"flexjax best": lambda: best_sim(best_inc),
               "mujoco.rollout": lambda: mb.run(prepared)}
        if default["setting"] != best["setting"]:
            fns["flexjax default"] = lambda: def_sim(def_inc)
        cores: dict = {}
        head = common.interleaved(fns, head_repeats, cores=cores)
    head_rate = {k: B / common.median(v) for k, v in head.items()}
    head_rate.setdefault("flexjax default", head_rate["flexjax best"])
    speedup_mj = head_rate["flexjax best"] / head_rate["mujoco.rollout"]
    speedup_mj_default = head_rate["flexjax default"] / head_rate["mujoco.rollout"]
    for k, v in head.items():
        print(f"  {k:16s} {common.spread(v)} per batch → {B / common.median(v):.3g} sims/s; "
              f"CPU time / wall {cores[k]:.2f}", flush=True)
    print(f"  mujoco.rollout batch accuracy: {worst(mj_batch_errs)}", flush=True)
    out["headline"] = {"times_s": head, "sims_per_s": head_rate, "mujoco_step_s": mp.timestep,
                       "mujoco_batch_errors": mj_batch_errs, "speedup": speedup_mj,
                       "cpu_time_per_wall": cores,
                       "speedup_default": speedup_mj_default}

    # 4. diffrax Kvaerno5, vmapped.
    dfx = None
    if not args.no_diffrax:
        print(f"\n[4] diffrax Kvaerno5, vmapped batch {Bd}", flush=True)
        try:
            dfx = _diffrax(robot, lanes_w[:Bd], refs, energetics, best_sim, increments[:Bd],
                           repeats=1 if args.quick else 2)
        except Exception as err:  # noqa: BLE001 - report, do not hide, a peer that fails
            dfx = {"error": f"{type(err).__name__}: {err}"}
            print(f"  diffrax failed: {dfx['error']}", flush=True)
        out["diffrax"] = dfx

    # 5. Experiment A at paper scale.
    expa = None
    if not args.no_expa:
        print("\n[5] experiment A at paper scale: flexjax run_pso vs pyswarms + SciPy Radau",
              flush=True)
        runs = [lambda: bench_pso.flexjax_experiment_a(iterations=2, chunk=2, full=False,
                                                       simulation={"kernel": kernel})]
        if not best["default"]:  # the same run at the fastest accurate setting
            runs.append(lambda: bench_pso.flexjax_experiment_a(
                iterations=2, chunk=2, full=False,
                simulation={"dt": best["step_s"], "newton_iterations": best["newton"],
                            "dtype": best["dtype"], "integrator": best["integrator"],
                            "kernel": kernel}))
        # Radau evaluations before, between and after the flexjax runs.
        results, ps = bench_pso.expa_interleaved(1 if args.quick else 3, runs)
        flex = results[0]
        flex_best = results[1] if len(results) > 1 else None
        for r in results:
            print(f"  flexjax ({r['setting']}): {r['per_iteration_s']:.3f} s/iteration",
                  flush=True)
        expa = {"flexjax": {k: v for k, v in flex.items() if k != "opt"}, "pyswarms": ps,
                "speedup": ps["paper_scale_s"] / flex["paper_scale_s"]}
        if flex_best is not None:
            expa["flexjax_best"] = {k: v for k, v in flex_best.items() if k != "opt"}
            expa["speedup_best"] = ps["paper_scale_s"] / flex_best["paper_scale_s"]
        print(f"  flexjax ({flex['setting']}): {flex['per_iteration_s']:.3f} s/iteration → "
              f"{flex['paper_scale_s']:.1f} s (extrapolated from {flex['measured_iterations']} "
              f"iterations; compile {flex['compile_time_s']:.1f} s excluded)", flush=True)
        print(f"  pyswarms + Radau: {ps['radau_eval_median_s']:.1f} s per evaluation → "
              f"{ps['paper_scale_s'] / 3600:.1f} h (extrapolated from "
              f"{ps['radau_evaluations_timed']} evaluations); speedup {expa['speedup']:.3g}×",
              flush=True)
        out["expA"] = expa
    loads.append(common.load_average())
    out.update({"device": common.device(), "versions": common.versions(), "date": common.now(),
                "load_average": loads, "wall_s": time.perf_counter() - t_start})

    # Tables.
    lanes = f"max rel err, {peers.ACCURACY_LANES} lanes (worst)"
    mj_header = ["MuJoCo RK4 h [ms]", lanes, "meets 0.5%", "serial s/sim"]
    fx_header = ["flexjax setting", lanes, "meets 0.5%", "compile [s]", "sims/s"]
    peer_header = ["implementation", "setting", f"accuracy ({lanes})", "sims/s",
                   "fastest flexjax ÷ this", "CPU time / wall"]
    mj_acc = next(e for e in mj_sweep if abs(e["h_ms"] - mj_step * 1e3) < 1e-9)["errors"]
    peer_rows = [
        ["flexjax (fastest accurate)", best["setting"],
         worst(best["errors"]), f"{head_rate['flexjax best']:.3g}",
         "1×", f"{cores['flexjax best']:.2f}"],
        ["flexjax (shipped default)", default["setting"],
         worst(default["errors"]),
         f"{head_rate['flexjax default']:.3g}",
         f"{head_rate['flexjax best'] / head_rate['flexjax default']:.3g}×",
         f"{cores.get('flexjax default', cores['flexjax best']):.2f}"],
        ["MuJoCo C mujoco.rollout, 2 threads", f"RK4 h {mp.timestep * 1e3:g} ms",
         worst(mj_acc), f"{head_rate['mujoco.rollout']:.3g}",
         f"{speedup_mj:.3g}×", f"{cores['mujoco.rollout']:.2f}"],
    ]
    if dfx and "error" not in dfx:
        peer_rows.append([f"diffrax Kvaerno5, vmap {Bd}", f"rtol {dfx['rtol']:g}",
                          worst(dfx["errors"]),
                          f"{dfx['sims_per_s']:.3g}", f"{dfx['speedup']:.3g}×", "–"])
    if expa:
        ps, fl = expa["pyswarms"], expa["flexjax"]
        expa_rows = [
            ["flexjax CP-PSO (run_pso, paper_a as shipped)", fl["setting"],
             f"{fl['paper_scale_s']:.4g}", f"extrapolated from {fl['measured_iterations']} "
             "iterations", "1×"],
            ["pyswarms GlobalBestPSO + SciPy Radau", "rtol 1e-8 per particle",
             f"{ps['paper_scale_s']:.4g}", f"extrapolated from {ps['radau_evaluations_timed']} "
             "evaluations", f"{expa['speedup']:.3g}×"],
        ]
        if "flexjax_best" in expa:
            fb = expa["flexjax_best"]
            expa_rows.insert(1, [
                "flexjax CP-PSO (run_pso, fastest accurate setting)", fb["setting"],
                f"{fb['paper_scale_s']:.4g}",
                f"extrapolated from {fb['measured_iterations']} iterations",
                f"{fl['paper_scale_s'] / fb['paper_scale_s']:.3g}× vs shipped"])
            expa_rows[-1][-1] += f" ({expa['speedup_best']:.3g}× vs fastest accurate)"
        expa_header = ["optimiser", "simulation", "wall [s], 200 × 64", "how", "speedup"]
    print("\n" + common.text_table(mj_header, mj_rows))
    print("\n" + common.text_table(fx_header, fx_rows))
    print("\n" + common.text_table(peer_header, peer_rows))
    if expa:
        print("\n" + common.text_table(expa_header, expa_rows))
    print(f"\n  fastest flexjax setting meeting 0.5 %: {best['setting']}")
    print(f"  load average start/end: {loads}; total {out['wall_s']:.0f} s")

    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2, default=float)
    if args.no_record:
        return 0

    extra = {"load_average": loads, "versions": common.versions(), "quick": args.quick,
             "batch": B, "kernel": kernel}
    acc_best = dict(accuracy(best["errors"]), reference="scipy Radau rtol 1e-11")
    records = [
        common.record("cpu_speedup_vs_mujoco", head_rate["flexjax best"], "simulations/s",
                      peer=f"MuJoCo C RK4 h {mp.timestep * 1e3:g} ms, mujoco.rollout 2 threads",
                      peer_value=head_rate["mujoco.rollout"], ratio=speedup_mj,
                      accuracy=dict(acc_best, peer=accuracy(mj_acc)),
                      flexjax_setting=best["setting"], **extra),
        common.record("cpu_speedup_vs_mujoco_default_setting", head_rate["flexjax default"],
                      "simulations/s",
                      peer=f"MuJoCo C RK4 h {mp.timestep * 1e3:g} ms, mujoco.rollout 2 threads",
                      peer_value=head_rate["mujoco.rollout"], ratio=speedup_mj_default,
                      accuracy=accuracy(default["errors"]),
                      flexjax_setting=default["setting"], **extra),
        common.record("cpu_fastest_accurate_setting", best["sims_per_s"], "simulations/s",
                      accuracy=acc_best, flexjax_setting=best["setting"],
                      notes="fastest flexjax (dt, Newton, dtype) meeting 0.5 % in the sweep",
                      sweep=[{k: e[k] for k in ("setting", "errors", "meets", "sims_per_s")}
                             for e in fx_sweep], **extra),
    ]
    if dfx and "error" not in dfx:
        records.append(common.record(
            "expA_cpu_speedup_vs_diffrax", dfx["flexjax_sims_per_s"], "simulations/s",
            peer=f"diffrax Kvaerno5 rtol {dfx['rtol']:g}, jit + vmap batch {Bd}",
            peer_value=dfx["sims_per_s"], ratio=dfx["speedup"],
            accuracy=dict(acc_best, peer=accuracy(dfx["errors"])),
            flexjax_setting=best["setting"], diffrax_compile_s=dfx["compile_s"],
            **dict(extra, batch=Bd)))
    if expa:
        records.append(common.record(
            "expA_cpu_speedup_vs_pyswarms_radau", expa["flexjax"]["paper_scale_s"], "s",
            peer="pyswarms GlobalBestPSO + SciPy Radau rtol 1e-8",
            peer_value=expa["pyswarms"]["paper_scale_s"], ratio=expa["speedup"],
            notes="value, peer_value: paper-scale wall times, both extrapolated; ratio = "
                  "peer / flexjax", flexjax_setting=expa["flexjax"]["setting"], **extra))
        if "flexjax_best" in expa:
            records.append(common.record(
                "expA_cpu_speedup_vs_pyswarms_radau_fastest_accurate_setting",
                expa["flexjax_best"]["paper_scale_s"], "s",
                peer="pyswarms GlobalBestPSO + SciPy Radau rtol 1e-8",
                peer_value=expa["pyswarms"]["paper_scale_s"], ratio=expa["speedup_best"],
                accuracy=acc_best, notes="paper_a with [simulation] set to the fastest accurate "
                "setting of the sweep; both extrapolated",
                flexjax_setting=expa["flexjax_best"]["setting"], **extra))
    common.update_results_json(records)

    md = [f"## CPU: flexjax against its peers (`bench_cpu_peers.py`"
          f"{' --quick' if args.quick else ''})",
          "",
          f"Experiment A's move, lbr4, T = {_T:g} s; flexjax kernel `{kernel}`; batch {B} = the "
          "initial trajectory (lane 0) "
          "and random increments in ±4° (lanes 1…). Accuracy = max relative error of V_d and "
          f"E_vib against SciPy Radau at rtol 1e-11, worst of lanes 0–{peers.ACCURACY_LANES - 1} "
          "(diffrax: of its batch); target 0.5 %.",
          "",
          "### Same accuracy, simulations per second (interleaved repeats)",
          "",
          common.md_table(peer_header, peer_rows),
          ""]
    if dfx and "error" not in dfx:
        md += [f"diffrax: compile {dfx['compile_s']:.0f} s; its row's ratio is against flexjax "
               f"({best['setting']}) at the same batch of {Bd}, interleaved "
               f"({dfx['flexjax_sims_per_s']:.3g} sims/s there).", ""]
    elif dfx:
        md += [f"diffrax: failed ({dfx['error']}).", ""]
    if expa:
        md += ["### Experiment A at paper scale (200 iterations × 64 particles)", "",
               common.md_table(expa_header, expa_rows), ""]
    md += ["### MuJoCo C: accuracy against step (serial `mj_step`)", "",
           common.md_table(mj_header, mj_rows), "",
           f"### flexjax settings (batch {B}; median of {repeats} interleaved rounds after a "
           "warm-up)", "",
           common.md_table(fx_header, fx_rows), "",
           f"**Fastest flexjax setting meeting 0.5 %: {best['setting']}.**", "",
           common.context_line(loads)]
    common.update_results_md("bench_cpu_peers", "\n".join(md))
    print(f"\n  updated {common.RESULTS_JSON} and {common.RESULTS_MD}")
    return 0


def _diffrax(robot, lanes_w, refs, energetics, flex_sim, increments, repeats: int) -> dict:
    """Loosest of rtol 1e-7, 1e-8 meeting the target; timed interleaved with flexjax."""
    Bd = lanes_w.shape[0]
    tried = []
    for rtol in (1e-7, 1e-8):
        peer = peers.DiffraxPeer(robot, _T, rtol=rtol, atol=rtol * 1e-4, energetics=energetics)
        prepared = peer.prepare(lanes_w)
        t0 = time.perf_counter()
        solve = peer.compile(prepared)
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        y, steps, result = jax.block_until_ready(solve(*prepared))
        first_s = time.perf_counter() - t0
        vals = [peer.energies(lanes_w[i][-1], y[i]) for i in range(min(Bd, len(refs)))]
        errs = lane_errors(vals, refs)
        codes = np.asarray(result)
        ok = max(errs) <= peers.ACCURACY and bool(np.all(codes == 0))
        tried.append({"rtol": rtol, "errors": errs, "steps": np.asarray(steps).tolist(),
                      "result_codes": codes.tolist(), "compile_s": compile_s,
                      "first_run_s": first_s, "meets": ok})
        print(f"  rtol {rtol:g}: compile {compile_s:.0f} s, first run {first_s:.1f} s, rel err "
              f"{worst(errs)} {'meets' if ok else 'misses'}; steps "
              f"{np.asarray(steps).tolist()}", flush=True)
        if ok:
            break
    inc = flex_sim.increments(increments)
    flex_sim.compile(inc)  # this batch size
    jax.block_until_ready(flex_sim(inc))
    times = {"diffrax": [first_s]}
    if repeats > 1:
        t = common.interleaved({"flexjax": lambda: flex_sim(inc),
                                "diffrax": lambda: solve(*prepared)}, repeats - 1,
                               warmup=False)
        times["diffrax"] += t["diffrax"]
        times["flexjax"] = t["flexjax"]
    else:
        times["flexjax"] = [common.timed(lambda: flex_sim(inc)) for _ in range(2)]
    rate = Bd / common.median(times["diffrax"])
    flex_rate = Bd / common.median(times["flexjax"])
    print(f"  diffrax {common.spread(times['diffrax'])} per batch → {rate:.3g} sims/s; flexjax "
          f"{common.spread(times['flexjax'])} → {flex_rate:.3g} sims/s; ratio "
          f"{flex_rate / rate:.3g}×", flush=True)
    last = tried[-1]
    return {"rtol": last["rtol"], "errors": last["errors"], "meets": last["meets"],
            "compile_s": last["compile_s"], "tried": tried, "times_s": times,
            "sims_per_s": rate, "flexjax_sims_per_s": flex_rate, "speedup": flex_rate / rate}


if __name__ == "__main__":
    sys.exit(main())
