"""A batch of tasks in one optimize call: each task's result equals the task run alone."""

from __future__ import annotations

import numpy as np

from flexjax import experiments
from flexjax.io import config as cfgmod

A = [-48.2, -20.4, 42.8, 66.9]
B = [-40.7, -33.1, 70.1, 62.5]


def _config(tasks):
    data = {
        "robot": {"model": "lbr4"},
        "task": {"start_deg": tasks[0][0], "target_deg": tasks[0][1], "duration_s": 0.5,
                 "waypoints": 3},
        "simulation": {"dt": 0.01, "settle_s": 0.1, "newton_iterations": 2},
        "optimizer": {"swarm": 4, "iterations": 2, "chunk": 2, "seed": 3},
        "constraints": {"max_increment_deg": 2.0},
    }
    if len(tasks) > 1:
        data["batch"] = {"tasks": [{"start_deg": s, "target_deg": t} for s, t in tasks[1:]]}
    return cfgmod.parse_config(data)


def test_64_task_batch_matches_each_task_alone(tmp_path):
    rng = np.random.default_rng(0)
    tasks = [(list(np.round(np.array(A) + rng.uniform(-5, 5, 4), 3)),
              list(np.round(np.array(B) + rng.uniform(-5, 5, 4), 3))) for _ in range(64)]
    batch = experiments.run_optimize(_config(tasks), str(tmp_path / "batch"), progress=False)
    assert batch["n_tasks"] == 64 and len(batch["tasks"]) == 64
    assert (tmp_path / "batch" / "result.json").exists()
    for i in (0, 17, 63):
        alone = experiments.run_optimize(_config([tasks[i]]), str(tmp_path / f"alone{i}"),
                                         progress=False, figures=False)
        row = batch["tasks"][i]
        assert row["initial"]["ok"] and row["optimized"]["ok"], row  # numbers, not failures
        np.testing.assert_allclose(row["waypoint_increments_deg"],
                                   alone["waypoint_increments_deg"], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(row["optimized"]["residual_vibration_energy_J"],
                                   alone["trajectories"]["optimized"][
                                       "residual_vibration_energy_J"], rtol=1e-9)
        np.testing.assert_allclose(row["initial"]["residual_vibration_energy_J"],
                                   alone["trajectories"]["initial"][
                                       "residual_vibration_energy_J"], rtol=1e-9)
        assert row["constraints_satisfied"] == alone["constraints_satisfied"]
