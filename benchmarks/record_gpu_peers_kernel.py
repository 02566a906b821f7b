"""RESULTS.md's section and results.json's peer records from one ``bench_gpu_peers.py`` run with
the lane kernel (``--skip flexjax``: the Pallas kernel, MJX and diffrax in one process on one
card), so that target 2's ratios are the GPU default kernel's, not the vmapped scan's.

Records ``gpu_sims_per_s_lbr4``, ``gpu_speedup_vs_mjx`` and ``gpu_speedup_vs_diffrax`` for the
card (each peer at its best measured batch against the kernel's best accurate float64 row), with
the scan's ratios of the same run in the notes.

Usage::

    python benchmarks/record_gpu_peers_kernel.py --json benchmarks/gpu_h100_s25/call5/\\
        peers_kernel.json [--record]
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402
import peers  # noqa: E402
from bench_gpu_peers import _best  # noqa: E402


def _kernel_rows(out: dict) -> list[dict]:
    """Every throughput row of the accurate float64 kernel entries, each with its block."""
    entries = out["pallas"]["float64"]["throughput"]
    return [dict(r, block=e, accuracy=t["accuracy"]) for e, t in entries.items()
            if t.get("accuracy", float("inf")) <= peers.ACCURACY for r in t["rows"]]


def report(out: dict, source: str) -> tuple[str, list[dict]]:
    card = out["device"].split(":", 1)[-1]
    kernel = _best(_kernel_rows(out))
    scan = out["pallas"]["float64"]["vmap_baseline"]
    mjx, dfx = _best(out["mjx"]["throughput"]), _best(out["diffrax"]["throughput"])
    mjx_ms = out["mjx"]["timestep_ms"]  # the step its throughput ran at
    mjx_acc = next(r["accuracy"] for r in out["mjx"]["steps"] if r["timestep_ms"] == mjx_ms)
    rows = []
    for e, t in out["pallas"]["float64"]["throughput"].items():
        for r in t.get("rows", []):
            rows.append([f"flexjax kernel, block {e}", r["batch"], f"{r['sims_per_s']:,.0f}",
                         f"{t['accuracy']:.2e}", f"{r['compile_s']:.1f}"])
    rows.append(["flexjax vmapped scan", scan["batch"], f"{scan['sims_per_s']:,.0f}", "–",
                 f"{scan['compile_s']:.1f}"])
    rows.append([f"MJX RK4 {mjx_ms:g} ms, vmapped", mjx["batch"], f"{mjx['sims_per_s']:,.1f}",
                 f"{mjx_acc:.2e}", f"{mjx['compile_s']:.1f}"])
    rows.append([f"diffrax Kvaerno5 rtol {out['diffrax']['rtol']:g}, vmapped", dfx["batch"],
                 f"{dfx['sims_per_s']:.3f}", f"{out['diffrax']['accuracy']:.2e}",
                 f"{dfx['compile_s']:.1f}"])
    r_mjx = kernel["sims_per_s"] / mjx["sims_per_s"]
    r_dfx = kernel["sims_per_s"] / dfx["sims_per_s"]
    text = "\n".join([
        f"## GPU peers with the lane kernel, {card}, session 25 (`bench_gpu_peers.py`)", "",
        "One process, one card, experiment A's 20-s `lbr4` simulation (lanes 0-7 against SciPy "
        "Radau rtol 1e-11, target 0.5 %), float64; flexjax's lane kernel (`simulation.kernel` "
        "`\"pallas\"` at block 32 and `\"pallas-stages\"` at 8, gl3 12.5 ms, one Newton "
        "iteration) and the vmapped scan at the same setting, MJX and diffrax as in session 3. "
        f"Raw: `{source}`; made by `python benchmarks/record_gpu_peers_kernel.py --record`. "
        f"Date {out['date']}, jax {out['jax']}, mujoco {out.get('mujoco', '?')}.", "",
        common.md_table(["simulator", "batch", "sims/s", "accuracy", "compile [s]"], rows), "",
        f"The kernel's best ({kernel['sims_per_s']:,.0f} sims/s, block {kernel['block']}, batch "
        f"{kernel['batch']}) is **{r_mjx:,.0f}× MJX** and **{r_dfx:,.0f}× diffrax** at each "
        f"one's best measured batch (the scan's: {scan['sims_per_s'] / mjx['sims_per_s']:.1f}× "
        f"and {scan['sims_per_s'] / dfx['sims_per_s']:,.0f}×; target 2: 10× each).",
    ])
    device = f"gpu: {card} (jax {out['jax']})"
    note = (f"session 25, one process ({source}); the vmapped scan in the same run "
            f"{scan['sims_per_s']:,.0f} sims/s")
    recs = [
        common.record("gpu_sims_per_s_lbr4", kernel["sims_per_s"], "sims/s",
                      peer="target 1e5 (issue 5)", peer_value=1e5,
                      ratio=kernel["sims_per_s"] / 1e5, accuracy={"max_rel_err": kernel["accuracy"],
                                                                  "target": peers.ACCURACY},
                      kernel=f"pallas, block {kernel['block']}", batch=kernel["batch"],
                      note=note),
        *[common.record(f"gpu_speedup_vs_{name}", kernel["sims_per_s"], "sims/s", peer=peer,
                        peer_value=best["sims_per_s"],
                        ratio=kernel["sims_per_s"] / best["sims_per_s"],
                        kernel=f"pallas, block {kernel['block']}",
                        note=note + f" ({scan['sims_per_s'] / best['sims_per_s']:,.1f}x {name})")
          for name, best, peer in (
              ("mjx", mjx, f"MJX RK4 {mjx_ms:g} ms float64 vmapped (best batch measured, "
                           f"{mjx['batch']})"),
              ("diffrax", dfx, f"diffrax Kvaerno5 rtol {out['diffrax']['rtol']:g} vmapped, "
                               f"batch {dfx['batch']}"))],
    ]
    for r in recs:
        r["device"], r["date"] = device, out["date"]
    return text, recs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", required=True)
    p.add_argument("--record", action="store_true")
    args = p.parse_args(argv)
    with open(args.json) as f:
        out = json.load(f)
    text, recs = report(out, os.path.relpath(args.json, os.path.dirname(os.path.dirname(
        os.path.abspath(__file__)))))
    print(text)
    if args.record:
        common.update_results_md("gpu_peers_kernel_s25", text)
        common.update_results_json(recs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
