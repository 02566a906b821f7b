"""Vibration prediction criterion (paper Algorithm 1) on synthetic torque-error records.

Expected firing times are computed independently of the monitor: the peaks of the continuous
signal are located with scipy's brentq on its analytic derivative, rounded to the sample grid
(checked to be unambiguous), cross-checked with scipy.signal.find_peaks on a numpy moving average,
and the k-th peak above the threshold is picked by hand.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.signal import find_peaks

from flexjax.online import monitor as mon

DT = 1e-3  # 1 kHz
FREQ = 5.0  # Hz; |tau| peaks every 0.1 s, on the sample grid up to the envelope's slope


def _growing(t, gain=1.0):
    """Amplitude 0.5 -> 3 Nm linearly over 5 s, at FREQ: tau(t) = gain (0.5 + 0.5 t) sin(w t)."""
    return gain * (0.5 + 0.5 * t) * np.sin(2 * np.pi * FREQ * t)


def _expected_peak_indices(n_samples, gain, threshold, smooth_samples):
    """Sample indices of the peaks of |moving average of _growing| above threshold, in order.

    Independent of the monitor: each continuous peak t* is found by brentq on the analytic
    derivative; the sampled peak is whichever of the two samples around t* is higher (after the
    same centred average, computed with numpy); scipy's find_peaks must agree.
    """
    w = 2 * np.pi * FREQ

    def slope(t):  # d/dt of (0.5 + 0.5 t) sin(w t)
        return 0.5 * np.sin(w * t) + (0.5 + 0.5 * t) * w * np.cos(w * t)

    x = _growing(np.arange(n_samples) * DT, gain)
    r = (smooth_samples - 1) // 2
    kernel = np.ones(smooth_samples) / smooth_samples
    smoothed = np.zeros(n_samples)
    smoothed[r : n_samples - r] = np.abs(np.convolve(x, kernel, mode="valid"))

    indices = []
    half_period = 0.5 / FREQ
    for m in range(int((n_samples - 1) * DT / half_period)):
        centre = (m + 0.5) * half_period
        t_star = brentq(slope, centre - 0.2 * half_period, centre + 0.2 * half_period)
        below, above = int(np.floor(t_star / DT)), int(np.ceil(t_star / DT))
        if above + r + 1 >= n_samples:
            break
        assert abs(smoothed[below] - smoothed[above]) > 1e-9, "tie between two samples"
        peak = below if smoothed[below] > smoothed[above] else above
        # Margin: no peak within 0.5 % of the threshold, so the test is not a coin toss.
        assert abs(smoothed[peak] - threshold) > 5e-3 * threshold
        if smoothed[peak] > threshold:
            indices.append(peak)

    found, _ = find_peaks(smoothed, height=threshold)
    common = min(len(found), len(indices))
    assert common >= 10 and abs(len(found) - len(indices)) <= 1
    np.testing.assert_array_equal(found[:common], indices[:common])
    return indices


_monitor_scan = jax.jit(mon.monitor_scan, static_argnames=("mode", "smooth_samples"))


def _scan(params, x, mode="any", smooth_samples=3):
    times = jnp.arange(x.shape[0]) * DT
    return _monitor_scan(params, times, jnp.asarray(x), mode=mode, smooth_samples=smooth_samples)


@pytest.mark.parametrize("smooth_samples", [1, 3])
@pytest.mark.parametrize("k_limit", [2, 5])
def test_growing_oscillation_fires_at_kth_rising_peak(smooth_samples, k_limit):
    """(a) Fires exactly at the k_limit-th rising peak above tau_limit, seen r + 1 samples on."""
    n = 5001
    x = _growing(np.arange(n) * DT)[:, None]
    params = mon.monitor_params(1, tau_limit=1.0, dt_limit=1.0, k_limit=k_limit)
    fire_time, state = _scan(params, x, smooth_samples=smooth_samples)

    peaks = _expected_peak_indices(n, 1.0, 1.0, smooth_samples)
    peak = peaks[k_limit - 1]
    delay = (smooth_samples - 1) // 2 + 1
    times = np.arange(n) * DT
    assert float(fire_time) == times[peak + delay]
    assert float(state.fire_time[0]) == times[peak]
    assert abs(times[peaks[0]] - 1.05) < 1e-3  # the first peak above 1 Nm: A(1.05) = 1.025
    assert bool(state.fired[0]) and int(state.count[0]) == k_limit


def test_white_noise_rarely_fires():
    """(b) White noise, sigma = 0.3 tau_limit, 1 kHz, 20 s: fires in < 1 % of 1,000 records."""
    n_runs, n = 1000, 20_000
    params = mon.monitor_params(1)
    times = jnp.arange(n) * DT

    @jax.jit
    @jax.vmap
    def run(key):
        noise = 0.3 * jax.random.normal(key, (n, 1))
        return mon.monitor_scan(params, times, noise)[0]

    fire_times = np.asarray(run(jax.random.split(jax.random.key(20240607), n_runs)))
    assert np.mean(np.isfinite(fire_times)) < 0.01


def test_raw_peaks_fire_on_noise_at_budget_scale():
    """Why peaks are taken on a 3-sample average: on raw samples the same noise fires about as
    often as the whole budget allows (1.3 % +- 0.1 % over 10,000 records, module docstring).
    1,000 records estimate it to +- 0.35 %, so this asserts only that it is not negligible."""
    n_runs, n = 1000, 20_000
    params = mon.monitor_params(1)
    times = jnp.arange(n) * DT

    @jax.jit
    @jax.vmap
    def run(key):
        noise = 0.3 * jax.random.normal(key, (n, 1))
        return mon.monitor_scan(params, times, noise, smooth_samples=1)[0]

    fire_times = np.asarray(run(jax.random.split(jax.random.key(20240607), n_runs)))
    assert np.mean(np.isfinite(fire_times)) > 0.005


@pytest.mark.parametrize("mode", ["any", "norm"])
def test_seven_joint_noise_rarely_fires(mode):
    """Seven noisy joints (sigma = 0.3 Nm each), 20 s: none of 100 records fires, either mode."""
    n_runs, n = 100, 20_000
    params = mon.monitor_params(7)
    times = jnp.arange(n) * DT

    @jax.jit
    @jax.vmap
    def run(key):
        return mon.monitor_scan(params, times, 0.3 * jax.random.normal(key, (n, 7)), mode=mode)[0]

    fire_times = np.asarray(run(jax.random.split(jax.random.key(7), n_runs)))
    assert not np.any(np.isfinite(fire_times))


@pytest.mark.parametrize("smooth_samples", [1, 3])
def test_decaying_oscillations_never_fire(smooth_samples):
    """(c) Decaying oscillations, linear and exponential, 2-40 Hz, from 3 Nm: never fire."""
    t = np.arange(10_001) * DT
    signals = [(3.0 - 0.25 * t) * np.sin(2 * np.pi * FREQ * t)]  # 3 -> 0.5 Nm over 10 s
    for f in (2.0, 5.0, 15.0, 40.0):
        for zeta in (0.01, 0.05):
            decay = np.exp(-zeta * 2 * np.pi * f * t)
            signals.append(3.0 * decay * np.sin(2 * np.pi * f * np.sqrt(1 - zeta**2) * t + 0.3))
    x = np.stack(signals, axis=1)  # one signal per joint
    params = mon.monitor_params(x.shape[1])
    fire_time, state = _scan(params, x, smooth_samples=smooth_samples)
    assert np.isinf(float(fire_time))
    assert not np.any(state.fired)
    assert np.all(state.count >= 1)  # the peaks were seen, they just never rose


def test_any_mode_seven_joints_planted_oscillation():
    """A growing oscillation in joint 3 among six quiet, noisy joints fires joint 3 only."""
    n = 5001
    rng = np.random.default_rng(3)
    x = 0.05 * rng.standard_normal((n, 7))
    x[:, 3] = _growing(np.arange(n) * DT)
    fire_time, state = _scan(mon.monitor_params(7), x)
    peak = _expected_peak_indices(n, 1.0, 1.0, 3)[4]
    assert float(fire_time) == (peak + 2) * DT
    np.testing.assert_array_equal(state.fired, np.arange(7) == 3)
    assert float(state.fire_time[3]) == peak * DT


@pytest.mark.parametrize("weight", [1.0, 4.0])
def test_norm_mode_weighted_planted_oscillation(weight):
    """Norm mode on sqrt(sum w_j tau_j^2): with w_3 = 4 the joint counts double (threshold 0.5)."""
    n = 5001
    x = np.zeros((n, 7))
    x[:, 3] = _growing(np.arange(n) * DT)
    weights = np.ones(7)
    weights[3] = weight
    params = mon.monitor_params(7, weights=weights)
    fire_time, state = _scan(params, x, mode="norm")
    peak = _expected_peak_indices(n, np.sqrt(weight), 1.0, 3)[4]
    assert float(fire_time) == (peak + 2) * DT
    assert state.fired.shape == (1,) and bool(state.fired[0])


def test_norm_mode_fires_where_no_single_joint_would():
    """Joints 1 and 5 at half amplitude each: their norm crosses the threshold at A = sqrt(2),
    each alone only at A = 2, so "norm" fires earlier than "any", both at the computed peaks."""
    n = 5001
    x = np.zeros((n, 7))
    x[:, 1] = x[:, 5] = _growing(np.arange(n) * DT, gain=0.5)
    params = mon.monitor_params(7)
    norm_time, _ = _scan(params, x, mode="norm")
    any_time, state = _scan(params, x, mode="any")
    norm_peak = _expected_peak_indices(n, 0.5 * np.sqrt(2), 1.0, 3)[4]
    any_peak = _expected_peak_indices(n, 0.5, 1.0, 3)[4]
    assert float(norm_time) == (norm_peak + 2) * DT
    assert float(any_time) == (any_peak + 2) * DT
    assert float(norm_time) < float(any_time)
    np.testing.assert_array_equal(state.fired, np.isin(np.arange(7), (1, 5)))


def test_late_or_lower_peak_restarts_count():
    """Hand-made peaks: a lower one and a late one each restart the run at 1."""
    n = 12_000
    x = np.zeros((n, 1))
    # Peak times (s) and heights (Nm); isolated triangular pulses of width 5 ms.
    plan = [(0.5, 1.2), (0.9, 1.3), (1.3, 1.25), (1.7, 1.4), (2.1, 1.5), (2.5, 1.6), (3.8, 1.7),
            (4.2, 1.8), (4.6, 1.9), (5.0, 2.0), (5.4, 2.1)]  # fmt: skip
    for t_peak, height in plan:
        i = round(t_peak / DT)
        x[i - 5 : i + 6, 0] = height * (1 - np.abs(np.arange(-5, 6)) / 6)
    fire_time, state = _scan(mon.monitor_params(1), x)
    # Runs: [1.2, 1.3] | 1.25 lower: restart [1.25, 1.4, 1.5, 1.6] | 3.8 is 1.3 s late: restart
    # [1.7, 1.8, 1.9, 2.0, 2.1] -> fires at 5.4 s (+2 samples).
    assert float(fire_time) == (round(5.4 / DT) + 2) * DT


def test_reset_lets_it_fire_again():
    """After monitor_reset at the first fire, the next k_limit rising peaks fire it again."""
    n = 5001
    x = _growing(np.arange(n) * DT)[:, None]
    params = mon.monitor_params(1)
    times = jnp.arange(n) * DT
    first, _ = _scan(params, x)
    peaks = _expected_peak_indices(n, 1.0, 1.0, 3)
    assert float(first) == times[peaks[4] + 2]
    cut = peaks[4] + 3  # samples consumed up to and including the one that fired
    first, state = _scan(params, x[:cut])
    assert float(first) == times[cut - 1]
    state = mon.monitor_reset(state)
    assert not bool(jnp.any(state.fired)) and int(state.count[0]) == 0
    second, state = _monitor_scan(params, times[cut:], jnp.asarray(x[cut:]), state=state)
    assert float(second) == times[peaks[9] + 2]


def test_step_eager_jit_and_scan_agree():
    """monitor_step eagerly, under jit, and inside monitor_scan's lax.scan: the same states."""
    n = 1500
    x = _growing(np.arange(n) * DT + 0.9)[:, None]  # starts near the threshold: fires at ~1.4 s
    params = mon.monitor_params(1)
    times = jnp.arange(n) * DT
    _, scanned = _scan(params, x)
    eager = jitted = mon.monitor_init(1)
    step = jax.jit(mon.monitor_step)
    for i in range(n):
        if i < 200:  # eager dispatch is slow; compare the start step by step
            eager, _ = mon.monitor_step(params, eager, times[i], jnp.asarray(x[i]))
        jitted, fired = step(params, jitted, times[i], jnp.asarray(x[i]))
    assert bool(fired)
    for a, b in zip(jax.tree.leaves(jitted), jax.tree.leaves(scanned)):
        np.testing.assert_array_equal(a, b)
    _, partial = _scan(params, x[:200])
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(partial)):
        np.testing.assert_array_equal(a, b)


def test_bad_configuration_raises():
    with pytest.raises(ValueError, match="mode"):
        mon.monitor_init(3, mode="max")
    with pytest.raises(ValueError, match="smooth_samples"):
        mon.monitor_init(3, smooth_samples=2)
    with pytest.raises(ValueError, match="weights"):
        mon.monitor_params(3, weights=np.ones(4))
    with pytest.raises(ValueError, match="tau_limit"):
        mon.monitor_params(3, tau_limit=0.0)
    state = mon.monitor_init(3, mode="any")
    with pytest.raises(ValueError, match="state"):
        mon.monitor_step(mon.monitor_params(3), state, 0.0, jnp.zeros(3), mode="norm")
