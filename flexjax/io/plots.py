"""The paper's figure set as PNG files (Cao et al. 2019, section IV, Figs 2-19), from numpy arrays.

Every function draws one kind of figure, writes it as a PNG (``DPI`` dots per inch) and returns
the path(s) written. Inputs are plain numpy arrays (or anything ``np.asarray`` accepts); angles come
in radians and are drawn in degrees, torques in N·m, Cartesian positions in metres. Nothing here
imports jax, so plotting never touches a device.

Trajectories keep one look across all figures, as in the paper: the initial trajectory is a solid
black line, the quintic (five-order) point-to-point one grey dotted, the cycloid one grey
dash-dot and the optimised (or online-modified) one red dashed. The style is picked from the
label: a label containing "initial", "quintic" / "five-order", "cycloid", "optimi[sz]ed" /
"modified" gets that look; any other label gets a colour of its own.

Figures are built with pyplot on the non-interactive Agg backend and always closed, also when
drawing fails, so no figure is left open. A PNG is written to a temporary name and renamed into
place, so a failure never leaves a half-written file.

References: Cao et al. 2019, "Trajectory Modified in Joint Space for Vibration Suppression of
Manipulator", section IV (Figs 2-4 joint trajectories, Fig 5 fitness, Figs 6-7 residual torque,
Figs 10-13 tip paths, Figs 14-19 online prediction and DKA modification).
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Iterator, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

DPI = 120

# The paper's conventions (section IV-A: "black line is initial information, black dot line is
# five-order spline information, black dot-dash line is cycloid trajectory information, and the
# red dashed line is optimized information"); grey rather than black for the two control-group
# lines so that they stay distinguishable where all three overlap.
_RED = "#d62728"
_GREY = "0.45"
_STYLES = {
    "initial": dict(color="black", linestyle="-", linewidth=1.7, zorder=3),
    "quintic": dict(color=_GREY, linestyle=":", linewidth=2.0, zorder=4),
    "cycloid": dict(color=_GREY, linestyle="-.", linewidth=1.5, zorder=4),
    "optimised": dict(color=_RED, linestyle="--", linewidth=1.8, zorder=5),
}
_KEYWORDS = (  # checked in order: the first match wins
    ("cycloid", ("cycloid",)),
    ("quintic", ("quintic", "five-order", "fifth", "5th")),
    ("optimised", ("optimised", "optimized", "optimal", "modified")),
    ("initial", ("initial", "original")),
)
_WAYPOINT_MARKERS = {"initial": "o", "quintic": "v", "cycloid": "^", "optimised": "D"}
# Labels that match no keyword (e.g. "Cartesian line", benchmark names), in order of appearance.
_PALETTE = ("tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:cyan",
            "tab:olive", "tab:pink")
_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
# Event lines, in colours no trajectory uses.
_ARRIVAL = dict(color="tab:blue", linestyle=(0, (5, 2)), linewidth=1.1)
_TRIGGER = dict(color="tab:orange", linestyle="-", linewidth=1.2)
_BAND_COLOUR = "tab:green"

_ANGLE_UNITS = (("angle", "joint angle", "deg"), ("velocity", "joint velocity", "deg/s"),
                ("acceleration", "joint acceleration", "deg/s²"))


# ----------------------------------------------------------------------------------------------
# Helpers


def _kind(label: str) -> str | None:
    text = str(label).lower()
    for kind, words in _KEYWORDS:
        if any(word in text for word in words):
            return kind
    return None


class _Styler:
    """Line styles for one figure: the paper's look for known labels, palette colours otherwise."""

    def __init__(self) -> None:
        self._others: dict[str, int] = {}

    def line(self, label: str) -> dict:
        kind = _kind(label)
        if kind is not None:
            return dict(_STYLES[kind])
        index = self._others.setdefault(str(label), len(self._others))
        return dict(color=_PALETTE[index % len(_PALETTE)], linestyle="-", linewidth=1.5,
                    zorder=2)

    def marker(self, label: str) -> str:
        kind = _kind(label)
        if kind is not None:
            return _WAYPOINT_MARKERS[kind]
        index = self._others.setdefault(str(label), len(self._others))
        return _MARKERS[index % len(_MARKERS)]


def _array(name: str, value, ndim: int, shape: tuple | None = None) -> np.ndarray:
    """`value` as a float array of `ndim` dimensions; non-None entries of `shape` must match."""
    array = np.asarray(value, dtype=float)
    if array.ndim != ndim or (
        shape is not None and any(s is not None and s != a for s, a in zip(shape, array.shape))
    ):
        expected = "(" + ", ".join("?" if s is None else str(s) for s in (shape or (None,) * ndim))
        raise ValueError(f"{name}: expected shape {expected}{',' if ndim == 1 else ''}), "
                         f"got {array.shape}")
    return array


def _nonempty(name: str, mapping) -> Mapping:
    if not isinstance(mapping, Mapping) or len(mapping) == 0:
        raise ValueError(f"{name}: expected a non-empty dict of label -> array")
    return mapping


def _grid_shape(count: int) -> tuple[int, int]:
    """Rows and columns for one subplot per joint: a row of up to 3, then 2x2, then 3 wide."""
    if count <= 3:
        return 1, count
    if count == 4:
        return 2, 2
    return math.ceil(count / 3), 3


@contextlib.contextmanager
def _figure(path, nrows: int = 1, ncols: int = 1, *, panel=(4.6, 3.0), legend_rows: int = 0,
            **subplot_kw) -> Iterator[tuple[plt.Figure, np.ndarray]]:
    """A constrained-layout grid of axes, written to `path` on success and always closed."""
    width = panel[0] * ncols
    height = panel[1] * nrows + 0.35 * legend_rows + 0.5
    fig, axes = plt.subplots(nrows, ncols, figsize=(width, height), squeeze=False,
                             layout="constrained", **subplot_kw)
    try:
        yield fig, axes
        _write(fig, path)
    finally:
        plt.close(fig)


def _write(fig: plt.Figure, path) -> None:
    path = os.fspath(path)
    directory = os.path.dirname(path)
    if directory:
        os.makedirs(directory, exist_ok=True)
    temporary = f"{path}.tmp-{os.getpid()}"
    try:
        fig.savefig(temporary, dpi=DPI, format="png", facecolor="white")
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.remove(temporary)


def _style_axes(ax, *, grid_minor: bool = False) -> None:
    ax.grid(True, which="major", color="0.85", linewidth=0.8)
    if grid_minor:
        ax.grid(True, which="minor", color="0.93", linewidth=0.5)
    ax.set_axisbelow(True)


def _figure_legend(fig: plt.Figure, axes: Sequence, max_columns: int = 6,
                   lead: Sequence[str] = ()) -> None:
    """One legend below all panels, entries collected from every axis (first label wins).

    Labels in `lead` come first, in that order.
    """
    handles: dict[str, object] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            if not label.startswith("_"):
                handles.setdefault(label, handle)
    order = [label for label in lead if label in handles]
    order += [label for label in handles if label not in order]
    handles = {label: handles[label] for label in order}
    _fitted_legend(fig, list(handles.values()), list(handles.keys()), max_columns)


def _fitted_legend(fig: plt.Figure, handles: list, labels: list, max_columns: int = 6) -> None:
    """A figure legend below the panels with as many columns (up to `max_columns`) as fit."""
    if not handles:
        return
    renderer = fig.canvas.get_renderer()
    available = 0.98 * fig.get_figwidth() * fig.dpi
    for columns in range(min(len(handles), max_columns), 0, -1):
        legend = fig.legend(handles, labels, loc="outside lower center", ncols=columns,
                            frameon=False)
        if columns == 1 or legend.get_window_extent(renderer).width <= available:
            return
        legend.remove()


def _legend_rows(count: int, max_columns: int = 6) -> int:
    return math.ceil(count / max_columns)


def _joint_axes(axes: np.ndarray, count: int) -> list:
    """The first `count` axes of the grid, the rest hidden; each column's last gets the x axis."""
    flat = list(axes.ravel())
    for ax in flat[count:]:
        ax.set_visible(False)
    ncols = axes.shape[1]
    for index, ax in enumerate(flat[:count]):
        below = index + ncols
        if below >= count:  # nothing visible below this panel: it carries the time axis
            ax.set_xlabel("time [s]")
            ax.xaxis.set_tick_params(labelbottom=True)
    return flat[:count]


def _arrival_line(ax, arrival_time: float) -> None:
    ax.axvline(arrival_time, **_ARRIVAL, zorder=1, label=f"arrival (t = {arrival_time:g} s)")


def _trigger_lines(ax, trigger_times: Sequence[float]) -> None:
    for index, t in enumerate(trigger_times):
        ax.axvline(t, **_TRIGGER, zorder=6,
                   label="vibration predicted (DKA trigger)" if index == 0 else "_nolegend_")
        ax.annotate(f"trigger {round(t, 2):g} s", xy=(t, 1.0), xycoords=("data", "axes fraction"),
                    xytext=(3, -4), textcoords="offset points", ha="left", va="top", fontsize=8,
                    color=_TRIGGER["color"], rotation=90,
                    bbox=dict(boxstyle="round,pad=0.15", facecolor="white", edgecolor="none",
                              alpha=0.8))


def _names(joint_names, count: int) -> list[str]:
    names = [str(name) for name in (joint_names if joint_names is not None else [])]
    if len(names) != count:
        raise ValueError(f"joint_names: expected {count} names, got {len(names)}")
    return names


# ----------------------------------------------------------------------------------------------
# Figs 2-4: joint trajectories


def plot_joint_trajectories(path_prefix, times, trajectories, joint_names, waypoint_times=None,
                            waypoints=None, title: str | None = None) -> list[str]:
    """Joint angle, velocity and acceleration of several trajectories, one panel per joint.

    Args:
      path_prefix: output prefix; writes ``<prefix>_angle.png``, ``<prefix>_velocity.png`` and
        ``<prefix>_acceleration.png``.
      times: (S,) sample times [s].
      trajectories: label -> (pos (S, n) [rad], vel (S, n) [rad/s], acc (S, n) [rad/s²]), e.g.
        ``{"initial": ..., "quintic": ..., "cycloid": ..., "optimised": ...}``; drawn in this order.
      joint_names: n panel titles.
      waypoint_times: (N+2,) times [s] of the interpolation points (start and target included).
      waypoints: label -> (N+2, n) interpolation points [rad], drawn as markers on the angle plot.
      title: figure title prefix (default "Joint").

    Returns:
      The three paths written: angle, velocity, acceleration.

    References: Cao et al. 2019, Figs 2-4.
    """
    times = _array("times", times, 1)
    _nonempty("trajectories", trajectories)
    samples = times.shape[0]
    series = {}
    for label, triple in trajectories.items():
        if len(triple) != 3:
            raise ValueError(f"trajectories[{label!r}]: expected (pos, vel, acc)")
        arrays = [_array(f"trajectories[{label!r}][{i}]", a, 2, (samples, None))
                  for i, a in enumerate(triple)]
        series[label] = arrays
    count = next(iter(series.values()))[0].shape[1]
    for label, arrays in series.items():
        if any(a.shape[1] != count for a in arrays):
            raise ValueError(f"trajectories[{label!r}]: expected {count} joints in each array")
    names = _names(joint_names, count)
    marks = {}
    if waypoints:
        if waypoint_times is None:
            raise ValueError("waypoint_times: required when waypoints are given")
        waypoint_times = _array("waypoint_times", waypoint_times, 1)
        for label, points in waypoints.items():
            marks[label] = _array(f"waypoints[{label!r}]", points, 2,
                                  (waypoint_times.shape[0], count))

    prefix = os.fspath(path_prefix)
    nrows, ncols = _grid_shape(count)
    entries = len(series) + len(marks)
    paths = []
    for quantity, (suffix, name, unit) in enumerate(_ANGLE_UNITS):
        path = f"{prefix}_{suffix}.png"
        styler = _Styler()
        with _figure(path, nrows, ncols, legend_rows=_legend_rows(entries), sharex=True) as (
                fig, axes):
            panels = _joint_axes(axes, count)
            for joint, ax in enumerate(panels):
                for label, arrays in series.items():
                    ax.plot(times, np.rad2deg(arrays[quantity][:, joint]), label=str(label),
                            **styler.line(label))
                if quantity == 0:
                    for label, points in marks.items():
                        style = styler.line(label)
                        filled = _kind(label) == "initial"
                        ax.plot(waypoint_times, np.rad2deg(points[:, joint]), linestyle="none",
                                marker=styler.marker(label), markersize=5,
                                markerfacecolor=style["color"] if filled else "white",
                                markeredgecolor=style["color"], markeredgewidth=1.2,
                                zorder=style["zorder"] + 1, label=f"{label} waypoints")
                ax.set_title(names[joint])
                ax.set_ylabel(f"{suffix} [{unit}]")
                ax.set_xlim(times[0], times[-1])
                _style_axes(ax)
            _figure_legend(fig, panels)
            fig.suptitle(f"{title}: {name}" if title else name.capitalize(), fontweight="bold")
        paths.append(path)
    return paths


# ----------------------------------------------------------------------------------------------
# Fig 5: fitness history


def _best_so_far(values: np.ndarray) -> np.ndarray:
    # A failed evaluation (NaN) counts as no improvement.
    return np.minimum.accumulate(np.where(np.isnan(values), np.inf, values))


def plot_fitness_history(path, history, ylabel: str = "residual vibration energy [J]",
                         initial_value: float | None = None, title: str | None = None) -> str:
    """Best-so-far fitness per iteration, on a log scale.

    Args:
      path: output PNG path.
      history: (iterations,) fitness per iteration, or label -> (iterations,) for several seeds
        (drawn thin, with their per-iteration median bold). Each curve is turned into its running
        minimum; a seed that stopped early keeps its last best value for the remaining iterations.
      ylabel: y axis label, with units.
      initial_value: fitness of the initial trajectory, drawn as a dashed horizontal line.
      title: figure title (default "Convergence of CP-PSO").

    Returns:
      The path written. The y axis is logarithmic unless some value is not positive.

    References: Cao et al. 2019, Fig 5.
    """
    if isinstance(history, Mapping):
        _nonempty("history", history)
        runs = {str(k): _array(f"history[{k!r}]", v, 1) for k, v in history.items()}
    else:
        runs = {"": _array("history", history, 1)}
    if any(run.shape[0] == 0 for run in runs.values()):
        raise ValueError("history: expected at least one iteration")
    best = {label: _best_so_far(run) for label, run in runs.items()}
    length = max(run.shape[0] for run in best.values())
    padded = np.stack([np.pad(run, (0, length - run.shape[0]), mode="edge")
                       for run in best.values()])
    iterations = np.arange(1, length + 1)

    with _figure(path, panel=(7.0, 4.2)) as (fig, axes):
        ax = axes[0, 0]
        if len(best) == 1:
            final = padded[0, -1]
            ax.plot(iterations, padded[0], color=_RED, linewidth=2.0,
                    label=f"optimised, best so far (final {final:.4g})")
        else:
            for index, run in enumerate(best.values()):
                ax.plot(np.arange(1, run.shape[0] + 1), run, color=_RED, alpha=0.35,
                        linewidth=0.9, zorder=2,
                        label=f"individual seeds ({len(best)})" if index == 0 else "_nolegend_")
            median = np.median(padded, axis=0)
            ax.plot(iterations, median, color=_RED, linewidth=2.4, zorder=3,
                    label=f"median over {len(best)} seeds (final {median[-1]:.4g})")
        if initial_value is not None:
            ax.axhline(initial_value, color="black", linestyle="--", linewidth=1.3, zorder=1,
                       label=f"initial trajectory ({initial_value:.4g})")
        values = padded[np.isfinite(padded)]
        if initial_value is not None:
            values = np.append(values, initial_value)
        if values.size and np.all(values > 0):
            ax.set_yscale("log")
        ax.set_xlim(1, max(length, 2))
        ax.set_xlabel("iteration")
        ax.set_ylabel(ylabel)
        ax.set_title(title or "Convergence of CP-PSO (best fitness so far)", fontweight="bold")
        _style_axes(ax, grid_minor=True)
        ax.legend(loc="best", framealpha=0.9)
    return os.fspath(path)


# ----------------------------------------------------------------------------------------------
# Figs 6-7: residual joint torque


def plot_residual_torque(path, times, torques, joint_names, arrival_time: float,
                         title: str | None = None) -> str:
    """Elastic joint torque K(δ − δ*) around and after arrival, one panel per joint.

    Args:
      path: output PNG path.
      times: (S,) sample times [s].
      torques: label -> (S, n) elastic torque fluctuation [N·m], e.g. ``{"initial": ...,
        "optimised": ...}``.
      joint_names: n panel titles.
      arrival_time: time [s] the reference reaches the target; a vertical line, and the residual
        (after-arrival) part is shaded.
      title: figure title (default "Residual joint torque after arrival").

    Returns:
      The path written.

    References: Cao et al. 2019, Figs 6-7 (shoulder torque of optimised and spline trajectory).
    """
    times = _array("times", times, 1)
    _nonempty("torques", torques)
    series = {label: _array(f"torques[{label!r}]", value, 2, (times.shape[0], None))
              for label, value in torques.items()}
    count = next(iter(series.values())).shape[1]
    if any(value.shape[1] != count for value in series.values()):
        raise ValueError(f"torques: expected {count} joints in every entry")
    names = _names(joint_names, count)
    nrows, ncols = _grid_shape(count)
    styler = _Styler()
    with _figure(path, nrows, ncols, legend_rows=_legend_rows(len(series) + 2), sharex=True) as (
            fig, axes):
        panels = _joint_axes(axes, count)
        for joint, ax in enumerate(panels):
            ax.axhline(0.0, color="0.6", linewidth=0.8, zorder=1)
            for label, value in series.items():
                ax.plot(times, value[:, joint], label=str(label), **styler.line(label))
            _arrival_line(ax, arrival_time)
            if times[-1] > arrival_time:
                ax.axvspan(arrival_time, times[-1], color="0.94", zorder=0,
                           label="residual vibration (after arrival)")
            ax.set_title(names[joint])
            ax.set_ylabel("elastic torque K(δ − δ*) [N·m]")
            ax.set_xlim(times[0], times[-1])
            _style_axes(ax)
        _figure_legend(fig, panels)
        fig.suptitle(title or "Residual joint torque after arrival", fontweight="bold")
    return os.fspath(path)


# ----------------------------------------------------------------------------------------------
# Figs 10-13: tip path, top view


def plot_tip_path(path, paths, control_points, optimised_control=None, radius_mm: float = 10.0,
                  title: str | None = None) -> str:
    """Top view (x–y) of end-effector paths with the tolerance disc at each control point.

    Args:
      path: output PNG path.
      paths: label -> (S, 3) tip positions [m], e.g. ``{"initial": ..., "optimised": ...}``.
      control_points: (P, 3) the initial path's control positions [m]; each gets a green disc of
        radius `radius_mm`, drawn to scale.
      optimised_control: (P, 3) the optimised trajectory's tip positions at the control times [m],
        drawn as markers; the legend gives their largest 3-D distance to the control points.
      radius_mm: disc radius [mm] (the paper's 10 mm endpoint-error limit).
      title: figure title (default "End-effector path (top view)").

    Returns:
      The path written. Axes have equal aspect, so the discs are circles of true size.

    References: Cao et al. 2019, Figs 10-13 (and section IV-B, Case 3's 10 mm limit).
    """
    _nonempty("paths", paths)
    tips = {label: _array(f"paths[{label!r}]", value, 2, (None, 3))
            for label, value in paths.items()}
    control = _array("control_points", control_points, 2, (None, 3))
    moved = None
    if optimised_control is not None:
        moved = _array("optimised_control", optimised_control, 2, control.shape)
    radius = float(radius_mm) / 1000.0
    styler = _Styler()
    with _figure(path, panel=(6.4, 6.0), legend_rows=2) as (fig, axes):
        ax = axes[0, 0]
        for point in control:
            ax.add_patch(plt.Circle((point[0], point[1]), radius, facecolor="tab:green",
                                    alpha=0.35, edgecolor="darkgreen", linewidth=0.6, zorder=1))
        for label, tip in tips.items():
            ax.plot(tip[:, 0], tip[:, 1], label=str(label), **styler.line(label))
        ax.plot(control[:, 0], control[:, 1], linestyle="none", marker="+", color="darkgreen",
                markersize=6, zorder=2, label="control positions")
        if moved is not None:
            error_mm = 1000.0 * np.linalg.norm(moved - control, axis=1)
            inside = int(np.sum(error_mm <= radius_mm))
            ax.plot(moved[:, 0], moved[:, 1], linestyle="none", marker="x", color=_RED,
                    markersize=7, markeredgewidth=1.6, zorder=6,
                    label=f"optimised at control times\n(max error {error_mm.max():.1f} mm, "
                          f"{inside}/{len(error_mm)} in discs)")
        handles, labels = ax.get_legend_handles_labels()
        handles.insert(len(tips) + 1, Patch(facecolor="tab:green", alpha=0.35,
                                            edgecolor="darkgreen"))
        labels.insert(len(tips) + 1, f"{radius_mm:g} mm tolerance disc (to scale)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.margins(0.06)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(title or "End-effector path (top view)", fontweight="bold")
        _style_axes(ax)
        _fitted_legend(fig, handles, labels, max_columns=3)
    return os.fspath(path)


# ----------------------------------------------------------------------------------------------
# Figs 14-19: online vibration prediction and DKA modification


def _kinematics(name: str, triple, samples: int) -> list[np.ndarray]:
    if len(triple) != 3:
        raise ValueError(f"{name}: expected (pos, vel, acc)")
    return [_array(f"{name}[{i}]", a, 1, (samples,)) for i, a in enumerate(triple)]


def _angle_velocity(path, times, series: dict, trigger_times, arrival_time, title: str) -> None:
    styler = _Styler()
    entries = len(series) + 1 + (1 if trigger_times else 0)
    with _figure(path, 2, 1, panel=(8.0, 2.8), legend_rows=_legend_rows(entries),
                 sharex=True) as (fig, axes):
        panels = list(axes[:, 0])
        for quantity, ax in enumerate(panels):
            suffix, _, unit = _ANGLE_UNITS[quantity]
            for label, arrays in series.items():
                ax.plot(times, np.rad2deg(arrays[quantity]), label=label, **styler.line(label))
            _arrival_line(ax, arrival_time)
            for index, t in enumerate(trigger_times):
                ax.axvline(t, **_TRIGGER, zorder=6,
                           label="DKA trigger" if index == 0 else "_nolegend_")
            ax.set_ylabel(f"joint {suffix} [{unit}]")
            ax.set_xlim(times[0], times[-1])
            _style_axes(ax)
        panels[-1].set_xlabel("time [s]")
        _figure_legend(fig, panels)
        fig.suptitle(title, fontweight="bold")


def plot_online(path_prefix, times, initial, modified, torque, torque_error, tau_limit: float,
                trigger_times: Sequence[float], arrival_time: float) -> list[str]:
    """The online experiment: trajectory, torque, torque error with the threshold, modification.

    Args:
      path_prefix: output prefix; writes ``<prefix>_trajectory.png`` (initial angle and velocity,
        Fig 14), ``_torque.png`` (Figs 15/18), ``_torque_error.png`` (Figs 16/19) and
        ``_modified.png`` (Fig 17).
      times: (S,) sample times [s].
      initial: (pos (S,) [rad], vel (S,) [rad/s], acc (S,) [rad/s²]) of the initial trajectory.
      modified: the same for the DKA-modified trajectory, or None when nothing was triggered.
      torque: label -> (S,) joint torque [N·m], e.g. ``{"initial": ..., "modified": ...}``.
      torque_error: label -> (S,) joint torque error [N·m]; one panel per label, same y scale.
      tau_limit: torque-error threshold τ_elimit [N·m]; the band ±τ_elimit is shaded.
      trigger_times: times [s] at which vibration was predicted (the DKA switches on).
      arrival_time: time [s] the reference reaches the target.

    Returns:
      The four paths written, in the order above.

    References: Cao et al. 2019, Figs 14-19 (section IV-C; τ_elimit = 1 N·m).
    """
    times = _array("times", times, 1)
    samples = times.shape[0]
    initial = _kinematics("initial", initial, samples)
    if modified is not None:
        modified = _kinematics("modified", modified, samples)
    _nonempty("torque", torque)
    _nonempty("torque_error", torque_error)
    torque = {str(k): _array(f"torque[{k!r}]", v, 1, (samples,)) for k, v in torque.items()}
    errors = {str(k): _array(f"torque_error[{k!r}]", v, 1, (samples,))
              for k, v in torque_error.items()}
    tau_limit = float(tau_limit)
    if not tau_limit > 0:
        raise ValueError(f"tau_limit: expected a positive torque [N·m], got {tau_limit}")
    trigger_times = [float(t) for t in (trigger_times or [])]
    prefix = os.fspath(path_prefix)
    paths = [f"{prefix}_{name}.png" for name in ("trajectory", "torque", "torque_error",
                                                 "modified")]

    # Fig 14: the initial trajectory alone.
    _angle_velocity(paths[0], times, {"initial": initial}, [], arrival_time,
                    "Initial joint trajectory")

    # Figs 15 / 18: joint torque.
    styler = _Styler()
    with _figure(paths[1], panel=(8.0, 3.6), legend_rows=1) as (fig, axes):
        ax = axes[0, 0]
        for label, value in torque.items():
            ax.plot(times, value, label=label, **styler.line(label))
        _arrival_line(ax, arrival_time)
        for index, t in enumerate(trigger_times):
            ax.axvline(t, **_TRIGGER, zorder=6, label="DKA trigger" if index == 0 else "_nolegend_")
        ax.set_xlabel("time [s]")
        ax.set_ylabel("joint torque [N·m]")
        ax.set_xlim(times[0], times[-1])
        _style_axes(ax)
        _figure_legend(fig, [ax])
        fig.suptitle("Joint torque" + (" of initial and modified trajectory" if len(torque) > 1
                                       else ""), fontweight="bold")

    # Figs 16 / 19: torque error against the threshold band, one panel per trajectory.
    styler = _Styler()
    bound = max(float(np.nanmax(np.abs(v))) for v in errors.values())
    limit = 1.15 * max(bound, 1.5 * tau_limit)
    with _figure(paths[2], len(errors), 1, panel=(8.0, 2.9), legend_rows=1, sharex=True,
                 sharey=True) as (fig, axes):
        panels = list(axes[:, 0])
        for ax, (label, value) in zip(panels, errors.items()):
            ax.plot(times, value, label=f"torque error ({label})", **styler.line(label))
            ax.axhspan(-tau_limit, tau_limit, color=_BAND_COLOUR, alpha=0.13, zorder=0,
                       label=rf"$\pm\tau_{{e,\mathrm{{limit}}}}$ = ±{tau_limit:g} N·m")
            for sign in (-1.0, 1.0):
                ax.axhline(sign * tau_limit, color=_BAND_COLOUR, linestyle="--", linewidth=1.0,
                           zorder=1)
            _arrival_line(ax, arrival_time)
            _trigger_lines(ax, trigger_times)
            ax.set_title(f"{label} trajectory")
            ax.set_ylabel("torque error [N·m]")
            ax.set_ylim(-limit, limit)
            ax.set_xlim(times[0], times[-1])
            _style_axes(ax)
        panels[-1].set_xlabel("time [s]")
        _figure_legend(fig, panels, max_columns=3,
                       lead=[f"torque error ({label})" for label in errors])
        fig.suptitle("Joint torque error and vibration prediction", fontweight="bold")

    # Fig 17: initial against modified trajectory.
    series = {"initial": initial}
    if modified is not None:
        series["modified"] = modified
    _angle_velocity(paths[3], times, series, trigger_times, arrival_time,
                    "Initial and modified joint trajectory" if modified is not None
                    else "Joint trajectory (no modification triggered)")
    return paths


# ----------------------------------------------------------------------------------------------
# Summary charts


def plot_comparison_bars(path, table, ylabel: str, log: bool = True,
                         title: str | None = None) -> str:
    """Grouped bars: one group per label (e.g. a case), one bar per method.

    Args:
      path: output PNG path.
      table: label -> {method -> value}, e.g. ``{"case 1": {"initial": 8.7, "optimised": 0.3}}``.
        Methods are ordered by first appearance; a missing or NaN value leaves a gap marked "n/a".
      ylabel: y axis label, with units.
      log: logarithmic y axis (ignored, i.e. linear, when some value is not positive).
      title: figure title (default "Comparison").

    Returns:
      The path written.
    """
    _nonempty("table", table)
    groups = [str(label) for label in table]
    methods: list[str] = []
    for row in table.values():
        if not isinstance(row, Mapping):
            raise ValueError("table: expected label -> {method -> value}")
        methods.extend(str(m) for m in row if str(m) not in methods)
    if not methods:
        raise ValueError("table: expected at least one method value")
    rows = [{str(m): v for m, v in row.items()} for row in table.values()]
    values = np.array([[float(row.get(m, np.nan)) for m in methods] for row in rows])
    finite = values[np.isfinite(values)]
    logarithmic = bool(log and finite.size and np.all(finite > 0))

    width = 0.8 / len(methods)
    centres = np.arange(len(groups))
    fills = {"initial": dict(color="black"), "quintic": dict(color="0.75", hatch="..."),
             "cycloid": dict(color="0.55", hatch="//"), "optimised": dict(color=_RED)}
    bars_total = len(groups) * len(methods)
    vertical = bars_total > 8
    others = 0
    with _figure(path, panel=(max(6.0, 0.55 * bars_total + 2.0), 4.4)) as (fig, axes):
        ax = axes[0, 0]
        for index, method in enumerate(methods):
            kind = _kind(method)
            if kind is not None:
                fill = fills[kind]
            else:
                fill = dict(color=_PALETTE[others % len(_PALETTE)])
                others += 1
            heights = values[:, index]
            positions = centres + (index - (len(methods) - 1) / 2) * width
            present = np.isfinite(heights)
            container = ax.bar(positions[present], heights[present], width * 0.92, label=method,
                               edgecolor="black", linewidth=0.6, zorder=3, **fill)
            ax.bar_label(container, labels=[f"{h:.3g}" for h in heights[present]], padding=2,
                         fontsize=8, rotation=90 if vertical else 0)
            for position in positions[~present]:
                ax.annotate("n/a", xy=(position, 0.0), xycoords=("data", "axes fraction"),
                            xytext=(0, 3), textcoords="offset points", ha="center", va="bottom",
                            fontsize=8, rotation=90 if vertical else 0, color="0.4")
        if logarithmic:
            ax.set_yscale("log")
            ax.set_ylim(finite.min() / 3.0, finite.max() * (12.0 if vertical else 4.0))
        elif finite.size:
            low = min(0.0, float(finite.min()))
            ax.set_ylim(low * 1.2, max(float(finite.max()), 0.0) * (1.45 if vertical else 1.3)
                        or 1.0)
        ax.set_xticks(centres, groups)
        ax.set_ylabel(ylabel)
        ax.set_title(title or "Comparison", fontweight="bold")
        _style_axes(ax, grid_minor=logarithmic)
        ax.grid(False, axis="x", which="both")
        ax.legend(ncols=min(len(methods), 4), loc="upper left", framealpha=0.9)
    return os.fspath(path)


def plot_scaling(path, x, series, xlabel: str, ylabel: str, logx: bool = True, logy: bool = True,
                 title: str | None = None) -> str:
    """Line plot of benchmark scaling curves (e.g. run time against swarm size).

    Args:
      path: output PNG path.
      x: (K,) abscissa values.
      series: label -> (K,) values; NaN marks a missing point.
      xlabel, ylabel: axis labels, with units.
      logx, logy: logarithmic axes (each falls back to linear when some value is not positive).
      title: figure title (default "Scaling").

    Returns:
      The path written.
    """
    x = _array("x", x, 1)
    _nonempty("series", series)
    ys = {str(k): _array(f"series[{k!r}]", v, 1, x.shape) for k, v in series.items()}
    with _figure(path, panel=(7.0, 4.6), legend_rows=_legend_rows(len(ys), 4)) as (fig, axes):
        ax = axes[0, 0]
        for index, (label, y) in enumerate(ys.items()):
            ax.plot(x, y, marker=_MARKERS[index % len(_MARKERS)], markersize=5, linewidth=1.6,
                    color=_PALETTE[index % len(_PALETTE)], label=label, zorder=3)
        finite_y = np.concatenate([y[np.isfinite(y)] for y in ys.values()])
        if logx and np.all(x[np.isfinite(x)] > 0):
            ax.set_xscale("log")
        if logy and finite_y.size and np.all(finite_y > 0):
            ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(title or "Scaling", fontweight="bold")
        _style_axes(ax, grid_minor=True)
        _figure_legend(fig, [ax], max_columns=4)
    return os.fspath(path)
