"""RESULTS.md's section and results.json's records from ``gpu_s25_compile.sh`` calls: experiment
A's CP-PSO program compiled and run in fresh processes on a GPU, variants side by side.

Reads each call folder's ``summary.txt`` (a line a run: label, round, windows, compile_s, run_s,
best fitness, XLA's HLO-pass and IR-emission seconds) and ``gpu.txt`` (the card), and writes one
table a call: medians and ranges over the rounds of each label. With ``--record``, the section
"gpu_compile_s<SESSION>" of RESULTS.md and, from the call named by ``--records-from``, the
records ``expA_gpu_wall_s`` and ``gpu_pso_compile_s`` (label ``--label``, the windowed program)
and, unless ``--serial-label`` is empty, their ``_pallas_stages`` (serial) counterparts in
results.json.

Usage::

    python benchmarks/record_gpu_compile.py --dirs benchmarks/gpu_h100_s25/call1,... \\
        [--records-from benchmarks/gpu_h100_s25/call2] [--label new] [--serial-label new1]
        [--session 25] [--kernel-note TEXT] [--record]
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402

LINE = re.compile(r"^(?P<label>\S+) r(?P<round>\d+) W=(?P<w>\d+) compile_s': (?P<compile>[\d.]+), "
                  r"'run_s': (?P<run>[\d.]+), 'best_fitness': \[(?:(?P<best>[\d.]+e[+-]\d+)\])?"
                  r".*?RunHloPasses (?P<hlo>[\d.]+) (?P<hlo_u>m?s) IR emission (?P<ir>[\d.]+) "
                  r"(?P<ir_u>m?s)")
SETTING = ("paper_a at gl3 12.5 ms (fastest accurate step), \"pallas-stages\", float64, 200 "
           "iterations x 64 particles")


def _seconds(value: str, unit: str) -> float:
    return float(value) / (1000.0 if unit == "ms" else 1.0)


def read_call(folder: str) -> dict:
    """The runs of one call folder: {"card": ..., "runs": [dict per summary line]}."""
    with open(os.path.join(folder, "gpu.txt")) as f:
        card = f.readline().split(",")[0].strip()
    runs = []
    with open(os.path.join(folder, "summary.txt")) as f:
        for line in f:
            m = LINE.match(line.strip())
            if not m:
                raise SystemExit(f"{folder}/summary.txt: unreadable line {line.strip()[:80]!r}")
            runs.append({"label": m["label"], "round": int(m["round"]), "windows": int(m["w"]),
                         "compile_s": float(m["compile"]), "run_s": float(m["run"]),
                         "best": m["best"], "hlo_s": _seconds(m["hlo"], m["hlo_u"]),
                         "ir_s": _seconds(m["ir"], m["ir_u"])})
    return {"card": card, "runs": runs}


def _best(text: str) -> str:
    """The best fitness as printed, or "–" where the summary line cut it short."""
    return f"{float(text):.6e}" if text else "–"


def _by_label(runs: list[dict]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for r in runs:
        out.setdefault(r["label"], []).append(r)
    return out


def _cell(values: list[float], digits: int = 2) -> str:
    med = statistics.median(values)
    if len(values) == 1:
        return f"{med:.{digits}f}"
    return f"{med:.{digits}f} [{min(values):.{digits}f}–{max(values):.{digits}f}]"


def section(calls: dict[str, dict], session: int = 25) -> str:
    parts = [f"## GPU: the CP-PSO program's compile, session {session} (`gpu_s25_compile.sh`)",
             "",
             f"Experiment A's program ({SETTING}) compiled and run in a fresh process per run; "
             "compile = lowering + XLA compile of the CP-PSO loop (what `run_pso` reports), run "
             "= the 200 iterations after it; HLO passes and IR emission are XLA's timers for the "
             "loop's module (the Triton kernel is built during IR emission). Median [min–max] "
             f"over the rounds. Labels and what each call ran: `gpu_h100_s{session}/README.md`. "
             "Made by `python benchmarks/record_gpu_compile.py --record`.", ""]
    for folder, call in calls.items():
        rows = []
        for label, runs in _by_label(call["runs"]).items():
            rows.append([label, runs[0]["windows"], len(runs),
                         _cell([r["compile_s"] for r in runs]),
                         _cell([r["run_s"] for r in runs], 3),
                         _cell([r["hlo_s"] for r in runs]), _cell([r["ir_s"] for r in runs]),
                         _best(runs[0]["best"])])
        parts += [f"`{os.path.basename(folder.rstrip('/'))}` ({call['card']}):", "",
                  common.md_table(["label", "windows", "rounds", "compile [s]", "run [s]",
                                   "HLO passes [s]", "IR emission [s]", "best fitness"], rows),
                  ""]
    return "\n".join(parts)


def records(call: dict, label: str, serial_label: str, source: str, extra_note: str = "",
            kernel_note: str = "") -> list[dict]:
    """results.json's records from one call: the windowed program (``label``) and the serial
    one (``serial_label``; none where empty), medians over the rounds; ``extra_note`` ends each
    record's note and ``kernel_note`` the windowed record's kernel field."""
    by = _by_label(call["runs"])
    out = []
    for lab, suffix in ((label, ""), (serial_label, "_pallas_stages")):
        if not lab:
            continue
        runs = by.get(lab)
        if not runs:
            raise SystemExit(f"no runs labelled {lab!r} in {source}")
        w = runs[0]["windows"]
        run_s = statistics.median(r["run_s"] for r in runs)
        compile_s = statistics.median(r["compile_s"] for r in runs)
        kernel = "pallas-stages" + (f", simulation.windows = {w}{kernel_note}" if w > 1 else "")
        device = f"gpu: {call['card']} (jax 0.11.2)"
        note = (f"median of {len(runs)} fresh processes ({source}); "
                f"compile {min(r['compile_s'] for r in runs):.2f}-"
                f"{max(r['compile_s'] for r in runs):.2f} s" + (f"; {extra_note}" if extra_note
                                                                 else ""))
        wall = common.record(f"expA_gpu_wall_s{suffix}", run_s, "s", peer="target 1 s (issue 5)",
                             peer_value=1.0, ratio=run_s, compile_s=compile_s, setting=SETTING,
                             kernel=kernel, note="run time after compilation, " + note)
        comp = common.record(f"gpu_pso_compile_s{suffix}", compile_s, "s", peer="target 10 s",
                             peer_value=10.0, ratio=compile_s / 10.0, setting=SETTING,
                             kernel=kernel, note="the whole CP-PSO program, " + note)
        for r in (wall, comp):
            r["device"] = device
        out += [wall, comp]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dirs", required=True, help="comma-separated call folders")
    p.add_argument("--records-from", default=None, help="the call folder the records come from")
    p.add_argument("--label", default="new")
    p.add_argument("--serial-label", default="new1")
    p.add_argument("--note", default="", help="appended to the records' notes")
    p.add_argument("--kernel-note", default="", help="appended to the windowed record's kernel")
    p.add_argument("--session", type=int, default=25, help="the section's session")
    p.add_argument("--record", action="store_true",
                   help="write RESULTS.md's section (and the records, with --records-from)")
    args = p.parse_args(argv)
    calls = {d: read_call(d) for d in args.dirs.split(",")}
    text = section(calls, args.session)
    print(text)
    if args.record:
        common.update_results_md(f"gpu_compile_s{args.session}", text)
        if args.records_from:
            src = args.records_from
            recs = records(calls.get(src) or read_call(src), args.label, args.serial_label, src,
                           args.note, args.kernel_note)
            common.update_results_json(recs)
            print(f"{len(recs)} records written")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
