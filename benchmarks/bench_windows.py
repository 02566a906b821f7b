"""Accuracy of the time-parallel simulation (``flexjax.windows``, ``simulation.windows``) on
experiment A's accuracy lanes (issue 5).

For each window count W and number of passes, the windowed energies of lanes 0-7 (the initial
trajectory and 7 random swarm members) against the serial simulation at the same setting and
against SciPy Radau rtol 1e-11 (``gpu_reference.json``): the serial error is the integrator's,
the difference from the serial run is what the windows add. Float64, gl3 at 12.5 ms with one
simplified-Newton iteration (the benchmarks' setting), the reference segment simulator
(``windows.segment_scan``; the Pallas segment kernel equals it to 1e-15, tests/test_windows.py).

Usage::

    python benchmarks/bench_windows.py [--windows 11,29,55] [--passes 1,2,3] [--json OUT]
        [--record]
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
from flexjax import windows  # noqa: E402


def measure(window_counts, passes_list, log=print) -> dict:
    robot, w0, refs = _reference()
    x = jnp.asarray(_swarm([1])[:peers.ACCURACY_LANES])
    problem = peers.move_problem(robot, w0)
    serial = jax.device_get(jax.jit(jax.vmap(lambda v: fj.simulate(problem, v, tip=False)))(x))
    e_s = np.asarray(serial.residual_vibration_energy)
    v_s = np.asarray(serial.residual_elastic_energy)
    out = {"steps": problem.n_steps, "serial_accuracy": _accuracy(
        peers.lane_energies(serial, len(refs)), refs), "rows": []}
    log(f"serial: accuracy {out['serial_accuracy']:.2e}")
    for W in window_counts:
        for p in passes_list:
            m = jax.device_get(jax.jit(lambda v, W=W, p=p: windows.simulate_windows(
                problem, v, W, passes=p))(x))
            row = {"windows": W, "passes": p,
                   "window_steps": int(windows.cut(problem.n_steps, W).steps),
                   "vs_serial": float(max(
                       np.max(np.abs(np.asarray(m.residual_vibration_energy) / e_s - 1)),
                       np.max(np.abs(np.asarray(m.residual_elastic_energy) / v_s - 1)))),
                   "accuracy": _accuracy(peers.lane_energies(m, len(refs)), refs),
                   "ok": bool(np.all(m.ok))}
            out["rows"].append(row)
            log(f"W={W:3d} passes={p}: vs serial {row['vs_serial']:.2e}, accuracy "
                f"{row['accuracy']:.2e}, ok {row['ok']}")
    return out


def section(out) -> str:
    rows = [[r["windows"], r["window_steps"], r["passes"], f"{r['vs_serial']:.1e}",
             f"{r['accuracy']:.2e}" + (" ✓" if r["accuracy"] <= peers.ACCURACY else ""),
             "yes" if r["ok"] else "no"] for r in out["rows"]]
    return (
        "## CPU: time-parallel windows, accuracy (`bench_windows.py`)\n\n"
        f"{out['device']}, jax {out['versions'].get('jax', '?')}, {out['date']}. Experiment A's "
        f"20-s move ({out['steps']} steps of gl3 at 12.5 ms, one Newton iteration, float64), "
        "lanes 0-7; `vs serial` = the largest relative difference of V_d and E_vib from the "
        "serial simulation at the same setting, `accuracy` = against SciPy Radau rtol 1e-11 "
        f"(target {peers.ACCURACY:.1%}; the serial run's {out['serial_accuracy']:.2e}).\n\n"
        + common.md_table(["windows", "steps a window", "passes", "vs serial", "accuracy",
                           "ok"], rows)
        + "\n\n`flexjax optimize` runs two passes (`windows.simulate_windows`'s default). Each "
        "pass after the first re-simulates every window from the corrected starts; the passes "
        "converge linearly (the Newton predictor and M̄ a window starts from are outside the "
        "forward-difference Jacobian), more windows leaving more to correct.\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--windows", default="11,29,55")
    p.add_argument("--passes", default="1,2,3")
    p.add_argument("--json")
    p.add_argument("--record", action="store_true", help="write the RESULTS.md section")
    args = p.parse_args(argv)
    out = measure([int(w) for w in args.windows.split(",")],
                  [int(x) for x in args.passes.split(",")])
    out.update(device=common.device(), versions=common.versions(), date=common.now())
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    text = section(out)
    print(text)
    if args.record:
        common.update_results_md("bench_windows", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
