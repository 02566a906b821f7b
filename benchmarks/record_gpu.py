"""Records the GPU runs (raw JSON in ``benchmarks/gpu_h100/``) into results.json and RESULTS.md.

The device machine cannot write to this checkout, so its JSON comes back and this script turns it
into records and tables (nothing is typed by hand):

* ``gpu_peers.json``: ``bash benchmarks/gpu_peers_run.sh --skip diffrax --batches
  1,1024,16384,65536 --mjx-batches 1024,4096`` (flexjax settings and throughput, MJX);
* ``gpu_peers_diffrax.json``: ``bash benchmarks/gpu_peers_run.sh --skip flexjax,mjx
  --diffrax-batches 64 --diffrax-repeats 1``;
* ``pso.json``: ``bash benchmarks/gpu_run.sh expA_scale`` (experiment A at paper scale,
  per-iteration time against swarm size).

Usage::

    python benchmarks/record_gpu.py [--dir benchmarks/gpu_h100]
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402
from bench_gpu_peers import _best  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def _load(folder, name):
    with open(os.path.join(folder, name)) as f:
        return json.load(f)


def _table(rows):
    return common.md_table(
        ["batch", "sims/s", "s per batch", "compile [s]"],
        [[r["batch"], f"{r['sims_per_s']:.1f}", f"{r['median_s']:.3f}", f"{r['compile_s']:.1f}"]
         for r in rows])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dir", default=os.path.join(HERE, "gpu_h100"))
    args = p.parse_args(argv)
    peers_run = _load(args.dir, "gpu_peers.json")
    dfx_run = _load(args.dir, "gpu_peers_diffrax.json")
    pso_run = _load(args.dir, "pso.json")
    with open(os.path.join(args.dir, "gpu.txt")) as f:
        card = f.readline().split(",")[0].strip()
    device = f"gpu: {card} (jax {peers_run['jax']})"
    date = peers_run["date"]
    rel = os.path.relpath(args.dir, os.path.join(HERE, os.pardir))

    fx = peers_run["flexjax"]
    dt, newton, dtype, integrator = fx["fastest_accurate"]
    acc_row = next(s for s in fx["settings"] if (s["dt"], s["integrator"], s["dtype"])
                   == (dt, integrator, dtype))
    setting = f"{integrator} dt {dt * 1e3:g} ms, {newton} Newton, {dtype}, 20 s, settle 0"
    fx_rows = fx["throughput"]["accurate"]
    fx_best = _best(fx_rows)
    f32_best = _best(fx["throughput"]["float32"])
    mjx = peers_run["mjx"]
    mjx_best = _best(mjx["throughput"])
    mjx_step = mjx["timestep_ms"]
    mjx_acc = {s["timestep_ms"]: s["accuracy"] for s in mjx["steps"]}
    by_batch = {r["batch"]: r["sims_per_s"] for r in fx_rows}
    equal = {r["batch"]: by_batch[r["batch"]] / r["sims_per_s"] for r in mjx["throughput"]
             if r["batch"] in by_batch}
    dfx = dfx_run["diffrax"]
    dfx_best = _best(dfx["throughput"])
    expa = pso_run["expA_paper_scale"]
    per_it = expa["run_s"] / expa["iterations"]
    expa_s = per_it * 200
    flat = pso_run["per_iteration_vs_swarm_fast_a"]
    flat_ratio = flat[-1]["s_per_iteration"] / flat[0]["s_per_iteration"]

    records = [
        common.record("gpu_sims_per_s_lbr4", fx_best["sims_per_s"], "sims/s",
                      "target 1e5 (issue 5)", 1e5, fx_best["sims_per_s"] / 1e5,
                      accuracy=acc_row["accuracy"], date=date,
                      device=device, batch=fx_best["batch"], setting=setting),
        common.record("gpu_speedup_vs_mjx", fx_best["sims_per_s"], "sims/s",
                      f"MJX RK4 {mjx_step:g} ms float64 vmapped (best batch measured, "
                      f"{mjx_best['batch']})", mjx_best["sims_per_s"],
                      fx_best["sims_per_s"] / mjx_best["sims_per_s"], accuracy=acc_row["accuracy"],
                      date=date, device=device,
                      peer_accuracy=mjx_acc.get(mjx_step), equal_batch_ratios=equal,
                      setting=setting),
        common.record("gpu_speedup_vs_diffrax", fx_best["sims_per_s"], "sims/s",
                      f"diffrax Kvaerno5 rtol {dfx['rtol']:g} vmapped, batch "
                      f"{dfx_best['batch']}", dfx_best["sims_per_s"],
                      fx_best["sims_per_s"] / dfx_best["sims_per_s"], accuracy=acc_row["accuracy"],
                      date=date, device=device,
                      peer_accuracy=dfx["accuracy"], setting=setting,
                      note="flexjax at its best batch against diffrax's one measured batch"),
        common.record("gpu_compile_s", fx_best["compile_s"], "s", "target 10 s", 10.0,
                      fx_best["compile_s"] / 10.0,
                      date=date, device=device, note=f"vmapped simulate, batch "
                      f"{fx_best['batch']}, {setting}"),
        common.record("expA_gpu_wall_s", expa_s, "s", "target 1 s (issue 5)", 1.0, expa_s,
                      date=date, device=device, compile_s=expa["compile_s"],
                      note=f"paper_a as shipped, extrapolated from {expa['iterations']} "
                      f"iterations x {expa['swarm']} particles ({expa['run_s']:.2f} s)"),
        common.record("gpu_per_iteration_flatness", flat_ratio, "x", "target 2x", 2.0,
                      flat_ratio / 2.0,
                      date=date, device=device, rows=flat,
                      note="fast_a as shipped, s per iteration at the largest swarm over swarm 1"),
    ]
    common.update_results_json(records)

    settings_lines = "; ".join(
        f"{s['integrator']} {s['dt'] * 1e3:g} ms {s['dtype']} {s['accuracy']:.1e}"
        for s in fx["settings"])
    text = f"""## GPU: flexjax vs MJX vs diffrax on one card (`bench_gpu_peers.py`)

{card}, jax {peers_run['jax']}, mujoco {peers_run.get('mujoco', '?')}, {date}; raw JSON and logs in
`{rel}/` (made by `python benchmarks/record_gpu.py`). Experiment A's 20-s simulation; accuracy =
worst relative error of V_d and E_vib over lanes 0-7 against SciPy Radau rtol 1e-11
(`benchmarks/gpu_reference.json`, computed on the CPU machine), target 0.5%.

Accuracy by setting (flexjax, 1 Newton iteration): {settings_lines}. The cheapest setting meeting
the target (fewest steps × stages): **{setting}** ({acc_row['accuracy']:.1e}). float32 misses
by far (lane 0's E_vib of 7.7e-11 J is below float32's resolution next to the 0.14 J static sag).
MJX RK4 float64: {', '.join(f'{h:g} ms {a:.1e}' for h, a in mjx_acc.items())}; its largest step
meeting the target is {mjx_step:g} ms. diffrax Kvaerno5 rtol {dfx['rtol']:g}: {dfx['accuracy']:.1e}.

flexjax, {setting}:

{_table(fx_rows)}

flexjax float32 at the same step (not accurate enough; for the record): peak
{f32_best['sims_per_s']:.0f} sims/s at {f32_best['batch']:,}.

MJX (`mjx.step`, RK4 {mjx_step:g} ms, float64, `lax.scan`, vmapped):

{_table(mjx['throughput'])}

diffrax Kvaerno5 rtol {dfx['rtol']:g}, vmapped: {dfx_best['sims_per_s']:.3f} sims/s at batch
{dfx_best['batch']} ({dfx_best['median_s']:.1f} s per batch, compile {dfx_best['compile_s']:.0f} s;
one timed run after the warm-up).

**Ratios** (same card, same accuracy target): flexjax's best ({fx_best['sims_per_s']:.0f} sims/s at
{fx_best['batch']:,}) over MJX's best ({mjx_best['sims_per_s']:.0f} at {mjx_best['batch']:,}) =
**{fx_best['sims_per_s'] / mjx_best['sims_per_s']:.1f}×**; at equal batch
{', '.join(f'{b}: {r:.1f}×' for b, r in equal.items())} (target 10×). Over diffrax:
**{fx_best['sims_per_s'] / dfx_best['sims_per_s']:,.0f}×** (target 10×). Target 10⁵ sims/s:
missed by {1e5 / fx_best['sims_per_s']:.1f}×.

### Experiment A at paper scale and per-iteration time (`gpu_run.sh expA_scale`, same card)

`paper_a` as shipped, 200 iterations × 64 particles: {expa['iterations']} iterations ran in
{expa['run_s']:.2f} s after a {expa['compile_s']:.1f} s compile, {per_it:.3f} s per iteration,
**≈{expa_s:.0f} s extrapolated** (target 1 s: missed by {expa_s:.0f}×; compile target 10 s:
{'met' if expa['compile_s'] <= 10 else 'missed'}).

| swarm (`fast_a`, 10 iterations) | s / iteration |
|---|---|
""" + "\n".join(f"| {r['swarm']} | {r['s_per_iteration']:.3f} |" for r in flat) + f"""

{flat[-1]['swarm']} particles take {flat_ratio:.2f}× the time of one (target within 2×:
{'met' if flat_ratio <= 2 else 'missed'})."""
    common.update_results_md("gpu_peers", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
