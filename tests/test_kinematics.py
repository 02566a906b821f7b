"""Tests for flexjax.kinematics: FK against MuJoCo C, IK of experiment B's circle, tip errors."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from flexjax import kinematics as kin
from flexjax.dynamics import make_dynamics
from flexjax.errors import ConfigError
from flexjax.io.config import load_config
from flexjax.robot import BUILTIN_MODELS, load_robot

_FK_TOLERANCE = 1e-12  # [m] tip_position vs MuJoCo C site_xpos, both float64
_IK_TOLERANCE = 1e-6  # [m] required tip residual for reachable points
_MAX_NEIGHBOUR_JUMP_DEG = 20.0  # 12 points (30° of arc apart): measured 19.4° (lbr4 q4)
_DENSE_POINTS = 120  # 3° of arc apart
_MAX_DENSE_JUMP_DEG = 2.5  # measured 1.96°: no branch switch anywhere on the lap
_BRANCH_TOLERANCE = 1e-8  # [rad] 12-point solutions vs the dense path's samples
_CLOSURE_TOLERANCE = 1e-10  # [rad] control point 0 solved again after one lap

# One compiled entry point per test module (STYLE: jit at the entry points); compiles per shape.
_endpoint_errors = jax.jit(kin.endpoint_errors)


def _mujoco_tips(robot, qs):
    """(..., 3) tip positions from MuJoCo C (``mj_kinematics``) for joint angles (..., n)."""
    qs = np.asarray(qs)
    data = mujoco.MjData(robot.mj_model)
    out = np.empty(qs.shape[:-1] + (3,))
    for idx in np.ndindex(qs.shape[:-1]):
        data.qpos[:] = qs[idx]
        mujoco.mj_kinematics(robot.mj_model, data)
        out[idx] = data.site_xpos[robot.tip_site]
    return out


@pytest.fixture(scope="module")
def lbr4():
    robot = load_robot("lbr4")
    return robot, make_dynamics(robot)


@pytest.fixture(scope="module")
def paper_circle():
    return load_config("paper_b_case1").task.circle


@pytest.fixture(scope="module")
def lbr4_circle(lbr4, paper_circle):
    _, dyn = lbr4
    return kin.circle_waypoints(dyn, paper_circle, kin.default_ik_posture("lbr4"))


@pytest.mark.parametrize("name", ["lbr4", "iiwa7dof"])
def test_tip_position_matches_mujoco_site_xpos(name):
    """Independent reference: MuJoCo C forward kinematics of the same compiled model."""
    robot = load_robot(name)
    dyn = make_dynamics(robot)
    qs = np.random.default_rng(1).uniform(-np.pi, np.pi, size=(16, robot.n_joints))
    ours = np.asarray(jax.jit(jax.vmap(dyn.tip_position))(jnp.asarray(qs)))
    np.testing.assert_allclose(ours, _mujoco_tips(robot, qs), rtol=0, atol=_FK_TOLERANCE)


def test_circle_points_uniform_counter_clockwise():
    pts = kin.circle_points((0.7, -0.1), 0.4, 0.2, 12)
    assert pts.shape == (12, 3)
    np.testing.assert_allclose(pts[0], [0.9, -0.1, 0.4], atol=1e-15)  # angle 0: +x of the centre
    np.testing.assert_allclose(pts[3], [0.7, 0.1, 0.4], atol=1e-15)  # a quarter lap: +y
    rel = pts[:, :2] - np.array([[0.7, -0.1]])
    np.testing.assert_allclose(np.hypot(rel[:, 0], rel[:, 1]), 0.2, atol=1e-15)
    chords = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
    np.testing.assert_allclose(chords, 2 * 0.2 * np.sin(np.pi / 12), atol=1e-15)
    # Counter-clockwise seen from above: positive z component of r_k × r_{k+1}.
    nxt = np.roll(rel, -1, axis=0)
    cross_z = rel[:, 0] * nxt[:, 1] - rel[:, 1] * nxt[:, 0]
    assert np.all(cross_z > 0)


def test_default_ik_posture_for_every_builtin():
    for name, n in BUILTIN_MODELS.items():
        assert kin.default_ik_posture(name).shape == (n,)
    with pytest.raises(ConfigError) as err:
        kin.default_ik_posture("no_such_arm")
    assert err.value.field == "robot.model"


def test_ik_paper_circle_converges_elbow_up_and_continuous(lbr4, paper_circle, lbr4_circle):
    """Experiment B's 12 control points (centre [0.7, 0], r = 0.2 m, config height) on lbr4."""
    robot, dyn = lbr4
    waypoints, points = lbr4_circle
    assert points.shape == (12, 3) and waypoints.shape == (13, 4)
    np.testing.assert_array_equal(waypoints[-1], waypoints[0])  # start = target
    np.testing.assert_allclose(
        points, kin.circle_points(paper_circle.center_m, paper_circle.height_m, 0.2, 12)
    )
    # Residual checked through MuJoCo C, not through the solver's own number.
    m = robot.mj_model
    data = mujoco.MjData(m)
    elbow = m.body("link4").id
    for q, p in zip(waypoints[:-1], points):
        data.qpos[:] = q
        mujoco.mj_kinematics(m, data)
        assert np.linalg.norm(data.site_xpos[robot.tip_site] - p) < _IK_TOLERANCE
        # Elbow up: the elbow lies above both the shoulder (z = 0.36 m) and the tip.
        assert data.xpos[elbow][2] > max(0.36, p[2]) + 0.1
    jumps = np.rad2deg(np.abs(np.diff(waypoints, axis=0)))
    assert jumps.max() < _MAX_NEIGHBOUR_JUMP_DEG


def test_ik_dense_lap_same_branch_and_closes(lbr4, paper_circle, lbr4_circle):
    """The 12 solutions lie on one continuous IK branch, and a lap returns to the start posture.

    Without the null-space pull (null_gain = 0) the self-motion drifts with the history and the
    same control point solved after one lap comes back degrees away: the reason for the pull.
    """
    _, dyn = lbr4
    c = paper_circle
    dense = kin.circle_points(c.center_m, c.height_m, c.radius_m, _DENSE_POINTS)
    lap = np.concatenate([dense, dense[:1]])
    q0 = kin.default_ik_posture("lbr4")
    q, residual = kin.solve_ik(dyn, lap, q0)
    q = np.asarray(q)
    assert np.asarray(residual).max() < _IK_TOLERANCE
    assert np.rad2deg(np.abs(np.diff(q, axis=0))).max() < _MAX_DENSE_JUMP_DEG
    step = _DENSE_POINTS // c.control_points
    np.testing.assert_allclose(
        q[: _DENSE_POINTS : step], lbr4_circle[0][:-1], rtol=0, atol=_BRANCH_TOLERANCE
    )
    np.testing.assert_allclose(q[-1], q[0], rtol=0, atol=_CLOSURE_TOLERANCE)

    q_free, _ = kin.solve_ik(dyn, lap, q0, null_gain=0.0)
    assert np.rad2deg(np.abs(np.asarray(q_free)[-1] - np.asarray(q_free)[0])).max() > 1.0


def test_ik_redundant_iiwa7dof(paper_circle):
    robot = load_robot("iiwa7dof")
    dyn = make_dynamics(robot)
    waypoints, points = kin.circle_waypoints(dyn, paper_circle, kin.default_ik_posture("iiwa7dof"))
    assert waypoints.shape == (13, 7)
    errors = np.linalg.norm(_mujoco_tips(robot, waypoints[:-1]) - points, axis=-1)
    assert errors.max() < _IK_TOLERANCE
    assert np.rad2deg(np.abs(np.diff(waypoints, axis=0))).max() < _MAX_NEIGHBOUR_JUMP_DEG


def test_circle_on_the_joints_kept_starts_from_their_posture(paper_circle):
    """robot.joints = three of lbr4's four (joint 3 welded at 0): the IK starts from the
    default posture of the joints kept (it once got all four angles, a traceback) and its
    waypoints put the tip on every control point, checked against MuJoCo C."""
    from flexjax import experiments
    from flexjax.io.config import parse_config

    circle = {"center_m": list(paper_circle.center_m), "radius_m": paper_circle.radius_m,
              "height_m": paper_circle.height_m, "control_points": paper_circle.control_points}
    cfg = parse_config({"robot": {"model": "lbr4", "joints": ["joint1", "joint2", "joint4"]},
                        "task": {"duration_s": 2.0, "circle": circle}})
    setup = experiments.make_setup(cfg)
    assert setup.waypoints.shape == (13, 3)
    errors = np.linalg.norm(_mujoco_tips(setup.robot, setup.waypoints[:-1])
                            - setup.control_points, axis=-1)
    assert errors.max() < _IK_TOLERANCE
    # The same arm from its MJCF file (stiffness given for the three joints kept): the same
    # waypoints (the file's stiffness once had to be given for all four).
    from flexjax.robot import builtin_path

    cfg = parse_config({"robot": {"model": builtin_path("lbr4"), "stiffness": [1e4, 1e4, 5e3],
                                  "joints": ["joint1", "joint2", "joint4"]},
                        "task": {"duration_s": 2.0, "circle": circle}})
    np.testing.assert_array_equal(experiments.make_setup(cfg).waypoints, setup.waypoints)


def test_unreachable_circle_raises_config_error(lbr4, paper_circle):
    _, dyn = lbr4
    circle = dataclasses.replace(paper_circle, radius_m=2.0)
    with pytest.raises(ConfigError) as err:
        kin.circle_waypoints(dyn, circle, kin.default_ik_posture("lbr4"))
    assert err.value.field == "task.circle"
    assert "control point 0 at (2.700, 0.000, " in str(err.value)
    assert "unreachable: IK residual" in str(err.value)


def test_endpoint_errors_zero_at_ik_and_hand_computed_when_perturbed(lbr4, lbr4_circle):
    """Turning joint 1 (vertical base axis) by α moves the tip on a horizontal circle about the
    z axis: the error is the chord 2 ρ sin(α/2), ρ the point's distance from the axis."""
    _, dyn = lbr4
    waypoints, points = lbr4_circle
    errors = np.asarray(_endpoint_errors(dyn, jnp.asarray(waypoints), points))
    assert errors.shape == (12,)
    assert errors.max() < _IK_TOLERANCE

    k, alpha = 4, np.deg2rad(2.0)
    perturbed = waypoints.copy()
    perturbed[k, 0] += alpha
    perturbed[-1, 1] += 0.3  # the closing row P repeats row 0 and is not counted
    errors = np.asarray(_endpoint_errors(dyn, jnp.asarray(perturbed), points))
    rho = np.hypot(points[k, 0], points[k, 1])
    np.testing.assert_allclose(errors[k], 2 * rho * np.sin(alpha / 2), rtol=1e-9)
    assert np.delete(errors, k).max() < _IK_TOLERANCE

    with pytest.raises(ValueError, match="P \\+ 1 = 13 rows"):
        kin.endpoint_errors(dyn, jnp.asarray(waypoints[:-1]), points)


def test_endpoint_errors_batched_jit_vmap_against_mujoco(lbr4, lbr4_circle):
    """A PSO-like swarm: leading batch axes and jax.vmap give the same, MuJoCo C's distances."""
    robot, dyn = lbr4
    waypoints, points = lbr4_circle
    swarm = jnp.asarray(waypoints)[None] + 0.02 * jax.random.normal(
        jax.random.PRNGKey(0), (8,) + waypoints.shape
    )
    reference = np.linalg.norm(_mujoco_tips(robot, np.asarray(swarm)[:, :-1]) - points, axis=-1)
    batched = _endpoint_errors(dyn, swarm, points)
    vmapped = jax.jit(jax.vmap(kin.endpoint_errors, in_axes=(None, 0, None)))(dyn, swarm, points)
    assert batched.shape == vmapped.shape == (8, 12)
    np.testing.assert_allclose(np.asarray(batched), reference, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.asarray(vmapped), reference, rtol=1e-12, atol=1e-14)


def test_endpoint_errors_gradient_finite_at_zero_distance(lbr4, lbr4_circle):
    """Regression: |d| through sqrt has an infinite derivative at d = 0, which made the gradient
    NaN exactly on a control point (the IK solution); it must be finite there."""
    _, dyn = lbr4
    waypoints, points = lbr4_circle
    exact = jnp.asarray(waypoints)
    # Put control point 0 exactly at the tip of waypoint 0, so its distance is exactly 0.
    on_point = jnp.asarray(points).at[0].set(dyn.tip_position(exact[0]))
    value, grad = jax.jit(
        jax.value_and_grad(lambda w: kin.endpoint_errors(dyn, w, on_point)[0])
    )(exact)
    assert float(value) == 0.0
    assert np.all(np.isfinite(np.asarray(grad)))


def test_a_model_mujoco_cannot_parse_is_one_line_with_mujocos_reason(tmp_path):
    bad = tmp_path / "arm.xml"
    bad.write_text('<mujoco><worldbody><body name="a">\n<joint type="hinge"/>\n'
                   "</worldbody></mujoco>\n")  # <body> never closed
    with pytest.raises(ConfigError) as err:
        load_robot(str(bad), stiffness=[100.0])
    message = str(err.value)
    assert "\n" not in message and message.startswith("robot.model: cannot load ")
    assert "XML_ERROR_MISMATCHED_ELEMENT" in message and "Line number=" in message, message
