"""Online closed loop (paper experiment C): plant, input shapers, monitor + DKA switching.

References used here, independent of the code under test:

* the transmission error's chain rule against ``jax.jvp`` of e(θ(t)) along a trajectory;
* ZV / ZVD shapers against the defining property, the residual vibration of a damped mode
  V = |Σ A_i exp(ζ ω t_i) exp(i ω_d t_i)| (zero, and for ZVD also its derivative in ω);
* the closed-form quintic against `flexjax.trajectory.quintic_basis`;
* the initial static equilibrium against MuJoCo C's gravity and mass matrix.

Acceptance of experiment C (``paper_c`` with the plant values documented in
`flexjax.online.plant`, float64): the initial trajectory fires; with DKA the peak |τ_err| from
the unmodified run's first fire to T + 2 s is at most half the unmodified one; the command
reaches the target at T and the link is within 0.01° of it over the last 0.5 s; ZV and ZVD run on
the same plant and arrive late by exactly their shaper duration.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexjax import trajectory as traj
from flexjax.io.config import config_to_dict, load_config, parse_config
from flexjax.io.results import read_trajectory_csv
from flexjax.online import dka, shaping
from flexjax.online import loop as online_loop
from flexjax.online import plant as plant_mod
from flexjax.robot import load_robot

#: Plant of experiment C as documented in flexjax.online.plant (K ε, ζ); the config's
#: excitation_amplitude_Nm may still hold an older placeholder.
PAPER_C_EXCITATION_NM = 0.2
ARRIVAL_TOL_DEG = 0.01


def paper_c_config():
    cfg = load_config("paper_c")
    return dataclasses.replace(
        cfg, plant=dataclasses.replace(cfg.plant, excitation_amplitude_Nm=PAPER_C_EXCITATION_NM)
    )


# ----------------------------------------------------------------------------------------------
# Plant


def test_transmission_drive_chain_rule_matches_jvp():
    """θ̇_eff, θ̈_eff equal d/dt and d²/dt² of θ(t) + ε sin(2πνθ(t)) along a quintic."""
    p = plant_mod.plant_params([2000.0, 500.0], [0.1, 0.1], [0.2, 0.05], [77.0, 20.0], 0.0)
    start, target, T = jnp.array([0.1, -0.3]), jnp.array([0.8, 0.4]), 3.0

    def drive_pos(t):
        pos, _, _ = online_loop.quintic(start, target, T, jnp.broadcast_to(t, (2,)))
        return plant_mod.transmission_drive(p, pos, pos, pos)[0]

    def drive_vel(t):
        return jax.jvp(drive_pos, (t,), (jnp.ones(()),))[1]

    @jax.jit
    def both(t):
        pos, vel, acc = online_loop.quintic(start, target, T, jnp.broadcast_to(t, (2,)))
        eff = plant_mod.transmission_drive(p, pos, vel, acc)
        return eff, drive_vel(t), jax.jvp(drive_vel, (t,), (jnp.ones(()),))[1]

    for t in (0.3, 1.1, 1.5, 2.7):
        eff, vel, acc = both(jnp.asarray(t))
        np.testing.assert_allclose(eff[1], vel, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(eff[2], acc, rtol=1e-11, atol=1e-13)


def test_sensor_is_spring_plus_damper_plus_scaled_noise():
    p = plant_mod.plant_params([2000.0], [1.5], 0.2, 77.0, 0.05)
    tau = plant_mod.measured_torque(p, jnp.array([1e-3]), jnp.array([0.02]), jnp.array([2.0]))
    np.testing.assert_allclose(tau, [2000.0 * 1e-3 + 1.5 * 0.02 + 0.05 * 2.0], rtol=1e-14)
    assert float(p.transmission_error[0]) == pytest.approx(0.2 / 2000.0, rel=1e-14)


def test_plant_params_rejects_bad_values():
    with pytest.raises(ValueError, match="noise_std_Nm"):
        plant_mod.plant_params([2000.0], [0.0], 0.2, 77.0, -1.0)
    with pytest.raises(ValueError, match="cycles_per_rad"):
        plant_mod.plant_params([2000.0], [0.0], 0.2, 0.0, 0.1)


def test_resonant_cycles_per_rad_for_paper_c():
    """ν = f_n / θ̇_peak = 76.9 /rad for `single` on the 0 → 40°, 20 s quintic (config: 77)."""
    f_n = math.sqrt(2000.0 / 2.0) / (2 * math.pi)
    peak = 1.875 * math.radians(40.0) / 20.0
    nu = float(plant_mod.resonant_cycles_per_rad(f_n, peak))
    robot = load_robot("single")
    np.testing.assert_allclose(plant_mod.nominal_frequency(robot, robot.stiffness, [0.3]), [f_n],
                               rtol=1e-12)
    np.testing.assert_allclose(plant_mod.damping_for_ratio(robot, robot.stiffness, [0.3], 0.01),
                               [0.02 * math.sqrt(2000.0 * 2.0)], rtol=1e-12)
    assert nu == pytest.approx(76.897, abs=1e-3)
    assert load_config("paper_c").plant.excitation_cycles_per_rad == pytest.approx(nu, rel=2e-3)


def test_quintic_matches_trajectory_basis():
    start, target, T = np.array([0.0, 0.2]), np.array([0.7, -0.4]), 20.0
    times = np.linspace(-1.0, 21.0, 45)
    basis = traj.quintic_basis(times, T)
    ends = np.stack([start, target])
    tau = jnp.broadcast_to(jnp.asarray(times)[:, None], (times.size, 2))
    got = online_loop.quintic(jnp.asarray(start), jnp.asarray(target), T, tau)
    for g, b in zip(got, (basis.pos, basis.vel, basis.acc)):
        np.testing.assert_allclose(g, b @ ends, rtol=1e-12, atol=1e-15)


def test_initial_state_is_static_equilibrium():
    """K δ = g(θ_eff − δ) at the start of a gravity-loaded arm, checked with MuJoCo C here."""
    import mujoco

    robot = load_robot("lbr4")
    start = np.array([0.3, 0.9, -0.4, 1.1])
    p = plant_mod.plant_params(robot.stiffness, np.zeros(4), 0.5, 30.0, 0.0)
    state, residual = online_loop.initial_plant_state(robot, p, start)
    eps, nu = np.asarray(p.transmission_error), np.asarray(p.cycles_per_rad)
    eff = start + eps * np.sin(2 * np.pi * nu * start)
    data = mujoco.MjData(robot.mj_model)
    data.qpos[:] = eff - np.asarray(state.deflection)
    mujoco.mj_forward(robot.mj_model, data)
    assert np.max(np.abs(np.asarray(state.deflection))) > 1e-4  # gravity really loads the arm
    np.testing.assert_allclose(robot.stiffness * np.asarray(state.deflection), data.qfrc_bias,
                               rtol=1e-12, atol=1e-9)
    assert float(residual) < 1e-9
    mass = np.zeros((4, 4))
    mujoco.mj_fullM(robot.mj_model, data, mass)
    np.testing.assert_allclose(state.frozen_mass, mass, rtol=1e-14)
    np.testing.assert_array_equal(state.deflection_rate, np.zeros(4))


# ----------------------------------------------------------------------------------------------
# Input shapers


def _residual_vibration(shaper, f, zeta, scale=1.0):
    """|Σ A_i e^{ζω t_i} e^{i ω_d t_i}| / Σ A_i e^{ζω t_i} for a mode at ``scale`` · f."""
    w = 2 * np.pi * f * scale
    wd = w * np.sqrt(1 - zeta**2)
    t, a = np.asarray(shaper.times[:, 0]), np.asarray(shaper.amplitudes[:, 0])
    weights = a * np.exp(zeta * w * t)
    return abs(np.sum(weights * np.exp(1j * wd * t))) / np.sum(weights)


@pytest.mark.parametrize("zeta", [0.0, 0.01, 0.1])
def test_zv_zvd_cancel_the_mode(zeta):
    f = 5.0329
    zv, zvd = shaping.zv_shaper(jnp.array([f]), zeta), shaping.zvd_shaper(jnp.array([f]), zeta)
    for s in (zv, zvd):
        np.testing.assert_allclose(np.sum(s.amplitudes, axis=0), 1.0, rtol=1e-14)
        assert float(s.times[0, 0]) == 0.0
    assert _residual_vibration(zv, f, zeta) < 1e-12
    assert _residual_vibration(zvd, f, zeta) < 1e-12
    # ZVD is also flat in frequency: its residual grows quadratically, ZV's linearly.
    d = 0.02
    zv_slope = _residual_vibration(zv, f, zeta, 1 + d) / d
    zvd_slope = _residual_vibration(zvd, f, zeta, 1 + d) / d
    assert zvd_slope < 0.05 * zv_slope
    period = 1.0 / (f * np.sqrt(1 - zeta**2))
    np.testing.assert_allclose(shaping.shaper_duration(zv), [period / 2], rtol=1e-14)
    np.testing.assert_allclose(shaping.shaper_duration(zvd), [period], rtol=1e-14)


def test_shaped_quintic_arrives_late_by_the_shaper_duration():
    start, target, T = jnp.array([0.0]), jnp.array([0.7]), 2.0
    s = shaping.zvd_shaper(jnp.array([4.0]), 0.02)
    delay = float(shaping.shaper_duration(s)[0])

    def quintic(tau):
        return online_loop.quintic(start, target, T, tau)

    t = jnp.array([T, T + delay - 1e-3, T + delay, T + delay + 0.5])
    pos, vel, acc = shaping.shape(s, quintic, t)
    assert float(target[0] - pos[1, 0]) > 0  # not yet there just before T + delay
    np.testing.assert_allclose(pos[2:, 0], 0.7, rtol=0, atol=1e-15)
    np.testing.assert_allclose(vel[2:, 0], 0.0, atol=1e-15)


# ----------------------------------------------------------------------------------------------
# Experiment C


@pytest.fixture(scope="module")
def experiment_c(tmp_path_factory):
    out = tmp_path_factory.mktemp("online") / "paper_c"
    result = online_loop.run_online(paper_c_config(), str(out), figures=True)
    return result, out


def test_experiment_c_outputs(experiment_c):
    result, out = experiment_c
    assert result["ok"], result.get("error")
    with open(out / "result.json") as f:
        on_disk = json.load(f)
    assert on_disk["trigger_times_s"] == result["trigger_times_s"]
    for name in ("trajectory.csv", "online_trajectory.png", "online_torque.png",
                 "online_torque_error.png", "online_modified.png", "comparison.png"):
        assert os.path.getsize(out / name) > 0, name
    t, pos, vel, acc = read_trajectory_csv(str(out / "trajectory.csv"))
    assert t.shape == (22001,) and pos.shape == (22001, 1)
    np.testing.assert_allclose(np.rad2deg(pos[-1]), [40.0], atol=1e-12)
    for key in ("peak_abs_torque_error_after_trigger_Nm", "rms_torque_error_after_trigger_Nm",
                "arrival_error_deg", "arrival_time_s"):
        assert set(on_disk[key]) == set(online_loop.METHODS), key
    assert on_disk["plant"]["excitation_amplitude_Nm"] == [pytest.approx(PAPER_C_EXCITATION_NM)]
    assert max(on_disk["newton_residual_Nm"].values()) < 1e-9


def test_experiment_c_initial_trajectory_fires(experiment_c):
    """The unmodified move fires Algorithm 1 and goes on to "obvious vibration" (> 2 Nm)."""
    result, _ = experiment_c
    fires = result["monitor_fire_times_s"]["unmodified"]
    assert fires and 5.0 < fires[0] < 10.0  # paper: 6.1 s (see flexjax.online.plant)
    assert result["peak_abs_torque_error_Nm"]["unmodified"] > 2.0
    assert result["trigger_times_s"][0] == pytest.approx(fires[0])  # same plant and noise
    assert result["dka_status"][0] == "OK"
    assert result["after_trigger_interval_s"] == [pytest.approx(fires[0]), pytest.approx(22.0)]


def test_experiment_c_dka_halves_the_torque_error(experiment_c):
    result, _ = experiment_c
    peak = result["peak_abs_torque_error_after_trigger_Nm"]
    rms = result["rms_torque_error_after_trigger_Nm"]
    assert peak["dka"] <= 0.5 * peak["unmodified"]
    assert rms["dka"] <= 0.5 * rms["unmodified"]
    assert result["dka_peak_ratio_to_unmodified"] == pytest.approx(peak["dka"] / peak["unmodified"])


def test_experiment_c_dka_arrives_on_time(experiment_c):
    """Command at the target at T and at T + 2 s; link within 0.01° over the last 0.5 s."""
    result, _ = experiment_c
    assert result["arrival_time_s"]["dka"] == pytest.approx(20.0)
    assert result["arrival_error_deg"]["dka"] < 1e-9
    assert result["commanded_error_at_T_deg"]["dka"] < 1e-9
    assert result["output_error_final_window_deg"]["dka"] <= ARRIVAL_TOL_DEG
    assert result["output_error_at_end_deg"]["dka"] <= ARRIVAL_TOL_DEG
    assert result["settling_time_s"]["dka"] is not None
    assert result["settling_time_s"]["dka"] <= 21.5
    # The unmodified move still rings at T + 2 s.
    assert result["output_error_final_window_deg"]["unmodified"] > ARRIVAL_TOL_DEG


def test_experiment_c_shapers_arrive_late_by_their_duration(experiment_c):
    result, _ = experiment_c
    f_n = math.sqrt(2000.0 / 2.0) / (2 * math.pi)
    zeta = result["plant"]["damping_ratio"][0]
    period = 1.0 / (f_n * math.sqrt(1 - zeta**2))
    delays = {"zv": period / 2, "zvd": period}
    for name, delay in delays.items():
        assert result["shaper_delay_s"][name] == pytest.approx(delay, rel=1e-9)
        assert result["arrival_delay_s"][name] == pytest.approx(delay, rel=1e-9)
        assert result["arrival_time_s"][name] == pytest.approx(20.0 + delay, rel=1e-12)
        assert result["commanded_error_at_T_deg"][name] > 1e-6  # not there at T
        # Reached to rounding at the first sample after T + delay.
        assert result["arrival_error_deg"][name] < 1e-6
        assert math.isfinite(result["peak_abs_torque_error_after_trigger_Nm"][name])


def test_experiment_c_in_float32_matches_float64(experiment_c):
    """The product path in float32 (the ZV/ZVD shapers once came back in float64 under x64 and
    broke the loop's scan): every run fires on the same peak of the oscillation (within a
    quarter period: round-off moves the maximum of the smoothed error along its flat top by a
    few samples), with the same peak errors within 5 %."""
    result, _ = experiment_c
    cfg = paper_c_config()
    cfg = dataclasses.replace(cfg, simulation=dataclasses.replace(cfg.simulation,
                                                                  dtype="float32"))
    setup = online_loop.make_online_setup(cfg)
    assert setup.params.start.dtype == jnp.float32
    ev = online_loop.evaluate_methods(setup)
    assert not ev["errors"], ev["errors"]
    assert ev["results"]["dka"].record.pos.dtype == np.float32
    fires = ev["metrics"]["monitor_fire_times_s"]
    quarter_period = 0.25 / float(np.max(setup.frequency_hz))
    for name in online_loop.METHODS:
        assert abs(fires[name][0] - result["monitor_fire_times_s"][name][0]) < quarter_period
        peak = ev["metrics"]["peak_abs_torque_error_after_trigger_Nm"][name]
        assert peak == pytest.approx(result["peak_abs_torque_error_after_trigger_Nm"][name],
                                     rel=0.05), name


@pytest.mark.parametrize("override, field, words", [
    ({"task": None}, "task.circle", "point-to-point"),
    ({"robot.damping": [200.0]}, "robot.damping", "overdamped"),
    ({"online.sample_rate_hz": 0.01}, "online.sample_rate_hz", "at least 100"),
    ({"online.sample_rate_hz": 1e9}, "online.sample_rate_hz", "at most"),
    ({"online.sample_rate_hz": 1.7e308}, "online.sample_rate_hz", "at most"),  # h underflows
])
def test_online_setups_it_cannot_run_are_config_errors(override, field, words):
    """Each of these once ended in a traceback (NaN damping, NaN shaper times) or ran out of
    memory; now a ConfigError naming the field, before anything is simulated."""
    from flexjax.errors import ConfigError
    from flexjax.io import config as cfgmod

    if "task" in override:
        cfg = load_config("paper_b_case1")
    else:
        cfg = cfgmod.with_overrides(paper_c_config(), override)
    with pytest.raises(ConfigError) as info:
        online_loop.make_online_setup(cfg)
    assert info.value.field == field and words in info.value.message, str(info.value)


def test_noise_alone_never_fires_and_empty_interval_is_reported():
    """Without transmission error the torque error is sensor noise plus a tiny rigid-model
    mismatch: the monitor never fires, and the metrics say so instead of a silent number."""
    cfg = load_config("paper_c")
    cfg = dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant,
                                                             excitation_amplitude_Nm=0.0))
    setup = online_loop.make_online_setup(cfg)
    ev = online_loop.evaluate_methods(setup)
    for name, res in ev["results"].items():
        assert int(res.n_triggers) == 0, name
        assert np.max(np.abs(res.record.torque_error)) < 0.5, name
    assert any("never fired" in e for e in ev["errors"])
    assert math.isnan(ev["metrics"]["peak_abs_torque_error_after_trigger_Nm"]["dka"])
    # The DKA run, never switched, is the unmodified run sample for sample.
    np.testing.assert_array_equal(ev["results"]["dka"].record.pos,
                                  ev["results"]["unmodified"].record.pos)


# ----------------------------------------------------------------------------------------------
# Seven joints (smoke test)


@pytest.mark.parametrize("mode", ["any", "norm"])
def test_iiwa_seven_joints_planted_excitation(mode):
    """All 7 joints of iiwa7dof in the loop, a transmission error on joint 4 only: the monitor
    fires, DKA replans every joint, and every joint's command reaches its target at T."""
    data = config_to_dict(load_config("paper_c"))
    data["robot"] = {"model": "iiwa7dof"}
    data["task"].update(start_deg=[0.0] * 7, target_deg=[10, 20, 10, 30, 10, 10, 10],
                        duration_s=3.0)
    cfg = parse_config(data)
    robot = load_robot("iiwa7dof")
    start = np.zeros(7)
    target = np.deg2rad(cfg.task.target_deg)
    f_n = plant_mod.nominal_frequency(robot, robot.stiffness, start)
    nu = plant_mod.resonant_cycles_per_rad(f_n, 1.875 * np.abs(target - start) / 3.0)
    amplitude = np.zeros(7)
    # 1 Nm: at 0.5 Nm the crests of the resulting vibration (largest on joint 2) rose by only
    # ~0.05 Nm (2.10 -> 2.15 Nm), so with 0.05 Nm sensor noise whether "any" mode fired depended
    # on the noise seed (seed 0: never, once noise maxima on one crest stopped counting as
    # separate occurrences; before, it fired at 0.82 s on five of them). At 1 Nm both modes fire
    # for noise seeds 0-9.
    amplitude[3] = 1.0
    p = plant_mod.plant_params(robot.stiffness,
                               plant_mod.damping_for_ratio(robot, robot.stiffness, start, 0.01),
                               amplitude, nu, 0.05)
    setup = online_loop.make_online_setup(cfg, settle_s=0.5, plant=p, mode=mode)
    res = jax.device_get(online_loop.run_loop(setup.static, setup.dyn, setup.params, setup.noise))
    rec = res.record
    assert rec.pos.shape == (3501, 7) and np.all(np.isfinite(rec.torque_error))
    assert float(np.max(rec.newton_residual)) < online_loop.NEWTON_TOLERANCE_NM
    assert int(res.n_triggers) >= 1
    assert res.trigger_status[0] == dka.OK  # the first fire switches every joint
    assert np.all(res.replanned)
    assert np.all(res.plan.status == dka.OK)
    np.testing.assert_allclose(rec.pos[3000], target, rtol=0, atol=1e-12)  # at T
    np.testing.assert_allclose(rec.pos[-1], target, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rec.vel[3000:], 0.0, atol=1e-12)
    # Before the first fire the command is the initial quintic.
    k = int(round(float(res.trigger_times[0]) / setup.static.sample_time))
    tau = jnp.broadcast_to(jnp.asarray(rec.time[:k])[:, None], (k, 7))
    q_pos = online_loop.quintic(setup.params.start, setup.params.target, 3.0, tau)[0]
    np.testing.assert_allclose(rec.pos[:k], q_pos, rtol=0, atol=1e-14)
    # At low speed the ripple is far below resonance: the start is quiet.
    assert np.max(np.abs(rec.torque_error[: int(0.3 / setup.static.sample_time)])) < 0.5
