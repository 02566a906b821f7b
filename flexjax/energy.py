"""Static equilibria and residual energies of the elastic-joint arm.

References: Cao et al. 2019, eq. (12) (V_d); flexjax DESIGN §5 (E_vib, deviation form).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from flexjax import _small
from flexjax.dynamics import Dynamics


def static_deflection(
    dyn: Dynamics, stiffness: jax.Array, motor_pos: jax.Array, iterations: int = 8
) -> jax.Array:
    """Deflection δ* (n,) [rad] of the arm at rest with the motors at ``motor_pos``.

    Solves K δ = g(θ − δ) by Newton's method (Jacobian K + ∂g/∂q); the spring is far stiffer than
    gravity's gradient, so a handful of iterations reach round-off.
    """
    def body(delta, _):
        q = motor_pos - delta
        r = stiffness * delta - dyn.gravity(q)
        jac = jnp.diag(stiffness) + dyn.gravity_curvature(q)
        return delta - jnp.linalg.solve(jac, r), None

    delta0 = dyn.gravity(motor_pos) / stiffness
    delta, _ = jax.lax.scan(body, delta0, None, length=iterations)
    return delta


def elastic_energy(stiffness: jax.Array, deflection: jax.Array) -> jax.Array:
    """V_d = ½ δᵀ K δ [J] (paper eq. 12); deflection (..., n)."""
    return 0.5 * jnp.sum(stiffness * deflection * deflection, axis=-1)


# 3-point Gauss–Legendre nodes and weights on [0, 1].
_GL3_NODES = 0.5 + 0.5 * np.array([-np.sqrt(0.6), 0.0, np.sqrt(0.6)])
_GL3_WEIGHTS = np.array([5.0, 8.0, 5.0]) / 18.0


def vibration_energy(
    dyn: Dynamics,
    stiffness: jax.Array,
    motor_pos: jax.Array,
    deflection: jax.Array,
    deflection_rate: jax.Array,
    static: jax.Array,
    motor_vel: jax.Array | None = None,
) -> jax.Array:
    """Residual vibration energy E_vib [J] about the static equilibrium with motors at rest.

    E_vib = T + V(δ) − V(δ*) with V the elastic plus gravitational potential, in deviation form
    so float32 keeps its digits: with e = δ − δ* and K δ* = g(q*) the linear terms cancel exactly,

        E_vib = ½ q̇ᵀ M(q) q̇ + ½ eᵀ K e + ∫₀¹ (1 − s) eᵀ G(q* − s e) e ds,   G = ∂g/∂q,

    the integral by 3-point Gauss–Legendre (exact to O(|e|⁷)). Zero only at rest in equilibrium.

    Args:
      motor_pos: (n,) θ, held fixed (the target after arrival).
      deflection, deflection_rate: (n,) δ, δ̇.
      static: (n,) δ* = static_deflection(dyn, K, motor_pos).
      motor_vel: (n,) θ̇ (default zero).
    """
    q = motor_pos - deflection
    qd = -deflection_rate if motor_vel is None else motor_vel - deflection_rate
    mass, _ = dyn.terms(q, jnp.zeros_like(q))
    kinetic = 0.5 * _small.matmul(qd, _small.matmul(mass, qd))
    e = deflection - static
    q_star = motor_pos - static

    def potential_along(s):  # V_g(q* − s e)
        return dyn.potential(q_star - s * e)

    def curvature(s):  # d²/ds² V_g(q* − s e) = eᵀ G(q* − s e) e
        first = lambda u: jax.jvp(potential_along, (u,), (jnp.ones_like(u),))[1]  # noqa: E731
        return jax.jvp(first, (s,), (jnp.ones_like(s),))[1]

    nodes = jnp.asarray(_GL3_NODES, e.dtype)
    weights = jnp.asarray(_GL3_WEIGHTS, e.dtype)
    curv = jax.vmap(curvature)(nodes)
    gravity_dev = jnp.sum(weights * (1.0 - nodes) * curv)
    return kinetic + 0.5 * jnp.sum(stiffness * e * e) + gravity_dev
