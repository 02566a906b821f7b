"""Variants of the Gauss–Legendre step, A/B in one process (issue 5, "make it fast").

A variant is ``SOLVER:DOTS``. ``integrate.NEWTON_SOLVER`` (SOLVER) picks how each step's frozen
Newton matrix N = I⊗M̄ + h² A²⊗K + h A⊗D is factorised and solved:

- ``lu``: one pivoted LU of the whole (sn, sn) matrix (``jax.scipy.linalg``: LAPACK on the CPU,
  cuBLAS/cuSOLVER batched kernels on a GPU), the sessions 1–4 design;
- ``eigen``: A's real eigenbasis splits N into one real and one complex n × n block (s = 3) or
  one complex block (s = 2), each an unrolled, unpivoted LU of elementwise operations that XLA
  fuses with the rest of the step.

``_small.SMALL_DOTS`` (DOTS) picks how the tiny contractions (rotations, Jacobian sums, the
stage algebra) are written: ``dot`` (``jnp.einsum``/``@``) or ``elementwise`` (broadcast
product and sum). Default variants: ``lu:dot`` (sessions 1-4), ``eigen:dot``,
``eigen:elementwise``; the first is the baseline of every ratio. An optional third field sets
``rollout.SCAN_UNROLL``, the time steps per iteration of the scan (``eigen:elementwise:4``).

Experiment A's 20-s simulation (lbr4, 10 interior waypoints; lane 0 the initial trajectory,
lanes 1 on CP-PSO-like increments). For each solver: accuracy of lanes 0-7 against SciPy
Radau rtol 1e-11 (``benchmarks/gpu_reference.json``), agreement between the solvers, then
simulations/s against batch, the variants interleaved per batch; AOT-compiled, blocked until
ready, median of repeats. ``--profile B`` also traces one batch-B call of each solver and
tabulates its device kernels (count per step and share of the time).

Usage::

    python benchmarks/bench_newton_solver.py --json OUT.json [--batches 1,64] [--dt 0.0125]
        [--integrator gl3] [--dtype float64] [--variants lu:dot,eigen:elementwise]
        [--profile 4096] [--record]
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402
import peers  # noqa: E402
from bench_gpu_peers import _accuracy, _reference, _swarm  # noqa: E402

import flexjax as fj  # noqa: E402
from flexjax import _small, integrate, rollout  # noqa: E402


def _compiled(problem, variant, x):
    """AOT-compiled vmapped simulate under ``variant`` "SOLVER:DOTS[:UNROLL]" (all read at
    trace time)."""
    solver, dots, *unroll = variant.split(":")
    saved = integrate.NEWTON_SOLVER, _small.SMALL_DOTS, rollout.SCAN_UNROLL
    integrate.NEWTON_SOLVER, _small.SMALL_DOTS = solver, dots
    rollout.SCAN_UNROLL = int(unroll[0]) if unroll else 1
    try:
        fn = jax.jit(jax.vmap(lambda v: fj.simulate(problem, v, tip=False)))
        t0 = time.perf_counter()
        c = fn.lower(x).compile()
        return c, time.perf_counter() - t0
    finally:
        integrate.NEWTON_SOLVER, _small.SMALL_DOTS, rollout.SCAN_UNROLL = saved


def _kernel_table(trace_dir, n_steps, top=25):
    """Device kernels of a perfetto trace: name, launches per step, share of device time."""
    files = glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True)
    if not files:
        return None
    with gzip.open(files[0], "rt") as f:
        events = json.load(f)
    events = events.get("traceEvents", events) if isinstance(events, dict) else events
    names = {e["pid"]: e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    device = {p for p, n in names.items() if "gpu" in n.lower() or "device" in n.lower()}
    dur, cnt = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and (not device or e.get("pid") in device):
            dur[e["name"]] += float(e.get("dur", 0.0))
            cnt[e["name"]] += 1
    total = sum(dur.values()) or 1.0
    rows = [{"kernel": k[:120], "per_step": cnt[k] / n_steps, "share": v / total,
             "us_per_step": v / n_steps} for k, v in dur.most_common(top)]
    return {"device_us_per_step": total / n_steps,
            "launches_per_step": sum(cnt.values()) / n_steps, "top": rows}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", metavar="PATH")
    p.add_argument("--batches", default="1,64", help="comma-separated")
    p.add_argument("--dt", type=float, default=0.0125)
    p.add_argument("--integrator", default="gl3", choices=("gl2", "gl3"))
    p.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--variants", default="lu:dot,eigen:dot,eigen:elementwise",
                   help="SOLVER:DOTS[:UNROLL], comma-separated; the first is the baseline")
    p.add_argument("--profile", type=int, default=0, metavar="B", help="trace one batch-B call")
    p.add_argument("--record", action="store_true", help="write the RESULTS.md section")
    p.add_argument("--from-json", metavar="PATH", help="record a saved run, measure nothing")
    args = p.parse_args(argv)
    if args.from_json:
        with open(args.from_json) as f:
            out = _normalise(json.load(f))
        common.update_results_md(f"bench_newton_solver_{out['device'].split(':')[0]}",
                                 _section(out, os.path.relpath(args.from_json)))
        return 0
    batches = [int(b) for b in args.batches.split(",")]
    variants = args.variants.split(",")
    base = variants[0]
    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    robot, w0, refs = _reference()
    problem = fj.make_problem(robot, w0, peers.PAPER_DURATION, dt=args.dt, settle=0.0,
                              newton_iterations=1, dtype=dtype, integrator=args.integrator)
    inc = _swarm(batches + [args.profile])
    dev = jax.devices()[0]
    device = common.device() if dev.platform == "cpu" else f"{dev.platform}:{dev.device_kind}"
    out = {"device": device, "versions": common.versions(), "date": common.now(),
           "load_average": common.load_average(),
           "setting": {"dt": args.dt, "integrator": args.integrator, "dtype": args.dtype,
                       "newton": 1, "steps": problem.n_steps},
           "variants": variants, "accuracy": {}, "throughput": []}

    def save():
        if args.json:
            with open(args.json, "w") as f:
                json.dump(out, f, indent=2)

    x8 = jnp.asarray(inc[:peers.ACCURACY_LANES], dtype)
    energies = {}
    for v in variants:
        c, _ = _compiled(problem, v, x8)
        m = jax.device_get(c(x8))
        energies[v] = np.asarray(m.residual_vibration_energy, np.float64)
        e = peers.lane_energies(m, len(refs))
        out["accuracy"][v] = {"accuracy": _accuracy(e, refs), "ok": bool(np.all(m.ok)),
                              "agreement": float(np.max(np.abs(energies[v] - energies[base])
                                                        / np.abs(energies[base])))}
        print(f"{v:18s}: accuracy {out['accuracy'][v]['accuracy']:.2e} (ok "
              f"{out['accuracy'][v]['ok']}), E_vib against {base}: "
              f"{out['accuracy'][v]['agreement']:.1e}", flush=True)
    save()
    for b in batches:
        x = jnp.asarray(inc[:b], dtype)
        comp = {v: _compiled(problem, v, x) for v in variants}
        for v in variants:
            jax.block_until_ready(comp[v][0](x))
        times = {v: [] for v in variants}
        for _ in range(args.repeats):  # interleaved, so drift hits all alike
            for v in variants:
                t0 = time.perf_counter()
                jax.block_until_ready(comp[v][0](x))
                times[v].append(time.perf_counter() - t0)
        row = {"batch": b}
        for v in variants:
            t = float(np.median(times[v]))
            row[v] = {"sims_per_s": b / t, "median_s": t, "times_s": times[v],
                      "compile_s": comp[v][1]}
        for v in variants:
            row[v]["speedup"] = row[base]["median_s"] / row[v]["median_s"]
        out["throughput"].append(row)
        print(f"batch {b:6d}: " + ", ".join(
            f"{v} {row[v]['sims_per_s']:.1f}/s ({row[v]['speedup']:.2f}x, compile "
            f"{row[v]['compile_s']:.1f} s)" for v in variants), flush=True)
        del comp
        save()
    if args.profile:
        out["profile"] = {"batch": args.profile}
        x = jnp.asarray(inc[:args.profile], dtype)
        for v in variants:
            c, _ = _compiled(problem, v, x)
            jax.block_until_ready(c(x))
            with tempfile.TemporaryDirectory() as tmp:
                with jax.profiler.trace(tmp, create_perfetto_trace=True):
                    jax.block_until_ready(c(x))
                table = _kernel_table(tmp, problem.n_steps)
            out["profile"][v] = table
            if table:
                print(f"profile {v} batch {args.profile}: {table['launches_per_step']:.1f} "
                      f"launches and {table['device_us_per_step']:.1f} us of device time per "
                      "step; top:", flush=True)
                for r in table["top"][:8]:
                    print(f"  {r['share'] * 100:5.1f}%  {r['per_step']:5.2f}/step  "
                          f"{r['kernel'][:90]}", flush=True)
            save()
    if args.record:
        common.update_results_md(f"bench_newton_solver_{dev.platform}",
                                 _section(out, args.json and os.path.relpath(args.json)))
    return 0


def _normalise(out):
    """A run saved before variants existed (keys "lu", "eigen" = lu:dot, eigen:dot)."""
    if "variants" in out:
        return out
    names = {"lu": "lu:dot", "eigen": "eigen:dot"}
    out["variants"] = list(names.values())
    acc = out["accuracy"]
    out["accuracy"] = {names[k]: dict(v, agreement=0.0 if k == "lu" else out["agreement"])
                       for k, v in acc.items()}
    for row in out["throughput"]:
        for k, v in names.items():
            row[v] = row.pop(k)
        row["lu:dot"]["speedup"] = 1.0
        row["eigen:dot"]["speedup"] = row.pop("speedup")
    if out.get("profile"):
        out["profile"] = {names.get(k, k): v for k, v in out["profile"].items()}
    return out


def _section(out, raw=None) -> str:
    st = out["setting"]
    variants = out["variants"]
    rows = [[r["batch"]] + [f"{r[v]['sims_per_s']:.1f} ({r[v]['speedup']:.2f}×)" for v in variants]
            + [" / ".join(f"{r[v]['compile_s']:.1f}" for v in variants)]
            for r in out["throughput"]]
    acc = "; ".join(f"{v} {out['accuracy'][v]['accuracy']:.2e} (E_vib within "
                    f"{out['accuracy'][v]['agreement']:.0e} of {variants[0]})" for v in variants)
    prof = ""
    if out.get("profile"):
        lines = [f"- {v}: {t['launches_per_step']:.0f} kernels and "
                 f"{t['device_us_per_step']:.0f} µs of device time per step; GEMM kernels "
                 f"{sum(r['share'] for r in t['top'] if 'gemm' in r['kernel']) * 100:.0f} % of it"
                 for v, t in out["profile"].items() if v != "batch" and t]
        prof = (f"\nProfile at batch {out['profile']['batch']} (one traced call):\n\n"
                + "\n".join(lines) + "\n")
    return f"""## {out['device'].split(':')[0].upper()}: variants of the step (`bench_newton_solver.py`)

{out['device']}, {out['date']}; experiment A's 20-s simulation, {st['integrator']} dt
{st['dt'] * 1e3:g} ms ({st['steps']} steps), 1 Newton iteration, {st['dtype']}; variants
SOLVER:DOTS interleaved per batch, AOT-compiled, median of repeats; speed-up against
{variants[0]} in brackets. Accuracy (lanes 0-7 against Radau rtol 1e-11): {acc}. Commit
{out['versions'].get('flexjax_commit', '?')}; raw `{raw or '-'}`.

{common.md_table(['batch'] + [f'{v} sims/s' for v in variants] + ['compile [s]'], rows)}
{prof}"""


if __name__ == "__main__":
    sys.exit(main())
