"""Accuracy of the Gauss–Legendre steps against step size and Newton iterations (issue 5).

The benchmarks' setting (gl3, 12.5 ms, one simplified-Newton iteration) was chosen as the
cheapest that meets the 0.5% target on lanes 0-7 of experiment A. This script asks whether that
setting is accurate because the step is, or because the one-iteration error happens to offset
the discretisation error: it runs each step size with 1, 2 and 3 iterations (2 and 3 agreeing
means the stage equations are converged, so their error is the integrator's alone), for each
integrator asked for; with ``--throughput B`` it then times, in one process, the cheapest setting
within the target of each integrator and Newton count at batch B.

Accuracy = worst relative error of V_d and E_vib over lanes 0-7 against SciPy Radau rtol 1e-11
(``gpu_reference.json``), float64, as in ``bench_gpu_peers.py``.

Usage::

    python benchmarks/bench_step_accuracy.py [--integrators gl3,gl4] [--newton 1,2,3]
        [--dts 0.00625,0.008,0.01,0.0125,0.016,0.02] [--throughput 64] [--json OUT.json] [--record]
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402
import peers  # noqa: E402
from bench_gpu_peers import _accuracy, _reference, _swarm  # noqa: E402

import flexjax as fj  # noqa: E402

TARGET = peers.ACCURACY


def measure(integrators, dts, newtons, log=print) -> list[dict]:
    """Rows {integrator, dt, steps, newton, accuracy, ok} for every setting."""
    robot, w0, refs = _reference()
    x = jnp.asarray(_swarm([1])[:peers.ACCURACY_LANES])
    rows = []
    for integrator in integrators:
        for dt in dts:
            for k in newtons:
                problem = peers.move_problem(robot, w0, dt=dt, newton=k, integrator=integrator)
                m = jax.device_get(
                    jax.jit(jax.vmap(lambda v: fj.simulate(problem, v, tip=False)))(x))
                acc = _accuracy(peers.lane_energies(m, len(refs)), refs)
                rows.append({"integrator": integrator, "dt": dt, "steps": problem.n_steps,
                             "newton": k, "accuracy": acc if np.isfinite(acc) else None,
                             "ok": bool(np.all(m.ok))})
                log(f"{integrator} dt {dt * 1e3:6.3f} ms ({problem.n_steps} steps), {k} Newton: "
                    f"accuracy {acc:.2e}, ok {rows[-1]['ok']}")
    return rows


def _good(r) -> bool:
    return r is not None and r["ok"] and r["accuracy"] is not None and r["accuracy"] <= TARGET


def cheapest(rows) -> list[dict]:
    """Per (integrator, Newton count), the setting of fewest stage evaluations (steps × stages ×
    iterations) that meets the target."""
    best = {}
    for r in rows:
        if not _good(r):
            continue
        cost = r["steps"] * fj.integrate.TABLEAUS[r["integrator"]].b.size * r["newton"]
        key = (r["integrator"], r["newton"])
        if key not in best or cost < best[key]["cost"]:
            best[key] = dict(r, cost=cost)
    return [best[k] for k in sorted(best)]


def throughput(settings, batch, repeats, log=print) -> list[dict]:
    """sims/s of each setting at ``batch``, AOT-compiled, repeats interleaved, median."""
    robot, w0, _ = _reference()
    x = jnp.asarray(_swarm([batch])[:batch])
    fns = {}
    for i, r in enumerate(settings):
        problem = peers.move_problem(robot, w0, dt=r["dt"], newton=r["newton"],
                                       integrator=r["integrator"])
        c = jax.jit(jax.vmap(lambda v, p=problem: fj.simulate(p, v, tip=False))).lower(x).compile()
        fns[i] = lambda c=c: c(x)
    times = common.interleaved(fns, repeats)
    out = []
    for i, r in enumerate(settings):
        t = common.median(times[i])
        out.append(dict(r, batch=batch, median_s=t, sims_per_s=batch / t))
        log(f"{r['integrator']} {r['dt'] * 1e3:g} ms {r['newton']} Newton: {batch / t:.1f} sims/s")
    return out


def _reading(rows) -> str:
    """Where one iteration's accuracy is not the converged step's: computed from the rows."""
    cell = {(r["integrator"], r["dt"], r["newton"]): r for r in rows}
    kmin, kmax = min(r["newton"] for r in rows), max(r["newton"] for r in rows)
    parts = []
    for integ in sorted({r["integrator"] for r in rows}):
        one = [r for r in rows if r["integrator"] == integ and r["newton"] == kmin and _good(r)]
        if not one:
            continue
        r = max(one, key=lambda r: r["dt"])
        c = cell.get((integ, r["dt"], kmax))
        if c is not None and not _good(c):
            acc = "diverged" if c["accuracy"] is None or not c["ok"] else f"{c['accuracy']:.2e}"
            parts.append(f"{integ}'s largest {kmin}-iteration step within the target, "
                         f"{r['dt'] * 1e3:g} ms ({r['accuracy']:.2e}), is {acc} off converged "
                         f"({kmax} iterations): there the iteration error partly offsets the "
                         f"discretisation error on these lanes")
    return ("; ".join(parts) + ".") if parts else ""


def section(out: dict) -> str:
    rows = out["rows"]
    newtons = sorted({r["newton"] for r in rows})
    cell = {(r["integrator"], r["dt"], r["newton"]): r for r in rows}

    def fmt(r):
        if r is None:
            return ""
        if r["accuracy"] is None or not r["ok"]:
            return "diverged"
        return f"{r['accuracy']:.2e}" + (" ✓" if _good(r) else "")

    keys = sorted({(r["integrator"], r["dt"]) for r in rows})
    table = common.md_table(
        ["integrator", "dt [ms]", "steps"] + [f"{k} Newton" for k in newtons],
        [[i, f"{dt * 1e3:g}", cell[(i, dt, newtons[0])]["steps"]]
         + [fmt(cell.get((i, dt, k))) for k in newtons] for i, dt in keys])
    rows_date = f" (accuracy rows from {out['rows_date']})" if out.get("rows_date") else ""
    speed = ""
    if out.get("throughput"):
        tp = out["throughput"]
        base = tp[0]
        speed = (f"\n\nThe cheapest setting within the target per integrator and Newton count, "
                 f"batch {base['batch']}, float64, AOT-compiled, repeats interleaved, median "
                 f"(`--throughput {base['batch']}`):\n\n" + common.md_table(
                     ["setting", "stage evaluations", "accuracy", "sims/s", "vs first"],
                     [[f"{r['integrator']} {r['dt'] * 1e3:g} ms, {r['newton']} Newton",
                       f"{r['cost']:,}", f"{r['accuracy']:.2e}", f"{r['sims_per_s']:.1f}",
                       f"{r['sims_per_s'] / base['sims_per_s']:.2f}×"] for r in tp]))
    return f"""## CPU: accuracy against step and Newton iterations (`bench_step_accuracy.py`)

{out['device']}, jax {out['versions'].get('jax', '?')}, {out['date']}{rows_date}. Experiment A's 20-s move,
float64; worst relative error of V_d and E_vib over lanes 0-7 against SciPy Radau rtol 1e-11
(`gpu_reference.json`); ✓ = within the {TARGET:.1%} target. The stage equations are solved by
simplified Newton from the extrapolated predictor; where the iteration counts agree the error is
the integrator's alone.

{table}

{_reading(rows)}{speed}
"""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--integrators", default="gl3")
    p.add_argument("--dts", default="0.00625,0.008,0.01,0.0125,0.016,0.02")
    p.add_argument("--newton", default="1,2,3")
    p.add_argument("--throughput", type=int, default=0, metavar="B",
                   help="also time the cheapest settings at batch B")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--rows-from", metavar="PATH",
                   help="take the accuracy rows from this script's earlier JSON, measure only "
                        "the throughput")
    p.add_argument("--json", metavar="PATH")
    p.add_argument("--record", action="store_true", help="write the RESULTS.md section")
    args = p.parse_args(argv)
    integrators = args.integrators.split(",")
    for i in integrators:
        if i not in fj.integrate.TABLEAUS:
            p.error(f"--integrators: {i!r} is not one of {sorted(fj.integrate.TABLEAUS)}")
    dts = [float(s) for s in args.dts.split(",")]
    newtons = [int(s) for s in args.newton.split(",")]
    out = {"device": common.device(), "versions": common.versions(), "date": common.now()}
    if args.rows_from:
        with open(args.rows_from) as f:
            earlier = json.load(f)
        out["rows"] = earlier["rows"]
        out["rows_date"] = earlier.get("rows_date", earlier["date"])
    else:
        out["rows"] = measure(integrators, dts, newtons)
    if args.throughput:
        out["throughput"] = throughput(cheapest(out["rows"]), args.throughput, args.repeats)
    common.finish(out, args.json, "bench_step_accuracy", section(out), args.record)
    return 0


if __name__ == "__main__":
    sys.exit(main())
