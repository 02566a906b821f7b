"""Figures (flexjax.io.plots): each function writes a valid, non-blank PNG and leaks no figure.

The synthetic data builders (`joint_data`, `online_data`, ...) mimic the paper's experiments
(section IV) closely enough that the rendered figures can be inspected by eye.
"""

import os

import matplotlib

matplotlib.use("Agg")

import matplotlib.image as mpimg  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from flexjax.io import plots  # noqa: E402

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
MIN_BYTES = 10_000
MIN_PIXEL_VARIANCE = 1e-3  # a blank white figure has variance 0; any drawn figure is far above

DURATION = 20.0
JOINTS = ("joint 1 (waist)", "joint 2 (shoulder)", "joint 3 (elbow)", "joint 4 (wrist)")
START_DEG = np.array([-48.2, -20.4, 42.8, 66.9])  # paper section IV-A, A and B
TARGET_DEG = np.array([-40.7, -33.1, 70.1, 62.5])


def _derivatives(times, pos):
    vel = np.gradient(pos, times, axis=0)
    return pos, vel, np.gradient(vel, times, axis=0)


def _between(blend, samples=401):
    times = np.linspace(0.0, DURATION, samples)
    s = blend(times / DURATION)[:, None]
    pos = np.deg2rad(START_DEG + s * (TARGET_DEG - START_DEG))
    return times, pos


def joint_data():
    """Experiment A look-alike: initial, quintic, cycloid and optimised trajectories of 4 joints."""
    times, initial = _between(lambda s: 3 * s**2 - 2 * s**3)
    _, quintic = _between(lambda s: 10 * s**3 - 15 * s**4 + 6 * s**5)
    _, cycloid = _between(lambda s: s - np.sin(2 * np.pi * s) / (2 * np.pi))
    bump = np.sin(np.pi * times / DURATION)[:, None] * np.sin(3 * np.pi * times / DURATION)[:, None]
    optimised = initial + np.deg2rad(1.8) * bump * np.array([1.0, -0.6, 0.8, -1.0])
    trajectories = {
        "initial": _derivatives(times, initial),
        "quintic": _derivatives(times, quintic),
        "cycloid": _derivatives(times, cycloid),
        "optimised": _derivatives(times, optimised),
    }
    waypoint_times = np.linspace(0.0, DURATION, 10)
    index = np.searchsorted(times, waypoint_times).clip(max=len(times) - 1)
    waypoints = {"initial": initial[index], "optimised": optimised[index]}
    return times, trajectories, waypoint_times, waypoints


def fitness_data(seeds=5, iterations=200):
    rng = np.random.default_rng(0)
    history = {}
    for seed in range(seeds):
        decay = 0.155 * np.exp(-np.linspace(0, 1.7 + 0.1 * seed, iterations))
        history[str(seed)] = decay * (1 + 0.4 * rng.random(iterations))
    return history


def residual_data():
    times = np.linspace(15.0, 30.0, 1501)
    after = np.clip(times - DURATION, 0.0, None)
    ringing = np.sin(2 * np.pi * 1.3 * after)[:, None] * np.exp(-0.25 * after)[:, None]
    motion = np.where(times < DURATION, 0.05 * np.sin(2 * np.pi * 0.8 * times), 0.0)[:, None]
    gains = np.array([0.3, 1.0, 0.6, 0.15])
    return times, {
        "initial": motion + 0.6 * gains * ringing,
        "optimised": 0.3 * motion + 0.08 * gains * ringing,
    }


def tip_data():
    angles = np.linspace(0.0, 2 * np.pi, 361)
    centre, radius, height = np.array([0.7, 0.0]), 0.2, 0.3

    def circle(r):
        return np.column_stack([centre[0] + r * np.cos(angles), centre[1] + r * np.sin(angles),
                                np.full_like(angles, height)])

    initial = circle(radius)
    optimised = circle(radius + 0.006 * np.sin(5 * angles))
    control_angles = np.linspace(0.0, 2 * np.pi, 12, endpoint=False)
    control = np.column_stack([centre[0] + radius * np.cos(control_angles),
                               centre[1] + radius * np.sin(control_angles),
                               np.full(12, height)])
    rng = np.random.default_rng(1)
    moved = control + rng.uniform(-0.006, 0.006, control.shape) * np.array([1.0, 1.0, 0.2])
    return {"initial": initial, "optimised": optimised}, control, moved


def online_data():
    """Experiment C look-alike: one joint 0 -> 40 deg in 20 s, vibration predicted at 6.1 s."""
    times = np.linspace(0.0, 25.0, 2501)
    s = np.clip(times / DURATION, 0.0, 1.0)
    initial = _derivatives(times, np.deg2rad(40.0) * (10 * s**3 - 15 * s**4 + 6 * s**5))
    slow = np.clip(times - 6.1, 0.0, None)
    warp = times - 0.4 * slow * np.exp(-slow / 3.0)
    sw = np.clip(warp / DURATION, 0.0, 1.0)
    modified = _derivatives(times, np.deg2rad(40.0) * (10 * sw**3 - 15 * sw**4 + 6 * sw**5))
    growth = np.clip(times / 6.0, 0.0, None) ** 1.5
    oscillation = np.sin(2 * np.pi * 2.1 * times)
    error_initial = 0.9 * growth * oscillation * np.exp(-np.clip(times - 20.0, 0, None))
    damping = np.where(times > 6.1, np.exp(-(times - 6.1)), 1.0)
    error_modified = np.minimum(growth, 1.1) * 0.9 * oscillation * damping
    gravity = 12.0 * np.cos(initial[0])
    torque = {"initial": gravity + error_initial, "modified": gravity + 0.3 * error_modified}
    errors = {"initial": error_initial, "modified": error_modified}
    return times, initial, modified, torque, errors


def bar_data():
    return {
        "case 1": {"initial": 8.725, "quintic": 9.1, "cycloid": 10.2, "optimised": 0.21},
        "case 2": {"initial": 8.725, "quintic": 9.1, "cycloid": 10.2, "optimised": 0.93},
        "case 3": {"initial": 8.725, "quintic": 9.1, "cycloid": 10.2, "optimised": 1.7},
        "case 4": {"initial": 8.725, "cycloid": 10.2, "optimised": 2.4},  # quintic missing
    }


def scaling_data():
    swarm = np.array([8, 16, 32, 64, 128, 256, 512, 1024], dtype=float)
    return swarm, {
        "flexjax (vmap, jit)": 0.05 + 2e-4 * swarm,
        "numpy loop": 0.01 * swarm,
        "scipy solve_ivp": np.append(0.5 * swarm[:-2], [np.nan, np.nan]),
    }


def render_all(directory):
    """One sample of every figure into `directory`; returns all paths written."""
    os.makedirs(directory, exist_ok=True)
    out = []
    times, trajectories, waypoint_times, waypoints = joint_data()
    out += plots.plot_joint_trajectories(os.path.join(directory, "joints"), times, trajectories,
                                         JOINTS, waypoint_times, waypoints)
    out.append(plots.plot_fitness_history(os.path.join(directory, "fitness_seeds.png"),
                                          fitness_data(), initial_value=0.155))
    out.append(plots.plot_fitness_history(os.path.join(directory, "fitness_single.png"),
                                          fitness_data(1)["0"], initial_value=0.155))
    times, torques = residual_data()
    out.append(plots.plot_residual_torque(os.path.join(directory, "residual_torque.png"), times,
                                          torques, JOINTS, arrival_time=DURATION))
    paths, control, moved = tip_data()
    out.append(plots.plot_tip_path(os.path.join(directory, "tip_case3.png"), paths, control,
                                   moved, radius_mm=10.0, title="Case 3: endpoint error ≤ 10 mm"))
    times, initial, modified, torque, errors = online_data()
    out += plots.plot_online(os.path.join(directory, "online"), times, initial, modified, torque,
                             errors, tau_limit=1.0, trigger_times=[6.1], arrival_time=DURATION)
    out.append(plots.plot_comparison_bars(os.path.join(directory, "bars.png"), bar_data(),
                                          "residual vibration energy [J]",
                                          title="Residual vibration energy per case"))
    x, series = scaling_data()
    out.append(plots.plot_scaling(os.path.join(directory, "scaling.png"), x, series,
                                  "swarm size [particles]", "time per iteration [s]"))
    return out


def assert_png(path):
    """`path` is a PNG of real content: signature, size and pixel variance."""
    with open(path, "rb") as f:
        assert f.read(8) == PNG_SIGNATURE, path
    assert os.path.getsize(path) > MIN_BYTES, (path, os.path.getsize(path))
    pixels = mpimg.imread(path)
    assert pixels.ndim == 3 and pixels.shape[0] > 200 and pixels.shape[1] > 200
    assert float(np.var(pixels[..., :3])) > MIN_PIXEL_VARIANCE, path


@pytest.fixture(autouse=True)
def no_figure_leak():
    plt.close("all")
    yield
    assert plt.get_fignums() == [], "a plotting function left a figure open"


def test_joint_trajectories(tmp_path):
    times, trajectories, waypoint_times, waypoints = joint_data()
    paths = plots.plot_joint_trajectories(tmp_path / "a", times, trajectories, JOINTS,
                                          waypoint_times, waypoints)
    assert [os.path.basename(p) for p in paths] == [
        "a_angle.png", "a_velocity.png", "a_acceleration.png"]
    for path in paths:
        assert_png(path)


def test_joint_trajectories_without_waypoints_and_odd_joint_count(tmp_path):
    times, trajectories, _, _ = joint_data()
    pair = {k: trajectories[k] for k in ("initial", "optimised")}
    three = {k: tuple(a[:, :3] for a in v) for k, v in pair.items()}
    for path in plots.plot_joint_trajectories(tmp_path / "b", times, three, JOINTS[:3]):
        assert_png(path)
    five = {k: tuple(np.concatenate([a, a[:, :1]], axis=1) for a in v) for k, v in pair.items()}
    five["Cartesian line"] = five["initial"]  # a label outside the paper's set: palette colour
    for path in plots.plot_joint_trajectories(tmp_path / "c", times, five, [*JOINTS, "joint 5"]):
        assert_png(path)


@pytest.mark.parametrize("seeds", [1, 5, 12])
def test_fitness_history(tmp_path, seeds):
    history = fitness_data(seeds)
    if seeds == 1:
        history = history["0"]
    path = plots.plot_fitness_history(tmp_path / "fit.png", history, initial_value=0.155)
    assert path == os.fspath(tmp_path / "fit.png")
    assert_png(path)


def test_fitness_history_uneven_lengths_and_failed_evaluations(tmp_path):
    history = {"0": np.array([0.2, np.nan, 0.1, np.inf, 0.05]), "1": np.array([0.3, 0.2, 0.15])}
    assert_png(plots.plot_fitness_history(tmp_path / "fit.png", history))


def test_best_so_far_is_running_minimum_ignoring_nan():
    values = np.array([3.0, np.nan, 2.0, 5.0, 1.0])
    np.testing.assert_array_equal(plots._best_so_far(values), [3.0, 3.0, 2.0, 2.0, 1.0])


def test_residual_torque(tmp_path):
    times, torques = residual_data()
    assert_png(plots.plot_residual_torque(tmp_path / "res.png", times, torques, JOINTS,
                                          arrival_time=DURATION))


def test_tip_path(tmp_path):
    paths, control, moved = tip_data()
    assert_png(plots.plot_tip_path(tmp_path / "tip.png", paths, control, moved, title="Case 3"))
    assert_png(plots.plot_tip_path(tmp_path / "tip0.png", {"initial": paths["initial"]}, control,
                                   None))


def test_online(tmp_path):
    times, initial, modified, torque, errors = online_data()
    paths = plots.plot_online(tmp_path / "on", times, initial, modified, torque, errors, 1.0,
                              [6.1], DURATION)
    assert [os.path.basename(p) for p in paths] == [
        "on_trajectory.png", "on_torque.png", "on_torque_error.png", "on_modified.png"]
    for path in paths:
        assert_png(path)


def test_online_without_modification(tmp_path):
    times, initial, _, torque, errors = online_data()
    paths = plots.plot_online(tmp_path / "on", times, initial, None,
                              {"initial": torque["initial"]}, {"initial": errors["initial"]}, 1.0,
                              [], DURATION)
    for path in paths:
        assert_png(path)


def test_comparison_bars(tmp_path):
    assert_png(plots.plot_comparison_bars(tmp_path / "bars.png", bar_data(), "E_vib [J]"))
    linear = {"A": {"initial": 0.155, "quintic": 0.156, "cycloid": 0.186, "optimised": 0.0281}}
    assert_png(plots.plot_comparison_bars(tmp_path / "lin.png", linear, "E_vib [J]", log=False))


def test_scaling(tmp_path):
    x, series = scaling_data()
    assert_png(plots.plot_scaling(tmp_path / "scale.png", x, series, "swarm size",
                                  "time [s]"))


def test_creates_missing_directory(tmp_path):
    x, series = scaling_data()
    path = plots.plot_scaling(tmp_path / "new" / "dir" / "s.png", x, series, "n", "t [s]")
    assert_png(path)


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda d: plots.plot_scaling(d / "s.png", [1, 2, 3], {"a": [1, 2]}, "n", "t"),
         "series"),
        (lambda d: plots.plot_residual_torque(d / "r.png", np.arange(4.0),
                                              {"initial": np.zeros((4, 2))}, ["j1"], 2.0),
         "joint_names"),
        (lambda d: plots.plot_tip_path(d / "t.png", {"initial": np.zeros((5, 2))},
                                       np.zeros((3, 3))), "paths"),
        (lambda d: plots.plot_fitness_history(d / "f.png", {}), "history"),
    ],
)
def test_bad_input_names_the_argument_and_writes_nothing(tmp_path, call, field):
    with pytest.raises(ValueError, match=field):
        call(tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_failed_drawing_closes_figure_and_leaves_no_file(tmp_path, monkeypatch):
    """A failure while drawing (the figure already exists) must close it and write nothing."""

    def broken(*args, **kwargs):
        raise RuntimeError("drawing failed")

    monkeypatch.setattr(plots, "_style_axes", broken)
    x, series = scaling_data()
    with pytest.raises(RuntimeError, match="drawing failed"):
        plots.plot_scaling(tmp_path / "s.png", x, series, "n", "t [s]")
    assert list(tmp_path.iterdir()) == []
