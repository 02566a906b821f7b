"""``flexjax`` command line: simulate, optimize, online, reproduce, bench.

Bad input is reported as one line ``flexjax: error: <field>: <what is allowed>`` with exit
status 2 and no traceback; nothing that looks like a finished result is left behind.
"""

from __future__ import annotations

import argparse
import math
import os
import sys


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as one line (``flexjax optimize: error: ...``), exit status 2.

    argparse prints the whole usage block before the message; a one-line error names the
    command and points to its ``--help`` instead, like every other bad input here."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _parser() -> tuple[argparse.ArgumentParser, dict]:
    p = _Parser(
        prog="flexjax",
        description="Vibration suppression of elastic-joint robot arms (Cao et al. 2019), in JAX.",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    from flexjax.bench import SCRIPTS as bench_names

    def common(sp, default_config):
        sp.add_argument(
            "config", nargs="?", default=None,
            help=f"TOML config file or built-in name (default: {default_config})",
        )
        sp.add_argument("--config", dest="config_option", default=None, metavar="CONFIG",
                        help="the same as the positional CONFIG")
        sp.add_argument("--out", default=None, help="output directory (default: runs/<name>)")
        sp.add_argument(
            "--set", action="append", default=[], metavar="KEY=VALUE",
            help="override a config value, e.g. --set optimizer.iterations=50",
        )
        sp.add_argument("--quiet", action="store_true", help="no progress display")
        sp.add_argument("--no-figures", action="store_true", help="skip the PNG figures")

    s = sub.add_parser("simulate", help="simulate one trajectory of a config")
    common(s, "fast_a")
    s.add_argument("--trajectory", default="initial", choices=["initial", "quintic", "cycloid"])

    o = sub.add_parser("optimize", help="CP-PSO trajectory optimisation (experiments A, B)")
    common(o, "fast_a")
    o.add_argument("--seed", type=int, default=None, help="PRNG seed (overrides the config)")
    o.add_argument("--seeds", default=None, metavar="LIST",
                   help="several seeds in one batched run, e.g. 0-7 or 0,3,5 (median and range)")
    o.add_argument("--resume", action="store_true", help="continue from the last checkpoint")

    n = sub.add_parser("online", help="closed-loop vibration prediction and DKA (experiment C)")
    common(n, "paper_c")

    r = sub.add_parser("reproduce", help="run experiments A, B and C and write REPORT.md")
    r.add_argument("--quick", action="store_true", help="small swarms, coarse steps (minutes)")
    r.add_argument("--out", default="runs/reproduce", help="output directory")
    r.add_argument("--quiet", action="store_true")

    b = sub.add_parser("bench", help="run the benchmark scripts of benchmarks/")
    b.add_argument("--quick", action="store_true", help="smaller smoke-test variants")
    b.add_argument("--out", default=None,
                   help="a directory for one JSON per script (default: record into the "
                        "checkout's benchmarks/results.json and RESULTS.md)")
    b.add_argument("--only", help=f"comma-separated: {', '.join(bench_names)} (default: the "
                                  "CPU set, or the GPU set on a GPU)")
    return p, sub.choices


def _parse(argv):
    """The parsed arguments; an unknown option is reported by its command's parser."""
    parser, commands = _parser()
    args, unknown = parser.parse_known_args(argv)
    command = commands[args.command]
    if unknown:
        command.error(f"unrecognized arguments: {' '.join(unknown)}")
    option = getattr(args, "config_option", None)
    if option is not None:
        if args.config is not None and args.config != option:
            command.error(f"config given twice ({args.config!r} and --config {option!r})")
        args.config = option
    return args


def _load(args, default_name):
    from flexjax.io import config as cfgmod

    cfg = cfgmod.load_config(args.config if args.config is not None else default_name)
    if args.set:
        cfg = cfgmod.with_overrides(cfg, cfgmod.parse_overrides(args.set))
    name = args.config if args.config is not None else default_name
    name = os.path.splitext(os.path.basename(name))[0]
    return cfg, name


def _enable_x64():
    import jax

    # float64 is available to every config; a float32 config casts its arrays explicitly.
    jax.config.update("jax_enable_x64", True)
    # Compiled simulations are cached on disk, so a second run of the same shapes starts in
    # seconds rather than re-compiling (FLEXJAX_CACHE_DIR= empty disables it).
    cache = os.environ.get("FLEXJAX_CACHE_DIR",
                           os.path.join(os.path.expanduser("~"), ".cache", "flexjax", "jax"))
    if cache:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def main(argv: list[str] | None = None) -> int:
    from flexjax.errors import ConfigError

    args = _parse(argv)
    try:
        return _dispatch(args)
    except ConfigError as err:
        print(f"flexjax: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("flexjax: interrupted (outputs not published; --resume continues an optimize)",
              file=sys.stderr)
        return 130


def _dispatch(args) -> int:
    from flexjax.errors import ConfigError

    cmd = args.command
    if cmd == "simulate":
        cfg, name = _load(args, "fast_a")
        _enable_x64()
        from flexjax import experiments

        out = args.out or os.path.join("runs", f"simulate-{name}-{args.trajectory}")
        r = experiments.run_simulate(cfg, args.trajectory, out, figures=not args.no_figures)
        _summary_simulate(r, out)
        return 0 if r.get("ok", True) else 1
    if cmd == "optimize":
        cfg, name = _load(args, "fast_a")
        from flexjax.io.config import MAX_SEED

        if args.seed is not None and not 0 <= args.seed <= MAX_SEED:
            raise ConfigError("--seed", f"must be an integer from 0 to {MAX_SEED}")
        if args.seed is not None and args.seeds is not None:
            raise ConfigError("--seed", "give --seed or --seeds, not both")
        _enable_x64()
        from flexjax import experiments

        out = args.out or os.path.join("runs", f"optimize-{name}")
        seeds = _parse_seeds(args.seeds) if args.seeds is not None else None
        r = experiments.run_optimize(cfg, out, seed=args.seed, resume=args.resume,
                                     progress=not args.quiet, figures=not args.no_figures,
                                     seeds=seeds)
        if "tasks" in r:
            for t in r["tasks"]:
                e0 = _fmt(t["initial"]["residual_vibration_energy_J"])
                print(f"task {t['task']:3d}: E_vib {e0}"
                      f" -> {_fmt(t['optimized']['residual_vibration_energy_J'])} J, constraints "
                      f"satisfied: {t['constraints_satisfied']}")
            print(f"flexjax: {r['n_tasks']} tasks in one batch, {r['evaluations']} simulations in "
                  f"{r['wall_time_s']:.1f} s -> {out}/result.json")
            return 0 if all(t["optimized"]["ok"] for t in r["tasks"]) else 1
        _summary_optimize(r, out)
        return 0 if r["trajectories"]["optimized"]["ok"] else 1
    if cmd == "online":
        cfg, name = _load(args, "paper_c")
        _enable_x64()
        from flexjax.online import loop

        out = args.out or os.path.join("runs", f"online-{name}")
        r = loop.run_online(cfg, out, figures=not args.no_figures)
        print(f"flexjax: online run written to {out}/result.json "
              f"(triggers at {', '.join(f'{t:.3f}' for t in r['trigger_times_s']) or 'none'} s)")
        if not r.get("ok", True):
            print(f"flexjax: warning: {r.get('error') or 'the online run failed'}",
                  file=sys.stderr)
            return 1
        return 0
    if cmd == "reproduce":
        _enable_x64()
        from flexjax import reproduce

        path = reproduce.run_reproduce(args.out, quick=args.quick, progress=not args.quiet)
        print(f"flexjax: report written to {path}")
        return 0
    if cmd == "bench":
        _enable_x64()
        from flexjax import bench

        return bench.run_bench(args.out, quick=args.quick, only=args.only)
    raise ConfigError("command", f"unknown command {cmd!r}")


#: The most swarms one ``--seeds`` run may batch.
MAX_SEEDS = 4096


def _parse_seeds(text: str) -> list[int]:
    from flexjax.errors import ConfigError
    from flexjax.io.config import MAX_SEED

    too_many = ConfigError("--seeds", f"at most {MAX_SEEDS} seeds in one run")
    parts = text.split(",")
    try:  # each part as (lo, hi), a single seed as (s, s)
        ranges = [tuple(int(x) for x in part.split("-", 1)) if "-" in part else (int(part),) * 2
                  for part in parts]
    except ValueError:
        raise ConfigError("--seeds", f"expected e.g. 0-7 or 0,3,5, got {text!r}") from None
    seeds: list[int] = []
    for part, (lo, hi) in zip(parts, ranges):
        if hi < lo:
            raise ConfigError("--seeds", f"the range {part!r} runs backwards")
        if hi - lo + 1 > MAX_SEEDS:
            raise too_many
        seeds.extend(range(lo, hi + 1))
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise ConfigError("--seeds", "needs distinct integers >= 0")
    if max(seeds) > MAX_SEED:
        raise ConfigError("--seeds", f"seeds go up to {MAX_SEED}, got {max(seeds)}")
    if len(seeds) > MAX_SEEDS:
        raise too_many
    return seeds


def _fmt(x, unit=""):
    return "n/a" if x is None else f"{x:.4g}{unit}"


def _summary_simulate(r, out):
    if not r.get("ok", True):
        print(f"flexjax: {r['trajectory']} trajectory: no metrics, the simulation failed "
              f"-> {out}/result.json")
        print(f"flexjax: warning: {r.get('error')}", file=sys.stderr)
        return
    print(
        f"flexjax: {r['trajectory']} trajectory: "
        f"V_d = {_fmt(r['residual_elastic_energy_J'], ' J')}, "
        f"E_vib = {_fmt(r['residual_vibration_energy_J'], ' J')}, "
        f"peak residual torque = {_fmt(r['peak_residual_torque_Nm'], ' Nm')}, "
        f"tip amplitude = {_fmt(r['tip_amplitude_mm'], ' mm')} -> {out}/result.json"
    )


def _metrics_row(label: str, m: dict) -> str:
    """One row of the optimize table; a failed simulation gets its message, not its numbers."""
    if m.get("ok") is False:
        return f"{label:<12} {m.get('error') or 'simulation failed'}"
    return (f"{label:<12} {_fmt(m['residual_vibration_energy_J']):>12} "
            f"{_fmt(m['residual_elastic_energy_J']):>12} "
            f"{_fmt(m['peak_residual_torque_Nm']):>12} {_fmt(m['tip_amplitude_mm']):>10}")


def _summary_optimize(r, out):
    t = r["trajectories"]
    lines = [f"{'trajectory':<12} {'E_vib [J]':>12} {'V_d [J]':>12} {'torque [Nm]':>12} "
             f"{'tip [mm]':>10}"]
    for k in ("initial", "quintic", "cycloid", "optimized"):
        m = t[k]
        if "note" in m:
            lines.append(f"{k:<12} {m['note']}")
            continue
        lines.append(_metrics_row(k, m))
    shaped_rows = 0
    for k, m in r.get("shaped_baselines", {}).items():
        if isinstance(m, dict) and "residual_vibration_energy_J" in m:
            label = k.replace("ZVD all modes, ", "ZVD ").replace(", on time", "")  # ZVD spline
            shaped_rows += 1
            lines.append(_metrics_row(label, m))
    if "shaped_baselines" in r:
        delay = r["shaped_baselines"]["shaper_duration_s"]
        if shaped_rows:
            lines.append(f"(ZVD: the spline or the cycloid, shortened by the shaper's "
                         f"{delay:.3f} s and shaped for all modes at the target, arriving at T; "
                         "not bound by the increment limits)")
        elif delay is None or not math.isfinite(delay):
            lines.append("(ZVD: none: a mode at the target does not oscillate, K is below "
                         "gravity's curvature)")
        else:
            lines.append(f"(ZVD: none: the all-mode shaper's {delay:.3f} s outlasts the move)")
    print("\n".join(lines))
    if "robustness" in r:
        rb = r["robustness"]
        print(f"flexjax: E_vib over stiffness ±{100 * rb['stiffness_rel']:.0f}% (worst / nominal): "
              + "; ".join(f"{k} {_fmt(v['worst_J'])} / {_fmt(v['nominal_J'])} J"
                          for k, v in rb["trajectories"].items()))
    if "seed_summary" in r:
        s = r["seed_summary"]
        q = s["vibration_energy_ratio"]
        failed = f" ({s['failed']} seed(s) failed to simulate)" if s.get("failed") else ""
        ratios = ("no ratio: no seed's simulation succeeded" if q["median"] is None else
                  f"median {100 * q['median']:.3g}%, range {100 * q['min']:.3g}-"
                  f"{100 * q['max']:.3g}%")
        print(f"flexjax: over {s['n_seeds']} seeds, optimised/initial E_vib: {ratios}{failed}; "
              f"all constraints satisfied: {s['all_constraints_satisfied']}")
    if r.get("resume_warning"):
        print(f"flexjax: warning: {r['resume_warning']}", file=sys.stderr)
    sc = r.get("step_check")
    if sc and sc["ok"] is False:
        print(f"flexjax: warning: halving simulation.dt changes V_d or E_vib by "
              f"{100 * sc['max_rel_change']:.2g}% (more than "
              f"{100 * sc['tolerance_rel']:.2g}%): the step {1e3 * sc['dt_s']:g} ms does not "
              "resolve these energies; use a smaller simulation.dt (result.json: step_check)",
              file=sys.stderr)
    jr = r.get("joint_range")
    if jr and not jr["satisfied"]:
        print(f"flexjax: warning: the optimised trajectory leaves {jr['joint']}'s range in the "
              f"model file by {-jr['worst_margin_deg']:.3g} deg (result.json: joint_range)",
              file=sys.stderr)
    failed = [k for k, m in t.items() if m.get("ok") is False]
    if failed:
        print(f"flexjax: warning: numerical failure in the simulation of {', '.join(failed)} "
              "(see above and result.json)", file=sys.stderr)
    if t["optimized"].get("ok") is False:
        print(f"flexjax: no optimum to report: the optimised trajectory's simulation failed; "
              f"{r['evaluations']} simulations in {r['wall_time_s']:.1f} s -> {out}/result.json")
        return
    ratio = r.get("vibration_energy_ratio")
    print(
        f"flexjax: optimised E_vib = {_fmt(100 * ratio if ratio is not None else None, '%')} of "
        f"the initial trajectory's; constraints satisfied: {r['constraints_satisfied']}; "
        f"{r['evaluations']} simulations in {r['wall_time_s']:.1f} s "
        + (f"(compile {r['compile_time_s']:.1f} s)" if r.get("compile_time_s") is not None
           else "(compile included)") + f" -> {out}/result.json"
    )


if __name__ == "__main__":
    sys.exit(main())
