"""Vibration prediction criterion (paper Algorithm 1) on synthetic torque-error records.

Expected firing times are computed independently of the monitor: the peaks of the continuous
signal are located with scipy's brentq on its analytic derivative, rounded to the sample grid
(checked to be unambiguous), cross-checked with scipy.signal.find_peaks on a numpy moving average,
and the k-th peak above the threshold is picked by hand.

Noise on a signal (the bug "several noise maxima on one crest counted as rising occurrences"):
the reference is the noise-free fire time, from scipy.signal.find_peaks on the numpy moving
average of the clean signal (k-th peak above the threshold of a strictly growing envelope), and a
noisy record must fire on the same crest or a neighbouring one: |t_noisy - t_clean| <= 1.5
crest spacings, a crest spacing being 1 / (2 f) (|tau| has two crests per period; 0.1 s at 5 Hz,
so 0.15 s). One crest of slack is the noise's own doing under any counting rule: it lifts a
crest's largest sample by about 1.5 sigma / sqrt(3), so a crest just under the threshold can count
(module docstring); half a crest covers where on the crest's flat top the noisy maximum falls.
"""

import functools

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
    often as the whole budget allows (1.13 % +- 0.11 % over 10,000 records, module docstring).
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
    """Issue 6 item 5: noise alone on all 7 joints (sigma = 0.3 tau_limit each), 1 kHz, 20 s:
    fires in < 1 % of 1,000 records, either mode (none fired when this was written)."""
    n_runs, n = 1000, 20_000
    params = mon.monitor_params(7)
    times = jnp.arange(n) * DT

    def run(key):
        return mon.monitor_scan(params, times, 0.3 * jax.random.normal(key, (n, 7)), mode=mode)[0]

    # lax.map in batches of 100 records keeps the noise at 110 MB instead of 1.1 GB.
    run_all = jax.jit(lambda keys: jax.lax.map(run, keys, batch_size=100))
    fire_times = np.asarray(run_all(jax.random.split(jax.random.key(7), n_runs)))
    assert np.mean(np.isfinite(fire_times)) < 0.01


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


# ----------------------------------------------------------------------------------------------
# Noise on a signal: one crest, one occurrence


def _growing_at(t, freq, growth):
    """(0.5 Nm + growth per crest) sin(2 pi f t): the envelope grows by ``growth`` Nm from one
    |tau| crest to the next (crests 1 / (2 f) apart)."""
    return (0.5 + growth * 2 * freq * t) * np.sin(2 * np.pi * freq * t)


def _clean_fire_time(x, threshold=1.0, k_limit=5, smooth_samples=3):
    """Noise-free fire time of a growing oscillation, independent of the monitor: the k-th peak
    (scipy find_peaks) of |numpy moving average| above the threshold, seen r + 1 samples later."""
    r = (smooth_samples - 1) // 2
    smoothed = np.zeros_like(x)
    smoothed[r : x.size - r] = np.abs(
        np.convolve(x, np.ones(smooth_samples) / smooth_samples, mode="valid")
    )
    peaks, props = find_peaks(smoothed, height=threshold)
    assert np.all(np.diff(props["peak_heights"][:k_limit]) > 0)  # a rising run from the first
    assert np.all(np.diff(peaks[:k_limit]) * DT < 1.0)
    return (peaks[k_limit - 1] + r + 1) * DT


@functools.partial(jax.jit, static_argnames=("mode",))
def _noisy_scan(params, x, sigma, keys, mode):
    times = jnp.arange(x.shape[0]) * DT

    def run(key):
        return mon.monitor_scan(
            params, times, x + sigma * jax.random.normal(key, x.shape), mode=mode
        )

    return jax.vmap(run)(keys)


def _noisy_fire_times(params, x, sigma, seed, n_seeds=20, mode="any"):
    """Fire times of ``x`` (m, n) plus white noise of ``sigma`` on every channel, per seed."""
    keys = jax.random.split(jax.random.key(seed), n_seeds)
    fire_times, state = _noisy_scan(params, jnp.asarray(x), sigma, keys, mode=mode)
    return np.asarray(fire_times), state


# (frequency Hz, sigma Nm, growth Nm per crest). The first two are the bug's own case: experiment
# C rings at 5 Hz with sigma = 0.05 Nm and grows by about 0.1 Nm per crest near 1 Nm. At
# sigma = 0.3 Nm the growth must be larger, because each crest's amplitude is then scattered by
# about 0.1 Nm and "higher than the previous" becomes a coin toss at 0.1 Nm per crest under any
# counting rule (module docstring). 2 Hz (long, flat crests: most noise maxima per crest) and
# 15 / 55 Hz (the arms' joint modes) check that the crest rule needs no frequency.
NOISY_CRESTS = [(5.0, 0.05, 0.1), (5.0, 0.3, 0.5), (2.0, 0.05, 0.25), (2.0, 0.3, 0.5),
                (15.0, 0.05, 0.25), (55.0, 0.05, 0.25)]  # fmt: skip


@pytest.mark.parametrize(("freq", "sigma", "growth"), NOISY_CRESTS)
def test_noise_maxima_on_one_crest_count_once(freq, sigma, growth):
    """The bug: noise puts several local maxima on one flat crest, and each was counted as a
    rising occurrence, so experiment C fired on two crests at 8.264 s instead of five at 8.588 s.
    A growing oscillation plus white noise must fire within 1.5 crests of the noise-free time
    (module docstring of this file) for each of 20 noise seeds. Before the fix, at 5 Hz and
    sigma = 0.05 Nm, 4 of 5 records fired 2-4 crests early."""
    crest = 1.0 / (2 * freq)
    n = int(np.ceil(35 * crest / DT))
    x = _growing_at(np.arange(n) * DT, freq, growth)
    clean = _clean_fire_time(x)
    params = mon.monitor_params(1)
    assert float(_scan(params, x[:, None])[0]) == pytest.approx(clean, abs=1e-12)
    fire_times, state = _noisy_fire_times(params, x[:, None], sigma, seed=int(freq * 100))
    offsets = (fire_times - clean) / crest  # in crests; inf if it never fired
    assert np.all(np.abs(offsets) <= 1.5), np.round(offsets, 2)
    assert np.all(np.asarray(state.count[:, 0]) == 5)


def test_noisy_decaying_oscillations_never_fire():
    """(c) with noise: the decaying signals of test_decaying_oscillations_never_fire plus
    sigma = 0.05 Nm never fire in 20 records. Before the fix the linear one, both 2 Hz ones and
    the 5 Hz one at 1 % damping fired in every record, on rising noise maxima of one crest."""
    t = np.arange(10_001) * DT
    signals = [(3.0 - 0.25 * t) * np.sin(2 * np.pi * FREQ * t)]
    for f in (2.0, 5.0, 15.0, 40.0):
        for zeta in (0.01, 0.05):
            decay = np.exp(-zeta * 2 * np.pi * f * t)
            signals.append(3.0 * decay * np.sin(2 * np.pi * f * np.sqrt(1 - zeta**2) * t + 0.3))
    x = np.stack(signals, axis=1)
    fire_times, state = _noisy_fire_times(mon.monitor_params(x.shape[1]), x, 0.05, seed=11)
    assert np.all(np.isinf(fire_times))
    assert not np.any(state.fired)


def _crest(t, sign, humps, half_width=0.025):
    """A crest of one sign made of triangular humps [(time, height)], overlapping so that the
    signal dips between them but does not reach zero; zero outside."""
    shape = np.zeros_like(t)
    for t_peak, height in humps:
        shape = np.maximum(shape, height * np.clip(1 - np.abs(t - t_peak) / half_width, 0, None))
    return sign * shape


def test_higher_maximum_on_the_same_crest_replaces_the_occurrence():
    """Hand-made crests of alternating sign, some with two humps (the dip between stays on the
    same side of zero). Two humps are one occurrence with the higher hump's amplitude and time:
    a crest is compared with the whole crest before, and a crest whose first hump is too low still
    counts once its second is higher."""
    t = np.arange(3200) * DT
    plan = [
        (+1, [(0.5, 1.2)]),
        (-1, [(0.88, 1.25), (0.92, 1.4)]),  # one crest: 1.4 (count 2)
        (+1, [(1.3, 1.3)]),  # 1.3 < 1.4: restart (it would rise over the first hump 1.25)
        (-1, [(1.68, 1.2), (1.72, 1.5)]),  # 1.2 < 1.3 restarts, then 1.5 > 1.3: count 2
        (+1, [(2.1, 1.6)]),  # 3
        (-1, [(2.5, 1.7)]),  # 4
        (+1, [(2.88, 1.65), (2.92, 1.8)]),  # 1.65 < 1.7 restarts, 1.8 > 1.7: 5, fires
    ]
    x = sum(_crest(t, sign, humps) for sign, humps in plan)
    params = mon.monitor_params(1)
    fire_time, state = _scan(params, x[:, None])
    assert float(fire_time) == pytest.approx(2.92 + 2 * DT, abs=1e-9)
    assert float(state.fire_time[0]) == pytest.approx(2.92, abs=1e-9)
    # Just after the second crest: one occurrence at the higher hump, run length 2.
    _, state = _scan(params, x[:1000, None])
    assert int(state.count[0]) == 2 and int(state.prev_count[0]) == 1
    assert float(state.last_time[0]) == pytest.approx(0.92, abs=1e-9)
    smoothed_peak = 1.4 * (1 - (2 / 3) * DT / 0.025)  # 3-sample average at a triangle's apex
    assert float(state.last_amp[0]) == pytest.approx(smoothed_peak, rel=1e-12)


def test_reset_on_a_crest_starts_the_new_run_at_the_next_crest():
    """The loop resets at the fire, on the crest that fired. A later, higher hump of that crest
    must not open the new run (it would, as occurrence 1, and fire a crest early)."""
    t = np.arange(5000) * DT
    heights = 1.1 + 0.1 * np.arange(10)
    plan = [(+1 if i % 2 == 0 else -1, [(0.4 * (i + 1), h)]) for i, h in enumerate(heights)]
    plan[4] = (+1, [(2.0, heights[4]), (2.04, heights[4] + 0.05)])  # the 5th crest: two humps
    x = sum(_crest(t, sign, humps) for sign, humps in plan)[:, None]
    params = mon.monitor_params(1)
    cut = round(2.0 / DT) + 3  # through the step that fires on the first hump
    first, state = _scan(params, x[:cut])
    assert float(first) == pytest.approx(2.0 + 2 * DT, abs=1e-9)
    state = mon.monitor_reset(state)
    times = jnp.arange(x.shape[0]) * DT
    _, mid = _monitor_scan(params, times[cut:2300], jnp.asarray(x[cut:2300]), state=state)
    assert int(mid.count[0]) == 0  # the second hump (2.04 s) did not count
    second, _ = _monitor_scan(params, times[cut:], jnp.asarray(x[cut:]), state=state)
    assert float(second) == pytest.approx(4.0 + 2 * DT, abs=1e-9)  # crests 6-10


@pytest.mark.parametrize("mode", ["any", "norm"])
def test_seven_joints_growing_vibration_in_any_one_joint_fires(mode):
    """Issue 6 item 5: a growing 5 Hz vibration (experiment C's 0.1 Nm per crest) in any ONE of
    seven joints, sigma = 0.05 Nm noise on all seven: fires within 1.5 crests of the noise-free
    time for each joint and each of 20 seeds; in "any" mode only that joint's channel fires."""
    freq, growth, crest = 5.0, 0.1, 0.1
    n = int(np.ceil(35 * crest / DT))
    signal = _growing_at(np.arange(n) * DT, freq, growth)
    clean = _clean_fire_time(signal)
    params = mon.monitor_params(7)
    for joint in range(7):
        x = np.zeros((n, 7))
        x[:, joint] = signal
        fire_times, state = _noisy_fire_times(params, x, 0.05, seed=joint, mode=mode)
        offsets = (fire_times - clean) / crest
        assert np.all(np.abs(offsets) <= 1.5), (joint, np.round(offsets, 2))
        if mode == "any":
            np.testing.assert_array_equal(
                state.fired, np.broadcast_to(np.arange(7) == joint, (20, 7))
            )


def test_norm_mode_noisy_mode_shape_counts_each_crest_once():
    """Norm mode on a vibration in one mode shape (joints 1 and 5 in anti-phase, weights 1 and
    4), sigma = 0.05 Nm on all seven joints: a crest ends where the weighted inner product with
    the last occurrence's vector changes sign, so the fire is within 1.5 crests of the noise-free
    one."""
    freq, growth, crest = 5.0, 0.1, 0.1
    n = int(np.ceil(35 * crest / DT))
    a = _growing_at(np.arange(n) * DT, freq, growth)
    weights = np.ones(7)
    weights[5] = 4.0
    x = np.zeros((n, 7))
    x[:, 1], x[:, 5] = 0.6 * a, -0.4 * a  # norm: sqrt(0.36 + 4 * 0.16) |a| = |a|
    params = mon.monitor_params(7, weights=weights)
    clean = _clean_fire_time(a)
    assert float(_scan(params, x, mode="norm")[0]) == pytest.approx(clean, abs=1e-12)
    fire_times, _ = _noisy_fire_times(params, x, 0.05, seed=15, mode="norm")
    offsets = (fire_times - clean) / crest
    assert np.all(np.abs(offsets) <= 1.5), np.round(offsets, 2)
