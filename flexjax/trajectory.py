"""Joint-space trajectories that are linear in their waypoints: spline, quintic and cycloid bases.

The optimised trajectory passes through N interior waypoints at constant time intervals
t_k = k T/(N+1), k = 0..N+1, with the start A at k = 0 and the target B at k = N+1. Between
waypoints it is the C² cubic spline with zero end velocity (clamped); the first and last segments
are replaced by quintics that keep the spline's position, velocity and acceleration at t_1 and
t_N but also bring the acceleration to zero at t = 0 and t = T.

Every trajectory here is linear in its waypoint values, so for a fixed time grid we build basis
matrices once (numpy, float64) and evaluate θ, θ̇, θ̈ for any batch of waypoints as one matrix
product (jnp, jit/vmap/grad-able).

References: Cao et al., "Trajectory Modified in Joint Space for Vibration Suppression of
Manipulator" (2019), section IV.A; flexjax DESIGN §4.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

__all__ = [
    "Basis",
    "cycloid_basis",
    "evaluate",
    "initial_waypoints",
    "quintic_basis",
    "spline_basis",
    "waypoint_times",
    "waypoints_from_increments",
]


class Basis(NamedTuple):
    """Linear maps from waypoint values to θ, θ̇, θ̈ sampled at S times.

    For waypoints W of shape (K, n_joints) [rad], ``pos @ W`` is θ [rad], ``vel @ W`` is θ̇ [rad/s]
    and ``acc @ W`` is θ̈ [rad/s²] at the S sample times. K = N+2 for :func:`spline_basis`
    (columns A, w_1..w_N, B) and K = 2 for the point-to-point bases (columns A, B).
    """

    pos: np.ndarray  # shape=(S, K), dimensionless.
    vel: np.ndarray  # shape=(S, K), [1/s].
    acc: np.ndarray  # shape=(S, K), [1/s²].


# Quintic Hermite basis on u ∈ [0, 1]: rows are the weights of (y0, y0', y0'', y1, y1', y1'')
# (derivatives in u), columns the coefficients of u^0..u^5.
_QUINTIC_HERMITE = np.array(
    [
        [1.0, 0.0, 0.0, -10.0, 15.0, -6.0],
        [0.0, 1.0, 0.0, -6.0, 8.0, -3.0],
        [0.0, 0.0, 0.5, -1.5, 1.5, -0.5],
        [0.0, 0.0, 0.0, 10.0, -15.0, 6.0],
        [0.0, 0.0, 0.0, -4.0, 7.0, -3.0],
        [0.0, 0.0, 0.0, 0.5, -1.0, 0.5],
    ]
)
# Cubic Hermite basis on u ∈ [0, 1]: rows weight (y0, y0', y1, y1'), columns u^0..u^3.
_CUBIC_HERMITE = np.array(
    [
        [1.0, 0.0, -3.0, 2.0],
        [0.0, 1.0, -2.0, 1.0],
        [0.0, 0.0, 3.0, -2.0],
        [0.0, 0.0, -1.0, 1.0],
    ]
)


# Places the cubic's (y0, y0', y1, y1') weights among the quintic's six end conditions.
_CUBIC_TO_QUINTIC_ENDS = np.eye(6)[[0, 1, 3, 4]]


def _check_hermite_tables() -> None:
    """Each basis polynomial must interpolate exactly one end condition."""
    for table, order in ((_QUINTIC_HERMITE, 3), (_CUBIC_HERMITE, 2)):
        ends = []
        for u in (0.0, 1.0):
            for d in range(order):
                ends.append(_powers(np.array([u]), table.shape[1], d)[0] @ table.T)
        assert np.allclose(np.stack(ends, axis=1), np.eye(table.shape[0]))


def _powers(u: np.ndarray, n_coeffs: int, derivative: int) -> np.ndarray:
    """(S, n_coeffs) matrix of d^derivative/du^derivative of u^p, p = 0..n_coeffs-1."""
    p = np.arange(n_coeffs)
    factor = np.ones(n_coeffs)
    for i in range(derivative):
        factor = factor * (p - i)
    exponent = np.maximum(p - derivative, 0)
    return factor[None, :] * u[:, None] ** exponent[None, :]


_check_hermite_tables()


def _check_grid(duration: float, n_waypoints: int) -> tuple[float, int]:
    duration = float(duration)
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive finite number of seconds, got {duration}")
    if int(n_waypoints) != n_waypoints or n_waypoints < 0:
        raise ValueError(f"n_waypoints must be a non-negative integer, got {n_waypoints}")
    return duration, int(n_waypoints)


def _check_times(times) -> np.ndarray:
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 1:
        raise ValueError(f"times must be one-dimensional (S,), got shape {times.shape}")
    return times


def waypoint_times(duration: float, n_waypoints: int) -> np.ndarray:
    """Knot times t_k = k T/(N+1), k = 0..N+1.

    Args:
      duration: T [s], the trajectory duration.
      n_waypoints: N, the number of interior waypoints.

    Returns:
      (N+2,) knot times [s], from 0 to T.

    References: Cao et al. 2019, section IV.A (constant time interval).
    """
    duration, n = _check_grid(duration, n_waypoints)
    return np.arange(n + 2, dtype=np.float64) * (duration / (n + 1))


def initial_waypoints(start, target, n_waypoints: int) -> np.ndarray:
    """Initial waypoints on the smooth curve A + (B − A)(3s² − 2s³), s = k/(N+1).

    Args:
      start: (n_joints,) start configuration A [rad].
      target: (n_joints,) target configuration B [rad].
      n_waypoints: N, the number of interior waypoints.

    Returns:
      (N+2, n_joints) waypoints [rad]: rows A, w_1..w_N, B.

    References: Cao et al. 2019, section IV.A ("three-order spline at constant time interval").
    """
    start = np.asarray(start, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if start.ndim != 1 or start.shape != target.shape:
        raise ValueError(
            f"start and target must be (n_joints,) vectors of equal length, "
            f"got {start.shape} and {target.shape}"
        )
    for name, v in (("start", start), ("target", target)):
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be finite joint angles [rad], got {v.tolist()}")
    _, n = _check_grid(1.0, n_waypoints)
    s = np.arange(n + 2, dtype=np.float64) / (n + 1)
    blend = 3.0 * s**2 - 2.0 * s**3
    return start[None, :] + (target - start)[None, :] * blend[:, None]


def _clamped_knot_derivatives(n_waypoints: int, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Maps from waypoint values to the clamped cubic spline's θ̇ and θ̈ at every knot.

    Returns (velocity, acceleration), each (N+2, N+2): row k gives θ̇(t_k) [1/s] resp. θ̈(t_k)
    [1/s²] as a combination of the N+2 waypoint values. The end accelerations are set to zero:
    they belong to the quintic end segments, not to the cubic spline.
    """
    k = n_waypoints + 2
    eye = np.eye(k)
    # Slope equations of a C² cubic spline on a uniform grid:
    # m_{k-1} + 4 m_k + m_{k+1} = 3 (y_{k+1} − y_{k-1}) / h, and m_0 = m_{N+1} = 0 (clamped).
    system = np.eye(k)
    rhs = np.zeros((k, k))
    interior = np.arange(1, k - 1)
    system[interior, interior] = 4.0
    system[interior, interior - 1] = 1.0
    system[interior, interior + 1] = 1.0
    rhs[interior] = 3.0 / step * (eye[interior + 1] - eye[interior - 1])
    velocity = np.linalg.solve(system, rhs)
    # θ̈ at the left end (u = 0) of the cubic Hermite segment starting at each interior knot.
    acceleration = np.zeros((k, k))
    acceleration[interior] = (
        6.0 * (eye[interior + 1] - eye[interior]) / step**2
        - (4.0 * velocity[interior] + 2.0 * velocity[interior + 1]) / step
    )
    return velocity, acceleration


def spline_basis(times, duration: float, n_waypoints: int) -> Basis:
    """Basis of the waypoint spline: clamped C² cubic inside, quintic first and last segments.

    The first segment [t_0, t_1] is the quintic with θ = A, θ̇ = θ̈ = 0 at t_0 and the cubic
    spline's θ, θ̇, θ̈ at t_1; the last segment [t_N, t_{N+1}] likewise at t_N and t_{N+1}, so the
    whole trajectory is C² with zero velocity and acceleration at both ends. With N = 1 both
    segments are quintics meeting at w_1 with the spline's velocity and acceleration; with N = 0
    it is the point-to-point quintic. Times outside [0, T] are clamped: θ = A for t ≤ 0, θ = B for
    t ≥ T, with zero velocity and acceleration.

    Args:
      times: (S,) sample times [s].
      duration: T [s].
      n_waypoints: N, the number of interior waypoints.

    Returns:
      :class:`Basis` with (S, N+2) matrices; columns are A, w_1..w_N, B.

    References: Cao et al. 2019, section IV.A; flexjax DESIGN §4.
    """
    duration, n = _check_grid(duration, n_waypoints)
    times = _check_times(times)
    step = duration / (n + 1)
    velocity, acceleration = _clamped_knot_derivatives(n, step)
    eye = np.eye(n + 2)

    clamped = np.clip(times, 0.0, duration)
    segment = np.clip(np.floor(clamped / step).astype(np.int64), 0, n)
    u = np.clip(clamped / step - segment, 0.0, 1.0)
    left, right = segment, segment + 1
    # End conditions of each sample's segment, in u-derivatives (d/du = h d/dt): (S, 6, N+2).
    ends = np.stack(
        [
            eye[left],
            step * velocity[left],
            step**2 * acceleration[left],
            eye[right],
            step * velocity[right],
            step**2 * acceleration[right],
        ],
        axis=1,
    )
    is_quintic = (segment == 0) | (segment == n)
    out = []
    for derivative in range(3):
        quintic = _powers(u, 6, derivative) @ _QUINTIC_HERMITE.T  # (S, 6)
        cubic = _powers(u, 4, derivative) @ _CUBIC_HERMITE.T  # (S, 4)
        weights = np.where(is_quintic[:, None], quintic, cubic @ _CUBIC_TO_QUINTIC_ENDS)
        row = np.einsum("sc,sck->sk", weights, ends) / step**derivative
        out.append(row)
    pos, vel, acc = out
    outside = (times <= 0.0) | (times >= duration)
    vel = np.where(outside[:, None], 0.0, vel)
    acc = np.where(outside[:, None], 0.0, acc)
    return Basis(pos=pos, vel=vel, acc=acc)


def _point_to_point_basis(times, duration: float, blend) -> Basis:
    """Basis with columns [A, B] for θ = A + (B − A) f(s), s = t/T; blend(s) gives f, f', f''."""
    duration, _ = _check_grid(duration, 0)
    times = _check_times(times)
    s = np.clip(times / duration, 0.0, 1.0)
    f, df, ddf = blend(s)
    outside = (times <= 0.0) | (times >= duration)
    vel = np.where(outside, 0.0, df / duration)
    acc = np.where(outside, 0.0, ddf / duration**2)
    return Basis(
        pos=np.stack([1.0 - f, f], axis=1),
        vel=np.stack([-vel, vel], axis=1),
        acc=np.stack([-acc, acc], axis=1),
    )


def quintic_basis(times, duration: float) -> Basis:
    """Point-to-point quintic θ = A + (B − A)(10s³ − 15s⁴ + 6s⁵), s = t/T.

    Zero velocity and acceleration at both ends; clamped to A / B outside [0, T].

    Args:
      times: (S,) sample times [s].
      duration: T [s].

    Returns:
      :class:`Basis` with (S, 2) matrices; columns are A, B.

    References: flexjax DESIGN §4 (baselines).
    """

    def blend(s):
        return (
            10.0 * s**3 - 15.0 * s**4 + 6.0 * s**5,
            30.0 * s**2 - 60.0 * s**3 + 30.0 * s**4,
            60.0 * s - 180.0 * s**2 + 120.0 * s**3,
        )

    return _point_to_point_basis(times, duration, blend)


def cycloid_basis(times, duration: float) -> Basis:
    """Cycloid θ = A + (B − A)(s − sin(2πs)/(2π)), s = t/T.

    Zero velocity and acceleration at both ends; clamped to A / B outside [0, T].

    Args:
      times: (S,) sample times [s].
      duration: T [s].

    Returns:
      :class:`Basis` with (S, 2) matrices; columns are A, B.

    References: flexjax DESIGN §4 (baselines).
    """

    def blend(s):
        angle = 2.0 * np.pi * s
        return (
            s - np.sin(angle) / (2.0 * np.pi),
            1.0 - np.cos(angle),
            2.0 * np.pi * np.sin(angle),
        )

    return _point_to_point_basis(times, duration, blend)


def evaluate(basis: Basis, waypoints):
    """θ, θ̇, θ̈ at the basis' sample times for (a batch of) waypoints.

    Args:
      basis: :class:`Basis` with (S, K) matrices (numpy or jax).
      waypoints: (..., K, n_joints) waypoint values [rad] (numpy or jax).

    Returns:
      (pos [rad], vel [rad/s], acc [rad/s²]), each (..., S, n_joints) jax arrays.

    References: flexjax DESIGN §4 (one matrix product per particle batch).
    """
    waypoints = jnp.asarray(waypoints)
    if not jnp.issubdtype(waypoints.dtype, jnp.floating):
        waypoints = waypoints.astype(jnp.result_type(float))
    return tuple(
        jnp.einsum("sk,...kn->...sn", jnp.asarray(m, dtype=waypoints.dtype), waypoints)
        for m in (basis.pos, basis.vel, basis.acc)
    )


def waypoints_from_increments(base_waypoints, increments):
    """Waypoints with increments Δθ added to the interior rows; start and target stay fixed.

    Args:
      base_waypoints: (N+2, n_joints) base waypoints [rad], e.g. :func:`initial_waypoints`.
      increments: (..., N, n_joints) waypoint increments Δθ [rad] (the decision variables).

    Returns:
      (..., N+2, n_joints) waypoints [rad].

    References: Cao et al. 2019, section IV.A; flexjax DESIGN §4 (decision variables).
    """
    base_waypoints = jnp.asarray(base_waypoints)
    increments = jnp.asarray(increments)
    k, n_joints = base_waypoints.shape
    if increments.ndim < 2 or increments.shape[-2:] != (k - 2, n_joints):
        raise ValueError(
            f"increments must have shape (..., {k - 2}, {n_joints}), got {increments.shape}"
        )
    pad = [(0, 0)] * (increments.ndim - 2) + [(1, 1), (0, 0)]
    padded = jnp.pad(increments, pad)
    return jnp.broadcast_to(base_waypoints, padded.shape) + padded
