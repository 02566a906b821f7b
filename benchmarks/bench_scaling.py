"""Scaling curves of the batched simulator (issue 5): simulations per second and compile time
against waypoints (10 → 100), joints (1, 4, 7) and horizon (2 s, 20 s), at one batch size, and
against batch size (1 → ``--max-batch``) on experiment A's arm. Peak device memory where the
backend reports it (GPU), else XLA's buffer assignment of the compiled program.

Arms: ``single`` (1 joint), ``lbr4`` (4), ``iiwa7dof`` (7); each moves from its built-in home to
a target 10–30° away per joint (lbr4: the paper's A → B) over the horizon; increments are random
in ±1° (CP-PSO-like particles). Every point is AOT-compiled first, blocked until ready, the median
of 3 repeats. Float64, 1 Newton iteration, settle 0 (energies at T only); by default the
3-stage integrator at 12.5 ms (steps on the knots), the fastest setting meeting 0.5 % on
experiment A (benchmarks/RESULTS.md). ``--kernel pallas`` times the lane-major Pallas kernel
(``flexjax.lanes``) instead of the vmapped scan (on a GPU; interpreted, so slow, elsewhere),
``--kernel pallas-stages`` its stages layout (``simulation.kernel = "auto"`` on a GPU), each at
its default block of one warp a program;
``--kernel llvm`` the CPU kernel (``flexjax.cpu_kernel``, CP-PSO's default on a CPU; its
memory column is XLA's part only, the kernel's own buffers being the lanes' carries).

Usage::

    python benchmarks/bench_scaling.py [--json PATH] [--png PATH] [--batch 64] [--quick]
        [--integrator gl3] [--dt 0.0125] [--kernel vmap|pallas|pallas-stages|llvm]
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

import flexjax as fj  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
MOVES = {  # start, target [deg]
    "single": ([0.0], [30.0]),
    "lbr4": ([-48.2, -20.4, 42.8, 66.9], [-40.7, -33.1, 70.1, 62.5]),
    "iiwa7dof": ([0.0] * 7, [10.0, 20.0, 10.0, 30.0, 10.0, 10.0, 10.0]),
}


SETTING = {"dt": 0.0125, "integrator": "gl3", "kernel": "vmap"}


def _point(robot_name, waypoints, duration, batch, repeats=3):
    from flexjax import lanes

    robot = fj.load_robot(robot_name)
    a, b = (np.deg2rad(x) for x in MOVES[robot_name])
    dt = min(SETTING["dt"], duration / (waypoints + 1))  # at most one step per knot interval
    problem = fj.make_problem(robot, fj.initial_waypoints(a, b, waypoints), duration, dt=dt,
                              settle=0.0, newton_iterations=1, dtype=jnp.float64,
                              integrator=SETTING["integrator"])
    if SETTING["kernel"] in ("pallas", "pallas-stages"):
        layout = "stages" if SETTING["kernel"] == "pallas-stages" else "lanes"
        fn = jax.jit(lambda x: lanes.simulate_batch_pallas(problem, x, tip=False, layout=layout)
                     .residual_vibration_energy)
    elif SETTING["kernel"] == "llvm":
        from flexjax import cpu_kernel

        fn = jax.jit(lambda x: cpu_kernel.simulate_batch_cpu(problem, x, tip=False)
                     .residual_vibration_energy)
    else:
        fn = jax.jit(jax.vmap(lambda x: fj.simulate(problem, x, tip=False)
                              .residual_vibration_energy))
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.uniform(-1, 1, (batch, waypoints, robot.n_joints)) * np.deg2rad(1.0))
    t0 = time.perf_counter()
    c = fn.lower(x).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(c(x))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(c(x))
        ts.append(time.perf_counter() - t0)
    t = float(np.median(ts))
    try:
        mem = c.memory_analysis()
        temp = int(mem.temp_size_in_bytes + mem.output_size_in_bytes)
    except Exception:  # not every backend implements it
        temp = None
    row = {"robot": robot_name, "joints": robot.n_joints, "waypoints": waypoints,
           "horizon_s": duration, "batch": batch, "steps": problem.n_steps,
           "sims_per_s": batch / t, "median_s": t, "times_s": ts, "compile_s": compile_s,
           "temp_bytes": temp}
    print(f"{robot_name:9s} N={waypoints:3d} T={duration:4.0f} s B={batch:6d}: "
          f"{batch / t:9.1f} sims/s, compile {compile_s:5.1f} s", flush=True)
    return row


def _plot(out, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    for ax, key, rows, xlab in (
        (axes[0], "batch", out["batch"], "batch size"),
        (axes[1], "waypoints", out["waypoints"], "waypoints per joint"),
        (axes[2], "joints", out["joints"], "joints"),
        (axes[3], "horizon_s", out["horizon"], "horizon [s]"),
    ):
        x = [r[key] for r in rows]
        ax.plot(x, [r["sims_per_s"] for r in rows], "o-", label="simulations / s")
        ax.set_xlabel(xlab)
        if key == "batch":
            ax.set_xscale("log")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        ax2 = ax.twinx()
        ax2.plot(x, [r["compile_s"] for r in rows], "s--", color="tab:red", label="compile [s]")
        ax2.set_ylabel("compile [s]", color="tab:red")
    axes[0].set_ylabel("simulations / s")
    st = out["setting"]
    fig.suptitle(f"flexjax batched simulation, {out['device']} (float64, {st['integrator']} "
                 f"dt {st['dt'] * 1e3:g} ms, {st['kernel']})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", metavar="PATH")
    p.add_argument("--png", metavar="PATH", help="figure (default benchmarks/scaling_<dev>.png)")
    p.add_argument("--batch", type=int, default=64, help="batch of the non-batch curves")
    p.add_argument("--max-batch", type=int, default=1024)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--dt", type=float, default=SETTING["dt"])
    p.add_argument("--integrator", default=SETTING["integrator"], choices=("gl2", "gl3"))
    p.add_argument("--kernel", default=SETTING["kernel"],
                   choices=("vmap", "pallas", "pallas-stages", "llvm"))
    p.add_argument("--record", action="store_true", help="write the RESULTS.md section")
    p.add_argument("--from-json", metavar="PATH",
                   help="plot and record a saved run, measure nothing")
    args = p.parse_args(argv)
    SETTING.update(dt=args.dt, integrator=args.integrator, kernel=args.kernel)
    dev = jax.devices()[0]
    device = common.device() if dev.platform == "cpu" else f"{dev.platform}:{dev.device_kind}"
    out = {"device": device, "versions": common.versions(), "date": common.now(),
           "load_average": common.load_average(), "setting": dict(SETTING)}
    tag = "cpu" if dev.platform == "cpu" else dev.device_kind.split()[1].lower()
    if args.kernel != "vmap":
        tag += f"_{args.kernel}"
    if args.from_json:  # re-plot and record a run made elsewhere (a GPU machine without matplotlib)
        with open(args.from_json) as f:
            out = json.load(f)
        args.json = args.from_json
        tag = out.get("tag", tag)
    else:
        out["tag"] = tag
        B = 4 if args.quick else args.batch
        horizon = 2.0
        batches = [1, 4] if args.quick else [b for b in (1, 8, 64, 256, 1024, 4096, 16384, 65536)
                                              if b <= args.max_batch]

        def save():
            if args.json:
                with open(args.json, "w") as f:
                    json.dump(out, f, indent=2)

        for key, pts in (
            ("batch", [("lbr4", 10, 20.0, b) for b in batches]),
            ("waypoints", [("lbr4", n, horizon, B) for n in ((10, 30) if args.quick
                                                            else (10, 30, 100))]),
            ("joints", [(r, 10, horizon, B) for r in ("single", "lbr4", "iiwa7dof")]),
            ("horizon", [("lbr4", 10, t, B) for t in (2.0, 20.0)]),
        ):
            out[key] = []
            for pt in pts:
                out[key].append(_point(*pt))
                save()  # each point as it comes: a run cut short keeps what it measured
    png = args.png or os.path.join(HERE, f"scaling_{tag}.png")
    try:
        _plot(out, png)
        print(f"figure: {png}")
    except ImportError as exc:  # matplotlib absent: the JSON is enough to plot later
        print(f"no figure ({exc}); re-plot with --from-json")
    if args.record:
        common.update_results_md(f"bench_scaling_{tag}", _section(out, png, args.json))
    return 0


def _section(out, png, json_path) -> str:
    """The RESULTS.md block of one run, from its numbers."""
    st = out["setting"]

    def table(rows, key, label):
        mib = lambda b: "-" if b is None else f"{b / 2**20:.0f}"  # noqa: E731
        return common.md_table([label, "steps", "sims/s", "compile [s]", "memory [MiB]"], [
            [r[key], r["steps"], f"{r['sims_per_s']:.1f}", f"{r['compile_s']:.1f}",
             mib(r.get("temp_bytes"))] for r in rows])

    rel = lambda p: os.path.relpath(p, os.path.join(HERE, os.pardir)) if p else "-"  # noqa: E731
    return f"""## {out['device'].split(':')[0].upper()}: scaling curves (`bench_scaling.py`)

{out['device']}, {out['date']}, load average {out['load_average']}; float64, {st['integrator']}
dt {st['dt'] * 1e3:g} ms (steps on the knots, at most one per knot interval), 1 Newton iteration,
settle 0, kernel `{st['kernel']}`, commit {out['versions'].get('flexjax_commit', '?')};
AOT-compiled, median of 3; memory = the compiled program's temporaries and outputs (XLA's
buffer assignment). Figure `{rel(png)}`, raw
`{rel(json_path)}`. Single runs on a shared machine: neighbouring points differ by noise (lbr4,
10 waypoints, 2 s, batch {out['joints'][1]['batch']} appears more than once below).

Batch (lbr4, 10 waypoints, 20 s):

{table(out['batch'], 'batch', 'batch')}

Waypoints per joint (lbr4, 2 s):

{table(out['waypoints'], 'waypoints', 'waypoints')}

Joints (single / lbr4 / iiwa7dof, 2 s):

{table(out['joints'], 'joints', 'joints')}

Horizon (lbr4):

{table(out['horizon'], 'horizon_s', 'horizon [s]')}
"""


if __name__ == "__main__":
    sys.exit(main())
