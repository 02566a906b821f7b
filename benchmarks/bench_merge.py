"""Chain kernel with and without folding jointless bodies into their parents
(``dynamics._merge_fixed_bodies``): 20-s lbr4 / iiwa7dof simulations per second at batch 64,
float64, dt 4 ms, 1 Newton iteration, settle 0; AOT-compiled, interleaved, median of 5; and the
largest relative difference of V_d and E_vib between the two.

Usage::

    python benchmarks/bench_merge.py
"""

from __future__ import annotations

import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import flexjax as fj  # noqa: E402
from flexjax import dynamics  # noqa: E402

MOVES = {"lbr4": ([-48.2, -20.4, 42.8, 66.9], [-40.7, -33.1, 70.1, 62.5]),
         "iiwa7dof": ([0.0] * 7, [10.0, 20.0, 10.0, 30.0, 10.0, 10.0, 10.0])}


def _unmerged(*arrays):
    """``_merge_fixed_bodies`` switched off: every body kept as MuJoCo has it."""
    return arrays


def main() -> int:
    for name, (a, b) in MOVES.items():
        robot = fj.load_robot(name)
        w = fj.initial_waypoints(np.deg2rad(a), np.deg2rad(b), 10)
        merge = dynamics._merge_fixed_bodies
        problems = {}
        for label, fn in (("all bodies", _unmerged), ("jointless folded", merge)):
            dynamics._merge_fixed_bodies = fn
            try:
                problems[label] = fj.make_problem(robot, w, 20.0, dt=0.004, settle=0.0,
                                                  newton_iterations=1, dtype=jnp.float64)
            finally:
                dynamics._merge_fixed_bodies = merge
        x = jnp.asarray(np.random.default_rng(0).uniform(-0.03, 0.03, (64, 10, robot.n_joints)))
        comp, out = {}, {}
        for label, p in problems.items():
            fn = jax.jit(jax.vmap(lambda xi, p=p: fj.simulate(p, xi, tip=False)))
            comp[label] = fn.lower(x).compile()
            out[label] = jax.device_get(comp[label](x))
        ts = {k: [] for k in comp}
        for _ in range(5):
            for k, c in comp.items():
                t0 = time.perf_counter()
                jax.block_until_ready(c(x))
                ts[k].append(time.perf_counter() - t0)
        med = {k: float(np.median(v)) for k, v in ts.items()}
        diff = max(float(np.max(np.abs(getattr(out["jointless folded"], f)
                                       / getattr(out["all bodies"], f) - 1)))
                   for f in ("residual_elastic_energy", "residual_vibration_energy"))
        nb = {k: len(p.dynamics.chain.parent) for k, p in problems.items()}
        print(f"{name}: bodies {nb}; sims/s " + ", ".join(
            f"{k} {64 / v:.1f}" for k, v in med.items())
            + f"; speedup {med['all bodies'] / med['jointless folded']:.2f}x; "
            f"max rel diff V_d/E_vib {diff:.1e}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
