"""Input-shaped baselines for the offline problem: ZVD shapers tuned to the arm's elastic modes.

A trajectory optimised for the nominal stiffness K cancels vibration at the nominal mode
frequencies; input shaping is the classical, model-light alternative: convolve the command with
impulses that cancel the response at a mode's frequency, ZVD (zero vibration and derivative)
being the shaper that tolerates frequency error best among the short ones. They cost a fixed
delay (one damped period per shaped mode), so the shaped move arrives late by that much.

Modes. With the motors held at the target θ* the links' small motion e about the static
equilibrium q* obeys M(q*) ë + D ė + (K + G(q*)) e = 0 (G = ∂g/∂q, the gravity curvature;
linearising eq. 7 of the paper), so ω_i² are the eigenvalues of (K + G, M) and the modal damping
ratios ζ_i = φ_iᵀ D φ_i / (2 ω_i φ_iᵀ M φ_i).

References: Singer & Seering 1990 (ZVD); Singhose 2009 (multi-mode shapers by convolution).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from flexjax import rollout
from flexjax.errors import check_number
from flexjax.online import shaping

SHAPED_MODES = ("first", "all")


def _mass_and_curvature_of(dyn, q):
    """M(q) and G(q) = ∂g/∂q, (n, n) each, in one compiled call (op by op, the Hessian's
    dispatch alone took seconds)."""
    return dyn.terms(q, jnp.zeros_like(q))[0], dyn.gravity_curvature(q)


_mass_and_curvature = rollout.one_shot_jit(_mass_and_curvature_of)


def mode_frequencies(problem: rollout.Problem, q=None) -> tuple[np.ndarray, np.ndarray]:
    """Natural frequencies [Hz] and damping ratios of the link modes about the static
    equilibrium at the target (or, given motor angles ``q`` (n,) [rad], at link angles
    q − δ*, δ* the target's static deflection, not re-solved at q), ascending; shapes (n,), (n,)."""
    theta = np.asarray(problem.target if q is None else q, dtype=np.float64)
    q_eq = theta - np.asarray(problem.target_deflection, dtype=np.float64)
    m, curvature = _mass_and_curvature(problem.dynamics, q_eq)
    m = np.asarray(m, dtype=np.float64)
    stiff = np.diag(np.asarray(problem.stiffness, np.float64)) + np.asarray(
        curvature, dtype=np.float64)
    # Symmetric-definite generalised eigenproblem via the Cholesky factor of M.
    chol = np.linalg.cholesky(m)
    inv = np.linalg.inv(chol)
    w2, y = np.linalg.eigh(inv @ stiff @ inv.T)
    phi = inv.T @ y
    omega = np.sqrt(np.maximum(w2, 0.0))
    d = np.diag(np.asarray(problem.damping, np.float64))
    with np.errstate(divide="ignore", invalid="ignore"):
        zeta = np.einsum("ji,jk,ki->i", phi, d, phi) / (2.0 * omega * np.einsum(
            "ji,jk,ki->i", phi, m, phi))
    # A mode with G's curvature above K's stiffness does not oscillate (the arm would sag away
    # from the target): frequency 0, damping ratio NaN.
    return omega / (2.0 * np.pi), np.where(omega > 0.0, zeta, np.nan)


def zvd(frequency_hz: float, damping_ratio: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """ZVD impulses (times (3,) [s], amplitudes (3,)) for one mode: ``shaping.zvd_shaper``'s,
    as float64 numpy (amplitudes renormalised so they sum to 1 in float64 whatever JAX's
    default float); a ValueError unless f > 0 finite and 0 <= ζ < 1 (no oscillation, no shaper)."""
    f = check_number("frequency_hz", frequency_hz, lambda x: x > 0, "> 0 [Hz]")
    zeta = check_number("damping_ratio", damping_ratio, lambda x: 0 <= x < 1, "in [0, 1)")
    s = shaping.zvd_shaper(np.array([f]), zeta)
    times = np.asarray(s.times, np.float64)[:, 0]
    amps = np.asarray(s.amplitudes, np.float64)[:, 0]
    return times, amps / amps.sum()


def convolve(*shapers) -> tuple[np.ndarray, np.ndarray]:
    """The impulse sequence of shapers applied one after another (times sorted, merged):
    ``shapers`` are (times (mᵢ,) [s], amplitudes (mᵢ,)) pairs; returns times (k,) [s] and
    amplitudes (k,), k ≤ Π mᵢ."""
    times, amps = np.zeros(1), np.ones(1)
    for t, a in shapers:
        times = (times[:, None] + np.asarray(t)[None, :]).reshape(-1)
        amps = (amps[:, None] * np.asarray(a)[None, :]).reshape(-1)
    order = np.argsort(times, kind="stable")
    times, amps = times[order], amps[order]
    keep = np.concatenate([[True], np.diff(times) > 1e-12])
    groups = np.cumsum(keep) - 1
    return times[keep], np.bincount(groups, weights=amps)


def _zvd_of_modes(frequency_hz, damping_ratio, modes: str):
    if modes not in SHAPED_MODES:
        raise ValueError(f"modes must be one of {SHAPED_MODES}, got {modes!r}")
    pick = range(1) if modes == "first" else range(len(frequency_hz))
    return convolve(*(zvd(frequency_hz[i], damping_ratio[i]) for i in pick))


def zvd_shaper(problem: rollout.Problem, modes: str = "first") -> tuple[np.ndarray, np.ndarray]:
    """ZVD for the lowest mode (``first``) or every mode convolved (``all``) of ``problem``'s arm
    at its target; returns (times (m,) [s], amplitudes (m,) summing to 1), m = 3 (``first``) or
    up to 3ⁿ (``all``), for ``rollout.make_problem(shaper=...)``."""
    return _zvd_of_modes(*mode_frequencies(problem), modes)


class ShapedBaselines(NamedTuple):
    """The ZVD baselines of a task (``shaped_problems``) and the modes they were tuned to."""

    problems: dict  # name -> rollout.Problem (simulate each with zero increments)
    frequency_hz: np.ndarray  # (n,) modes at the target, ascending
    damping_ratio: np.ndarray  # (n,)
    delay_s: float  # duration of the all-mode shaper (how much the on-time moves are shortened);
    # inf where a mode does not oscillate (then no baseline)


def shaped_problems(robot, waypoints, duration: float, problem: rollout.Problem,
                    simulation, on_time_only: bool = False) -> ShapedBaselines:
    """The ZVD baselines of a task, name → Problem in ``.problems``:

    * ``ZVD first mode, spline, late`` / ``ZVD all modes, spline, late``: the initial waypoint
      spline shaped for the lowest mode / for every mode; it arrives late by the shaper's
      duration (one damped period per shaped mode);
    * ``ZVD all modes, spline, on time`` / ``ZVD all modes, cycloid, on time``: the spline or the
      cycloid compressed to T − Δ and then shaped, so the move still arrives at T (faster, so
      larger peak speeds).

    ``problem`` is the task's nominal Problem (modes at its target); ``simulation`` the config's
    ``[simulation]`` section (dt, settle_s, newton_iterations). ``on_time_only``: only the
    variants arriving at T (they share the nominal problem's step count, hence its compiled
    simulation).
    """
    f, z = mode_frequencies(problem)
    if not np.all(f > 0.0):  # a mode that does not oscillate cannot be shaped
        return ShapedBaselines({}, f, z, math.inf)
    first, every = _zvd_of_modes(f, z, "first"), _zvd_of_modes(f, z, "all")
    delay = float(every[0][-1])
    out = {}
    for name, kind, shaper, length in (
        ("ZVD first mode, spline, late", "spline", first, duration),
        ("ZVD all modes, spline, late", "spline", every, duration),
        ("ZVD all modes, spline, on time", "spline", every, duration - delay),
        ("ZVD all modes, cycloid, on time", "cycloid", every, duration - delay),
    ):
        if length <= 0 or (on_time_only and length == duration):
            continue  # no on-time variant when the shaper outlasts the move
        out[name] = rollout.make_problem(
            robot, waypoints, length, dt=simulation.dt, settle=simulation.settle_s, kind=kind,
            newton_iterations=simulation.newton_iterations, dtype=problem.basis_pos.dtype,
            stiffness=problem.stiffness, shaper=shaper, integrator=simulation.integrator)
    return ShapedBaselines(out, f, z, delay)
