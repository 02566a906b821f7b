"""Many waypoints on all seven joints (issue 6 item 3): forward time, and the peak memory of the
forward and the backward pass (XLA's memory analysis of the compiled programs), on this CPU.

    python benchmarks/bench_waypoints.py [--waypoints 100] [--duration 2.0] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import flexjax as fj  # noqa: E402


def _mem(compiled):
    m = compiled.memory_analysis()
    return int(m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--waypoints", type=int, default=100)
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--dt", type=float, default=0.002)
    p.add_argument("--json", default=None)
    a = p.parse_args()
    robot = fj.load_robot("iiwa7dof")
    start = np.deg2rad([-48.2, -20.4, 42.8, 66.9, 10.0, 30.0, 0.0])
    target = np.deg2rad([-40.7, -33.1, 70.1, 62.5, 25.0, 10.0, 20.0])
    N = a.waypoints
    problem = fj.make_problem(robot, fj.initial_waypoints(start, target, N), a.duration,
                              dt=a.dt, settle=0.5, newton_iterations=1)
    x = jnp.zeros((N, 7))

    def energy(prob, inc, remat=False):
        return fj.simulate(prob, inc, tip=False, remat=remat).residual_vibration_energy

    # The problem is an argument (not a closure constant), so its arrays count as memory.
    variants = (
        ("forward", jax.jit(energy)),
        ("backward", jax.jit(jax.grad(energy, argnums=1))),
        ("backward_remat", jax.jit(jax.grad(lambda p, i: energy(p, i, True), argnums=1))),
    )
    rows = {}
    for name, fn in variants:
        t0 = time.perf_counter()
        c = fn.lower(problem, x).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(c(problem, x))
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(c(problem, x))
            ts.append(time.perf_counter() - t0)
        rows[name] = {"compile_s": compile_s, "median_s": float(np.median(ts)),
                      "peak_bytes": _mem(c)}
        print(f"{name:8s}: {np.median(ts):.3f} s (compile {compile_s:.1f} s), "
              f"peak memory {rows[name]['peak_bytes'] / 2**20:.1f} MiB", flush=True)
    ratio = rows["backward"]["peak_bytes"] / rows["forward"]["peak_bytes"]
    ratio_r = rows["backward_remat"]["peak_bytes"] / rows["forward"]["peak_bytes"]
    print(f"backward / forward peak memory: {ratio:.2f}x plain, {ratio_r:.2f}x with remat "
          f"({N} waypoints x 7 joints, {problem.n_steps + problem.n_settle} steps)")
    out = {"waypoints": N, "joints": 7, "steps": problem.n_steps + problem.n_settle,
           "device": str(jax.devices()[0]), "memory_ratio": ratio, "memory_ratio_remat": ratio_r,
           **rows}
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
