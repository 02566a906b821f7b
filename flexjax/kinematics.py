"""Tip kinematics for Cartesian tasks: circle control points, inverse kinematics, endpoint errors.

Forward kinematics is ``Dynamics.tip_position`` (pure JAX, checked against MuJoCo C's
``site_xpos``). This module adds what experiment B needs:

* :func:`circle_points`: the P control positions uniformly spaced on a horizontal circle;
* :func:`solve_ik`: damped least-squares inverse kinematics of a sequence of tip positions, each
  warm-started from the previous solution, with redundancy resolved by a null-space pull towards a
  rest posture;
* :func:`circle_waypoints`: the closed circle as joint waypoints (start = target = control point 0,
  interior waypoints = control points 1..P−1), with a reachability check;
* :func:`endpoint_errors`: the Cartesian error of (optimised) waypoints at the control points, the
  quantity bounded by case 3 / case 4's constraint (10 mm). Pure JAX, vmapped over a swarm.

References: Cao et al., "Trajectory Modified in Joint Space for Vibration Suppression of
Manipulator" (2019), §IV.B (12 control positions on a circle of centre [0.7, 0] m, radius 0.2 m;
penalty g_3 = sign(10 − |ΔP_err|)); flexjax DESIGN §4–§5.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from flexjax.dynamics import Dynamics
from flexjax.errors import ConfigError

__all__ = [
    "DEFAULT_IK_POSTURE",
    "IK_TOLERANCE_M",
    "circle_points",
    "circle_waypoints",
    "default_ik_posture",
    "endpoint_errors",
    "solve_ik",
]

#: A control point counts as reachable when the IK residual is at most this [m] (0.1 mm).
IK_TOLERANCE_M = 1e-4

#: Initial and rest posture of the IK per built-in robot, in degrees, generalised-coordinate order.
#: See `default_ik_posture` for how they were chosen.
DEFAULT_IK_POSTURE: dict[str, tuple[float, ...]] = {
    "lbr4": (0.0, 45.0, 0.0, -90.0),
    "iiwa7dof": (0.0, 45.0, 0.0, -90.0, 0.0, 45.0, 0.0),
    "single": (0.0,),
}


def default_ik_posture(robot_name: str) -> np.ndarray:
    """The default IK start / rest posture (n,) [rad] of a built-in robot.

    ``lbr4`` and ``iiwa7dof``: ``q1 = q3 (= q5 = q7) = 0``, shoulder pitched forward by
    ``q2 = 45°`` and the elbow bent "up" by ``q4 = −90°`` (positive q2 tilts the upper arm towards
    +x, negative q4 bends the forearm further forward and down), so the elbow sits above the
    shoulder–tip line and the tip lies in front of the arm, near the middle of experiment B's
    circle (lbr4 tip at (0.669, 0, 0.285) m). ``iiwa7dof`` bends the wrist by ``q6 = 45°`` so
    that the flange points straight down. ``single``: 0.

    Experiment B on ``lbr4`` (wrist locked straight): the tip's distance d from the shoulder
    (z = 0.36 m) fixes the elbow, d² = a² + b² + 2ab cos q4 with a = 0.42 m, b = 0.526 m, so the
    circle (centre [0.7, 0], r = 0.2 m) needs |q4| from ~36° at its far point 0 (0.9 m out) to
    ~117° at its near point 6 (0.5 m out), whatever the redundancy does. Its plane is reachable
    for 0.069 m <= z <= 0.651 m; conditioning is best at shoulder height (smallest singular value
    of the position Jacobian over the lap 0.126 m/rad at z = 0.36, 0.125 at z = 0.4, 0.105 at 0.2,
    0.057 at 0.1; always smallest at the far point, nearest the stretched-arm singularity). At the
    configs' 0.4 m the near point's |q4| = 117.1° is 2.9° inside the LBR iiwa's ±120° limit
    (joint limits are not modelled); z = 0.26 or 0.46 m gives 4.1° for a 6% lower minimum
    singular value.

    Raises:
      ConfigError: (field ``robot.model``) if the name is not a built-in.
    """
    try:
        return np.deg2rad(np.asarray(DEFAULT_IK_POSTURE[robot_name], dtype=np.float64))
    except KeyError:
        raise ConfigError(
            "robot.model",
            f"no default IK posture for {robot_name!r}: built-ins are "
            f"{', '.join(DEFAULT_IK_POSTURE)}; pass q_init explicitly",
        ) from None


def circle_points(
    center_xy: Sequence[float], height: float, radius: float, n_points: int
) -> np.ndarray:
    """Control positions uniformly spaced on a horizontal circle (numpy, setup time).

    Point k lies at angle φ_k = 2πk/P from the +x direction: point 0 is at
    ``(cx + r, cy, height)`` and the points run **counter-clockwise seen from above** (from +x
    towards +y, positive about world +z).

    Args:
      center_xy: (2,) centre (x, y) [m].
      height: z of the circle's plane [m].
      radius: > 0 [m].
      n_points: P >= 1 control positions.

    Returns:
      (P, 3) positions [m], float64.

    References: Cao et al. 2019, §IV.B ("12 control positions ... uniformly distributed").
    """
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    cx, cy = (float(c) for c in center_xy)
    phi = 2.0 * np.pi * np.arange(n_points) / n_points
    return np.stack(
        [cx + radius * np.cos(phi), cy + radius * np.sin(phi), np.full(n_points, float(height))],
        axis=-1,
    )


def _null_projector(jac: jax.Array) -> jax.Array:
    """(n, n) orthogonal projector onto the null space of the (3, n) position Jacobian.

    Taken from the SVD (right singular vectors 3..n−1) rather than I − J⁺J, so it is an exact
    projector with J N = 0 even at a singularity, where (J Jᵀ)⁻¹ does not exist. Zero if n <= 3.
    """
    _, _, vh = jnp.linalg.svd(jac, full_matrices=True)
    null = vh[jac.shape[0] :]  # (n − 3, n)
    return null.T @ null


def _ik_point(dyn, q0, target, q_rest, damping, null_gain, max_step_m, iterations):
    """Damped least-squares iterations for one tip target from q0; returns (q, residual [m])."""
    tip_jacobian = jax.jacfwd(dyn.tip_position)
    eye3 = jnp.eye(3, dtype=q0.dtype)

    def step(q, _):
        err = target - dyn.tip_position(q)
        # Clamp the Cartesian step: far from the solution the linearisation is poor.
        norm = jnp.sqrt(jnp.sum(err * err))
        err = err * jnp.minimum(1.0, max_step_m / jnp.maximum(norm, max_step_m))
        jac = tip_jacobian(q)  # (3, n)
        task = jac.T @ jnp.linalg.solve(jac @ jac.T + damping**2 * eye3, err)
        # The exact projector keeps J · (null-space term) = 0, so the pull towards q_rest never
        # biases the converged tip position (with the damped J# it would, by ~λ² (JJᵀ)⁻¹).
        null = _null_projector(jac) @ (q_rest - q)
        return q + task + null_gain * null, None

    q, _ = jax.lax.scan(step, q0, None, length=iterations)
    diff = dyn.tip_position(q) - target
    return q, jnp.sqrt(jnp.sum(diff * diff))


@functools.partial(jax.jit, static_argnames=("iterations",))
def _solve_ik(dyn, targets, q_init, q_rest, damping, null_gain, max_step_m, iterations):
    def point(q_prev, target):
        q, res = _ik_point(dyn, q_prev, target, q_rest, damping, null_gain, max_step_m, iterations)
        return q, (q, res)

    _, (q, residual) = jax.lax.scan(point, q_init, targets)
    return q, residual


def solve_ik(
    dyn: Dynamics,
    targets,
    q_init,
    q_rest=None,
    damping: float = 1e-2,
    iterations: int = 100,
    null_gain: float = 0.5,
    max_step_m: float = 0.1,
) -> tuple[jax.Array, jax.Array]:
    """Inverse kinematics of a sequence of tip positions, solved in order (jitted).

    Each target is solved by ``iterations`` damped least-squares (Levenberg–Marquardt) steps

        Δq = Jᵀ (J Jᵀ + λ² I)⁻¹ e + k_N N (q_rest − q),     e = p_target − p_tip(q),

    with J = ∂p_tip/∂q from ``jax.jacfwd(dyn.tip_position)``, λ = ``damping`` [m] (keeps the step
    bounded near singularities), e clamped to ``max_step_m`` per step, and N the exact projector
    onto J's null space. The targets run in a ``lax.scan``; each starts from the previous solution
    (the first from ``q_init``), so the joint path follows one IK branch (no elbow flip between
    neighbours).

    Redundancy (``lbr4``: 4 joints for a 3-D position, one self-motion; ``iiwa7dof``: 7, four) is
    resolved by the null-space pull towards ``q_rest``: at convergence the solution is the point of
    the self-motion manifold nearest (locally) to q_rest. Without it the self-motion is whatever
    the iterations leave, and drifts with the history: the same control point solved at the start
    and at the end of a closed lap gives different joint angles, so the lap would not close, and
    the posture can wander towards joint limits. With it each target maps to one posture, which
    varies continuously along the path and stays near a comfortable one.

    Args:
      dyn: the robot's dynamics (only ``tip_position`` is used).
      targets: (P, 3) tip positions [m].
      q_init: (n,) start of the first solve [rad].
      q_rest: (n,) posture the redundancy is pulled towards [rad]; default ``q_init``.
      damping: λ [m] of the damped least squares, > 0.
      iterations: fixed iteration count per target (static).
      null_gain: k_N in (0, 1], fraction of the null-space error removed per step.
      max_step_m: largest Cartesian error used in one step [m].

    Returns:
      q: (P, n) joint angles [rad]; residual: (P,) final tip error |p_tip(q_k) − target_k| [m]
      (for reachable targets ~1e-15 m in float64 with the defaults; a large value means
      unreachable, or not converged in ``iterations``).

    References: Cao et al. 2019, §IV.B (joint angles of the control positions as waypoints);
    Nakamura & Hanafusa 1986 / Wampler 1986 (damped least squares); Liégeois 1977 (gradient
    projection onto the null space).
    """
    targets = jnp.asarray(targets)
    q_init = jnp.asarray(q_init, dtype=targets.dtype)
    n = dyn.chain.n_joints
    if targets.ndim != 2 or targets.shape[1] != 3:
        raise ValueError(f"targets must have shape (P, 3), got {targets.shape}")
    if q_init.shape != (n,):
        raise ValueError(f"q_init must have shape ({n},), got {q_init.shape}")
    q_rest = q_init if q_rest is None else jnp.asarray(q_rest, dtype=targets.dtype)
    if q_rest.shape != (n,):
        raise ValueError(f"q_rest must have shape ({n},), got {q_rest.shape}")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    dt = targets.dtype
    return _solve_ik(
        dyn,
        targets,
        q_init,
        q_rest,
        jnp.asarray(damping, dt),
        jnp.asarray(null_gain, dt),
        jnp.asarray(max_step_m, dt),
        iterations=int(iterations),
    )


def circle_waypoints(dyn: Dynamics, circle_cfg, q_init) -> tuple[np.ndarray, np.ndarray]:
    """Joint waypoints of experiment B's closed circle, from IK of its control points.

    The lap starts and ends at control point 0; the interior waypoints are control points
    1..P−1 (N = P − 1). The null-space rest posture is ``q_init``.

    Args:
      dyn: the robot's dynamics.
      circle_cfg: a `flexjax.io.config.CircleConfig` (``center_m``, ``height_m``, ``radius_m``,
        ``control_points``).
      q_init: (n,) IK start and rest posture [rad], e.g. ``default_ik_posture("lbr4")``.

    Returns:
      waypoints: (P + 1, n) [rad], rows 0..P−1 the IK solutions of control points 0..P−1 and row
      P a copy of row 0 (the trajectory's start A = target B); control_points: (P, 3) [m].

    Raises:
      ConfigError: (field ``task.circle``) if a control point's IK residual exceeds
        `IK_TOLERANCE_M` (0.1 mm).
    """
    points = circle_points(
        circle_cfg.center_m, circle_cfg.height_m, circle_cfg.radius_m, circle_cfg.control_points
    )
    q, residual = solve_ik(dyn, points, q_init)
    q, residual = np.asarray(q), np.asarray(residual)
    for k, (p, r) in enumerate(zip(points, residual)):
        if not r <= IK_TOLERANCE_M:  # also catches NaN
            raise ConfigError(
                "task.circle",
                f"control point {k} at ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m is unreachable: "
                f"IK residual {r * 1e3:.1f} mm (tolerance {IK_TOLERANCE_M * 1e3:g} mm)",
            )
    return np.concatenate([q, q[:1]], axis=0), points


def endpoint_errors(dyn: Dynamics, waypoints: jax.Array, control_points) -> jax.Array:
    """Tip distance from each control position at its (possibly optimised) waypoint.

    Waypoint rows 0..P−1 belong to control points 0..P−1 (row 0 is the start A; row P = N+1, the
    target B, equals row 0 on a closed circle and is not counted twice). Pure JAX: jit-, vmap- and
    grad-able; the distance has gradient 0 (not NaN) where it is exactly zero.

    Args:
      dyn: the robot's dynamics.
      waypoints: (..., N + 2, n) joint waypoints [rad], N + 2 = P + 1; any leading batch axes.
      control_points: (P, 3) control positions [m].

    Returns:
      (..., P) distances |p_tip(w_k) − c_k| [m].

    References: Cao et al. 2019, §IV.B, case 3 (|ΔP_err,j| <= 10 mm); flexjax DESIGN §5.
    """
    waypoints = jnp.asarray(waypoints)
    control_points = jnp.asarray(control_points)
    p = control_points.shape[0]
    if waypoints.shape[-2] != p + 1:
        raise ValueError(
            f"waypoints must have P + 1 = {p + 1} rows (closed circle of {p} control points), "
            f"got shape {waypoints.shape}"
        )
    at_points = waypoints[..., :p, :]
    batch = at_points.shape[:-1]  # (..., P)
    tips = jax.vmap(dyn.tip_position)(at_points.reshape((-1, at_points.shape[-1])))
    tips = tips.reshape(batch + (3,))
    diff = tips - jnp.broadcast_to(control_points, tips.shape)
    sq = jnp.sum(diff * diff, axis=-1)
    positive = sq > 0
    # Double `where`: sqrt's derivative at 0 is inf, which would turn the gradient into NaN.
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)
