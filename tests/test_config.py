"""Config parsing: every shipped config parses; every bad input names its field in one line."""

from __future__ import annotations

import dataclasses
import json
import os
from importlib import resources

import pytest

from flexjax.errors import ConfigError
from flexjax.io import config as C

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIGS_DIR = os.path.join(REPO, "configs")

PAPER_A = [-48.2, -20.4, 42.8, 66.9]
PAPER_B = [-40.7, -33.1, 70.1, 62.5]
SHIPPED = (
    "paper_a",
    "fast_a",
    "quick_a",
    "paper_b_case1",
    "paper_b_case2",
    "paper_b_case3",
    "paper_b_case4",
    "paper_c",
    "batch_a",
    "hybrid_a",
    "robust_a",
    "online_iiwa7",
)


def _minimal(**sections) -> dict:
    """A valid point-to-point config dict for lbr4, with sections merged in."""
    data = {"task": {"start_deg": list(PAPER_A), "target_deg": list(PAPER_B)}}
    for name, table in sections.items():
        data.setdefault(name, {}).update(table)
    return data


def _circle(**circle) -> dict:
    base = {"center_m": [0.7, 0.0], "height_m": 0.4, "radius_m": 0.2, "control_points": 12}
    base.update(circle)
    return {"task": {"duration_s": 4.0, "circle": base}}


def _error(data: dict, **kw) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        C.parse_config(data, **kw)
    err = info.value
    assert "\n" not in str(err), f"multi-line message: {err!s}"
    assert str(err) == f"{err.field}: {err.message}"
    return err


def _toml_error(tmp_path, text: str) -> ConfigError:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        C.load_config(str(path))
    assert "\n" not in str(info.value)
    return info.value


# --------------------------------------------------------------------------------------------
# Shipped configs.


def test_builtin_names_are_the_shipped_set():
    assert set(C.builtin_config_names()) == set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_config_parses(name):
    by_name = C.load_config(name)
    by_file = C.load_config(os.path.join(CONFIGS_DIR, f"{name}.toml"))
    assert by_name == by_file
    assert C.load_config(f"{name}.toml") == by_name


@pytest.mark.parametrize("name", SHIPPED)
def test_repo_configs_are_identical_copies_of_the_packaged_ones(name):
    """configs/*.toml are copies for readers; the package data is the source of truth."""
    packaged = (resources.files("flexjax") / C.BUILTIN_CONFIG_DIR / f"{name}.toml").read_bytes()
    with open(os.path.join(CONFIGS_DIR, f"{name}.toml"), "rb") as f:
        assert f.read() == packaged, f"configs/{name}.toml differs from flexjax/configs_builtin/"


def test_repo_configs_folder_has_no_extra_files():
    tomls = {f[: -len(".toml")] for f in os.listdir(CONFIGS_DIR) if f.endswith(".toml")}
    assert tomls == set(SHIPPED)


def test_default_is_fast_a():
    assert C.load_config(None) == C.load_config("fast_a")
    assert C.DEFAULT_CONFIG == "fast_a"


def test_paper_a_values():
    cfg = C.load_config("paper_a")
    assert cfg.robot.model == "lbr4" and cfg.n_joints == 4
    assert cfg.task.start_deg == tuple(PAPER_A) and cfg.task.target_deg == tuple(PAPER_B)
    assert cfg.task.duration_s == 20.0 and cfg.task.waypoints == 10
    o = cfg.optimizer
    assert (o.iterations, o.swarm, o.c1, o.c2, o.penalty) == (200, 64, 2.05, 2.05, 100.0)
    assert o.objective == "residual_vibration_energy" and o.method == "cp-pso"
    assert cfg.constraints.max_increment_deg == 2.0
    assert cfg.constraints.max_endpoint_error_mm is None


def test_fast_a_is_paper_a_in_two_seconds():
    paper, fast = C.load_config("paper_a"), C.load_config("fast_a")
    assert fast.task.duration_s == 2.0
    assert fast.simulation.dt == 0.004 and paper.simulation.dt == 0.006  # the 20-s move's modes
    #   are excited less, so a longer step meets the same accuracy
    stretched = dataclasses.replace(
        fast, task=dataclasses.replace(fast.task, duration_s=20.0),
        simulation=dataclasses.replace(fast.simulation, dt=0.006))
    assert stretched == paper


def test_quick_a_is_small():
    q = C.load_config("quick_a")
    assert (q.optimizer.swarm, q.optimizer.iterations, q.task.waypoints) == (8, 4, 4)
    assert q.simulation.dt == 0.004 and q.task.duration_s == 2.0


@pytest.mark.parametrize(
    "case, increment, endpoint", [(1, None, None), (2, 2.0, None), (3, None, 10.0), (4, 2.0, 10.0)]
)
def test_paper_b_cases(case, increment, endpoint):
    cfg = C.load_config(f"paper_b_case{case}")
    circle = cfg.task.circle
    assert circle == C.CircleConfig((0.7, 0.0), 0.4, 0.2, 12)
    assert cfg.task.waypoints == 11  # the closed circle starts and ends at control point 0
    assert cfg.task.start_deg is None and cfg.task.duration_s == 4.0
    assert cfg.constraints.max_increment_deg == increment
    assert cfg.constraints.max_endpoint_error_mm == endpoint
    # The four cases differ only in their constraints.
    case1 = C.load_config("paper_b_case1")
    assert dataclasses.replace(cfg, constraints=case1.constraints) == case1


def test_paper_c_values():
    cfg = C.load_config("paper_c")
    assert cfg.robot.model == "single" and cfg.n_joints == 1
    assert cfg.task.start_deg == (0.0,) and cfg.task.target_deg == (40.0,)
    assert cfg.task.duration_s == 20.0
    o = cfg.online
    assert (o.tau_limit_Nm, o.dt_limit_s, o.k_limit) == (1.0, 1.0, 5)
    assert (o.k_v, o.k_t1, o.k_t2, o.sample_rate_hz) == (0.6, 0.2, 0.2, 1000.0)


def test_configs_are_frozen_and_hashable():
    cfg = C.load_config("paper_b_case4")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.optimizer.seed = 1  # type: ignore[misc]
    assert hash(cfg) == hash(C.load_config("paper_b_case4"))


def test_defaults_fill_missing_sections():
    cfg = C.parse_config(_minimal())
    assert cfg.simulation == C.SimulationConfig()
    assert cfg.optimizer == C.OptimizerConfig()
    assert cfg.constraints == C.ConstraintsConfig()
    assert cfg.robot == C.RobotConfig()


# --------------------------------------------------------------------------------------------
# Round trips and overrides.


@pytest.mark.parametrize("name", SHIPPED)
def test_config_to_dict_round_trips_through_json(name):
    cfg = C.load_config(name)
    data = json.loads(json.dumps(C.config_to_dict(cfg)))
    assert C.parse_config(data) == cfg


def test_with_overrides_seed_and_validation():
    cfg = C.load_config("paper_a")
    new = C.with_overrides(cfg, {"optimizer.seed": 7})
    assert new.optimizer.seed == 7 and cfg.optimizer.seed == 0
    assert dataclasses.replace(new, optimizer=cfg.optimizer) == cfg
    assert C.with_overrides(cfg, {"constraints.max_increment_deg": None}).constraints == (
        C.ConstraintsConfig()
    )
    with pytest.raises(ConfigError) as info:
        C.with_overrides(cfg, {"optimizer.seed": -1})
    assert info.value.field == "optimizer.seed"
    with pytest.raises(ConfigError) as info:
        C.with_overrides(cfg, {"optimizer.sed": 1})
    assert info.value.field == "optimizer.sed"
    with pytest.raises(ConfigError) as info:
        C.with_overrides(cfg, {"optimiser.seed": 1})
    assert info.value.field == "optimiser"


def test_with_overrides_circle_control_points():
    cfg = C.with_overrides(C.load_config("paper_b_case1"), {"task.circle.control_points": 8})
    assert cfg.task.waypoints == 7


def test_parse_overrides_from_command_line():
    got = C.parse_overrides(["optimizer.seed=3", "robot.model=iiwa7dof", "task.start_deg=[1, 2]"])
    assert got == {"optimizer.seed": 3, "robot.model": "iiwa7dof", "task.start_deg": [1, 2]}
    with pytest.raises(ConfigError):
        C.parse_overrides(["no-equals-sign"])


def test_tasks_lists_task_then_batch():
    cfg = C.parse_config(
        _minimal(
            batch={
                "tasks": [
                    {"start_deg": [0, 0, 0, 0], "target_deg": [1, 1, 1, 1]},
                    {"start_deg": [0, 0, 0, 0], "target_deg": [2, 2, 2, 2], "duration_s": 20.0},
                ]
            }
        )
    )
    tasks = cfg.tasks()
    assert len(tasks) == 3 and tasks[0] == cfg.task
    assert tasks[1].target_deg == (1.0,) * 4 and tasks[1].duration_s == cfg.task.duration_s
    assert tasks[2].duration_s == 20.0 and tasks[2].waypoints == cfg.task.waypoints


def test_batch_task_with_another_duration_is_refused():
    """The tasks of a batch are simulated step for step in one call: a task of another
    duration would be run at task.duration_s (it once was, silently)."""
    err = _error(_minimal(batch={"tasks": [
        {"start_deg": [0] * 4, "target_deg": [1] * 4},
        {"start_deg": [0] * 4, "target_deg": [2] * 4, "duration_s": 3.0}]}))
    assert err.field == "batch.tasks[1].duration_s" and "task.duration_s = 20 s" in err.message


def test_constraint_joint_indices():
    cfg = C.parse_config(_minimal(constraints={"max_increment_deg": 2.0, "joints": [1, "joint3"]}))
    names = ("joint1", "joint2", "joint3", "joint4")
    assert C.constraint_joint_indices(cfg, names) == (0, 2)
    assert C.constraint_joint_indices(C.parse_config(_minimal()), names) == (0, 1, 2, 3)


def test_relative_model_path_is_relative_to_the_config_file(tmp_path):
    (tmp_path / "arm.xml").write_text("<mujoco/>")
    (tmp_path / "run.toml").write_text(
        'robot.model = "arm.xml"\nrobot.stiffness = [100.0]\n'
        "task.start_deg = [0.0]\ntask.target_deg = [10.0]\n"
    )
    cfg = C.load_config(str(tmp_path / "run.toml"))
    assert cfg.robot.model == str(tmp_path / "arm.xml") and cfg.n_joints == 1


# --------------------------------------------------------------------------------------------
# Bad input: each names the right field.


@pytest.mark.parametrize(
    "data, field",
    [
        ({"taks": {}}, "taks"),  # unknown top-level section
        (_minimal(task={"foo": 1}), "task.foo"),
        (_minimal(optimizer={"swarm_size": 8}), "optimizer.swarm_size"),
        (_minimal(robot={"stifness": [1, 2, 3, 4]}), "robot.stifness"),
        (_circle(colour="red"), "task.circle.colour"),
        (
            _minimal(batch={"tasks": [{"start_deg": [0] * 4, "target": [0] * 4}]}),
            "batch.tasks[0].target",
        ),
    ],
)
def test_unknown_key(data, field):
    err = _error(data)
    assert err.field == field
    assert "unknown key; allowed:" in err.message


def test_unknown_key_lists_the_allowed_keys():
    err = _error(_minimal(task={"foo": 1}))
    for key in ("start_deg", "target_deg", "duration_s", "waypoints", "circle"):
        assert key in err.message


def test_unknown_robot_name():
    err = _error(_minimal(robot={"model": "ur5"}))
    assert err.field == "robot.model"
    assert "lbr4" in err.message and "iiwa7dof" in err.message and "single" in err.message


def test_missing_model_file(tmp_path):
    err = _error(_minimal(robot={"model": str(tmp_path / "nope.xml"), "stiffness": [1.0] * 4}))
    assert err.field == "robot.model" and "not found" in err.message


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError) as info:
        C.load_config(str(tmp_path / "nope.toml"))
    assert info.value.field == "config" and "not found" in info.value.message
    with pytest.raises(ConfigError) as info:
        C.load_config("paper_z")
    assert info.value.field == "config" and "paper_a" in info.value.message


def test_model_file_requires_stiffness(tmp_path):
    (tmp_path / "arm.xml").write_text("<mujoco/>")
    err = _error(_minimal(robot={"model": str(tmp_path / "arm.xml")}))
    assert err.field == "robot.stiffness"


@pytest.mark.parametrize(
    "robot, field",
    [
        ({"stiffness": [10000.0, -1.0, 5000.0, 5000.0]}, "robot.stiffness"),
        ({"stiffness": [10000.0, 0.0, 5000.0, 5000.0]}, "robot.stiffness"),
        ({"stiffness": [10000.0, 10000.0, 5000.0]}, "robot.stiffness"),
        ({"stiffness": [1.0] * 5}, "robot.stiffness"),
        ({"damping": [0.0, -0.1, 0.0, 0.0]}, "robot.damping"),
        ({"damping": [0.0, 0.0]}, "robot.damping"),
        ({"joints": ["joint1", "joint9"]}, "robot.joints"),
        ({"joints": ["joint1", "joint1"]}, "robot.joints"),
        ({"joints": "joint1"}, "robot.joints"),
        ({"tip": 3}, "robot.tip"),
        ({"model": 4}, "robot.model"),
    ],
)
def test_bad_robot(robot, field):
    assert _error(_minimal(robot=robot)).field == field


def test_stiffness_length_follows_the_active_joints():
    data = _minimal(
        robot={
            "model": "iiwa7dof",
            "joints": ["joint1", "joint2", "joint3", "joint4"],
            "stiffness": [1.0] * 4,
        }
    )
    assert C.parse_config(data).n_joints == 4
    data["robot"]["stiffness"] = [1.0] * 7
    assert _error(data).field == "robot.stiffness"


def test_wrong_length_message_says_how_many():
    err = _error(_minimal(robot={"stiffness": [1.0, 2.0, 3.0]}))
    assert "needs 4 values" in err.message and "got 3" in err.message


@pytest.mark.parametrize("duration", [0.0, -1.0, float("nan"), float("inf")])
def test_duration_not_positive(duration):
    assert _error(_minimal(task={"duration_s": duration})).field == "task.duration_s"


@pytest.mark.parametrize(
    "task, field",
    [
        ({"start_deg": [0.0, 0.0, 0.0]}, "task.start_deg"),
        ({"target_deg": [0.0] * 5}, "task.target_deg"),
        ({"start_deg": [0.0, 0.0, float("nan"), 0.0]}, "task.start_deg"),
        ({"start_deg": None}, "task.start_deg"),  # None = absent: required without a circle
    ],
)
def test_wrong_joint_angles(task, field):
    assert _error(_minimal(task=task)).field == field


def test_batch_task_wrong_length():
    data = _minimal(batch={"tasks": [{"start_deg": [0.0] * 4, "target_deg": [0.0] * 3}]})
    assert _error(data).field == "batch.tasks[0].target_deg"


@pytest.mark.parametrize("waypoints", [0, -2, 2.5, 3.0, "4", True, C.MAX_WAYPOINTS + 1])
def test_bad_waypoints(waypoints):
    assert _error(_minimal(task={"waypoints": waypoints})).field == "task.waypoints"


def test_circle_bounds_and_unused_angles():
    assert C.parse_config(_circle(control_points=C.MAX_WAYPOINTS + 1)).task.waypoints == 1000
    err = _error(_circle(control_points=C.MAX_WAYPOINTS + 2))
    assert err.field == "task.circle.control_points"
    for key in ("start_deg", "target_deg"):  # taken from the IK, so a given one would be ignored
        data = _circle()
        data["task"][key] = [0.0] * 4
        err = _error(data)
        assert err.field == f"task.{key}" and "omit it" in err.message


@pytest.mark.parametrize(
    "constraints, field",
    [
        ({"max_increment_deg": 0.0}, "constraints.max_increment_deg"),
        ({"max_increment_deg": -2.0}, "constraints.max_increment_deg"),
        ({"max_endpoint_error_mm": 0.0}, "constraints.max_endpoint_error_mm"),
    ],
)
def test_bound_not_positive(constraints, field):
    data = _minimal(constraints=constraints)
    if "max_endpoint_error_mm" in constraints:
        data = _circle()
        data["constraints"] = constraints
    assert _error(data).field == field


def test_endpoint_bound_requires_circle():
    err = _error(_minimal(constraints={"max_endpoint_error_mm": 10.0}))
    assert err.field == "constraints.max_endpoint_error_mm" and "task.circle" in err.message


@pytest.mark.parametrize(
    "optimizer, field",
    [
        ({"swarm": 0}, "optimizer.swarm"),
        ({"iterations": 0}, "optimizer.iterations"),
        ({"iterations": -5}, "optimizer.iterations"),
        ({"iterations": C.MAX_ITERATIONS + 1}, "optimizer.iterations"),
        ({"iterations": 600_000, "swarm": 4096}, "optimizer.iterations"),  # int32 evaluations
        ({"method": "hybrid", "penalty_kind": "smooth", "hybrid_pso_iterations": 600_000,
          "swarm": 4096}, "optimizer.hybrid_pso_iterations"),
        ({"chunk": C.MAX_ITERATIONS + 1}, "optimizer.chunk"),
        ({"gradient_steps": C.MAX_ITERATIONS + 1}, "optimizer.gradient_steps"),
        ({"method": "adam"}, "optimizer.method"),
        ({"c1": 1.0, "c2": 1.0}, "optimizer.c1"),
        ({"penalty": -1.0}, "optimizer.penalty"),
        ({"penalty_kind": "hard"}, "optimizer.penalty_kind"),
        ({"seed": -1}, "optimizer.seed"),
        ({"seed": 2**32}, "optimizer.seed"),  # JAX's 32-bit key would make it seed 0
        ({"c1": 1e300, "c2": 1e300}, "optimizer.c1"),
        ({"c1": 2.05, "c2": 10.5}, "optimizer.c2"),
        ({"robust_stiffness_rel": 0.2}, "optimizer.robust_samples"),  # 1 sample: nominal
        ({"robust_samples": 9}, "optimizer.robust_stiffness_rel"),  # no spread: nominal
        ({"robust_stiffness_rel": 0.2, "robust_samples": C.MAX_ROBUST_SAMPLES + 1},
         "optimizer.robust_samples"),
        ({"objective": "energy"}, "optimizer.objective"),
        ({"search_deg": 0.0}, "optimizer.search_deg"),
        ({"velocity_clamp_deg": -1.0}, "optimizer.velocity_clamp_deg"),
        ({"chunk": 0}, "optimizer.chunk"),
        ({"robust_stiffness_rel": 0.95}, "optimizer.robust_stiffness_rel"),
        ({"robust_samples": 0}, "optimizer.robust_samples"),
        ({"robust_mode": "median"}, "optimizer.robust_mode"),
        ({"learning_rate": 0.0}, "optimizer.learning_rate"),
    ],
)
def test_bad_optimizer(optimizer, field):
    assert _error(_minimal(optimizer=optimizer)).field == field


def test_iteration_bounds_admit_their_limits():
    opt = C.parse_config(_minimal(optimizer={"iterations": C.MAX_ITERATIONS, "swarm": 64}))
    assert opt.optimizer.iterations == C.MAX_ITERATIONS
    swarm = C.MAX_EVALUATIONS // 1001  # (1000 + 1) × swarm within the int32 count
    assert C.parse_config(_minimal(optimizer={"iterations": 1000, "swarm": swarm})
                          ).optimizer.swarm == swarm
    # a cp-pso run leaves hybrid_pso_iterations unused: not held to the count
    assert C.parse_config(_minimal(optimizer={"iterations": 1, "swarm": 10**9})
                          ).optimizer.swarm == 10**9


def test_gradient_method_needs_smooth_penalty_under_constraints():
    data = _minimal(optimizer={"method": "gradient"}, constraints={"max_increment_deg": 2.0})
    assert _error(data).field == "optimizer.penalty_kind"
    data["optimizer"]["penalty_kind"] = "smooth"
    assert C.parse_config(data).optimizer.method == "gradient"
    # Without PSO the constriction condition on c1 + c2 does not apply.
    assert C.parse_config(_minimal(optimizer={"method": "gradient", "c1": 1.0})).optimizer.c1 == 1.0


@pytest.mark.parametrize(
    "simulation, field",
    [
        ({"dt": 0.0}, "simulation.dt"),
        ({"dt": 30.0}, "simulation.dt"),  # longer than the move
        ({"dt": 2.0}, "simulation.dt"),  # longer than a waypoint interval (20 s / 11)
        ({"settle_s": -1.0}, "simulation.settle_s"),
        ({"newton_iterations": 0}, "simulation.newton_iterations"),
        ({"newton_iterations": 11}, "simulation.newton_iterations"),
        ({"dtype": "float16"}, "simulation.dtype"),
        ({"integrator": "rk4"}, "simulation.integrator"),
    ],
)
def test_bad_simulation(simulation, field):
    assert _error(_minimal(simulation=simulation)).field == field


@pytest.mark.parametrize(
    "section, values, field",
    [
        ("checkpoint", {"every": 0}, "checkpoint.every"),
        ("checkpoint", {"keep": 0}, "checkpoint.keep"),
        ("online", {"tau_limit_Nm": 0.0}, "online.tau_limit_Nm"),
        ("online", {"k_limit": 0}, "online.k_limit"),
        ("online", {"k_v": 1.5}, "online.k_v"),
        ("online", {"k_t1": 0.6, "k_t2": 0.5}, "online.k_t2"),
        ("online", {"mode": "all"}, "online.mode"),
        ("online", {"sample_rate_hz": -1.0}, "online.sample_rate_hz"),
        ("plant", {"noise_std_Nm": -0.1}, "plant.noise_std_Nm"),
        ("plant", {"seed": 2**32}, "plant.seed"),
        ("plant", {"excitation_cycles_per_rad": 0.0}, "plant.excitation_cycles_per_rad"),
    ],
)
def test_bad_online_plant_checkpoint(section, values, field):
    assert _error(_minimal(**{section: values})).field == field


@pytest.mark.parametrize(
    "joints, fragment",
    [
        ([5], "joint 5 does not exist"),
        ([0], "does not exist"),
        (["joint7"], "joint7"),
        ([1, 1], "more than once"),
        ([], "non-empty"),
        ([True], "indices or names"),
    ],
)
def test_constraint_on_a_joint_that_does_not_exist(joints, fragment):
    err = _error(_minimal(constraints={"max_increment_deg": 2.0, "joints": joints}))
    assert err.field == "constraints.joints" and fragment in err.message


def test_constraint_joints_require_the_increment_bound():
    err = _error(_minimal(constraints={"joints": [1]}))
    assert err.field == "constraints.joints"


@pytest.mark.parametrize(
    "circle",
    [
        {"center_m": [1.5, 0.0]},  # far side 1.7 m out
        {"center_m": [0.7, 0.0], "radius_m": 0.4},  # far side 1.1 m out
        {"height_m": 1.5},  # plane far above the arm
        {"center_m": [0.0, 0.0], "radius_m": 0.05, "height_m": 0.36},  # inside the elbow's fold
    ],
)
def test_unreachable_circle(circle):
    err = _error(_circle(**circle))
    assert err.field == "task.circle" and "unreachable" in err.message


@pytest.mark.parametrize(
    "circle, field",
    [
        ({"radius_m": 0.0}, "task.circle.radius_m"),
        ({"control_points": 2}, "task.circle.control_points"),
        ({"center_m": [0.7]}, "task.circle.center_m"),
    ],
)
def test_bad_circle(circle, field):
    assert _error(_circle(**circle)).field == field


def test_circle_waypoints_must_match_control_points():
    data = _circle()
    data["task"]["waypoints"] = 10
    assert _error(data).field == "task.waypoints"
    data["task"]["waypoints"] = 11
    assert C.parse_config(data).task.waypoints == 11


def test_batch_with_circle_is_rejected():
    data = _circle()
    data["batch"] = {"tasks": [{"start_deg": [0.0] * 4, "target_deg": [0.0] * 4}]}
    assert _error(data).field == "batch.tasks"


@pytest.mark.parametrize(
    "data, field",
    [
        (_minimal(task={"duration_s": "20"}), "task.duration_s"),
        (_minimal(task={"duration_s": True}), "task.duration_s"),
        (_minimal(optimizer={"swarm": "64"}), "optimizer.swarm"),
        (_minimal(optimizer={"swarm": False}), "optimizer.swarm"),
        (_minimal(optimizer={"c1": True}), "optimizer.c1"),
        (_minimal(simulation={"dt": "0.002"}), "simulation.dt"),
        (_minimal(task={"start_deg": [0.0, "1", 0.0, 0.0]}), "task.start_deg"),
        (_minimal(task={"start_deg": [0.0, True, 0.0, 0.0]}), "task.start_deg"),
        (_minimal(task={"start_deg": 0.0}), "task.start_deg"),
        (_minimal(robot={"stiffness": ["stiff"] * 4}), "robot.stiffness"),
        (_minimal(optimizer={"method": 1}), "optimizer.method"),
        ({"task": [1, 2]}, "task"),
        (_minimal(constraints={"max_increment_deg": "2"}), "constraints.max_increment_deg"),
    ],
)
def test_wrong_types(data, field):
    err = _error(data)
    assert err.field == field


def test_boolean_message_says_boolean():
    err = _error(_minimal(task={"duration_s": True}))
    assert "boolean" in err.message


def test_integer_accepted_for_float():
    cfg = C.parse_config(_minimal(task={"duration_s": 3}))
    assert cfg.task.duration_s == 3.0 and isinstance(cfg.task.duration_s, float)


# --------------------------------------------------------------------------------------------
# TOML files.


@pytest.mark.parametrize(
    "text, line",
    [
        ("[task]\nstart_deg = [1, 2\n", 2),
        ("[robot]\nmodel = lbr4\n", 2),
        ("[task]\n\n\nduration_s 20\n", 4),
        ("[task]\n[task]\n", 2),
    ],
)
def test_toml_syntax_error_names_the_line(tmp_path, text, line):
    err = _toml_error(tmp_path, text)
    assert err.field == "config" and f"line {line}" in err.message


def test_toml_errors_are_the_same_as_dict_errors(tmp_path):
    err = _toml_error(
        tmp_path,
        "[task]\nstart_deg = [0, 0, 0, 0]\ntarget_deg = [1, 1, 1, 1]\nwaypoints = 0\n",
    )
    assert err.field == "task.waypoints"
    err = _toml_error(
        tmp_path,
        "[task]\nstart_deg = [0, 0, 0, 0]\ntarget_deg = [1, 1, 1, 1]\n"
        "[task.circle]\nradius = 0.2\n",
    )
    assert err.field == "task.circle.radius"


def test_config_path_is_a_folder(tmp_path):
    with pytest.raises(ConfigError) as info:
        C.load_config(str(tmp_path))
    assert info.value.field == "config"


def test_the_readmes_config_example_loads_and_every_builtin_name_it_lists_exists(tmp_path):
    import re

    with open(os.path.join(REPO, "README.md"), encoding="utf-8") as f:
        readme = f.read()
    block = re.search(r"### Config\n\n```toml\n(.*?)```", readme, re.S).group(1)
    path = tmp_path / "readme.toml"
    path.write_text(block)
    cfg = C.load_config(str(path))
    assert cfg.simulation.integrator == "gl3" and cfg.optimizer.iterations == 200
    listed = re.search(r"`CONFIG` is a TOML file or the name of a built-in one \((.*?)\)", readme,
                       re.S).group(1)
    names = set(re.findall(r"`(\w+)`", listed)) - {"configs"}
    shipped = {os.path.splitext(n)[0] for n in os.listdir(CONFIGS_DIR) if n.endswith(".toml")}
    assert names <= shipped
    assert shipped - names <= {f"paper_b_case{i}" for i in (2, 3)}  # "paper_b_case1 …"
