"""The baselines of ``flexjax optimize`` evaluated on a second thread beside the optimiser."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from flexjax import experiments
from flexjax.io import config as cfgmod

A = [-48.2, -20.4, 42.8, 66.9]
B = [-40.7, -33.1, 70.1, 62.5]


def _config():
    return cfgmod.parse_config({
        "robot": {"model": "lbr4"},
        "task": {"start_deg": A, "target_deg": B, "duration_s": 0.5, "waypoints": 3},
        "simulation": {"dt": 0.01, "settle_s": 0.1, "newton_iterations": 1},
        "optimizer": {"swarm": 4, "iterations": 3, "chunk": 3, "seed": 5},
        "constraints": {"max_increment_deg": 2.0},
    })


def _background_threads():
    return [t for t in threading.enumerate() if t.name.startswith("flexjax-baselines")]


def test_baselines_beside_the_optimiser_give_the_sequential_result(tmp_path):
    """run_optimize(background=True), the default, writes the result the sequential order
    writes: the same table, ZVD baselines, swarm and history, to the bit; no thread is left."""
    cfg = _config()
    side = experiments.run_optimize(cfg, str(tmp_path / "side"), progress=False, figures=False)
    after = experiments.run_optimize(cfg, str(tmp_path / "after"), progress=False, figures=False,
                                     background=False)
    assert _background_threads() == []
    written = {k: json.loads((tmp_path / k / "result.json").read_text())
               for k in ("side", "after")}
    for key in ("trajectories", "shaped_baselines", "fitness_history", "waypoint_increments_deg",
                "constraints_satisfied", "vibration_energy_ratio"):
        assert written["side"][key] == written["after"][key], key
    assert list(side["trajectories"]) == ["initial", "quintic", "cycloid", "optimized"]
    assert set(after["shaped_baselines"]) >= {"mode_frequencies_hz", "shaper_duration_s"}


def test_a_failed_optimiser_stops_the_baselines_and_writes_nothing(tmp_path, monkeypatch):
    """When the optimiser fails, the error reaches the caller, the baselines' thread is told to
    stop and waited for, and the output directory gets no result."""
    started = threading.Event()
    real = experiments.recorded_run

    def recorded(*args):
        started.set()
        return real(*args)

    def failing(*args, **kwargs):
        assert started.wait(60), "the baselines did not start beside the optimiser"
        raise RuntimeError("optimiser failed")

    monkeypatch.setattr(experiments, "recorded_run", recorded)
    monkeypatch.setattr(experiments, "run_pso", failing)
    with pytest.raises(RuntimeError, match="optimiser failed"):
        experiments.run_optimize(_config(), str(tmp_path / "out"), progress=False, figures=False)
    assert _background_threads() == []
    assert not (tmp_path / "out" / "result.json").exists()


def test_cancelled_baselines_stop_before_the_next_simulation():
    setup = experiments.make_setup(_config())
    problem = experiments.make_problem(setup, "spline")
    calls = []

    def cancelled():
        calls.append(1)
        return len(calls) > 1  # the initial trajectory's run, then stop

    with pytest.raises(experiments._Cancelled):
        experiments.evaluate_baselines(setup, problem, cancelled)
    assert len(calls) == 2
    full = experiments.evaluate_baselines(setup, problem)
    assert list(full["runs"]) == ["initial", "quintic", "cycloid"]
    assert np.isfinite(full["runs"]["initial"][0].residual_vibration_energy)
