"""flexjax against SciPy's Radau and LSODA on this CPU, at the same accuracy target (issue 5).

Experiment A's 20-s simulation (lbr4, 10 interior waypoints); lanes 0-7 are the initial
trajectory and CP-PSO-like random increments in ±4° (``peers.swarm_increments``). Each SciPy
method (``solve_ivp``, finite-difference Jacobian, M and bias from MuJoCo C: ``peers.scipy_peer``)
simulates every lane once at each rtol of ``--rtols`` (atol = rtol · 1e-4); its accuracy is the
worst relative error of V_d and E_vib over the lanes against Radau at rtol 1e-11
(``peers.tight_reference``, cached), its cost the median wall time of a solve, and the ratio is
taken against its fastest rtol that meets the target. flexjax runs the same 8 lanes in one vmapped
call and a batch of 64 at its fastest accurate setting (gl3 12.5 ms, 1 Newton, float64), compiled
first, median of 3, in the same process. Ratio = flexjax simulations/s over the peer's.

Usage::

    python benchmarks/bench_scipy_peers.py [--json PATH] [--no-record]
"""

from __future__ import annotations

import argparse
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

import flexjax as fj  # noqa: E402

SETTING = {"dt": 0.0125, "integrator": "gl3", "newton": 1}
METHODS = ("Radau", "LSODA")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", metavar="PATH")
    p.add_argument("--no-record", action="store_true", help="do not touch results.json / .md")
    p.add_argument("--batch", type=int, default=64, help="flexjax batch for its throughput")
    p.add_argument("--rtols", default="1e-8,1e-7,1e-6,1e-5,1e-4",
                   help="SciPy tolerances, comma-separated")
    args = p.parse_args(argv)
    lanes = peers.ACCURACY_LANES
    robot, w0 = peers.experiment_a()
    inc = peers.swarm_increments(max(args.batch, lanes))
    ws = [peers.with_increments(w0, inc[i]) for i in range(lanes)]
    refs = [peers.tight_reference(robot, w, peers.PAPER_DURATION)["energies"] for w in ws]
    out = {"device": common.device(), "versions": common.versions(), "date": common.now(),
           "load_average_start": common.load_average(), "setting": SETTING, "peers": {}}

    problem = fj.make_problem(robot, w0, peers.PAPER_DURATION, dt=SETTING["dt"], settle=0.0,
                              newton_iterations=SETTING["newton"],
                              integrator=SETTING["integrator"])
    fn = jax.jit(jax.vmap(lambda x: fj.simulate(problem, x, tip=False)))
    m = jax.device_get(fn(jnp.asarray(inc[:lanes])))
    fx_err = max(peers.relative_error(e, r)
                 for e, r in zip(peers.lane_energies(m, len(refs)), refs))
    x = jnp.asarray(inc[:args.batch])
    c = fn.lower(x).compile()
    jax.block_until_ready(c(x))
    ts = []
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(c(x))
        ts.append(time.perf_counter() - t0)
    fx_rate = args.batch / float(np.median(ts))
    out["flexjax"] = {"accuracy": fx_err, "sims_per_s": fx_rate, "times_s": ts,
                      "batch": args.batch}
    print(f"flexjax gl3 12.5 ms: accuracy {fx_err:.1e}, {fx_rate:.1f} sims/s (batch "
          f"{args.batch})", flush=True)

    rtols = [float(x) for x in args.rtols.split(",")]
    out["sweep"] = {}
    for method in METHODS:
        rows = []
        for rtol in rtols:
            walls, errs = [], []
            for i, w in enumerate(ws):
                r = peers.scipy_peer(robot, w, peers.PAPER_DURATION, method=method, rtol=rtol,
                                     atol=rtol * 1e-4)
                walls.append(r.wall_s)
                errs.append(peers.relative_error(r.energies, refs[i]))
            wall = float(np.median(walls))
            rows.append({"rtol": rtol, "atol": rtol * 1e-4, "wall_s": walls, "median_s": wall,
                         "accuracy": max(errs), "errors": errs,
                         "meets": max(errs) <= peers.ACCURACY, "speedup": fx_rate * wall})
            print(f"{method} rtol {rtol:g}: {wall:.2f} s per simulation (median of {lanes}), "
                  f"accuracy {max(errs):.1e}; flexjax {fx_rate * wall:,.0f}× faster", flush=True)
        out["sweep"][method] = rows
        meeting = [r for r in rows if r["meets"]]
        if meeting:
            out["peers"][method] = min(meeting, key=lambda r: r["median_s"])
    out["load_average_end"] = common.load_average()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    if not args.no_record:
        _record(out)
    return 0


def _record(out) -> None:
    fx = out["flexjax"]
    setting = "gl3 dt 12.5 ms (knots), 1 Newton, float64, 20 s, settle 0"
    records = [common.record(
        f"cpu_speedup_vs_scipy_{m.lower()}", fx["sims_per_s"], "simulations/s",
        peer=f"SciPy {m} rtol {r['rtol']:g} atol {r['atol']:g}, one simulation per call",
        peer_value=1.0 / r["median_s"], ratio=r["speedup"],
        accuracy={"flexjax": fx["accuracy"], "peer": r["accuracy"], "target": peers.ACCURACY,
                  "lanes": peers.ACCURACY_LANES},
        flexjax_setting=setting, batch=fx["batch"]) for m, r in out["peers"].items()]
    common.update_results_json(records)
    rows = [[m, f"rtol {r['rtol']:g}" + (" (fastest meeting)" if out["peers"].get(m) is r
                                          else ""),
             f"{r['accuracy']:.1e}", "yes" if r["meets"] else "no",
             f"{r['median_s']:.2f}", f"{1.0 / r['median_s']:.3f}", f"{r['speedup']:,.0f}×"]
            for m, sweep in out["sweep"].items() for r in sweep]
    rows.insert(0, ["flexjax", setting, f"{fx['accuracy']:.1e}",
                    "yes" if fx["accuracy"] <= peers.ACCURACY else "no",
                    f"{1.0 / fx['sims_per_s']:.4f}", f"{fx['sims_per_s']:.1f}", "1×"])
    text = f"""## CPU: flexjax against SciPy Radau and LSODA (`bench_scipy_peers.py`)

Experiment A's 20-s simulation, lanes 0-7 (the initial trajectory and 7 random swarm members);
accuracy = worst relative error of V_d and E_vib against Radau rtol 1e-11, target 0.5 %. SciPy:
`solve_ivp` with a finite-difference Jacobian, M and bias from MuJoCo C, one solve per lane
(median wall time), atol = rtol · 1e-4; flexjax: batch {fx['batch']}, compiled first, median of 3,
same process. The records `cpu_speedup_vs_scipy_radau` / `_lsoda` take each method's fastest rtol
meeting the target.

{common.md_table(["implementation", "setting", "accuracy", "meets 0.5 %", "s / simulation",
                  "sims/s", "flexjax ÷ this"], rows)}

Device: {out['device']}. Versions: {', '.join(f'{k} {v}' for k, v in out['versions'].items())}.
Date: {out['date']}. Load average at start and end: {out['load_average_start']};
{out['load_average_end']}.
"""
    common.update_results_md("bench_scipy_peers", text)
    print(text)


if __name__ == "__main__":
    sys.exit(main())
