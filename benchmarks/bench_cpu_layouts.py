"""Two CPU questions about the kernel's layouts and precision (issue 5), in one process.

1. Layouts as XLA scans on the CPU: is the lane-major step (``lanes.simulate_batch``, lanes or
   stages layout) faster than the vmapped scan (``rollout.simulate`` under ``vmap``, the CPU
   default)? Batch B, the same move and setting, AOT-compiled, repeats interleaved, median.
2. Where float32 loses its accuracy: experiment A's lanes 0-7 against SciPy Radau rtol 1e-11
   (``gpu_reference.json``) in float64, in float32, and with the step evaluated in float32 but
   the state (δ, δ̇) summed in float64. If the last were within the 0.5% target, compensated
   summation of the state would make float32 usable (half the float64 issue cost on a GPU).

Setting: lbr4, experiment A's 20-s move, gl3 at 12.5 ms, one Newton iteration, settle 0.

Usage::

    python benchmarks/bench_cpu_layouts.py [--batch 64] [--repeats 3] [--json OUT.json] [--record]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402
import peers  # noqa: E402
from bench_gpu_peers import LANES, _accuracy, _reference  # noqa: E402

import flexjax as fj  # noqa: E402
from flexjax import integrate, lanes, rollout  # noqa: E402

SETTING = {"dt": 0.0125, "integrator": "gl3", "newton": 1}


def _problem(robot, w0, dtype):
    return peers.move_problem(robot, w0, dt=SETTING["dt"], newton=SETTING["newton"],
                              integrator=SETTING["integrator"], dtype=dtype)


def layouts(problem, batch: int, repeats: int, log=print) -> list[dict]:
    """Rows {layout, sims_per_s, median_s, times_s, compile_s} at ``batch``."""
    x = jnp.asarray(peers.swarm_increments(batch))
    fns = {
        "vmapped scan": jax.vmap(lambda v: fj.simulate(problem, v, tip=False)),
        "lanes layout": lambda v: lanes.simulate_batch(problem, v, tip=False, loop=True),
        "stages layout": lambda v: lanes.simulate_batch(problem, v, tip=False, loop=True,
                                                        layout="stages"),
    }
    compiled, compile_s = {}, {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        compiled[name] = jax.jit(fn).lower(x).compile()
        compile_s[name] = time.perf_counter() - t0
        log(f"{name}: compiled in {compile_s[name]:.1f} s")
    # one untimed run of each, then the repeats in turn
    times = common.interleaved({n: (lambda c=c: c(x)) for n, c in compiled.items()}, repeats)
    rows = []
    for name in fns:
        t = common.median(times[name])
        rows.append({"layout": name, "sims_per_s": batch / t, "median_s": t,
                     "times_s": times[name], "compile_s": compile_s[name]})
        log(f"{name}: {batch / t:.1f} sims/s (median {t:.3f} s)")
    return rows


def _float64_state_step(p32):
    """``integrate.gauss_step`` evaluated in float32 (``p32``'s dynamics, the carry and drive
    rounded to float32), the new state summed in float64 from the float32 stage accelerations."""
    step32 = integrate.gauss_step

    def step(dyn, stiffness, damping, h, state, drive, iterations):
        f32 = lambda x: x.astype(jnp.float32)  # noqa: E731
        new, res = step32(p32.dynamics, f32(stiffness), f32(damping), h,
                          integrate.DeflectionState(*map(f32, state)),
                          integrate.StageDrive(*map(f32, drive)), iterations)
        tab = integrate.tableau_for_stages(drive.pos.shape[0])
        acc = new.stage_accel.astype(jnp.float64)
        d0, v0 = state.deflection, state.deflection_rate
        new_d = d0 + h * v0 + h * h * (jnp.asarray(tab.b @ tab.a) @ acc)
        new_v = v0 + h * (jnp.asarray(tab.b) @ acc)
        return (integrate.DeflectionState(new_d, new_v, acc, new.frozen_mass.astype(jnp.float64)),
                res.astype(jnp.float64))

    return step


def precision(robot, w0, refs, log=print) -> list[dict]:
    """Rows {variant, accuracy (worst), per_lane} on lanes 0-7."""
    inc = jnp.asarray(peers.swarm_increments(LANES))
    p64, p32 = _problem(robot, w0, jnp.float64), _problem(robot, w0, jnp.float32)

    def run(problem, x):
        m = jax.device_get(jax.jit(jax.vmap(lambda v: fj.simulate(problem, v, tip=False)))(x))
        e = peers.lane_energies(m, LANES)
        return _accuracy(e, refs), [float(peers.relative_error(a, r)) for a, r in zip(e, refs)]

    rows = []
    for name, problem, x in (("float64", p64, inc), ("float32", p32, inc.astype(jnp.float32))):
        acc, per_lane = run(problem, x)
        rows.append({"variant": name, "accuracy": acc, "per_lane": per_lane})
    plain = rollout.gauss_step
    rollout.gauss_step = _float64_state_step(p32)  # the scan's step, for this one run
    try:
        acc, per_lane = run(p64, inc)
    finally:
        rollout.gauss_step = plain
    rows.append({"variant": "float32 step, float64 state", "accuracy": acc,
                 "per_lane": per_lane})
    for r in rows:
        log(f"{r['variant']}: worst {r['accuracy']:.2e}, lane 0 {r['per_lane'][0]:.2e}")
    return rows


def section(out: dict) -> str:
    b = out["batch"]
    base = next(r for r in out["layouts"] if r["layout"] == "vmapped scan")
    lay = common.md_table(["layout", f"sims/s (batch {b})", "vs vmapped scan", "compile [s]"], [
        [r["layout"], f"{r['sims_per_s']:.1f}", f"{r['sims_per_s'] / base['sims_per_s']:.2f}×",
         f"{r['compile_s']:.1f}"] for r in out["layouts"]])
    prec = common.md_table(["variant", "worst of lanes 0-7", "lane 0", "within 0.5%"], [
        [r["variant"], f"{r['accuracy']:.2e}", f"{r['per_lane'][0]:.2e}",
         "yes" if r["accuracy"] <= peers.ACCURACY else "no"] for r in out["precision"]])
    s = out["setting"]
    title = ("CPU: the kernel's layouts as XLA scans, and where float32 loses accuracy "
             "(`bench_cpu_layouts.py`)")
    return f"""## {title}

{out['device']}, jax {out['versions'].get('jax', '?')}, {out['date']}. lbr4, experiment A's 20-s
move, {s['integrator']} at {s['dt'] * 1e3:g} ms, {s['newton']} Newton iteration; AOT-compiled,
repeats interleaved, median of {out['repeats']}.

{lay}

On the CPU the vmapped scan stays the fastest, so it stays the CPU path. The lane-major step was
built for a GPU, where it runs as one Pallas kernel with the particles' state in registers, not
as an XLA scan; its GPU speed is not measured yet.

{prec}

With the state summed in float64, float32 is still far off on lane 0 (the initial trajectory,
whose residual energy is the smallest): the error comes from evaluating the step in float32, not
from rounding the sum, so compensated summation would not make float32 meet the target.
"""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", metavar="PATH")
    p.add_argument("--record", action="store_true", help="write the RESULTS.md section")
    args = p.parse_args(argv)
    if args.batch < 1 or args.repeats < 1:
        p.error("--batch and --repeats must be at least 1")
    robot, w0, refs = _reference()
    out = {"device": common.device(), "versions": common.versions(), "date": common.now(),
           "setting": SETTING, "batch": args.batch, "repeats": args.repeats}
    out["layouts"] = layouts(_problem(robot, w0, jnp.float64), args.batch, args.repeats)
    out["precision"] = precision(robot, w0, refs)
    common.finish(out, args.json, "bench_cpu_layouts", section(out), args.record)
    return 0


if __name__ == "__main__":
    sys.exit(main())
