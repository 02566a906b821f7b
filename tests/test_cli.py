"""Command line: bad input gives one line naming the field, exit status 2, nothing left behind;
simulate writes its three files; an optimize killed with SIGKILL resumes to the same result."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from flexjax.cli import main
from flexjax.io.results import read_trajectory_csv
from flexjax.robot import builtin_path

QUICK = "quick_a"


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


BASE = """
[robot]
model = "lbr4"
[task]
start_deg = [-48.2, -20.4, 42.8, 66.9]
target_deg = [-40.7, -33.1, 70.1, 62.5]
duration_s = 2.0
waypoints = 4
[simulation]
dt = 0.004
"""

BAD = {
    "unknown robot": (BASE.replace('model = "lbr4"', 'model = "lbr5"'), "robot.model"),
    "missing file": (BASE.replace('model = "lbr4"', 'model = "/nonexistent/arm.xml"'),
                     "robot.model"),
    "negative stiffness": (BASE.replace('model = "lbr4"',
                                        'model = "lbr4"\nstiffness = [1e4, -1e4, 5e3, 5e3]'),
                           "robot.stiffness"),
    "wrong-length stiffness": (BASE.replace('model = "lbr4"',
                                            'model = "lbr4"\nstiffness = [1e4, 1e4, 5e3]'),
                               "robot.stiffness"),
    "T <= 0": (BASE.replace("duration_s = 2.0", "duration_s = 0.0"), "task.duration_s"),
    "wrong number of angles": (BASE.replace("[-48.2, -20.4, 42.8, 66.9]", "[-48.2, -20.4]"),
                               "task.start_deg"),
    "waypoints < 1": (BASE.replace("waypoints = 4", "waypoints = 0"), "task.waypoints"),
    "unknown key": (BASE + "colour = 3\n", "simulation.colour"),
    "bound <= 0": (BASE + "[constraints]\nmax_increment_deg = 0.0\n",
                   "constraints.max_increment_deg"),
    "swarm 0": (BASE + "[optimizer]\nswarm = 0\n", "optimizer.swarm"),
    "iterations < 1": (BASE + "[optimizer]\niterations = 0\n", "optimizer.iterations"),
    "a simulation of too many steps": (BASE.replace("dt = 0.004", "dt = 1e-9"), "simulation.dt"),
    "a settle window of too many steps": (BASE + "settle_s = 1e9\n", "simulation.settle_s"),
    "excitation of a missing joint": (BASE + "[plant]\nexcitation_joints = [5]\n",
                                      "plant.excitation_joints"),
    "a joint excited twice": (BASE + "[plant]\nexcitation_joints = [2, 2]\n",
                              "plant.excitation_joints"),
    "constraint on a missing joint": (
        BASE + "[constraints]\nmax_increment_deg = 2.0\njoints = [5]\n", "constraints.joints"),
    "constraint on a joint a model file lacks": (
        BASE.replace('model = "lbr4"',
                     f'model = "{builtin_path("lbr4")}"\nstiffness = [1e4, 1e4, 5e3, 5e3]')
        + '[constraints]\nmax_increment_deg = 2.0\njoints = ["zzz"]\n', "constraints.joints"),
    "a joint constrained twice, by name and by index, on a model file": (
        BASE.replace('model = "lbr4"',
                     f'model = "{builtin_path("lbr4")}"\nstiffness = [1e4, 1e4, 5e3, 5e3]')
        + '[constraints]\nmax_increment_deg = 2.0\njoints = ["joint1", 1]\n',
        "constraints.joints"),
    "too many waypoints": (BASE.replace("waypoints = 4", "waypoints = 100000"), "task.waypoints"),
    "a batch task of another duration": (
        BASE + "[[batch.tasks]]\nstart_deg = [0, 0, 0, 0]\ntarget_deg = [1, 1, 1, 1]\n"
        "duration_s = 3.0\n", "batch.tasks[0].duration_s"),
    "unreachable circle": (
        BASE.replace("start_deg = [-48.2, -20.4, 42.8, 66.9]\n", "")
        .replace("target_deg = [-40.7, -33.1, 70.1, 62.5]\n", "")
        .replace("waypoints = 4\n", "waypoints = 11\n")
        + "[task.circle]\ncenter_m = [2.5, 0.0]\nradius_m = 0.2\nheight_m = 0.4\n"
        "control_points = 12\n",
        "task.circle",
    ),
    "a circle out of the plane of the joints kept": (  # was a traceback (IK posture length)
        BASE.replace('model = "lbr4"', 'model = "lbr4"\njoints = ["joint2", "joint4"]')
        .replace("start_deg = [-48.2, -20.4, 42.8, 66.9]\n", "")
        .replace("target_deg = [-40.7, -33.1, 70.1, 62.5]\n", "")
        .replace("waypoints = 4\n", "")
        + "[task.circle]\ncenter_m = [0.7, 0.0]\nradius_m = 0.2\nheight_m = 0.36\n",
        "task.circle",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
@pytest.mark.parametrize("command", ["simulate", "optimize"])
def test_bad_input_one_line_exit_2_nothing_left(case, command, tmp_path, capsys):
    text, field = BAD[case]
    cfg = _write(tmp_path, "bad.toml", text)
    out = tmp_path / "out"
    code = main([command, cfg, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1, err
    assert err[0].startswith(f"flexjax: error: {field}"), err[0]
    assert not out.exists()


@pytest.mark.parametrize("command", ["simulate", "optimize", "online"])
def test_out_that_is_a_file_is_one_line_exit_2(command, tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("kept")
    for out in (a_file, a_file / "below"):
        code = main([command, QUICK if command != "online" else "paper_c", "--out", str(out),
                     "--quiet", "--no-figures"])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and err[0].startswith("flexjax: error: --out: "), err
    assert a_file.read_text() == "kept"


def test_reproduce_out_that_is_a_file_is_one_line_exit_2(tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("kept")
    for out in (a_file, a_file / "below"):
        assert main(["reproduce", "--quick", "--out", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("flexjax: error: --out: "), err
    assert a_file.read_text() == "kept"


def test_a_swarm_beyond_the_devices_memory_is_one_line_exit_2(tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["optimize", QUICK, "--out", str(out), "--quiet", "--no-figures",
                 "--set", "optimizer.swarm=1000000000",  # ~1 TiB of swarm state
                 "--set", "optimizer.iterations=1"])  # (1 + 1) × swarm within int32
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith("flexjax: error: optimizer.swarm: 1000000000 particles"), err[0]
    assert "GiB for the swarm state alone" in err[0] and not out.exists()


def test_numerical_failure_is_a_message_not_a_number(tmp_path, capsys):
    """K far below gravity's curvature: every simulation diverges; the table gives the message
    where the numbers would be, a warning goes to stderr, no optimum is claimed, exit 1."""
    out = tmp_path / "out"
    code = main(["optimize", QUICK, "--out", str(out), "--quiet", "--no-figures",
                 "--set", "optimizer.iterations=1",
                 "--set", "robot.stiffness=[1e-9,1e-9,1e-9,1e-9]"])
    captured = capsys.readouterr()
    assert code == 1
    rows = {line.split()[0]: line for line in captured.out.splitlines()[1:5]}
    for name in ("initial", "quintic", "cycloid", "optimized"):
        assert "numerical failure" in rows[name] and "e+" not in rows[name], rows[name]
    assert "ZVD: none: a mode at the target does not oscillate" in captured.out
    assert "optimised E_vib" not in captured.out and "no optimum to report" in captured.out
    assert captured.err.strip().splitlines() == [
        "flexjax: warning: numerical failure in the simulation of initial, quintic, cycloid, "
        "optimized (see above and result.json)"]
    result = json.loads((out / "result.json").read_text())
    assert result["trajectories"]["optimized"]["ok"] is False
    assert result["shaped_baselines"]["shaper_duration_s"] is None


def test_online_run_that_fails_says_so_and_exits_1(tmp_path, capsys):
    out = tmp_path / "out"
    code = main(["online", "paper_c", "--out", str(out), "--no-figures",
                 "--set", "online.sample_rate_hz=5", "--set", "online.tau_limit_Nm=1e6"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and err[0].startswith("flexjax: warning: "), err
    assert "never fired" in err[0]
    assert json.loads((out / "result.json").read_text())["ok"] is False


def test_bench_unknown_name_one_line_exit_2(tmp_path, capsys):
    out = tmp_path / "bench"
    code = main(["bench", "--only", "simulate,nope", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("flexjax: error: only"), err
    assert "nope" in err[0] and not out.exists()


@pytest.mark.parametrize("argv, command, words", [
    (["optimize", "quick_a", "--bogus", "1"], "flexjax optimize", "--bogus 1"),
    (["simulate", "--trajectory", "foo"], "flexjax simulate", "'foo'"),
    (["optimize", "fast_a", "--config", "quick_a"], "flexjax optimize", "config given twice"),
    ([], "flexjax", "COMMAND"),
])
def test_command_line_errors_are_one_line_naming_the_command(argv, command, words, tmp_path,
                                                             capsys):
    with pytest.raises(SystemExit) as stop:
        main(argv + ["--out", str(tmp_path / "out")] if argv else argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and len(err) == 1, err
    assert err[0].startswith(f"{command}: error: ") and words in err[0], err[0]
    assert err[0].endswith(f"(see {command} --help)")
    assert not (tmp_path / "out").exists()


def test_config_option_is_the_positional_config():
    from flexjax.cli import _parse

    assert _parse(["optimize", "--config", "quick_a"]).config == "quick_a"
    assert _parse(["optimize", "quick_a", "--config", "quick_a"]).config == "quick_a"
    assert _parse(["simulate", "quick_a"]).config == "quick_a"
    assert _parse(["online"]).config is None


def test_bench_plan_picks_the_set_for_the_device():
    from flexjax import bench

    assert bench.plan(None, "cpu") == list(bench.CPU_SET)
    assert bench.plan(None, "gpu") == ["gpu", "gpu_peers"]
    assert bench.plan("online, pso", "gpu") == ["online", "pso"]
    for name in bench.SCRIPTS:  # every script named exists in the checkout
        assert (bench.benchmarks_dir() / bench.SCRIPTS[name][0].split()[0]).is_file()


def test_bench_records_into_the_checkout_from_any_directory(tmp_path, monkeypatch, capsys):
    from flexjax import bench

    calls = []
    monkeypatch.setattr(bench.subprocess, "call", lambda cmd, env: calls.append(cmd) or 0)
    monkeypatch.chdir(tmp_path)  # not the checkout: no ./benchmarks here
    assert bench.run_bench(None, only="online") == 0
    assert calls[0][-2:] == ["--json", str(bench.benchmarks_dir() / "online_cpu.json")]
    assert "--no-record" not in calls[0] and not (tmp_path / "benchmarks").exists()
    assert bench.run_bench(str(tmp_path / "elsewhere"), only="online") == 0
    assert calls[1][-3:] == ["--json", str(tmp_path / "elsewhere" / "online.json"),
                             "--no-record"]
    capsys.readouterr()


def test_bad_input_from_a_real_process(tmp_path):
    """The same from a real process (`python -m flexjax`): exit 2, one stderr line, no
    traceback."""
    cfg = _write(tmp_path, "bad.toml", BAD["unknown robot"][0])
    out = tmp_path / "out"
    p = subprocess.run(
        [sys.executable, "-m", "flexjax", "simulate", cfg, "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )
    lines = [line for line in p.stderr.splitlines() if "warp" not in line.lower()]
    assert p.returncode == 2
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert "robot.model" in lines[0]
    assert not out.exists()


def test_simulate_writes_result_csv_and_replayable_model(tmp_path, capsys):
    import mujoco

    out = tmp_path / "sim"
    assert main(["simulate", QUICK, "--out", str(out), "--no-figures"]) == 0
    r = json.loads((out / "result.json").read_text())
    for key in ("residual_elastic_energy_J", "residual_vibration_energy_J",
                "peak_residual_torque_Nm", "tip_amplitude_mm", "dt_s", "newton_residual",
                "versions", "config"):
        assert key in r
    assert r["residual_vibration_energy_J"] > 0 and r["ok"]
    t, pos, vel, acc = read_trajectory_csv(str(out / "trajectory.csv"))
    assert pos.shape[1] == 4 and np.allclose(np.diff(t), r["dt_s"])
    assert np.allclose(pos[0], np.deg2rad([-48.2, -20.4, 42.8, 66.9]))
    m = mujoco.MjModel.from_xml_path(str(out / "model.xml"))
    assert m.nu == 4 and np.allclose(m.actuator_gainprm[:, 0], [1e4, 1e4, 5e3, 5e3])
    assert not (out / ".partial").exists()


def _run_optimize(out, extra=(), wait=True):
    cmd = [sys.executable, "-m", "flexjax.cli", "optimize", QUICK, "--out", str(out), "--quiet",
           "--no-figures", "--set", "optimizer.iterations=40", "--set", "optimizer.chunk=2",
           "--set", "checkpoint.every=2", *extra]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if wait:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)


def test_sigkill_then_resume_equals_uninterrupted(tmp_path):
    full = tmp_path / "full"
    p = _run_optimize(full)
    assert p.returncode == 0, p.stderr
    reference = json.loads((full / "result.json").read_text())
    assert reference["kernel"] == "llvm"  # "auto" on a CPU: the compiled lane program

    killed = tmp_path / "killed"
    proc = _run_optimize(killed, wait=False)
    ck = killed / "checkpoints"
    deadline = time.time() + 300
    while time.time() < deadline:
        steps = [d for d in os.listdir(ck)] if ck.exists() else []
        if any(s.isdigit() and int(s) >= 4 for s in steps):
            break
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (killed / "result.json").exists(), "the run finished before it could be killed"

    p = _run_optimize(killed, extra=("--resume",))
    assert p.returncode == 0, p.stderr
    resumed = json.loads((killed / "result.json").read_text())
    assert 0 < resumed["resumed_from_iteration"] < 40
    assert resumed["fitness_history"] == reference["fitness_history"]
    assert resumed["waypoint_increments_deg"] == reference["waypoint_increments_deg"]
    assert resumed["trajectories"] == reference["trajectories"]
    # The on-time ZVD baselines are reported beside the result and arrive at T.
    shaped = reference["shaped_baselines"]
    initial = reference["trajectories"]["initial"]["residual_vibration_energy_J"]
    for name in ("ZVD all modes, spline, on time", "ZVD all modes, cycloid, on time"):
        assert shaped[name]["ok"] and shaped[name]["arrival_time_s"] == pytest.approx(
            reference["config"]["task"]["duration_s"])
        assert shaped[name]["residual_vibration_energy_J"] < 1e-2 * initial
    assert len(shaped["mode_frequencies_hz"]) == 4 and resumed["shaped_baselines"] == shaped


def test_resume_with_another_config_is_one_line_naming_the_value(tmp_path, capsys):
    """A checkpoint resumed under a config that changes the swarm or its fitness would not end
    where the uninterrupted run ends (or would not fit at all): refused, naming the value."""
    from flexjax.io.checkpoint import Checkpointer

    out = tmp_path / "run"
    base = ["optimize", QUICK, "--out", str(out), "--quiet", "--no-figures",
            "--set", "optimizer.iterations=2"]
    assert main(base) == 0
    published = (out / "result.json").read_text()
    capsys.readouterr()
    for override, words in (("task.waypoints=6", "task.waypoints = 4, this run has 6"),
                            ("optimizer.swarm=4", "optimizer.swarm = 8, this run has 4")):
        assert main(base + ["--resume", "--set", override]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("flexjax: error: --resume: "), err
        assert words in err[0], err[0]
        assert (out / "result.json").read_text() == published
    # A checkpoint without the config it was written with (an earlier version): the shapes
    # still decide, in one line.
    with Checkpointer(out / "checkpoints") as checkpointer:
        step = checkpointer.latest_step()
        meta = checkpointer.read_metadata(step)
    assert meta["run"]["task.waypoints"] == 4
    del meta["run"]
    (out / "checkpoints" / str(step) / "metadata" / "metadata").write_text(json.dumps(meta))
    assert main(base + ["--resume", "--set", "task.waypoints=6"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the checkpoint does not fit this run" in err[0], err
    assert main(base + ["--resume", "--set", "optimizer.iterations=3"]) == 0  # may run longer


def test_resume_on_another_device_warns_in_one_line(tmp_path, capsys):
    """A run resumed where its fitness is computed differently (another kernel, card or JAX) goes
    on, but need not end where the uninterrupted run ends: one warning line, kept in result.json;
    resumed where it was written, no warning."""
    from flexjax.io.checkpoint import Checkpointer

    out = tmp_path / "run"
    base = ["optimize", QUICK, "--out", str(out), "--quiet", "--no-figures",
            "--set", "optimizer.iterations=2"]
    assert main(base) == 0
    assert main(base + ["--resume", "--set", "optimizer.iterations=3"]) == 0
    assert "warning" not in capsys.readouterr().err
    assert "resume_warning" not in json.loads((out / "result.json").read_text())
    with Checkpointer(out / "checkpoints") as checkpointer:
        step = checkpointer.latest_step()
        meta = checkpointer.read_metadata(step)
    kernel = meta["ran_on"]["kernel"]
    meta["ran_on"].update(kernel="pallas", device="NVIDIA H100 80GB HBM3")
    (out / "checkpoints" / str(step) / "metadata" / "metadata").write_text(json.dumps(meta))
    assert main(base + ["--resume", "--set", "optimizer.iterations=4"]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(err) == 1 and err[0].startswith("flexjax: warning: resumed with kernel pallas -> "
                                               f"{kernel}, device NVIDIA H100 80GB HBM3 -> "), err
    result = json.loads((out / "result.json").read_text())
    assert result["resume_warning"] == err[0].removeprefix("flexjax: warning: ")
    assert result["resumed_from_iteration"] == 3 and result["iterations"] == 4


@pytest.mark.parametrize("args, words", [
    (["--seed", "3", "--seeds", "0-1"], "--seed: give --seed or --seeds, not both"),
    (["--seed", str(2**32)], "--seed: must be an integer from 0 to 4294967295"),
    (["--seeds", "0-100000000"], "--seeds: at most 4096 seeds in one run"),
    (["--seeds", f"0,{2**32}"], "--seeds: seeds go up to 4294967295, got 4294967296"),
    (["--seeds", "0,7-3"], "--seeds: the range '7-3' runs backwards"),  # was dropped silently
])
def test_seed_options_out_of_range_are_one_line(tmp_path, capsys, args, words):
    """A seed past 2**32 - 1 would alias another (JAX keeps 32 bits), a huge --seeds range
    used to hang building keys: one line each, nothing written."""
    out = tmp_path / "out"
    assert main(["optimize", QUICK, "--out", str(out), "--quiet", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0] == f"flexjax: error: {words}", err
    assert not out.exists()


@pytest.mark.parametrize("args, field", [
    (["--resume"], "--resume"),
    (["--seeds", "0-1"], "--seeds"),
    (["--set", 'optimizer.method="hybrid"'], "optimizer.method"),
    (["--set", "optimizer.robust_stiffness_rel=0.2", "--set", "optimizer.robust_samples=5"],
     "optimizer.robust_stiffness_rel"),
])
def test_batch_refuses_what_it_does_not_do(tmp_path, capsys, args, field):
    """A batch of tasks runs plain CP-PSO, one swarm per task, without checkpoints; each of
    these options was once silently ignored."""
    out = tmp_path / "out"
    assert main(["optimize", "batch_a", "--out", str(out), "--quiet", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"flexjax: error: {field}: a batch of tasks"), err
    assert not out.exists()


def test_seeds_summary_counts_failed_seeds_and_claims_no_ratio_without_numbers(tmp_path, capsys):
    """--seeds reports each seed; a seed whose simulation failed has null energies and ratios
    (once the diverged numbers, or NaN medians) and the summary says how many failed."""
    out = tmp_path / "ok"
    assert main(["optimize", QUICK, "--out", str(out), "--quiet", "--no-figures",
                 "--seeds", "0-1", "--set", "optimizer.iterations=2"]) == 0
    result = json.loads((out / "result.json").read_text())
    rows, summary = result["seeds"], result["seed_summary"]
    assert [r["seed"] for r in rows] == [0, 1] and all(r["ok"] for r in rows)
    assert summary["n_seeds"] == 2 and summary["failed"] == 0
    ratios = [r["vibration_energy_ratio"] for r in rows]
    assert summary["vibration_energy_ratio"] == {"median": float(np.median(ratios)),
                                                 "min": min(ratios), "max": max(ratios)}
    assert "flexjax: over 2 seeds, optimised/initial E_vib: median " in capsys.readouterr().out

    out = tmp_path / "failed"
    assert main(["optimize", QUICK, "--out", str(out), "--quiet", "--no-figures",
                 "--seeds", "0-1", "--set", "optimizer.iterations=1",
                 "--set", "robot.stiffness=[1e-9,1e-9,1e-9,1e-9]"]) == 1
    result = json.loads((out / "result.json").read_text())
    for r in result["seeds"]:
        assert not r["ok"] and r["residual_vibration_energy_J"] is None, r
        assert r["vibration_energy_ratio"] is None
    assert result["seed_summary"]["failed"] == 2
    assert result["seed_summary"]["vibration_energy_ratio"]["median"] is None
    assert ("flexjax: over 2 seeds, optimised/initial E_vib: no ratio: no seed's simulation "
            "succeeded (2 seed(s) failed to simulate)") in capsys.readouterr().out


def test_seeds_with_the_deterministic_gradient_method_are_refused(tmp_path, capsys):
    """Every seed of the gradient method gives the same run: a median and range over them
    would report a spread that does not exist."""
    out = tmp_path / "out"
    assert main(["optimize", QUICK, "--out", str(out), "--quiet", "--seeds", "0-1",
                 "--set", 'optimizer.method="gradient"',
                 "--set", 'optimizer.penalty_kind="smooth"']) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("flexjax: error: --seeds: the gradient method"), err
    assert not out.exists()


def test_step_check_compares_the_energies_at_half_the_step(tmp_path, capsys):
    """result.json's step_check: the initial and optimised trajectories' V_d and E_vib against
    an independent simulation at half the step (the config's arm and waypoints, settle 0, no
    motion_only); at a step that does not resolve them (20 ms here) it is not ok and says so on
    stderr, while the run still ends normally."""
    import jax.numpy as jnp

    import flexjax as fj
    from flexjax import experiments
    from flexjax.io import config as cfgmod

    for dt, ok in ((None, True), (0.02, False)):
        out = tmp_path / f"out{dt}"
        over = [] if dt is None else ["--set", f"simulation.dt={dt}"]
        assert main(["optimize", QUICK, "--out", str(out), "--quiet", "--no-figures",
                     "--set", "optimizer.iterations=1", *over]) == 0
        err = capsys.readouterr().err.strip().splitlines()
        r = json.loads((out / "result.json").read_text())
        sc = r["step_check"]
        assert sc["ok"] is ok and sc["half_dt_s"] == pytest.approx(r["dt_s"] / 2)
        cfg = cfgmod.load_config(QUICK)
        if dt is not None:
            cfg = cfgmod.with_overrides(cfg, {"simulation.dt": dt})
        setup = experiments.make_setup(cfg)
        s = cfg.simulation
        half = fj.make_problem(setup.robot, setup.waypoints, setup.duration, dt=r["dt_s"] / 2,
                               settle=0.0, newton_iterations=s.newton_iterations,
                               integrator=s.integrator, dtype=jnp.float64)
        best = np.radians(np.asarray(r["waypoint_increments_deg"]))
        worst = 0.0
        for label, inc in (("initial", np.zeros_like(best)), ("optimized", best)):
            m = fj.simulate(half, jnp.asarray(inc), tip=False)
            for key, field in (("residual_vibration_energy_J", "residual_vibration_energy"),
                               ("residual_elastic_energy_J", "residual_elastic_energy")):
                fine = float(getattr(m, field))
                change = abs(r["trajectories"][label][key] - fine) / abs(fine)
                assert sc["trajectories"][label][f"{field}_rel_change"] == pytest.approx(
                    change, rel=1e-6, abs=1e-12)
                worst = max(worst, change)
        assert sc["max_rel_change"] == pytest.approx(worst, rel=1e-6)
        assert (worst <= experiments.STEP_CHECK_TOLERANCE) is ok
        warned = [e for e in err if "halving simulation.dt" in e]
        assert len(warned) == (0 if ok else 1), err
        if not ok:
            assert "use a smaller simulation.dt" in warned[0] and "20 ms" in warned[0]


def test_step_check_that_cannot_run_says_so(monkeypatch):
    """Half a step that would exceed the step limit: no check, a null ok and the reason, not an
    error after the optimisation."""
    from flexjax import experiments
    from flexjax.io import config as cfgmod

    setup = experiments.make_setup(cfgmod.load_config(QUICK))
    problem = experiments.make_problem(setup)
    # this run's step count is the most allowed, so half the step is over the limit
    monkeypatch.setattr(cfgmod, "MAX_STEPS", round(setup.duration / problem.step))
    assert experiments.step_checker(setup, problem) is None
    sc = experiments.step_check(None, problem, {}, None)
    assert sc["ok"] is None and sc["note"].startswith("not run: half the step would take")
