"""Records one ``gpu_pallas_run.sh`` call (raw JSON in ``--dir``) into results.json and RESULTS.md.

The device machine cannot write to this checkout; its files come back and this script turns them
into records and the "gpu_pallas" section (nothing typed by hand):

* ``gpu_pallas.json``: the Pallas kernel's accuracy (lanes 0-7 against Radau) and throughput,
  with the vmapped scan at the largest batch as the baseline, in the same process;
* ``pso_pallas.json``: experiment A at paper scale (200 iterations × 64 particles) as shipped
  and at the fastest accurate step, and per-iteration time against swarm size;
* ``gpu_mjx.json``: MJX at its accurate step, same card, same call.

From session 8 the same files come from ``gpu_s5_run.sh`` stages ``pallas`` and
``expa_pallas`` (experiment A with ``simulation.kernel = "pallas"``), with ``pso_dot.json`` (stage
``expa``, the vmapped scan), when present, as experiment A's baseline in the same call; from
session 9 also ``pso_stages.json`` (stage ``expa_stages``, ``kernel = "pallas-stages"``). Where
both kernels ran experiment A, the faster one gives the ``expA_gpu_wall_s`` records and the other
is recorded under the same names with its kernel appended.

Usage::

    python benchmarks/record_gpu_pallas.py --dir DIR [--session N]
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402
import peers  # noqa: E402
from bench_gpu_peers import _best, block_entry  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


#: What the JSON cannot say about a call: how the device tool treated it (folder name → text).
CALL_NOTES = {
    "gpu_h100_s4": "The only call of this session that got a machine (of 13 calls, 4 found no "
                   "machine to start, 7 were refused without a try after those, 1 lost its "
                   "machine mid-call).",
    "gpu_h200_s21": "Two calls, each on a fresh H200 (06:17 and 06:57 UTC; of 11 calls, 8 "
                    "found no machine or were refused, and one got an H100: "
                    "`benchmarks/gpu_h100_s21/`): the first ran the stages llvm, "
                    "expa_llvm, expa and pallas, the second expa_stages, expa_pallas and the "
                    "default `flexjax optimize` (`opt_auto.log`: 74.9 s, compile 72.1 s, with "
                    "`\"auto\"` then resolved to `\"pallas-stages\"`). The llvm stage wrote no "
                    "JSON: it did not finish its first compile within its 170 s. expa_stages "
                    "and expa_pallas reached no swarm-size point after their 80-s compiles.",
    "gpu_h100_s23": "Seven calls on one H100 kept warm (10:21-10:41 UTC; before them two calls "
                    "found no machine and three were refused without a try). First (10:21) "
                    "`gpu_s5_run.sh compile_parts expa_stages pallas optimize` (`gpu.txt`; its "
                    "pso_stages.json did not come back, too many files under $OUT; its "
                    "experiment A at block 32, 2.61 s, is in the call's output only); second "
                    "`expa_stages expa_blocks expa_llvm` (`gpu_second_call.txt`, "
                    "`pso_stages_b32.json` is its expa_stages); third blocks 4 and 2 "
                    "(`gpu_third_call.txt`); fourth blocks 16 and 32 with fewer warps (block 32 "
                    "with 1 and with 2 warps did not compile within their 60-s limits and wrote "
                    "no JSON) and block 8 at every swarm size (`pso_stages_b8_flat.json`); "
                    "fifth the default `flexjax optimize` (`gpu_fifth_call.txt`); sixth "
                    "experiment A at the new default block (`pso_stages.json`); seventh the "
                    "scan's experiment A on the same machine (`pso_dot.json`). The fifth and "
                    "sixth ran the working tree that this section's commit holds: one warp a "
                    "program as the kernel's default block and `\"auto\"` the stages kernel.",
    "call5": "Session 24: five calls, each on a fresh H100 (12:37-14:20 UTC), raw files in "
             "`gpu_h100_s24/call1` to `call5`. This section is the fifth (14:20): "
             "`bench_gpu.py --skip-throughput --skip-shipped --expa-iterations 200 --expa-dts "
             "0.0125 --swarms 64 --kernel pallas-stages --windows W` for W = 29, then 1, one "
             "process each, with every pass of the windows through one kernel shape. The "
             "earlier calls ran earlier versions of the windows, each call's serial run "
             "2.13-2.15 s: call 1 0.92 / 0.76 / 0.82 s at W = 55 / 29 / 11 (compile 29.6-31.2 "
             "s, the guess's M(q) and bias vmapped); call 2 0.62 / 0.72 s at 29 / 11 (compile "
             "15.3-15.7 s, the guess in a loop), then every shipped config with \"auto\" (all "
             "rc 0, each \"pallas-stages\"); call 3 0.56 / 0.66 / 0.63 s at 29 / 11 / 55 "
             "(compile 15.7-16.8 s, the gravity-only guess), then the scaling curves with the "
             "stages kernel; call 4 0.475 s at 29 (compile 11.6 s against the serial 9.5 s, "
             "the contractions elementwise; the second pass's base lanes a second kernel), and "
             "with `XLA_FLAGS=--xla_gpu_autotune_level=0` 0.481 s (compile 13.2 s).",
}


def _load(folder, *names):
    """The first of ``names`` present in ``folder``, parsed, or None."""
    for name in names:
        path = os.path.join(folder, name)
        if os.path.exists(path):
            with open(path) as f:
                return json.load(f)
    return None


def _stage_seconds(lines_txt):
    """Wall seconds of each ``== stage HH:MM:SS`` block of gpu.txt."""
    import datetime

    marks = []
    for line in lines_txt:
        if line.startswith("== "):
            name, clock = line[3:].rsplit(" ", 1)
            marks.append((name, datetime.datetime.strptime(clock, "%H:%M:%S")))
    return {a[0]: (b[1] - a[1]).total_seconds() for a, b in zip(marks, marks[1:])}


def _kernel_part(run, folder, lines_txt, device, date, session=4):
    """(text, records, best row or None) of the Pallas throughput stage; a stage that left no
    JSON (killed at its limit while compiling) is reported as such."""
    if run is None:
        stages = _stage_seconds(lines_txt)
        kernel_s = stages.get("pallas throughput", stages.get("pallas"))  # session 4, 8
        if kernel_s is None:  # the call did not run the throughput stage
            return "", [], None
        log = os.path.join(folder, "gpu_pallas.log")
        slow = os.path.exists(log) and "Very slow compile" in open(log).read()
        text = (
            f"**Pallas kernel: no result.** The stage (`bench_gpu_peers.py --skip flexjax,mjx,"
            f"diffrax --pallas-blocks 32`, lbr4, gl3 12.5 ms, float64) was killed at its "
            f"{kernel_s:.0f}-s limit before its first call returned"
            + (" (XLA's slow-compile alarm fired for module `jit__lambda`, the kernel's; the "
               "8-lane vmapped reference before it compiles in about 5 s)" if slow else "")
            + (": compiling the kernel through Triton takes more than 2 minutes (its loop body "
               "is about 6,500 scalar operations per lane, unrolled), so it misses the 10-s "
               "compile target by itself and `flexjax optimize` does not use it. Experiment A "
               "below ran the vmapped scan (the CP-PSO program jits the problem as an argument, "
               "which the kernel cannot fold)." if session == 4 else "."))
        return text, [], None
    # every dtype's entries (session 13's gpu_llvm.json has float32 too), keyed "entry dtype"
    secs = run["pallas"]
    sec = secs.get("float64") or next(iter(secs.values()))
    dt, newton, _, integrator = sec["setting"]
    blocks = {f"{b} {name}": v for name, sec_d in secs.items()
              for b, v in sec_d["throughput"].items() if "rows" in v}
    failed = {f"{b} {name}": v for name, sec_d in secs.items()
              for b, v in sec_d["throughput"].items() if "error" in v}
    accurate = {b: v for b, v in blocks.items() if v["accuracy"] <= peers.ACCURACY}

    def setting_of(b):
        return (f"{integrator} dt {dt * 1e3:g} ms, {newton} Newton, {b.rsplit(' ', 1)[1]}, "
                f"20 s, settle 0")

    def label(b):
        entry, dtype = b.rsplit(" ", 1)
        layout, size = block_entry(entry)
        if layout.startswith("llvm"):
            regs, _, level = layout[4:].partition("o")
            return (f"LLVM CUDA kernel ({dtype}), {size} threads a block"
                    + (f", at most {regs} registers" if regs else "")
                    + (f", NVPTX back end -O{level}" if level else ""))
        return (f"Stages layout ({dtype}), {size} lanes per program (a thread per lane and "
                f"stage)" if layout == "stages" else f"Block {size} lanes per program ({dtype})")

    lines = []
    for b, v in blocks.items():
        lines.append(f"{label(b)}: accuracy {v['accuracy']:.1e} (worst of lanes "
                     f"0-7), agreement with the vmapped scan {v['agreement_vs_vmap']:.1e}, first "
                     f"call (compile + run at 8 lanes) {v['first_call_s']:.1f} s.\n\n"
                     + common.md_table(["batch", "sims/s", "s per batch", "compile [s]"], [
                         [r["batch"], f"{r['sims_per_s']:.1f}", f"{r['median_s']:.3f}",
                          f"{r['compile_s']:.1f}"] for r in v["rows"]]))
    lines += [f"{label(b)}: did not run: `{v['error'][:300]}`" for b, v in failed.items()]
    if not accurate:
        return "\n\n".join(lines), [], None
    best_block, best = max(((b, _best(v["rows"])) for b, v in accurate.items()),
                           key=lambda bv: bv[1]["sims_per_s"])
    setting = setting_of(best_block)
    best = {**best, "block": best_block, "accuracy": blocks[best_block]["accuracy"],
            "setting": setting}
    kernel_name = label(best_block)
    base = sec["vmap_baseline"]
    records = [
        common.record("gpu_sims_per_s_lbr4", best["sims_per_s"], "sims/s",
                      "target 1e5 (issue 5)", 1e5, best["sims_per_s"] / 1e5,
                      accuracy=best["accuracy"], date=date, device=device, batch=best["batch"],
                      setting=setting, kernel=kernel_name),
        common.record("gpu_pallas_speedup_vs_vmap", best["sims_per_s"], "sims/s",
                      f"flexjax vmapped scan, same setting, batch {base['batch']}, same process",
                      base["sims_per_s"], best["sims_per_s"] / base["sims_per_s"],
                      accuracy=best["accuracy"], date=date, device=device, setting=setting),
    ]
    lines.append(
        f"Baseline in the same process: the vmapped scan at batch {base['batch']:,}, "
        f"{base['sims_per_s']:.0f} sims/s (compile {base['compile_s']:.1f} s). **Fastest kernel "
        f"meeting the accuracy: {kernel_name}, {best['sims_per_s']:.0f} sims/s at "
        f"{best['batch']:,}, "
        f"{best['sims_per_s'] / base['sims_per_s']:.1f}× the scan; target 10⁵ sims/s "
        f"{'met' if best['sims_per_s'] >= 1e5 else 'missed'} on this card.**")
    return "\n\n".join(lines), records, best


EXPA_COMMAND = "bench_gpu.py --skip-throughput --expa-iterations 200 --expa-dts 0.0125"


def _expa_runs(pso):
    """(as shipped, at the fastest accurate step) experiment A rows of a bench_gpu.py JSON,
    None for one the call did not run."""
    return ((pso or {}).get("expA_paper_scale"),
            ((pso or {}).get("expA_paper_scale_dt") or [None])[-1])


def _wall_200(r) -> float:
    """A run's time for all 200 iterations [s] (extrapolated where it ran fewer)."""
    return r["run_s"] * 200 / r["iterations"]


def _wall(pso) -> float:
    """Experiment A's 200-iteration wall time [s] of a bench_gpu.py JSON (the fastest accurate
    step where it ran, else as shipped); inf where neither ran."""
    ship, fast = _expa_runs(pso)
    best = fast or ship
    return float("inf") if best is None else _wall_200(best)


def _expa_part(pso, device, date, kernel="vmapped scan", command=EXPA_COMMAND):
    """(text parts, records) of experiment A at paper scale (as shipped and/or at the fastest
    accurate step, whichever the call ran) and the per-iteration times."""
    ship, fast = _expa_runs(pso)
    if ship is None and fast is None:
        return [], []
    rows = []
    for label, r in (("paper_a as shipped (gl3 6 ms)", ship),
                     (None if fast is None else
                      f"paper_a at gl3 {fast['dt'] * 1e3:g} ms (fastest accurate step)", fast)):
        if r is None:
            continue
        how = "measured" if r["iterations"] == 200 else f"from {r['iterations']} iterations"
        rows.append([label, r["iterations"], f"{r['run_s']:.3g}",
                     f"{_wall_200(r):.3g} ({how})",
                     f"{r['compile_s']:.1f}"])
    best = fast or ship
    wall = _wall(pso)
    records = [
        common.record("expA_gpu_wall_s", wall, "s", "target 1 s (issue 5)", 1.0, wall,
                      date=date, device=device, compile_s=best["compile_s"],
                      setting=rows[-1][0], kernel=kernel,
                      note=f"{best['iterations']} iterations x {best['swarm']} particles, "
                           "run time after compilation"),
        common.record("gpu_pso_compile_s", best["compile_s"], "s", "target 10 s", 10.0,
                      best["compile_s"] / 10.0, date=date, device=device,
                      note="the whole CP-PSO program, " + rows[-1][0]),
    ]
    if ship is not None:
        ship_wall = _wall_200(ship)
        records.insert(1, common.record(
            "expA_gpu_wall_s_paper_a_shipped", ship_wall, "s", "target 1 s (issue 5)", 1.0,
            ship_wall, date=date, device=device, compile_s=ship["compile_s"], kernel=kernel))
    parts = [f"### Experiment A at paper scale (200 iterations × 64 particles, `{command}`)"
             "\n\n" + common.md_table(
                 ["run", "iterations run", "run [s]", "200 iterations [s]", "compile [s]"],
                 rows)]
    flat = next((v for key, v in pso.items() if key.startswith("per_iteration_vs_swarm_fast_a")),
                None)  # "_wW" with simulation.windows = W
    if flat and len(flat) == 1:  # one swarm size: a time, but no flatness to speak of
        parts.append(f"Per-iteration time (`fast_a`, 10 iterations): "
                     f"{flat[0]['s_per_iteration']:.4f} s at {flat[0]['swarm']:,} particles.")
    elif flat:
        # flat within 2×: the slowest swarm size against the fastest, whichever they are
        times = [r["s_per_iteration"] for r in flat]
        ratio = max(times) / min(times)
        last = flat[-1]["swarm"]
        name = ("gpu_per_iteration_flatness" if last >= 4096
                else f"gpu_per_iteration_flatness_to_{last}")
        records.append(common.record(
            name, ratio, "x", "target 2x (to 4,096)", 2.0,
            ratio / 2.0, date=date, device=device, rows=flat,
            note="fast_a, the slowest swarm size's s per iteration over the fastest's"
                 + ("" if last >= 4096 else "; the 4,096 point was cut by the stage's time "
                                            "limit")))
        parts.append("Per-iteration time (`fast_a`, 10 iterations each):\n\n" +
                     common.md_table(["swarm", "s / iteration"],
                                     [[r["swarm"], f"{r['s_per_iteration']:.4f}"]
                                      for r in flat]) +
                     f"\n\nThe slowest swarm size takes {ratio:.2f}× the time of the "
                     f"fastest, {flat[0]['swarm']:,} to {last:,} particles (target: "
                     "within 2× up to 4,096" + ("" if last >= 4096 else
                                               "; 4,096 not reached in this call") + ").")
    return parts, records


def _blocks_part(folder):
    """Text of experiment A with ``"pallas-stages"`` at each Pallas block (and warp count) the
    call ran (``pso_stages_b*.json``, bench_gpu.py --pallas-block/--pallas-warps), or None."""

    rows = []
    for path in glob.glob(os.path.join(folder, "pso_stages_b*.json")):
        with open(path) as f:
            r = json.load(f)
        fast = (r.get("expA_paper_scale_dt") or [None])[-1]
        flat = {x["swarm"]: x["s_per_iteration"]
                for x in r.get("per_iteration_vs_swarm_fast_a", [])}
        rows.append((r["pallas_block"], r.get("pallas_warps") or 0, os.path.basename(path),
                     fast, flat.get(64)))
    if not rows:
        return None
    rows.sort(key=lambda x: (x[0], x[1], x[2]))
    table = [[b, w or "one thread per (lane, stage)", name,
              "–" if fast is None else f"{fast['run_s']:.2f}",
              "–" if fast is None else f"{fast['compile_s']:.1f}",
              "–" if it is None else f"{it * 1e3:.2f}"] for b, w, name, fast, it in rows]
    return ("### Experiment A with `\"pallas-stages\"` by Pallas block (`bench_gpu.py "
            "--pallas-block B [--pallas-warps W]`)\n\nLanes (particles) per Triton program and "
            "warps per program; 200 iterations × 64 particles, paper_a at gl3 12.5 ms, float64 "
            "(the config's dtype; the JSON's `dtype` is the throughput stage's, not run); "
            "fast_a's time per iteration at 64 particles.\n\n" + common.md_table(
                ["block", "warps", "file", "exp. A run [s]", "compile [s]",
                 "fast_a ms / iteration (64)"], table))


def _optimize_part(folder, device, date):
    """(text, records) of the default ``flexjax optimize`` by kernel, cold and warm (the lines
    ``optimize KERNEL RUN rc=RC wall_s=S`` of the call's gpu*.txt files), or (None, [])."""
    import re

    runs = {}
    for path in sorted(glob.glob(os.path.join(folder, "gpu*.txt"))):
        for line in open(path):
            m = re.match(r"optimize (\S+) (cold|warm) rc=(\d+) wall_s=([\d.]+)", line)
            if m:
                runs[(m[1], m[2])] = (int(m[3]), float(m[4]))
    if not runs:
        return None, []
    kernels = sorted({k for k, _ in runs}, key=lambda k: ("auto", "scan").index(k)
                     if k in ("auto", "scan") else 2)
    table = []
    for k in kernels:
        log = os.path.join(folder, f"opt_{k}_cold.log")
        tail = ""
        if os.path.exists(log):
            m = re.search(r"E_vib = ([\d.]+%).*?in ([\d.]+) s \(compile ([\d.]+) s\)",
                          open(log).read())
            tail = f"{m[1]}; optimiser {m[2]} s, compile {m[3]} s" if m else ""
        cells = [f"{runs[(k, r)][1]:.1f}" + ("" if runs[(k, r)][0] == 0
                                            else f" (rc {runs[(k, r)][0]})")
                 if (k, r) in runs else "–" for r in ("cold", "warm")]
        table.append([k, *cells, tail or "–"])
    records = []
    if ("auto", "cold") in runs and ("scan", "cold") in runs:
        auto, scan = runs[("auto", "cold")][1], runs[("scan", "cold")][1]
        records.append(common.record(
            "gpu_optimize_default_wall_s", auto, "s", "the same run with simulation.kernel = "
            "'scan', same machine, cold", scan, scan / auto, date=date, device=device,
            warm_s=runs.get(("auto", "warm"), (0, None))[1],
            peer_warm_s=runs.get(("scan", "warm"), (0, None))[1],
            note="`flexjax optimize` (fast_a) as a new process, wall time of the whole run"))
    return ("### The default `flexjax optimize` by kernel (`gpu_s5_run.sh optimize`)\n\n"
            "fast_a, 200 iterations × 64 particles, a new process each, wall seconds of the "
            "whole run: cold (the persistent compilation cache empty) and warm (filled by a "
            "cold run with caching). `auto` is the shipped default as of this session.\n\n"
            + common.md_table(["kernel", "cold [s]", "warm [s]", "cold run's E_vib ratio; "
                               "optimiser time"], table)), records


def _mjx_part(mjx_run, best, device, date):
    """(text, records) of MJX in the same call, with the ratio when the kernel ran."""
    if not (mjx_run and mjx_run.get("mjx", {}).get("throughput")):
        return None, []
    mjx = mjx_run["mjx"]
    mb = _best(mjx["throughput"])
    acc = {x["timestep_ms"]: x["accuracy"] for x in mjx["steps"]}.get(mjx["timestep_ms"])
    text = (f"MJX (`mjx.step` RK4 {mjx['timestep_ms']:g} ms, float64, accuracy {acc:.1e}): "
            f"{mb['sims_per_s']:.0f} sims/s at batch {mb['batch']:,} (compile "
            f"{mb['compile_s']:.1f} s)")
    if best is None:
        return text + ", as in session 3 on the same kind of card (632).", []
    ratio = best["sims_per_s"] / mb["sims_per_s"]
    record = common.record(
        "gpu_speedup_vs_mjx", best["sims_per_s"], "sims/s",
        f"MJX RK4 {mjx['timestep_ms']:g} ms float64 vmapped, batch {mb['batch']}",
        mb["sims_per_s"], ratio, accuracy=best["accuracy"], date=date, device=device,
        peer_accuracy=acc, setting=best["setting"], kernel="pallas")
    return text + f". **Pallas kernel / MJX: {ratio:.0f}×** (target 10×).", [record]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dir", required=True)
    p.add_argument("--session", type=int, default=4)
    args = p.parse_args(argv)
    run = _load(args.dir, "gpu_pallas.json")
    llvm_run = _load(args.dir, "gpu_llvm.json")  # session 13: the LLVM CUDA kernel
    if llvm_run is not None:  # one table: the LLVM entries beside the Pallas ones (same setting)
        if run is None:
            run = llvm_run
        else:
            for name, sec_d in llvm_run["pallas"].items():
                run["pallas"].setdefault(name, sec_d)
                if sec_d is not run["pallas"][name]:
                    run["pallas"][name]["throughput"].update(sec_d["throughput"])
    pso = _load(args.dir, "pso_pallas.json")
    llvm_pso = _load(args.dir, "pso_llvm.json")
    stages_run = _load(args.dir, "pso_stages.json")
    baseline = _load(args.dir, "pso_dot.json")  # the scan's experiment A, when the call ran it
    mjx_run = _load(args.dir, "gpu_mjx.json")
    with open(os.path.join(args.dir, "gpu.txt")) as f:
        lines_txt = f.read().splitlines()
    card = lines_txt[0].split(",")[0].strip()
    meta = run or pso or stages_run or llvm_pso or mjx_run
    device = f"gpu: {card} (jax {meta['jax']})"
    date = meta["date"]
    rel = os.path.relpath(args.dir, os.path.join(HERE, os.pardir))

    kernel_text, records, best = _kernel_part(run, args.dir, lines_txt, device, date,
                                              args.session)
    expa_parts, expa_records = [], []
    # the kernel each file's runs used (session 4's pso_pallas.json ran the vmapped scan)
    kernels = ("pallas", "pallas-stages", "llvm")
    kernel_runs = [(r.get("kernel") if r.get("kernel") in kernels else "scan", r)
                   for r in (pso, stages_run, llvm_pso) if r]
    if baseline is not None and all(k != "scan" for k, _ in kernel_runs):
        # the scan's run of this call is recorded too (suffixed "_scan" unless it is the fastest):
        # a kernel's records must not hide that the scan met a target they miss
        kernel_runs.append(("scan", baseline))
        baseline = None
    for path in sorted(glob.glob(os.path.join(args.dir, "pso_stages_w*.json"))):
        # session 24: "pallas-stages" with simulation.windows = W (flexjax.windows)
        r = _load(args.dir, os.path.basename(path))
        kernel_runs.append((f"pallas-stages-w{r['expA_paper_scale_dt'][-1]['windows']}", r))
    kernel_runs.sort(key=lambda kr: _wall(kr[1]))  # the fastest first: it names the records

    def label(k):
        if k == "scan":
            return "vmapped scan", ""
        kernel, _, windows = k.partition("-w")
        return ((f"{kernel}, simulation.windows = {windows}", f" --kernel {kernel} --windows "
                 f"{windows}") if windows else (k, f" --kernel {k}"))

    for i, (k, r) in enumerate(kernel_runs):
        name, flags = label(k)
        parts_k, records_k = _expa_part(r, device, date, kernel=name,
                                        command=EXPA_COMMAND + flags)
        if i:
            records_k = [{**rec, "name": f"{rec['name']}_{k.replace('-', '_')}"}
                         for rec in records_k]
        expa_parts += parts_k
        expa_records += records_k
    serial = dict(kernel_runs).get("pallas-stages")
    for k, r in kernel_runs:
        if "-w" in k and serial is not None:  # windows against the serial kernel, same call
            expa_parts.append(
                f"With {k.partition('-w')[2]} windows experiment A ran "
                f"{_wall(serial) / _wall(r):.2f}× as fast as the serial stages kernel in the "
                f"same call ({_wall(r):.3g} s against {_wall(serial):.3g} s); the windowed "
                "fitness's accuracy on the 8 accuracy lanes is in the section \"CPU: "
                "time-parallel windows\" (`bench_windows.py`).")
    if baseline is not None:
        base_parts, _ = _expa_part(baseline, device, date)
        expa_parts += ["Baseline in the same call, the vmapped scan (`expa` stage):",
                       *base_parts]
    mjx_text, mjx_records = _mjx_part(mjx_run, best, device, date)
    blocks_text = _blocks_part(args.dir)
    opt_text, opt_records = _optimize_part(args.dir, device, date)
    parts = [t for t in (kernel_text, *expa_parts, blocks_text, opt_text, mjx_text) if t]
    common.update_results_json(records + expa_records + mjx_records + opt_records)
    note = CALL_NOTES.get(os.path.basename(os.path.normpath(args.dir)), "")
    ran = [line[3:].rsplit(" ", 1)[0] for line in lines_txt
           if line.startswith("== ") and not line.startswith("== end")]
    script = ("gpu_pallas_run.sh" if args.session < 8 else
              "bench_gpu.py" if args.session >= 23 and not ran else
              "gpu_s5_run.sh " + " ".join(ran) if args.session >= 23 else
              "gpu_s5_run.sh pallas expa_pallas expa"
              + (" expa_stages" if stages_run else "")
              + (" llvm" if llvm_run else "") + (" expa_llvm" if llvm_pso else ""))
    flag = "" if args.session == 4 else f" --session {args.session}"
    text = (f"## GPU: session {args.session} (`{script}`)\n\n{card}, jax {meta['jax']}, {date}; "
            f"raw JSON and logs in `{rel}/`, this section made by `python "
            f"benchmarks/record_gpu_pallas.py --dir {rel}{flag}`. {note}\n\n"
            + "\n\n".join(parts) + "\n")
    common.update_results_md(f"gpu_session{args.session}", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
