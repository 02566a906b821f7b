"""Vibration prediction criterion (paper Algorithm 1) as a streaming, jittable step.

The joint torque error ``tau_err = tau_theo - tau_meas`` (eq. 16) arrives one sample at a time
(1 kHz). The paper's two conditions, as flexjax reads them (DESIGN.md §7):

* condition 1, an *occurrence*: a crest of ``|tau_err|`` whose peak is above ``tau_limit``
  (tau_elimit); one crest is one occurrence, however many local maxima noise puts on it (below);
* condition 2: ``k_limit`` occurrences in a row, each higher than the previous one and each
  within ``dt_limit`` (Delta t_limit, strict ``<``) of the previous one. A crest that is not higher
  than the last, or comes too late, restarts the count at 1 with itself. Crests below the
  threshold neither count nor break a run (a vibrating signal passes through zero between its
  peaks; ``dt_limit`` is what bounds the gaps). The criterion fires as soon as the ``k_limit``-th
  rising crest is seen and stays fired (latched) until :func:`monitor_reset`.

Peak definition (a decision, with its reason). Sensor noise is white up to the Nyquist frequency
(500 Hz at 1 kHz), the vibration it must not be confused with is narrow-band at the arm's natural
frequencies (a few Hz to tens of Hz: DESIGN.md §3 quotes 15-55 Hz, experiment C's joint rings at
5 Hz). On the raw samples, white noise of sigma = 0.3 tau_limit exceeds the threshold in about
9e-4 of all samples (17 times in 20 s); nearly every exceedance is a local maximum, and chance
runs of five rising ones less than 1 s apart fire the criterion in 1.13 % +- 0.11 % of 20 s
records (measured over 10,000 records, 1 kHz): over the 1 % budget. A minimum peak
separation or a wider peak window would not help, because noise exceedances are already isolated.
The amplitude of a vibration is not a property of one sample, so flexjax takes peaks of the
*centred moving average* of ``tau_err`` over ``smooth_samples`` samples (default 3, i.e. 3 ms):
it divides the noise sigma by sqrt(3), moving the threshold from 3.3 sigma to 5.8 sigma
(exceedance probability 8e-9 per sample; no false fire in 10,000 records), and keeps 96.1 % of a
55 Hz oscillation's amplitude (99.97 % at 5 Hz). The centred window is linear-phase, so a peak
stays at its sample. ``smooth_samples=1`` gives the raw definition. Below, tau_bar is the
smoothed error and sigma_s = sigma / sqrt(smooth_samples) its noise.

One occurrence per crest (a decision, with its reason). Near its top a crest is flat: a 5 Hz
crest of 1 Nm stays within 0.03 Nm (sigma_s of experiment C's sigma = 0.05 Nm sensor) of its
peak for +-8 ms, within 0.17 Nm (sigma_s at sigma = 0.3 Nm) for +-19 ms, so noise puts several
local maxima on it, and counting each as an occurrence lets one or two crests pass for
``k_limit`` rising ones. (It did: experiment C fired at 8.264 s on a maximum at 8.252 s and four
more on the next crest within 10 ms, against 8.588 s without noise, five real crests; over
noise seeds 0-49 it fired anywhere in 8.15-8.90 s; and a decaying 5 Hz oscillation with
sigma = 0.05 Nm noise fired in every record.) So a crest is one occurrence:

* a local maximum of ``|tau_bar|`` (``norm`` mode: of the weighted norm) above ``tau_limit``
  *opens* a crest if the crest before has ended; it becomes the latest occurrence and is compared
  with the crest before, as above;
* later maxima on the same crest do not count again: a higher one *replaces* the occurrence's
  amplitude and time (the crest's amplitude is its highest maximum so far) and the run is
  re-evaluated against the crest before, so a crest whose first maximum was not higher than the
  previous crest still counts as rising once a later one is; lower ones are ignored;
* a crest ends when tau_bar swings to the other side: in ``"any"`` mode when the joint's tau_bar
  changes sign (or reaches 0) relative to its value at the last occurrence; in ``"norm"`` mode
  when the weighted inner product ``sum_j w_j tau_bar_j(t) tau_bar_j(t_occ)`` with the vector at
  the last occurrence is <= 0 (for a vibration in one mode shape, tau = phi a(t), that is the sign
  change of a(t); noise on the other joints is orthogonal to the crest's direction to first
  order). ``|tau|`` has two crests per period, one on each side of zero, so each half-period is
  one crest at any frequency.

Alternatives rejected, on the arms' range of about 2-55 Hz (``|tau|`` crests every 1/(2 f): 250 ms
down to 9 ms). A refractory window after each occurrence cannot be one constant: the noisy top of
a 2 Hz crest (+-38 ms within sigma_s = 0.17 Nm of a 1.5 Nm peak) is longer than a whole 55 Hz
crest, so any window either still splits slow crests or merges fast ones, and setting it per
frequency needs the frequency. A magnitude hysteresis (a new crest only after ``|tau_bar|`` fell
below, say, tau_limit / 2) is frequency-free but weaker on both ends: at sigma = 0.3 tau_limit
the band is only 2.9 sigma_s, so noise on a long 2 Hz crest crosses it both ways (200 noise seeds,
2 Hz, amplitude growing 0.5 Nm per crest: 69 % of fires within one crest of the noise-free one,
against 100 % with the sign rule); at 55 Hz and large amplitude consecutive samples can step over
the band (slope 2 pi f A h = 1.7 Nm per sample at 5 Nm), skipping a re-arm and merging crests,
which a sign change cannot do; and in ``"norm"`` mode the noise floor of the norm,
sigma_s sqrt(n) = 0.46 Nm (RMS) for 7 joints at sigma = 0.3 Nm, sits at the re-arm level. To
fake the sign rule, noise must carry tau_bar across zero from a crest above tau_limit,
5.8 sigma_s at sigma = 0.3 tau_limit.

What noise still does (not crest counting, and the same under any counting rule): a crest's
amplitude is the largest of its noisy smoothed samples, biased up by 1.1-1.6 sigma_s and
scattered by 0.55-0.7 sigma_s (5 Hz, 1-1.5 Nm, sigma = 0.05-0.3 Nm). So a crest just below
``tau_limit`` can count, firing one crest early (experiment C, noise seeds 0-49: 8.467-8.580 s,
against 8.588 s without noise, crests 0.105 s apart), and where the crest-to-crest growth is
not large against the scatter a rising comparison can fail and restart the run, firing late (at
sigma = 0.3 Nm and 0.1 Nm growth per crest only about a third of the records fire within one
crest of the noise-free time, at 0.5 Nm per crest all of 200; at sigma = 0.05 Nm, 0.1 Nm per
crest suffices, as in experiment C).

Assumption: ``tau_err`` oscillates about zero (it is the deviation from the rigid model; in
experiment C its mean over 1 s windows is below 0.05 Nm). An oscillation riding on an offset
larger than its amplitude never swings and is one long crest, so it does not fire. (Already a
smaller offset b makes the crests alternate between A + b and A - b, which breaks "each higher
than the previous" in any reading once 2 |b| exceeds the growth per crest; remove known offsets
before the monitor.)

Streaming delay. The average centred on sample k - r (r = (smooth_samples - 1) / 2) is known at
sample k, and deciding that it is a local maximum needs the next one, so a maximum at sample j is
seen at sample j + r + 1 (one sample for the raw definition). The state remembers the maximum's
own time; ``fired`` becomes true at the step that sees the maximum that completes the run (the
first maximum of the ``k_limit``-th rising crest without noise, possibly a later, higher one of
that crest with noise).

Modes (static): ``"any"`` applies the criterion to every joint separately and fires when any
joint does (the state's per-channel arrays have one entry per joint); ``"norm"`` applies it once
to the weighted norm ``sqrt(sum_j w_j tau_j^2)`` of the smoothed errors (one channel).

References:
    Cao et al., "Trajectory modified in joint space for vibration suppression of manipulator",
    IEEE Access 2019, section III.B.1, eq. (16) and Algorithm 1.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = [
    "MonitorParams",
    "MonitorState",
    "monitor_params",
    "monitor_init",
    "monitor_step",
    "monitor_reset",
    "monitor_scan",
]

_MODES = ("any", "norm")


class MonitorParams(NamedTuple):
    """Numeric parameters of the criterion (a pytree; vmap over it to sweep thresholds)."""

    tau_limit: jax.Array  # () or (c,), Nm: tau_elimit, condition 1
    dt_limit: jax.Array  # () or (c,), s: Delta t_limit, largest gap between occurrences
    k_limit: jax.Array  # () or (c,), int32: occurrences of rising amplitude that fire
    weights: jax.Array  # (n,), 1: joint weights w_j of the "norm" mode (unused by "any")


class MonitorState(NamedTuple):
    """Streaming state. n joints, w = smooth_samples, c channels (n for "any", 1 for "norm")."""

    tau_window: jax.Array  # (w, n), Nm: the last w torque errors, oldest first
    time_window: jax.Array  # (w,), s: their sample times
    n_seen: jax.Array  # (), int32: samples seen, saturating at w + 2
    mag_prev2: jax.Array  # (c,), Nm: smoothed magnitude two steps ago
    mag_prev1: jax.Array  # (c,), Nm: smoothed magnitude one step ago (the peak candidate)
    tau_prev1: jax.Array  # (n,), Nm: smoothed torque errors one step ago (the candidate's)
    time_prev1: jax.Array  # (), s: sample time of the candidate
    crest_tau: jax.Array  # (n,), Nm: smoothed torque errors at the last occurrence
    armed: jax.Array  # (c,), bool: the latest crest has ended (a new one may open)
    count: jax.Array  # (c,), int32: run length up to and including the latest crest
    last_amp: jax.Array  # (c,), Nm: the latest crest's amplitude (its highest maximum so far)
    last_time: jax.Array  # (c,), s: time of that maximum
    prev_count: jax.Array  # (c,), int32: run length up to the crest before (0: none)
    prev_amp: jax.Array  # (c,), Nm: the crest before's amplitude
    prev_time: jax.Array  # (c,), s: its time
    fired: jax.Array  # (c,), bool: latched per-channel result of Algorithm 1
    fire_time: jax.Array  # (c,), s: time of the peak that fired the channel (inf if none)


def monitor_params(n_joints: int, tau_limit=1.0, dt_limit=1.0, k_limit=5, weights=None):
    """Builds :class:`MonitorParams`; defaults are the paper's (1 Nm, 1 s, 5), unit weights.

    Raises:
        ValueError: at construction, for a non-positive limit or weights of the wrong shape.
    """
    dtype = jnp.result_type(float)
    if weights is None:
        weights = jnp.ones((n_joints,), dtype)
    weights = jnp.asarray(weights, dtype)
    if weights.shape != (n_joints,):
        raise ValueError(f"weights: expected shape ({n_joints},), got {weights.shape}")
    for name, value in (("tau_limit", tau_limit), ("dt_limit", dt_limit), ("k_limit", k_limit)):
        if not isinstance(value, jax.core.Tracer) and not bool(jnp.all(jnp.asarray(value) > 0)):
            raise ValueError(f"{name}: must be > 0, got {value}")
    return MonitorParams(
        tau_limit=jnp.asarray(tau_limit, dtype),
        dt_limit=jnp.asarray(dt_limit, dtype),
        k_limit=jnp.asarray(k_limit, jnp.int32),
        weights=weights,
    )


def _channels(n_joints: int, mode: str) -> int:
    if mode not in _MODES:
        raise ValueError(f"mode: must be one of {_MODES}, got {mode!r}")
    return n_joints if mode == "any" else 1


def monitor_init(n_joints: int, *, mode: str = "any", smooth_samples: int = 3, dtype=None):
    """Initial :class:`MonitorState` for ``n_joints`` joints.

    Args:
        n_joints: number of joints n.
        mode: ``"any"`` or ``"norm"`` (static; pass the same to :func:`monitor_step`).
        smooth_samples: odd length w of the centred moving average (module docstring); 1 = raw.
        dtype: float dtype (default: JAX's default float).
    """
    if smooth_samples < 1 or smooth_samples % 2 != 1:
        raise ValueError(f"smooth_samples: must be an odd integer >= 1, got {smooth_samples}")
    c = _channels(n_joints, mode)
    dtype = jnp.result_type(float) if dtype is None else dtype
    zeros_c = jnp.zeros((c,), dtype)
    inf_c = jnp.full((c,), jnp.inf, dtype)
    return MonitorState(
        tau_window=jnp.zeros((smooth_samples, n_joints), dtype),
        time_window=jnp.zeros((smooth_samples,), dtype),
        n_seen=jnp.zeros((), jnp.int32),
        mag_prev2=zeros_c,
        mag_prev1=zeros_c,
        tau_prev1=jnp.zeros((n_joints,), dtype),
        time_prev1=jnp.zeros((), dtype),
        crest_tau=jnp.zeros((n_joints,), dtype),
        armed=jnp.ones((c,), bool),
        count=jnp.zeros((c,), jnp.int32),
        last_amp=zeros_c,
        last_time=-inf_c,
        prev_count=jnp.zeros((c,), jnp.int32),
        prev_amp=zeros_c,
        prev_time=-inf_c,
        fired=jnp.zeros((c,), bool),
        fire_time=inf_c,
    )


def monitor_reset(state: MonitorState) -> MonitorState:
    """Restarts the criterion (after a switch to a DKA trajectory), so it can fire again.

    The signal history (moving-average window, peak candidate, ``armed``) is kept: those are
    measurements, and keeping them means no samples are blind after the reset. The run is
    cleared, and the crest in progress (the one that fired, when the loop resets at a fire) is
    closed: ``last_amp = +inf`` stops its later maxima from replacing it, so the new run starts
    at the next crest, as it would without noise.
    """
    return state._replace(
        count=jnp.zeros_like(state.count),
        last_amp=jnp.full_like(state.last_amp, jnp.inf),
        last_time=jnp.full_like(state.last_time, -jnp.inf),
        prev_count=jnp.zeros_like(state.prev_count),
        prev_amp=jnp.zeros_like(state.prev_amp),
        prev_time=jnp.full_like(state.prev_time, -jnp.inf),
        fired=jnp.zeros_like(state.fired),
        fire_time=jnp.full_like(state.fire_time, jnp.inf),
    )


def monitor_step(params: MonitorParams, state: MonitorState, t, tau_err, *, mode: str = "any"):
    """One sample of Algorithm 1.

    Args:
        params: :class:`MonitorParams`.
        state: :class:`MonitorState` from :func:`monitor_init` with the same ``mode``.
        t: sample time, s, shape (); increasing from call to call.
        tau_err: torque error tau_theo - tau_meas (eq. 16), Nm, shape (n,).
        mode: ``"any"`` or ``"norm"`` (static).

    Returns:
        ``(state, fired)``: the new state and a bool scalar, true once any channel has fired
        (latched until :func:`monitor_reset`). ``state.fired`` holds the per-channel flags.
    """
    n = tau_err.shape[-1]
    c = _channels(n, mode)
    if state.count.shape != (c,) or state.tau_window.shape[1:] != (n,):
        raise ValueError(
            f"state: built for {state.tau_window.shape[1:]} joints and {state.count.shape} "
            f"channels, but mode={mode!r} with {n} joints needs ({c},) channels"
        )
    w = state.tau_window.shape[0]
    dtype = state.tau_window.dtype
    t = jnp.asarray(t, dtype)
    tau_err = jnp.asarray(tau_err, dtype)

    tau_window = jnp.concatenate([state.tau_window[1:], tau_err[None, :]], axis=0)
    time_window = jnp.concatenate([state.time_window[1:], t[None]], axis=0)
    n_seen = jnp.minimum(state.n_seen + 1, w + 2)
    smoothed = jnp.mean(tau_window, axis=0)  # centred on sample k - r, (n,)
    if mode == "any":
        mag = jnp.abs(smoothed)
    else:
        mag = jnp.sqrt(jnp.sum(params.weights * smoothed**2))[None]

    # The candidate (one step ago) is a local maximum if it rose from two steps ago and the
    # current value does not exceed it (>= so a two-sample plateau counts once, at its start).
    candidate, peak_time = state.mag_prev1, state.time_prev1
    warm = n_seen >= w + 2  # all three magnitudes come from full windows
    occurrence = (
        warm & (candidate > state.mag_prev2) & (candidate >= mag) & (candidate > params.tau_limit)
    )
    live = occurrence & ~state.fired
    # One occurrence per crest: an armed maximum opens a new crest (the latest one becomes the
    # crest before); an unarmed one is on the latest crest and replaces it if higher.
    new_crest = live & state.armed
    higher = live & ~state.armed & (candidate > state.last_amp)
    update = new_crest | higher
    base_count = jnp.where(new_crest, state.count, state.prev_count)
    base_amp = jnp.where(new_crest, state.last_amp, state.prev_amp)
    base_time = jnp.where(new_crest, state.last_time, state.prev_time)
    rising = (base_count > 0) & (candidate > base_amp) & (peak_time - base_time < params.dt_limit)
    run = jnp.where(rising, base_count + 1, 1)
    fires = update & (run >= params.k_limit)
    # The crest ends (re-arm) when the newest smoothed error, which comes after the candidate,
    # has swung to the other side of the last occurrence's (or to zero).
    crest_tau = jnp.where(occurrence, state.tau_prev1, state.crest_tau)
    if mode == "any":
        swung = crest_tau * smoothed <= 0
    else:
        swung = (jnp.sum(params.weights * crest_tau * smoothed) <= 0)[None]
    armed = (state.armed & ~occurrence) | swung
    state = MonitorState(
        tau_window=tau_window,
        time_window=time_window,
        n_seen=n_seen,
        mag_prev2=state.mag_prev1,
        mag_prev1=mag,
        tau_prev1=smoothed,
        time_prev1=time_window[(w - 1) // 2],
        crest_tau=crest_tau,
        armed=armed,
        count=jnp.where(update, run, state.count),
        last_amp=jnp.where(update, candidate, state.last_amp),
        last_time=jnp.where(update, peak_time, state.last_time),
        prev_count=jnp.where(new_crest, state.count, state.prev_count),
        prev_amp=jnp.where(new_crest, state.last_amp, state.prev_amp),
        prev_time=jnp.where(new_crest, state.last_time, state.prev_time),
        fired=state.fired | fires,
        fire_time=jnp.where(fires, peak_time, state.fire_time),
    )
    return state, jnp.any(state.fired)


def monitor_scan(
    params: MonitorParams,
    times,
    tau_err_series,
    *,
    mode: str = "any",
    smooth_samples: int = 3,
    state: MonitorState | None = None,
):
    """Runs :func:`monitor_step` over a whole record with ``lax.scan``.

    Args:
        params: :class:`MonitorParams`.
        times: sample times, s, shape (m,).
        tau_err_series: torque errors, Nm, shape (m, n).
        mode, smooth_samples: as in :func:`monitor_init` / :func:`monitor_step`.
        state: initial state (default: a fresh :func:`monitor_init`).

    Returns:
        ``(fire_time, state)``: the time of the first sample at which the criterion is fired
        (``inf`` if never), s, shape (); and the final state (its ``fire_time`` holds the
        firing peak's own time per channel).
    """
    times = jnp.asarray(times)
    tau_err_series = jnp.asarray(tau_err_series)
    if state is None:
        state = monitor_init(
            tau_err_series.shape[-1],
            mode=mode,
            smooth_samples=smooth_samples,
            dtype=jnp.result_type(tau_err_series.dtype, float),
        )
    inf = jnp.asarray(jnp.inf, state.time_window.dtype)

    def body(carry, sample):
        state, first = carry
        t, tau = sample
        state, fired = monitor_step(params, state, t, tau, mode=mode)
        first = jnp.where(fired & jnp.isinf(first), t.astype(first.dtype), first)
        return (state, first), None

    (state, first), _ = jax.lax.scan(body, (state, inf), (times, tau_err_series))
    return first, state
