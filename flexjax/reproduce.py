"""``flexjax reproduce``: experiments A, B (four cases) and C, and a REPORT.md beside the paper.

Full mode uses the paper's settings (200 iterations, swarm 64, 8 seeds on ``fast_a``); ``--quick``
uses small swarms, few iterations and 4 ms steps so that the whole report is made in minutes on a
laptop CPU. Either way every number in the report is measured in this run.
"""

from __future__ import annotations

import os
import time
from typing import Any

from flexjax.io import config as cfgmod
from flexjax.io.results import make_out_dir

#: What the paper reports (Cao et al. 2019, §IV), for the side-by-side tables.
PAPER = {
    "A": {"initial": 0.155, "quintic": 0.156, "cycloid": 0.186, "optimized": 0.0281},
    "B_initial_Vd": 8.725,
    "C_trigger_s": 6.1,
}

_QUICK = {
    "optimizer.swarm": 16,
    "optimizer.iterations": 20,
    "optimizer.chunk": 5,
    "simulation.dt": 0.004,
    "checkpoint.every": 20,
}


def _overrides(quick: bool, extra: dict | None = None) -> dict:
    o = dict(_QUICK) if quick else {}
    o.update(extra or {})
    return o


def _run_opt(name: str, out: str, quick: bool, seeds, progress: bool, extra=None) -> dict:
    from flexjax import experiments

    cfg = cfgmod.with_overrides(cfgmod.load_config(name), _overrides(quick, extra))
    t0 = time.perf_counter()
    r = experiments.run_optimize(cfg, out, seeds=seeds, progress=progress)
    r["_elapsed_s"] = time.perf_counter() - t0
    r["_dir"] = out
    return r


def _run_online(loop, name: str, out: str) -> dict:
    t0 = time.perf_counter()
    r = loop.run_online(cfgmod.load_config(name), out)
    r["_elapsed_s"] = time.perf_counter() - t0
    r["_dir"] = out
    return r


def run_reproduce(out_dir: str, quick: bool = False, progress: bool = True) -> str:
    """Runs every experiment into ``out_dir`` and writes ``out_dir/REPORT.md``; returns its path."""
    make_out_dir(out_dir)
    t_start = time.perf_counter()
    results: dict[str, Any] = {}
    seeds_a = [0, 1] if quick else list(range(8))
    results["fast_a"] = _run_opt("fast_a", os.path.join(out_dir, "A_fast"), quick, seeds_a,
                                 progress)
    paper_extra = {"optimizer.swarm": 8, "optimizer.iterations": 4} if quick else None
    results["paper_a"] = _run_opt("paper_a", os.path.join(out_dir, "A_paper"), quick,
                                  [0] if quick else [0, 1, 2], progress, paper_extra)
    for case in (1, 2, 3, 4):
        name = f"paper_b_case{case}"
        results[name] = _run_opt(name, os.path.join(out_dir, f"B_case{case}"), quick, [0],
                                 progress)
    try:
        from flexjax.online import loop
    except ImportError:  # the online experiment is optional in this build
        loop = None
    if loop is not None:
        results["paper_c"] = _run_online(loop, "paper_c", os.path.join(out_dir, "C_online"))
    # Beyond the paper (issue 6): the hybrid, the robust objective, a batch of tasks, and the
    # seven-joint online loop.
    beyond_quick = {"optimizer.swarm": 16, "optimizer.hybrid_pso_iterations": 5,
                    "optimizer.gradient_steps": 40}
    for name, iterations in (("hybrid_a", 10), ("robust_a", 10), ("batch_a", 30)):
        extra = dict(beyond_quick, **{"optimizer.iterations": iterations})
        results[name] = _run_opt(name, os.path.join(out_dir, f"X_{name}"), quick, [0], progress,
                                 extra if quick else None)
    if "robustness" in results["robust_a"]:
        results["robust_a"]["robustness"]["trajectories"]["fast_a optimum (nominal K)"] = (
            _nominal_over_stiffness(results["robust_a"], results["fast_a"]))
    if loop is not None:
        results["online_iiwa7"] = _run_online(loop, "online_iiwa7",
                                              os.path.join(out_dir, "X_online_iiwa7"))
    total = time.perf_counter() - t_start
    path = os.path.join(out_dir, "REPORT.md")
    with open(path + ".tmp", "w") as f:
        f.write(_report(results, quick, total, out_dir))
    os.replace(path + ".tmp", path)
    return path


def _nominal_over_stiffness(robust_result: dict, nominal_result: dict) -> dict:
    """``stiffness_report`` of the nominal optimum (fast_a's best increments) on the robust run's
    problem and stiffness grid, so the two are compared on the same samples."""
    import numpy as np

    from flexjax import experiments
    from flexjax.optim import robust

    cfg = cfgmod.parse_config(robust_result["config"])
    problem = experiments.make_problem(experiments.make_setup(cfg))
    x = np.deg2rad(np.asarray(nominal_result["waypoint_increments_deg"], dtype=np.float64))
    return robust.stiffness_report(problem, x, cfg.optimizer.robust_stiffness_rel)


def _g(x, unit="", digits=4):
    if x is None:
        return "n/a"
    return f"{x:.{digits}g}{unit}"


def _rel(path, out_dir):
    return os.path.relpath(path, out_dir)


def _fig(r, name, out_dir, caption):
    p = os.path.join(r["_dir"], name)
    return f"![{caption}]({_rel(p, out_dir)})\n" if os.path.exists(p) else ""


def _traj_table(r, paper=None) -> str:
    rows = ["| trajectory | E_vib [J] | V_d [J] | peak residual torque [Nm] | tip amplitude [mm] |"
            + (" paper V_d [J] |" if paper else ""),
            "|---|---|---|---|---|" + ("---|" if paper else "")]
    for k in ("initial", "quintic", "cycloid", "optimized"):
        m = r["trajectories"][k]
        if "note" in m:
            rows.append(f"| {k} | {m['note']} | | | |" + (" |" if paper else ""))
            continue
        line = (f"| {k} | {_g(m['residual_vibration_energy_J'])} | "
                f"{_g(m['residual_elastic_energy_J'])} | {_g(m['peak_residual_torque_Nm'])} | "
                f"{_g(m['tip_amplitude_mm'])} |")
        if paper:
            line += f" {paper.get(k, 'n/a')} |"
        rows.append(line)
    return "\n".join(rows) + "\n"


def _seed_lines(r) -> str:
    s = r.get("seed_summary")
    if not s:
        return ""
    q, v = s["vibration_energy_ratio"], s["elastic_energy_ratio"]
    if q["median"] is None or v["median"] is None:
        return f"Over {s['n_seeds']} seeds: no ratio, no seed's simulation succeeded.\n"
    failed = f" ({s['failed']} seed(s) failed to simulate)" if s.get("failed") else ""
    return (
        f"Over {s['n_seeds']} seeds: optimised / initial E_vib median {100 * q['median']:.3g}% "
        f"(range {100 * q['min']:.3g}–{100 * q['max']:.3g}%); V_d ratio median "
        f"{100 * v['median']:.3g}% (range {100 * v['min']:.3g}–{100 * v['max']:.3g}%); every "
        f"seed within the constraints: {s['all_constraints_satisfied']}{failed}.\n"
    )


def _paper_a_text(p) -> str:
    t = p["trajectories"]
    vi, vo = t["initial"]["residual_elastic_energy_J"], t["optimized"]["residual_elastic_energy_J"]
    ei, eo = t["initial"]["residual_vibration_energy_J"], t["optimized"][
        "residual_vibration_energy_J"]
    return (
        f"The paper reports V_d = 0.155 J for its initial trajectory and 0.0281 J (18%) after "
        f"CP-PSO. We measure V_d = {_g(vi)} J initially and {_g(vo)} J optimised "
        f"({_g(100 * vo / vi if vi else None)}%), and E_vib = {_g(ei)} J → {_g(eo)} J. Our "
        f"initial V_d is close to the paper's, but it is almost all static sag under gravity "
        f"(½δ*ᵀKδ* at the target): at T = 20 s the arm moves so slowly that the vibration left "
        f"at arrival is tiny, and V_d can only be lowered by ending the move swinging against the "
        f"sag, which is not vibration suppression. We therefore optimise E_vib; the 2-s move "
        f"(`fast_a`, above) is where the method matters.\n"
    )


def _report(results: dict, quick: bool, total: float, out_dir: str) -> str:
    from flexjax.io.results import versions

    v = versions()
    mode = ("quick (small swarms, few iterations, 4 ms steps: a smoke run of the whole pipeline; "
            "see the full run for the paper-scale numbers)" if quick else
            "full (the paper's settings: 200 iterations, swarm 64, c1 = c2 = 2.05, "
            "K_penalty = 100)")
    out = [
        "# flexjax reproduction report\n",
        f"Mode: {mode}. Total time {total:.0f} s on {v['device']}; jax {v['jax']}, mujoco "
        f"{v['mujoco']}, {v['date']}.\n",
        "Objective: the residual vibration energy E_vib (kinetic + elastic + gravitational energy "
        "at arrival above the static equilibrium at the target). The paper's V_d = ½δᵀKδ is "
        "reported beside it: it includes the static sag under gravity, which no trajectory "
        "removes, so on a realistic arm it barely changes.\n",
    ]
    a = results["fast_a"]
    out += [
        "## Experiment A (§IV.A): joint-space move, every waypoint increment within 2°\n",
        "### `fast_a`: the paper's move in T = 2 s\n",
        _traj_table(a),
        _seed_lines(a),
        f"Best seed: optimised E_vib = {_g(100 * a.get('vibration_energy_ratio', float('nan')))}% "
        f"of the initial trajectory's; constraints re-checked on output: "
        f"{a['constraints_satisfied']} (worst increment margin "
        f"{_g(a.get('worst_increment_margin_deg'))}°); {a['evaluations']} simulations in "
        f"{a['wall_time_s']:.1f} s (compile {a['compile_time_s']:.1f} s).\n",
        _fig(a, "fig_joint_angle.png", out_dir, "joint angles (Fig. 2)"),
        _fig(a, "fig_joint_velocity.png", out_dir, "joint velocities (Fig. 3)"),
        _fig(a, "fig_joint_acceleration.png", out_dir, "joint accelerations (Fig. 4)"),
        _fig(a, "fig_fitness.png", out_dir, "residual energy against iteration (Fig. 5)"),
        _fig(a, "fig_residual_torque.png", out_dir, "residual torque after arrival (Figs. 6-7)"),
        _shaped_lines(a),
    ]
    p = results["paper_a"]
    out += [
        "### `paper_a`: the paper's setting, T = 20 s\n",
        _traj_table(p, PAPER["A"]),
        _seed_lines(p),
        _paper_a_text(p),
    ]
    out.append("## Experiment B (§IV.B): the circle, four penalty cases\n")
    out.append(f"The paper reports V_d = {PAPER['B_initial_Vd']} J for its initial circle "
               "trajectory (its arm and timing are not given in full).\n")
    table = ["| case | constraints | initial E_vib [J] | optimised E_vib [J] | ratio | "
             "max endpoint error [mm] | max increment [°] | satisfied |\n|---|---|---|---|---|"
             "---|---|---|\n"]
    names = {1: "none", 2: "increments ≤ 2°", 3: "endpoint ≤ 10 mm", 4: "both"}
    for case in (1, 2, 3, 4):
        r = results[f"paper_b_case{case}"]
        t = r["trajectories"]
        import numpy as np

        inc = float(np.max(np.abs(np.asarray(r["waypoint_increments_deg"]))))
        table.append(
            f"| {case} | {names[case]} | {_g(t['initial']['residual_vibration_energy_J'])} | "
            f"{_g(t['optimized']['residual_vibration_energy_J'])} | "
            f"{_g(100 * r.get('vibration_energy_ratio', float('nan')), '%')} | "
            f"{_g(r.get('max_endpoint_error_mm'))} | {_g(inc)} | {r['constraints_satisfied']} |\n"
        )
    out.append("".join(table))
    for case in (1, 2, 3, 4):
        r = results[f"paper_b_case{case}"]
        out.append(_fig(r, "fig_tip_path.png", out_dir, f"case {case} tip path (Figs. 10-13)"))
    c = results.get("paper_c")
    if c is not None:
        out.append("## Experiment C (§IV.C): online vibration prediction and DKA\n")
        trig = ", ".join(f"{t:.3f}" for t in c.get("trigger_times_s", [])) or "none"
        out.append(f"Trigger times (DKA run): {trig} s; the paper predicts vibration at "
                   f"{PAPER['C_trigger_s']} s.\n\n")
        out.append(_online_table(c))
        for name, cap in (("online_trajectory.png", "initial trajectory (Fig. 14)"),
                          ("online_torque.png", "joint torque (Figs. 15, 18)"),
                          ("online_torque_error.png", "torque error and trigger (Figs. 16, 19)"),
                          ("online_modified.png", "initial and modified trajectory (Fig. 17)")):
            out.append(_fig(c, name, out_dir, cap))
    out += _beyond(results, out_dir)
    return "\n".join(x for x in out if x)


def _online_table(c) -> str:
    rows = ["| method | peak abs torque error after trigger [Nm] | RMS [Nm] | arrival error [°] | "
            "arrival time [s] |\n|---|---|---|---|---|\n"]
    pk = c.get("peak_abs_torque_error_after_trigger_Nm", {})
    rms = c.get("rms_torque_error_after_trigger_Nm", {})
    err, at = c.get("arrival_error_deg", {}), c.get("arrival_time_s", {})
    for k in ("unmodified", "dka", "zv", "zvd"):
        rows.append(f"| {k} | {_g(pk.get(k))} | {_g(rms.get(k))} | {_g(err.get(k))} | "
                    f"{_g(at.get(k))} |\n")
    return "".join(rows)


def _shaped_lines(r) -> str:
    sb = r.get("shaped_baselines")
    if not sb:
        return ""
    rows = [f"{k}: E_vib {_g(v['residual_vibration_energy_J'])} J, peak residual torque "
            f"{_g(v['peak_residual_torque_Nm'])} Nm" for k, v in sb.items() if isinstance(v, dict)]
    modes = ", ".join(f"{f:.3g}" for f in sb["mode_frequencies_hz"])
    return (f"Input-shaping baselines (modes at the target {modes} Hz; "
            f"the move shortened by the all-mode ZVD shaper's {sb['shaper_duration_s']:.3f} s and "
            f"shaped, so it arrives at T): " + "; ".join(rows) + ".\n")


def _beyond(results: dict, out_dir: str) -> list[str]:
    """The report's section on the modes beyond the paper (issue 6)."""
    out = ["## Beyond the paper\n"]
    h = results.get("hybrid_a")
    if h is not None:
        o = h["config"]["optimizer"]
        out += [
            "### Hybrid: CP-PSO, then projected Adam through the simulator (`hybrid_a`)\n",
            f"{o['hybrid_pso_iterations']} CP-PSO iterations (swarm {o['swarm']}), then "
            f"{o['gradient_steps']} Adam steps from the best particle; {h['evaluations']} "
            "simulation-equivalents (a gradient step counted at its measured cost).\n",
            _traj_table(h),
            f"Bounds satisfied: {h['constraints_satisfied']}. For the comparison with CP-PSO "
            "alone at equal simulation counts over 8 seeds see `benchmarks/bench_hybrid.py` "
            "(benchmarks/RESULTS.md).\n",
        ]
    r = results.get("robust_a")
    if r is not None and "robustness" in r:
        rb = r["robustness"]
        rows = ["| trajectory | E_vib at nominal K [J] | worst [J] | median [J] "
                "| worst K / K_nom − 1 |\n|---|---|---|---|---|\n"]
        for k, v in rb["trajectories"].items():
            worst_k = ", ".join(f"{x:+.2f}" for x in v["worst_stiffness_rel"])
            rows.append(f"| {k} | {_g(v['nominal_J'])} | {_g(v['worst_J'])} | "
                        f"{_g(v['median_J'])} | {worst_k} |\n")
        o = r["config"]["optimizer"]
        out += [
            "### Robust to stiffness error (`robust_a`)\n",
            f"Objective: the {o['robust_mode']} E_vib over {o['robust_samples']} stiffness samples "
            f"within ±{100 * o['robust_stiffness_rel']:.0f}% per joint; evaluated over "
            f"{rb['evaluation']} (not the optimised samples). `optimized` is the robust "
            "trajectory; `fast_a optimum (nominal K)` is experiment A's CP-PSO result above, on "
            "the same grid.\n",
            "".join(rows),
        ]
    b = results.get("batch_a")
    if b is not None and "tasks" in b:
        rows = ["| task | start [°] | target [°] | initial E_vib [J] | optimised E_vib [J] | "
                "ratio | constraints |\n|---|---|---|---|---|---|---|\n"]
        for t in b["tasks"]:
            fmt = lambda xs: ", ".join(f"{x:g}" for x in xs)  # noqa: E731
            ratio = t["vibration_energy_ratio"]
            rows.append(
                f"| {t['task']} | {fmt(t['start_deg'])} | {fmt(t['target_deg'])} | "
                f"{_g(t['initial']['residual_vibration_energy_J'])} | "
                f"{_g(t['optimized']['residual_vibration_energy_J'])} | "
                f"{_g(100 * ratio if ratio else None, '%')}"
                f" | {t['constraints_satisfied']} |\n")
        out += [
            "### A batch of tasks in one call (`batch_a`)\n",
            f"{b['n_tasks']} tasks, each with its own swarm, simulated in the same vmapped call: "
            f"{b['evaluations']} simulations in {b['wall_time_s']:.1f} s (compile "
            f"{b['compile_time_s']:.1f} s).\n",
            "".join(rows),
        ]
    c = results.get("online_iiwa7")
    if c is not None:
        trig = ", ".join(f"{t:.3f}" for t in c.get("trigger_times_s", [])) or "none"
        out += [
            "### Seven joints online (`online_iiwa7`)\n",
            f"iiwa7dof, all seven joints monitored ({c['monitor']['mode']} criterion), a "
            f"transmission error on joint 4 only; fired at {trig} s; DKA replanned every joint "
            f"(final status {', '.join(c['dka_final_status_per_joint'])}).\n",
            _online_table(c),
            _fig(c, "online_torque_error.png", out_dir, "torque error, seven joints"),
        ]
    return out
