"""Bad arguments to the library's entry points are a ValueError naming the argument and what is
allowed, raised before anything is simulated or planned. Each case below once ran: silently
(a step longer than the move clamped to one step, a negative settle window ending the scan
before T, both with ok = True; a DKA plan with its sections running backwards; a NaN swarm), or
into an error from deep inside JAX or numpy that named no argument."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import flexjax as fj
from flexjax import baselines
from flexjax.errors import ConfigError
from flexjax.online.dka import DKAPlanner, dka_plan
from flexjax.optim import pso

A = np.deg2rad([-48.2, -20.4, 42.8, 66.9])
B = np.deg2rad([-40.7, -33.1, 70.1, 62.5])


@pytest.fixture(scope="module")
def lbr4():
    return fj.load_robot("lbr4")


@pytest.mark.parametrize("kwargs, starts", [
    ({"settle": -0.1}, "settle: "),
    ({"dt": 3.0}, "dt: "),  # longer than the 2-s move
    ({"dt": -0.002}, "dt: "),
    ({"dt": float("inf")}, "dt: "),
    ({"dt": 1e-12}, "dt: "),  # 2e12 steps
    ({"duration": 0.0}, "duration: "),
    ({"duration": float("nan")}, "duration: "),
    ({"newton_iterations": 0}, "newton_iterations: "),
    ({"newton_iterations": 2.7}, "newton_iterations: "),
    ({"dtype": jnp.float16}, "dtype: "),
    ({"dtype": jnp.int32}, "dtype: "),
    ({"stiffness": [1e4, 1e4, 5e3]}, "stiffness: "),
    ({"stiffness": [-1e4, 1e4, 5e3, 5e3]}, "stiffness: "),
    ({"waypoints": np.zeros((12, 3))}, "waypoints: "),  # 3 joints for a 4-joint arm
    ({"waypoints": A}, "waypoints: "),  # one row, no start/target pair
    ({"waypoints": np.zeros((0, 4))}, "waypoints: "),
    ({"waypoints": np.where(np.eye(12, 4) > 0, np.nan, 0.0)}, "waypoints: "),  # NaN ran, ok False
    ({"waypoints": np.full((12, 4), np.inf)}, "waypoints: "),
])
def test_make_problem_names_the_bad_argument(lbr4, kwargs, starts):
    args = {"waypoints": fj.initial_waypoints(A, B, 10), "duration": 2.0, **kwargs}
    with pytest.raises(ValueError) as info:
        fj.make_problem(lbr4, **args)
    assert str(info.value).startswith(starts) and "\n" not in str(info.value), str(info.value)


def test_make_problem_limits_are_inclusive(lbr4):
    """The bounds themselves still build: dt = duration (one step), settle = 0."""
    p = fj.make_problem(lbr4, fj.initial_waypoints(A, B, 1), 2.0, dt=2.0, settle=0.0,
                        newton_iterations=1)
    assert (p.n_steps, p.n_settle) == (1, 0)


@pytest.mark.parametrize("kwargs, starts", [
    ({"min_time": -1.0}, "min_time: "),  # planned sections ran backwards, status OK
    ({"min_time": 0.0}, "min_time: "),  # a NaN plan with status OK
    ({"min_speed": -1.0}, "min_speed: "),
    ({"dtype": np.int32}, "dtype: "),  # inputs were truncated to integers
    ({"dtype": np.float16}, "dtype: "),
    ({"k_v": 1.5}, "k_v, k_t1, k_t2: "),
    ({"k_t1": 0.6, "k_t2": 0.5}, "k_v, k_t1, k_t2: "),
])
def test_dka_planner_names_the_bad_argument(kwargs, starts):
    with pytest.raises(ValueError) as info:
        DKAPlanner(4, backend="xla", **kwargs)
    assert str(info.value).startswith(starts), str(info.value)


@pytest.mark.parametrize("n", [0, -1, 2.5, True])
def test_dka_planner_needs_a_joint_count(n):
    with pytest.raises(ValueError, match="n_joints: must be an integer >= 1"):
        DKAPlanner(n, backend="xla")


def test_dka_replan_names_an_input_of_the_wrong_shape():
    planner = DKAPlanner(4, backend="xla")
    z = np.zeros(4)
    with pytest.raises(ValueError, match=r"^pos0: must be a number or \(4,\) numbers, got \(3,\)"):
        planner.replan(0.5, 2.0, np.zeros(3), z, z, z)
    with pytest.raises(ValueError, match=r"^target: "):
        planner.replan(0.5, 2.0, z, z, z, "abc")
    # A scalar broadcasts to every joint (numpy's rule), and plans as the (n,) form does.
    a = planner.replan(0.5, 2.0, 0.0, z + 0.1, z, z + 1.0).array.copy()
    np.testing.assert_array_equal(a, planner.replan(0.5, 2.0, z, z + 0.1, z, z + 1.0).array)


def test_dka_plan_refuses_a_min_time_that_is_not_positive():
    z = np.zeros(2)
    with pytest.raises(ValueError, match="^min_time: "):
        dka_plan(2.5, 2.0, z, z + 0.1, z, z + 1.0, min_time=-1.0)


@pytest.mark.parametrize("lower, upper, kwargs, words", [
    (-np.inf * np.ones(2), np.inf * np.ones(2), {}, "finite"),  # a NaN swarm
    (-np.ones(2), np.ones(2), {"c1": np.inf}, "c1 must be a finite number >= 0"),
    (-np.ones(2), np.ones(2), {"c1": -1.0, "c2": 6.0}, "c1 must be a finite number >= 0"),
    (-1.5 * np.ones(2), 1.5 * np.ones(2), {"dtype": jnp.int32}, "floating dtype"),
    (np.zeros(0), np.ones(0), {}, "at least one dimension"),
])
def test_pso_params_refuse_what_cannot_seed_a_swarm(lower, upper, kwargs, words):
    with pytest.raises(ValueError, match=words):
        pso.make_params(lower, upper, **kwargs)


@pytest.mark.parametrize("f, zeta, starts", [
    (0.0, 0.0, "frequency_hz: "), (-3.0, 0.0, "frequency_hz: "), (np.nan, 0.0, "frequency_hz: "),
    (3.0, 1.0, "damping_ratio: "), (3.0, 1.5, "damping_ratio: "), (3.0, -0.1, "damping_ratio: "),
])
def test_zvd_needs_an_oscillating_mode(f, zeta, starts):
    with pytest.raises(ValueError) as info:
        baselines.zvd(f, zeta)
    assert str(info.value).startswith(starts)


@pytest.mark.parametrize("joints, words", [
    (["joint1", "joint1"], "lists 'joint1' more than once"),  # n = 2 joints, a 1-dof model
    ("joint1", "must be a list of joint names"),  # a string was iterated letter by letter
    ([], "must name at least one hinge joint"),
])
def test_load_robot_joint_lists(joints, words):
    with pytest.raises(ConfigError) as info:
        fj.load_robot("lbr4", joints=joints, stiffness=[1e4, 1e4])
    assert info.value.field == "robot.joints" and words in info.value.message
