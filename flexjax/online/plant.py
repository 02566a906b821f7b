"""Simulated plant of the online experiment: elastic joints behind a harmonic drive with a
kinematic transmission error, and a noisy joint torque sensor (DESIGN §7, paper §IV.C).

Physical model. A harmonic drive does not pass the motor angle θ to its output exactly: the
flexspline's tooth engagement adds a *kinematic transmission error*, periodic in the drive's
angle. flexjax models it as one harmonic of the output angle,

    e(θ) = ε sin(2π ν θ),        θ_eff = θ + e(θ),

so the spring (the joint's elasticity, between drive output and link) is stretched by
θ_eff − q rather than θ − q:

    M(q) q̈ + C(q, q̇) q̇ + g(q) = K (θ_eff − q) + D (θ̇_eff − q̇).

θ_eff is what is handed to the integrator as the prescribed motor angle, with its derivatives by
the chain rule (φ = 2π ν θ):

    θ̇_eff = θ̇ (1 + 2π ν ε cos φ),
    θ̈_eff = θ̈ (1 + 2π ν ε cos φ) − (2π ν)² ε θ̇² sin φ.

The error acts as a periodic torque of amplitude K ε whose frequency ν |θ̇| is proportional to the
joint speed: at low speed the link just follows the ripple (torque error ≈ 0); as ν|θ̇| nears the
joint's natural frequency f_n the quasi-steady torque fluctuation grows like K ε r²/(1 − r²),
r = ν|θ̇|/f_n, and at resonance only damping and the sweep rate bound it. ν (cycles per radian of
output) stands for gear ratio × harmonic order of the wave generator's error: ν = 77 /rad is 484
cycles per output revolution, e.g. the 2nd harmonic of a 1:242 drive (typical ratios 50-160 with
errors up to the 4th harmonic span 100-640 cycles/rev).

Torque sensor (paper eq. 16). The sensor sits between drive output and link and measures the
torque carried by the elastic element: τ_meas = K (θ_eff − q) + D (θ̇_eff − q̇) + noise, white
Gaussian of standard deviation σ, sampled at 1 kHz. (The damper term is included because a sensor
sees the whole transmitted torque; it is 2 ζ r ≤ 2 % of the elastic term for the values below.)
The integrator's state is the deflection δ = θ_eff − q itself, so τ_meas = K δ + D δ̇ + noise,
with no cancellation of large numbers. τ_theo = M(θ) θ̈ + C(θ, θ̇) θ̇ + g(θ), the rigid model's
inverse dynamics along the *commanded* trajectory; τ_err = τ_theo − τ_meas.

Parameters for paper experiment C (robot ``single``: J = 2 kg m², K = 2000 Nm/rad,
f_n = √(K/J)/2π = 5.033 Hz; quintic 0 → 40° in T = 20 s, peak speed 1.875 · 40°/20 s =
3.75°/s = 0.06545 rad/s):

* ν = f_n / θ̇_peak = 76.90 cycles/rad (the config's 77 is 0.1 % above): the excitation reaches
  resonance at the initial trajectory's peak speed (t = T/2), approaching it from below.
* K ε = 0.2 Nm (ε = 1.0e-4 rad = 0.0057°). The torque error's quasi-steady amplitude is
  K ε r²/(1 − r²): it crosses τ_elimit = 1 Nm where r = 0.91 and Algorithm 1 (1 Nm, 1 s, 5
  rising crests) fires at 8.47-8.58 s (noise seeds 0-49; paper: 6.1 s), and the unmodified error
  grows to 5.9 Nm near 11.7 s (paper: "obvious vibration" above 2 Nm). Why not 6.1 s: there
  r = 0.72, which needs K ε ≈ 0.9 Nm, i.e. ε = 0.026°; but ε is also the drive's static position
  error at the target (ε sin(2π ν θ_B), |sin| = 0.999 for 40°), which the 0.01° arrival tolerance
  of the experiment cannot absorb; and at 0.9 Nm the DKA's catch-up acceleration, which must
  again run near the initial peak speed, fires twice more and the arm does not settle by T + 2 s.
* ζ = 1 % of critical damping (D = 2 ζ √(K J) = 1.26 Nm s/rad), the top of the usual 0.2-1 %
  for harmonic drives with torque sensors: the vibration left at the switch (peaks of about 2.0 Nm)
  decays with time constant 1/(ζ ω_n) = 3.2 s, to within the 0.01° band before T (0.5 %:
  6.3 s, and the link is still up to 0.011° off at T + 2 s).
* σ = 0.05 Nm sensor noise: 5 % of τ_elimit, so noise alone never fires the monitor.

References:
    Cao et al., "Trajectory modified in joint space for vibration suppression of manipulator",
    IEEE Access 2019, eq. (16), §IV.C; flexjax DESIGN §7.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from flexjax.dynamics import Dynamics

__all__ = [
    "DEFAULT_DAMPING_RATIO",
    "PlantParams",
    "plant_params",
    "mass_matrix",
    "nominal_frequency",
    "damping_for_ratio",
    "resonant_cycles_per_rad",
    "transmission_drive",
    "measured_torque",
    "theoretical_torque",
]


#: Damping ratio ζ of the joints when the config gives none (fraction of critical damping).
DEFAULT_DAMPING_RATIO = 0.01


class PlantParams(NamedTuple):
    """Numeric parameters of the simulated plant (a pytree; n joints)."""

    stiffness: jax.Array  # (n,), Nm/rad: joint stiffness K
    damping: jax.Array  # (n,), Nm s/rad: spring-parallel damping D
    transmission_error: jax.Array  # (n,), rad: amplitude ε of e(θ) = ε sin(2π ν θ)
    cycles_per_rad: jax.Array  # (n,), 1/rad: ν, error cycles per radian of output angle
    noise_std: jax.Array  # (n,), Nm: torque sensor noise σ


def _joint(x, like):
    """A joint-shaped (n,) parameter reshaped to broadcast against ``like`` (..., n)."""
    return jnp.reshape(x, (1,) * (like.ndim - 1) + x.shape)


def mass_matrix(robot, pos) -> np.ndarray:
    """M(θ) (n, n) [kg m²] of ``robot`` (a `flexjax.robot.Robot`) at ``pos`` θ (n,) [rad], from
    MuJoCo C, host side.

    Setup-time helper: an eager JAX evaluation of a 7-joint chain costs seconds.
    """
    import mujoco

    model = robot.mj_model
    data = mujoco.MjData(model)
    data.qpos[:] = np.asarray(pos, np.float64)
    mujoco.mj_forward(model, data)
    mass = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, mass)
    return mass


def nominal_frequency(robot, stiffness, pos) -> np.ndarray:
    """Per-joint nominal natural frequency f_j = √(K_j / M_jj(θ)) / 2π (n,) [Hz] for K (n,)
    [Nm/rad] at θ = ``pos`` (n,) [rad], host side.

    Exact for one joint; for a chain, the frequency of joint j with every other joint held, a
    decoupled estimate for tuning excitations and shapers.
    """
    mass = np.diag(mass_matrix(robot, pos))
    return np.sqrt(np.asarray(stiffness, np.float64) / mass) / (2.0 * np.pi)


def damping_for_ratio(robot, stiffness, pos, damping_ratio) -> np.ndarray:
    """Spring-parallel damping D_j = 2 ζ √(K_j M_jj(θ)) (n,) [Nm s/rad] for damping ratio ζ,
    stiffness K (n,) [Nm/rad] and motor angles ``pos`` θ (n,) [rad]."""
    mass = np.diag(mass_matrix(robot, pos))
    critical = 2.0 * np.sqrt(np.asarray(stiffness, np.float64) * mass)
    return np.asarray(damping_ratio, np.float64) * critical


def resonant_cycles_per_rad(frequency_hz, peak_speed) -> np.ndarray:
    """ν = f_n / |θ̇_peak| [1/rad]: the error reaches resonance at the trajectory's peak speed."""
    speed = np.maximum(np.abs(np.asarray(peak_speed, float)), 1e-12)
    return np.asarray(frequency_hz, float) / speed


def plant_params(
    stiffness,
    damping,
    excitation_amplitude_Nm,
    cycles_per_rad,
    noise_std_Nm,
    excited=None,
    dtype=None,
) -> PlantParams:
    """Builds :class:`PlantParams` (host side).

    Args:
        stiffness: (n,) K [Nm/rad].
        damping: (n,) D [Nm s/rad].
        excitation_amplitude_Nm: K ε [Nm], scalar or (n,): the excitation torque amplitude; the
            kinematic error amplitude is ε = amplitude / K.
        cycles_per_rad: ν [1/rad], scalar or (n,).
        noise_std_Nm: σ [Nm], scalar or (n,).
        excited: optional (n,) bool mask of the joints that carry the error (default all).
        dtype: float dtype (default JAX's default float).

    Raises:
        ValueError: for a negative amplitude or noise, a non-positive stiffness or ν.
    """
    k = np.asarray(stiffness, np.float64).reshape(-1)
    n = k.shape[0]
    amp = np.broadcast_to(np.asarray(excitation_amplitude_Nm, np.float64), (n,))
    nu = np.broadcast_to(np.asarray(cycles_per_rad, np.float64), (n,))
    sigma = np.broadcast_to(np.asarray(noise_std_Nm, np.float64), (n,))
    d = np.broadcast_to(np.asarray(damping, np.float64), (n,))
    mask = np.ones(n, bool) if excited is None else np.asarray(excited, bool).reshape(n)
    for name, value, ok in (
        ("stiffness", k, np.all(k > 0)),
        ("damping", d, np.all(d >= 0)),
        ("excitation_amplitude_Nm", amp, np.all(amp >= 0)),
        ("cycles_per_rad", nu, np.all(nu > 0)),
        ("noise_std_Nm", sigma, np.all(sigma >= 0)),
    ):
        if not (ok and np.all(np.isfinite(value))):
            raise ValueError(f"{name}: out of range, got {value}")
    dtype = jnp.result_type(float) if dtype is None else dtype
    as_ = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return PlantParams(
        stiffness=as_(k),
        damping=as_(d),
        transmission_error=as_(np.where(mask, amp / k, 0.0)),
        cycles_per_rad=as_(nu),
        noise_std=as_(sigma),
    )


def transmission_drive(params: PlantParams, pos, vel, acc):
    """The drive output θ_eff = θ + ε sin(2π ν θ) and its two time derivatives (chain rule).

    Args:
        params: :class:`PlantParams`.
        pos, vel, acc: commanded motor-side θ [rad], θ̇ [rad/s], θ̈ [rad/s²], shape (..., n).

    Returns:
        ``(pos_eff, vel_eff, acc_eff)``, each (..., n): what the spring sees.
    """
    eps = _joint(params.transmission_error, pos)
    w = _joint(2.0 * jnp.pi * params.cycles_per_rad, pos)
    phase = w * pos
    s, c = jnp.sin(phase), jnp.cos(phase)
    gain = 1.0 + eps * w * c  # dθ_eff/dθ
    return pos + eps * s, vel * gain, acc * gain - eps * w * w * vel * vel * s


def measured_torque(params: PlantParams, deflection, deflection_rate, noise):
    """Torque sensor reading K δ + D δ̇ + σ ξ [Nm], δ = θ_eff − q, ξ standard normal (..., n)."""
    return (
        _joint(params.stiffness, deflection) * deflection
        + _joint(params.damping, deflection) * deflection_rate
        + _joint(params.noise_std, noise) * noise
    )


def theoretical_torque(dyn: Dynamics, pos, vel, acc):
    """Rigid-model inverse dynamics M(θ) θ̈ + C(θ, θ̇) θ̇ + g(θ) [Nm] along the command (n,)."""
    mass, bias = dyn.terms(pos, vel)
    return mass @ acc + bias
