"""Constraint penalties for the CP-PSO fitness (paper eq. 15).

    F(x) = f(x) + K_penalty Σ_j [min(0, g_j(x))]²                                    (15)

Constraints are passed as *margins*: one number per constraint, ≥ 0 when it is satisfied and < 0
when violated (how far inside the limit). The paper's g_j is sign(margin_j) (eq. 25 for the joint
increments; §IV.B case 3, unnumbered, for the end-point errors), so its penalty is K_penalty ×
(number of violated constraints); `smooth_penalty` squares the violation itself instead, which has a
gradient.

Case 4 of the paper (joint increments and Cartesian end-point errors together) writes the
constraint as g_2 + g_3: with one satisfied (+1) and one violated (−1) the sum is 0 and the
violation goes unpunished. Here both families are penalised in full: concatenate their margins
(or add two `sign_penalty` calls), i.e. K Σ_j min(0, g_2j)² + K Σ_k min(0, g_3k)².

The simulator-based objective f lives elsewhere; this module only scores constraints.

References: Cao et al., "Trajectory Modified in Joint Space for Vibration Suppression of
Manipulator", eqs. (15), (25), (26) and §IV.B cases 1–4; flexjax DESIGN §5.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

#: Paper's penalty factor K_penalty (§IV, "K_penalty = 100").
PAPER_PENALTY_WEIGHT = 100.0
#: Paper's bound on each interpolation-point increment, 2° (eq. 25), in rad.
PAPER_MAX_INCREMENT = math.radians(2.0)
#: Paper's bound on each Cartesian control-point error, 10 mm, in m (§IV.B case 3, unnumbered:
#: g₃,ⱼ = sign(10 − |ΔP_err,j|)).
PAPER_MAX_ENDPOINT_ERROR = 0.010


def _align(value, margins: jax.Array) -> jax.Array:
    # Explicit broadcasting (rank promotion is an error in flexjax): a scalar, or a vector over
    # the trailing constraint axis, is lifted to the rank of `margins`.
    value = jnp.asarray(value, margins.dtype)
    if value.ndim == 0:
        return value
    if value.ndim > margins.ndim:
        raise ValueError(f"penalty: cannot align shape {value.shape} with {margins.shape}")
    return jnp.reshape(value, (1,) * (margins.ndim - value.ndim) + value.shape)


def _batch_weight(weight, penalty_sum: jax.Array) -> jax.Array:
    weight = jnp.asarray(weight, penalty_sum.dtype)
    if weight.shape not in ((), penalty_sum.shape):
        raise ValueError(
            f"penalty: weight must be a scalar or of batch shape {penalty_sum.shape}, "
            f"got {weight.shape}"
        )
    return weight


def sign_penalty(margins: jax.Array, weight=PAPER_PENALTY_WEIGHT) -> jax.Array:
    """Paper's penalty: weight · Σ_j min(0, sign(margin_j))² = weight · #violated.

    A margin of exactly 0 counts as satisfied (sign 0). A NaN margin gives a NaN penalty, which
    CP-PSO then counts as +inf fitness (a failed check is never taken as satisfied).

    Args:
      margins: (..., m) constraint margins, g_j = sign(margin_j); ≥ 0 is satisfied.
      weight: K_penalty, a scalar or of batch shape (...); default the paper's 100.

    Returns:
      (...) penalty, to be added to the objective f.

    References: Cao et al., eqs. (15), (25); §IV.B case 3.
    """
    margins = jnp.asarray(margins)
    g = jnp.sign(margins)
    total = jnp.sum(jnp.square(jnp.minimum(0.0, g)), axis=-1)
    return _batch_weight(weight, total) * total


def smooth_penalty(margins: jax.Array, weight=PAPER_PENALTY_WEIGHT, scale=1.0) -> jax.Array:
    """Differentiable penalty: weight · Σ_j (min(0, margin_j) / scale_j)².

    Zero inside the feasible set, quadratic in the violation outside, with a continuous first
    derivative, for gradient methods. `scale` sets the violation that costs `weight` (e.g. the
    limit itself, so that exceeding 2° by 2° costs K_penalty).

    Args:
      margins: (..., m) constraint margins; ≥ 0 is satisfied.
      weight: scalar or (...) penalty factor.
      scale: scalar or (m,) positive violation scale, in the margins' units.

    Returns:
      (...) penalty.

    References: Cao et al., eq. (15) with g_j = margin_j / scale_j instead of its sign.
    """
    margins = jnp.asarray(margins)
    violation = jnp.minimum(0.0, margins) / _align(scale, margins)
    total = jnp.sum(jnp.square(violation), axis=-1)
    return _batch_weight(weight, total) * total


def increment_margins(increments: jax.Array, max_increment=PAPER_MAX_INCREMENT) -> jax.Array:
    """Margins of the joint-increment constraint |Δθ_j^k| ≤ max (paper case 2, eq. 25).

    Args:
      increments: (..., N, n) interpolation-point increments Δθ [rad], N points, n joints.
      max_increment: scalar or (n,) per-joint bound [rad]; default the paper's 2°.

    Returns:
      (..., N·n) margins max − |Δθ| [rad], point-major (point k, joint j at k·n + j).

    References: Cao et al., eq. (25).
    """
    increments = jnp.asarray(increments)
    if increments.ndim < 2:
        raise ValueError(
            f"increment_margins: increments must be (..., N, n), got {increments.shape}"
        )
    margins = _align(max_increment, increments) - jnp.abs(increments)
    return jnp.reshape(margins, increments.shape[:-2] + (-1,))


def endpoint_margins(errors: jax.Array, max_error=PAPER_MAX_ENDPOINT_ERROR) -> jax.Array:
    """Margins of the Cartesian constraint |ΔP_err| ≤ max at each control point (§IV.B case 3).

    Args:
      errors: (..., P) end-point position error [m] at each of P control points (a distance,
        ≥ 0).
      max_error: scalar or (P,) bound [m]; default the paper's 10 mm.

    Returns:
      (..., P) margins max − error [m].

    References: Cao et al., §IV.B case 3 (unnumbered).
    """
    errors = jnp.asarray(errors)
    if errors.ndim < 1:
        raise ValueError(f"endpoint_margins: errors must be (..., P), got {errors.shape}")
    return _align(max_error, errors) - errors


def satisfied(margins: jax.Array) -> jax.Array:
    """Whether every constraint holds (all margins ≥ 0; NaN counts as violated).

    Args:
      margins: (..., m) constraint margins.

    Returns:
      (...) bool.
    """
    return jnp.all(jnp.asarray(margins) >= 0.0, axis=-1)
