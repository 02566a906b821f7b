"""ZVD baselines: the shaper algebra in closed form, the arm's modes against MuJoCo C, and the
shaped command's physical effect (it removes the residual vibration the unshaped one leaves)."""

import jax
import mujoco
import numpy as np
import pytest

from flexjax import baselines, load_robot, rollout
from flexjax.trajectory import initial_waypoints

jax.config.update("jax_enable_x64", True)

A = np.deg2rad([-48.2, -20.4, 42.8, 66.9])
B = np.deg2rad([-40.7, -33.1, 70.1, 62.5])


@pytest.fixture(scope="module")
def lbr4():
    return load_robot("lbr4")


def _residual(times, amps, f, zeta):
    """|Σ A_i e^{(ζω + iω_d) t_i}| and its derivative in t: zero for a shaper tuned to (f, ζ)."""
    w = 2 * np.pi * f
    s = zeta * w + 1j * w * np.sqrt(1 - zeta**2)
    e = amps * np.exp(s * times)
    return abs(e.sum()), abs((times * e).sum())


@pytest.mark.parametrize("zeta", [0.0, 0.05])
def test_zvd_cancels_its_mode_and_convolution_cancels_both(zeta):
    t, a = baselines.zvd(7.0, zeta)
    assert np.isclose(a.sum(), 1.0, rtol=0, atol=1e-15) and t[0] == 0
    assert max(_residual(t, a, 7.0, zeta)) < 1e-13
    assert _residual(t, a, 9.0, zeta)[0] > 1e-2  # not some other mode
    t2, a2 = baselines.convolve((t, a), baselines.zvd(20.0, zeta))
    assert len(t2) == 9 and np.all(np.diff(t2) > 0) and np.isclose(a2.sum(), 1.0, atol=1e-15)
    for f in (7.0, 20.0):
        assert max(_residual(t2, a2, f, zeta)) < 1e-12
    # Equal modes merge coincident impulses: ZVD * ZVD has 5 distinct times.
    assert len(baselines.convolve((t, a), (t, a))[0]) == 5


def test_mode_frequencies_match_mujoco_linearisation(lbr4):
    """ω² = eig(K + G, M) at the static equilibrium, with M from mj_fullM and G by central
    differences of MuJoCo's gravity force (qfrc_bias at rest)."""
    p = rollout.make_problem(lbr4, initial_waypoints(A, B, 3), 2.0, dt=0.004)
    f, zeta = baselines.mode_frequencies(p)
    q = np.asarray(p.target - p.target_deflection)
    m, d = lbr4.mj_model, mujoco.MjData(lbr4.mj_model)
    n = m.nv

    def bias(x):
        d.qpos[:], d.qvel[:] = x, 0.0
        mujoco.mj_forward(m, d)
        return d.qfrc_bias.copy()

    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    mass = np.zeros((n, n))
    mujoco.mj_fullM(m, d, mass)
    h = 1e-6
    G = np.stack([(bias(q + h * e) - bias(q - h * e)) / (2 * h) for e in np.eye(n)], axis=1)
    w2 = np.sort(np.linalg.eigvals(np.linalg.solve(mass, np.diag(lbr4.stiffness) + G)).real)
    np.testing.assert_allclose(f, np.sqrt(w2) / (2 * np.pi), rtol=1e-6)
    assert np.all(np.diff(f) > 0) and np.all(zeta >= 0)


def test_shaped_problem(lbr4):
    """A unit impulse changes nothing; ZVD on every mode of the arm leaves < 1% of the cycloid's
    residual vibration energy and arrives late by exactly the shaper's duration."""
    w = initial_waypoints(A, B, 3)
    kw = dict(dt=0.004, settle=0.0, kind="cycloid", newton_iterations=1)
    plain = rollout.make_problem(lbr4, w, 2.0, **kw)
    unit = rollout.make_problem(lbr4, w, 2.0, shaper=([0.0], [1.0]), **kw)
    np.testing.assert_array_equal(unit.basis_pos, plain.basis_pos)
    shaper = baselines.zvd_shaper(plain, "all")
    shaped = rollout.make_problem(lbr4, w, 2.0, shaper=shaper, **kw)
    assert np.isclose(shaped.duration, 2.0 + shaper[0][-1])
    zero = np.zeros((3, 4))
    energy = jax.jit(lambda p: rollout.simulate(p, zero, tip=False).residual_vibration_energy)
    e_plain, e_shaped = float(energy(plain)), float(energy(shaped))
    assert e_plain > 1e-9 and e_shaped < 1e-2 * e_plain, (e_plain, e_shaped)
    with pytest.raises(ValueError, match="shaper"):
        rollout.make_problem(lbr4, w, 2.0, shaper=([0.0, 0.1], [0.5, 0.6]), **kw)
