"""Accuracy of the Gauss–Legendre step against step size and Newton iterations (issue 5).

The benchmarks' setting (gl3, 12.5 ms, one simplified-Newton iteration) was chosen as the
cheapest that meets the 0.5% target on lanes 0-7 of experiment A. This script asks whether that
setting is accurate because the step is, or because the one-iteration error happens to offset
the discretisation error: it runs each step size with 1, 2 and 3 iterations (2 and 3 agreeing
means the stage equations are converged, so their error is the integrator's alone).

Accuracy = worst relative error of V_d and E_vib over lanes 0-7 against SciPy Radau rtol 1e-11
(``gpu_reference.json``), float64, as in ``bench_gpu_peers.py``.

Usage::

    python benchmarks/bench_step_accuracy.py [--dts 0.00625,0.008,0.01,0.0125,0.016,0.02]
        [--integrator gl3] [--newton 1,2,3] [--json OUT.json] [--record]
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


def measure(dts, integrator, newtons, log=print) -> list[dict]:
    """Rows {dt, steps, newton, accuracy, ok} for every step size × iteration count."""
    robot, w0, refs = _reference()
    x = jnp.asarray(_swarm([1])[:peers.ACCURACY_LANES])
    rows = []
    for dt in dts:
        for k in newtons:
            problem = fj.make_problem(robot, w0, peers.PAPER_DURATION, dt=dt, settle=0.0,
                                      newton_iterations=k, integrator=integrator)
            m = jax.device_get(jax.jit(jax.vmap(lambda v: fj.simulate(problem, v, tip=False)))(x))
            e = [peers.Energies(float(m.residual_elastic_energy[i]),
                                float(m.residual_vibration_energy[i])) for i in range(len(refs))]
            acc = _accuracy(e, refs)
            rows.append({"dt": dt, "steps": problem.n_steps, "newton": k,
                         "accuracy": acc if np.isfinite(acc) else None, "ok": bool(np.all(m.ok))})
            log(f"{integrator} dt {dt * 1e3:6.3f} ms ({problem.n_steps} steps), {k} Newton: "
                f"accuracy {acc:.2e}, ok {rows[-1]['ok']}")
    return rows


def _reading(out: dict, dts, newtons) -> str:
    """One paragraph computed from the rows: the cheapest one-iteration and converged settings."""
    cell = {(r["dt"], r["newton"]): r for r in out["rows"]}
    good = lambda r: r is not None and r["ok"] and r["accuracy"] is not None \
        and r["accuracy"] <= TARGET  # noqa: E731
    one = [dt for dt in dts if good(cell.get((dt, newtons[0])))]
    conv = [dt for dt in dts if good(cell.get((dt, newtons[-1])))]
    parts = []
    if one:
        dt = max(one)
        r, c = cell[(dt, newtons[0])], cell.get((dt, newtons[-1]))
        parts.append(f"The largest step within the target with {newtons[0]} iteration is "
                     f"{dt * 1e3:g} ms ({r['accuracy']:.2e})")
        if c is not None and c["accuracy"] is not None and c["accuracy"] > TARGET:
            parts[-1] += (f"; converged ({newtons[-1]} iterations) the same step is "
                          f"{c['accuracy']:.2e} off, so there the one-iteration step meets the "
                          f"target by its iteration error partly offsetting the discretisation "
                          f"error on these lanes, not by convergence")
    if conv:
        dt = max(conv)
        parts.append(f"the largest step within the target converged is {dt * 1e3:g} ms "
                     f"({cell[(dt, newtons[-1])]['steps']} steps, "
                     f"{cell[(dt, newtons[-1])]['accuracy']:.2e})")
    return ("; ".join(parts) + ".") if parts else "No setting meets the target."


def section(out: dict) -> str:
    newtons = sorted({r["newton"] for r in out["rows"]})
    dts = sorted({r["dt"] for r in out["rows"]})
    cell = {(r["dt"], r["newton"]): r for r in out["rows"]}

    def fmt(r):
        if r is None:
            return ""
        if r["accuracy"] is None or not r["ok"]:
            return "diverged"
        return f"{r['accuracy']:.2e}" + (" ✓" if r["accuracy"] <= TARGET else "")

    rows = [[f"{dt * 1e3:g}", cell[(dt, newtons[0])]["steps"]]
            + [fmt(cell.get((dt, k))) for k in newtons] for dt in dts]
    table = common.md_table(["dt [ms]", "steps"] + [f"{k} Newton" for k in newtons], rows)
    return f"""## CPU: accuracy against step and Newton iterations (`bench_step_accuracy.py`)

{out['device']}, jax {out['versions'].get('jax', '?')}, {out['date']}. Experiment A's 20-s move,
{out['integrator']}, float64; worst relative error of V_d and E_vib over lanes 0-7 against SciPy
Radau rtol 1e-11 (`gpu_reference.json`); ✓ = within the {TARGET:.1%} target. The stage equations
are solved by simplified Newton from the extrapolated predictor; where 2 and 3 iterations agree
the error is the integrator's alone.

{table}

{_reading(out, dts, newtons)}
"""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dts", default="0.00625,0.008,0.01,0.0125,0.016,0.02")
    p.add_argument("--integrator", default="gl3", choices=("gl2", "gl3"))
    p.add_argument("--newton", default="1,2,3")
    p.add_argument("--json", metavar="PATH")
    p.add_argument("--record", action="store_true", help="write the RESULTS.md section")
    args = p.parse_args(argv)
    dts = [float(s) for s in args.dts.split(",")]
    newtons = [int(s) for s in args.newton.split(",")]
    out = {"device": common.device(), "versions": common.versions(), "date": common.now(),
           "integrator": args.integrator, "rows": measure(dts, args.integrator, newtons)}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    text = section(out)
    print(text)
    if args.record:
        common.update_results_md("bench_step_accuracy", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
