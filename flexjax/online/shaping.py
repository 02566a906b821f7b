"""Input shaping baselines: ZV and ZVD impulse sequences convolved with a commanded trajectory.

A shaper is a sequence of impulses of amplitudes A_i at times t_i (Σ A_i = 1, t_0 = 0); the shaped
command is the convolution

    θ_s(t) = Σ_i A_i θ(t − t_i)      (and likewise θ̇_s, θ̈_s),

with θ held at its start before 0 and at its target after T, so the shaped move arrives at
T + t_last: a fixed delay (the shaper's duration). For a mode of natural frequency f_n and damping
ratio ζ, with ω_d = 2π f_n √(1 − ζ²), T_d = 2π/ω_d and K = exp(−ζπ/√(1 − ζ²)):

* ZV (zero vibration): A = [1, K]/(1 + K), t = [0, T_d/2];
* ZVD (zero vibration and derivative): A = [1, 2K, K²]/(1 + K)², t = [0, T_d/2, T_d].

The impulse times and amplitudes here are per joint, shape (m, n), so every joint can be tuned to
its own frequency.

Note on the online experiment. A shaper cancels the vibration that the *command's own*
accelerations excite at f_n. The harmonic-drive excitation of `flexjax.online.plant` is a
kinematic error of the drive, a function of the (shaped) motor angle, so shaping the command
cannot remove it; the baseline shows exactly that.

References:
    N. C. Singer and W. P. Seering, "Preshaping command inputs to reduce system vibration",
    J. Dyn. Syst. Meas. Control 112 (1990); W. Singhose, "Command shaping for flexible systems:
    a review of the first 50 years", Int. J. Precis. Eng. Manuf. 10 (2009).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Shaper", "identity_shaper", "zv_shaper", "zvd_shaper", "shaper_duration", "shape"]


class Shaper(NamedTuple):
    """An impulse sequence per joint (a pytree)."""

    times: jax.Array  # (m, n), s: impulse times, times[0] = 0, increasing
    amplitudes: jax.Array  # (m, n), 1: impulse amplitudes, summing to 1 over m


def _floats(x):
    """``x`` as a JAX array in its own float dtype (float32 stays float32 under x64), or in the
    default float for integers and Python numbers."""
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


def _ratio(damping_ratio, dtype):
    zeta = jnp.asarray(damping_ratio, dtype)
    root = jnp.sqrt(1.0 - zeta * zeta)
    return jnp.exp(-zeta * jnp.pi / root), root


def identity_shaper(n_joints: int, dtype=None) -> Shaper:
    """One unit impulse at t = 0: the unshaped command; a Shaper of (1, n) times [s] and
    amplitudes."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    return Shaper(jnp.zeros((1, n_joints), dtype), jnp.ones((1, n_joints), dtype))


def zv_shaper(frequency_hz, damping_ratio=0.0) -> Shaper:
    """ZV shaper (two impulses) for natural frequencies ``frequency_hz`` (n,) [Hz], ratio ζ.

    Args:
        frequency_hz: (n,) undamped natural frequency f_n per joint, Hz, > 0.
        damping_ratio: ζ in [0, 1), scalar or (n,).

    Returns:
        a Shaper of (2, n) times [s] and amplitudes (each column summing to 1).
    """
    f = _floats(frequency_hz)
    k, root = _ratio(damping_ratio, f.dtype)
    k = jnp.broadcast_to(k, f.shape)
    half_period = 0.5 / (f * root)  # T_d / 2
    times = jnp.stack([jnp.zeros_like(f), half_period])
    amplitudes = jnp.stack([jnp.ones_like(f), k]) / (1.0 + k)[None, :]
    return Shaper(times, amplitudes)


def zvd_shaper(frequency_hz, damping_ratio=0.0) -> Shaper:
    """ZVD shaper (three impulses per joint: a Shaper of (3, n) times [s] and amplitudes),
    arguments as :func:`zv_shaper`."""
    f = _floats(frequency_hz)
    k, root = _ratio(damping_ratio, f.dtype)
    k = jnp.broadcast_to(k, f.shape)
    half_period = 0.5 / (f * root)
    times = jnp.stack([jnp.zeros_like(f), half_period, 2.0 * half_period])
    amplitudes = jnp.stack([jnp.ones_like(f), 2.0 * k, k * k]) / ((1.0 + k) ** 2)[None, :]
    return Shaper(times, amplitudes)


def shaper_duration(shaper: Shaper) -> jax.Array:
    """Delay the shaper adds to the arrival, per joint (n,) [s]: its last impulse time."""
    return jnp.max(shaper.times, axis=0)


def shape(shaper: Shaper, trajectory: Callable, t):
    """The shaped command Σ_i A_i θ(t − t_i) and its derivatives.

    Args:
        shaper: :class:`Shaper`, (m, n).
        trajectory: ``f(tau) -> (pos, vel, acc)`` mapping times of shape (k, m, n) [s] to the
            per-joint command of the same shape [rad, rad/s, rad/s²]; it must hold its end
            values outside its duration.
        t: (k,) times [s].

    Returns:
        ``(pos, vel, acc)``, each (k, n).
    """
    t = jnp.asarray(t, shaper.times.dtype)
    tau = t[:, None, None] - shaper.times[None, :, :]
    weights = shaper.amplitudes[None, :, :]
    return tuple(jnp.sum(weights * x, axis=1) for x in trajectory(tau))
