"""Accuracy of the time-parallel simulation (``simulation.windows``) on a shipped config's own
problem: the windowed energies of 8 lanes (the initial trajectory and 7 random increments in
±4°, seed 0) against the serial simulation at the config's own step, for each window count.
``bench_windows.py`` does the same for experiment A at the benchmarks' setting, against Radau
too; this one checks the configs ``simulation.windows = "auto"`` would cut (fast_a: 9 windows on
a GPU). Float64, the reference segment simulator (``windows.segment_scan``), this CPU.

Usage::

    python benchmarks/bench_windows_config.py [--config fast_a] [--windows 5,10,20,29]
"""

from __future__ import annotations

import argparse
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from flexjax import experiments, rollout, windows  # noqa: E402
from flexjax.io import config as cfgmod  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="fast_a")
    p.add_argument("--windows", default="5,10,20,29")
    p.add_argument("--record", action="store_true", help="write the RESULTS.md section")
    args = p.parse_args(argv)
    load = [common.load_average()]
    cfg = cfgmod.with_overrides(cfgmod.load_config(args.config), {"simulation.kernel": "scan",
                                                                  "simulation.dtype": "float64"})
    opt = experiments.make_optimisation(experiments.make_setup(cfg))
    prob = rollout.motion_only(opt.problem)
    N, n = prob.n_waypoints, prob.n_joints
    rng = np.random.default_rng(0)
    inc = np.zeros((8, N, n))
    inc[1:] = np.radians(rng.uniform(-4.0, 4.0, (7, N, n)))
    serial = jax.jit(jax.vmap(lambda x: rollout.simulate(prob, x, tip=False)))(inc)
    rows = []
    for w in [int(x) for x in args.windows.split(",")]:
        m = jax.jit(lambda x, w=w: windows.simulate_windows(prob, x, w))(inc)
        rel = {f: float(np.max(np.abs(np.asarray(getattr(m, f))
                                      / np.asarray(getattr(serial, f)) - 1)))
               for f in ("residual_vibration_energy", "residual_elastic_energy")}
        rows.append([w, -(-prob.n_steps // w), f"{rel['residual_vibration_energy']:.2e}",
                     f"{rel['residual_elastic_energy']:.2e}"])
        print(rows[-1], flush=True)
    load.append(common.load_average())
    text = "\n".join([
        f"## CPU: time-parallel windows on `{args.config}` (`bench_windows_config.py`)", "",
        f"`{args.config}`'s own problem ({prob.n_steps} steps at {1e3 * prob.step:g} ms, "
        f"{cfg.simulation.integrator}, float64, the reference segment simulator): 8 lanes (the "
        "initial trajectory and 7 random increments in ±4°), the largest relative difference "
        "of the windowed energies from the serial run's, two passes.", "",
        common.md_table(["windows", "steps a window", "E_vib", "V_d"], rows), "",
        common.context_line(load)])
    common.finish({}, None, f"bench_windows_config_{args.config}", text, args.record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
