"""Numerical failure is reported as a value and a message, never silently as a number."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np

import flexjax as fj
from flexjax.cli import main

A = np.deg2rad([-48.2, -20.4, 42.8, 66.9])
B = np.deg2rad([-40.7, -33.1, 70.1, 62.5])


def test_newton_divergence_flags_metrics_not_ok():
    """A step far too large for the joint modes: the Newton residual exceeds the tolerance."""
    robot = fj.load_robot("lbr4")
    p = fj.make_problem(robot, fj.initial_waypoints(A, B, 4), 0.5, dt=0.05, settle=0.1,
                        newton_iterations=1)
    m = jax.jit(fj.simulate)(p, jnp.zeros((4, 4)))
    assert not bool(m.ok)
    assert float(m.newton_residual) > float(fj.rollout.newton_tolerance(p))


def test_converged_run_is_ok_with_residual_far_below_tolerance():
    robot = fj.load_robot("lbr4")
    p = fj.make_problem(robot, fj.initial_waypoints(A, B, 4), 0.5, dt=0.005, settle=0.1,
                        newton_iterations=2)
    m = jax.jit(fj.simulate)(p, jnp.zeros((4, 4)))
    assert bool(m.ok)
    assert float(m.newton_residual) < 1e-2 * float(fj.rollout.newton_tolerance(p))


def test_divergence_reported_as_failure_in_result_json(tmp_path, capsys):
    """The CLI publishes the failed run with null energies and an error message, exit 1."""
    out = tmp_path / "sim"
    code = main(["simulate", "quick_a", "--out", str(out), "--no-figures",
                 "--set", "simulation.dt=0.05", "--set", "task.duration_s=0.5",
                 "--set", "simulation.settle_s=0.1"])
    r = json.loads((out / "result.json").read_text())
    assert code == 1
    assert r["ok"] is False and "Newton" in r["error"]
    for key in ("residual_elastic_energy_J", "residual_vibration_energy_J",
                "peak_residual_torque_Nm", "tip_amplitude_mm"):
        assert r[key] is None, key  # the diverged run's finite numbers mean nothing
    assert r["newton_residual_Nm"] > 0  # the diagnosis stays
    captured = capsys.readouterr()
    assert "no metrics, the simulation failed" in captured.out and "E_vib =" not in captured.out
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("flexjax: warning: numerical failure"), err


def test_rematerialised_gradient_equals_plain_gradient():
    """remat=True recomputes each step in reverse mode: the same gradient, bounded memory."""
    robot = fj.load_robot("lbr4")
    p = fj.make_problem(robot, fj.initial_waypoints(A, B, 3), 0.5, dt=0.01, settle=0.1,
                        newton_iterations=1)
    x = jnp.asarray(np.random.default_rng(1).uniform(-0.01, 0.01, (3, 4)))

    def energy(inc, remat):
        return fj.simulate(p, inc, tip=False, remat=remat).residual_vibration_energy

    g_plain = jax.jit(jax.grad(lambda i: energy(i, False)))(x)
    g_remat = jax.jit(jax.grad(lambda i: energy(i, True)))(x)
    np.testing.assert_allclose(g_remat, g_plain, rtol=1e-10, atol=1e-16)


def test_motion_only_problem_gives_the_same_energies_at_arrival():
    """The CP-PSO fitness drops the settle window for energies at T: same V_d and E_vib as the
    full run (bitwise: the scan over the motion is the same), zero-length window otherwise."""
    robot = fj.load_robot("lbr4")
    p = fj.make_problem(robot, fj.initial_waypoints(A, B, 4), 0.5, dt=0.005, settle=0.3,
                        newton_iterations=1)
    short = fj.rollout.motion_only(p)
    assert short.n_settle == 0 and short.basis_pos.shape[0] == p.n_steps == 100
    x = jnp.asarray(np.random.default_rng(0).uniform(-0.02, 0.02, (3, 4, 4)))
    sim = jax.jit(jax.vmap(lambda prob, xi: fj.simulate(prob, xi, tip=False),
                           in_axes=(None, 0)))
    full, cut = sim(p, x), sim(short, x)
    for field in fj.rollout.AT_ARRIVAL:
        np.testing.assert_allclose(getattr(cut, field), getattr(full, field), rtol=1e-13)
    assert np.all(np.asarray(cut.ok)) and float(jnp.max(full.peak_residual_torque)) > 0
