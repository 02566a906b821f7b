"""Full-length reference validation of flexjax's rollout (too slow for CI).

For experiments ``fast_a`` (T = 2 s) and ``paper_a`` (T = 20 s), both the lbr4 move of paper
experiment A with 10 interior waypoints and zero increments:

* SciPy Radau at rtol 1e-11 of the deflection dynamics with M and bias from MuJoCo C, energies
  from MuJoCo C (deviation form; the potential-totals form is reported as a noise check);
* MuJoCo C replaying ``export_mjcf`` + a trajectory CSV with RK4 at 0.1 ms;
* a step-size study of flexjax's Gauss–Legendre rollout: V_d and E_vib relative error against
  Radau for h in {0.5, 1, 2, 4, 5, 8} ms, 2 and 3 Newton iterations, float64 and float32; plus,
  in float64 with 3 iterations, the nearest step that puts every spline knot on a step boundary
  (the spline's θ''' jumps at the knots; a knot inside a step costs the method its order);
* undamped energy drift over a 20 s settle window after a brisk move (fast_a in 0.5 s) and after
  fast_a, for 2, 3 and 4 Newton iterations.

The reference implementations are those of ``tests/test_reference.py`` (one implementation, tested
in CI on fast_a). Each timing compiles first and takes the minimum of 3 runs.

Usage:
  PYTHONPATH=. python benchmarks/validate_reference.py --json results/validate_reference.json
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import os
import platform
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402

from flexjax import rollout  # noqa: E402
from flexjax.energy import vibration_energy  # noqa: E402
from flexjax.robot import load_robot  # noqa: E402

_HERE = os.path.dirname(os.path.abspath(__file__))


def _load_references():
    path = os.path.join(_HERE, os.pardir, "tests", "test_reference.py")
    spec = importlib.util.spec_from_file_location("flexjax_test_reference", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


ref = _load_references()

EXPERIMENTS = {"fast_a": 2.0, "paper_a": 20.0}  # name -> T [s]
DEFAULT_STEPS_MS = (0.5, 1.0, 2.0, 4.0, 5.0, 8.0)
DTYPES = {"float64": jnp.float64, "float32": jnp.float32}


def _rel(a: float, b: float) -> float:
    return abs(a - b) / abs(b)


def _timed(fn, repeats: int = 3):
    """(result, compile+first-run seconds, min run seconds over ``repeats``)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return out, first, best


def run_references(robot, waypoints, duration: float) -> dict:
    t0 = time.perf_counter()
    radau = ref.radau_reference(robot, waypoints, duration)
    radau_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        replay = ref.mujoco_replay(robot, waypoints, duration, tmp)
        replay_s = time.perf_counter() - t0
    return {
        "radau": {
            "rtol": ref.RADAU_RTOL,
            "atol": ref.RADAU_ATOL,
            "V_d": radau.residual_elastic_energy,
            "E_vib": radau.residual_vibration_energy,
            "E_vib_total_form": radau.residual_vibration_energy_total,
            "E_vib_noise_rel": _rel(
                radau.residual_vibration_energy_total, radau.residual_vibration_energy
            ),
            "rhs_evaluations": radau.evaluations,
            "wall_s": radau_s,
        },
        "mujoco_rk4": {
            "timestep": ref.REPLAY_TIMESTEP,
            "V_d": replay.residual_elastic_energy,
            "E_vib": replay.residual_vibration_energy,
            "E_vib_total_form": replay.residual_vibration_energy_total,
            "rel_err_V_d_vs_radau": _rel(
                replay.residual_elastic_energy, radau.residual_elastic_energy
            ),
            "rel_err_E_vib_vs_radau": _rel(
                replay.residual_vibration_energy, radau.residual_vibration_energy
            ),
            "steps": replay.evaluations,
            "wall_s": replay_s,
        },
    }


def step_study(robot, waypoints, duration, steps_ms, newtons, dtypes, radau, aligned: bool):
    rows = []
    n_intervals = waypoints.shape[0] - 1
    cases = [(h, k, dt, False) for dt in dtypes for k in newtons for h in steps_ms]
    if aligned:
        cases += [(h, 3, "float64", True) for h in steps_ms]
    for h_ms, newton, dtype_name, on_knots in cases:
        dt = h_ms * 1e-3
        if on_knots:  # nearest step with a whole number of steps per knot interval
            per_interval = max(1, round(duration / n_intervals / dt))
            dt = duration / (n_intervals * per_interval)
        dtype = DTYPES[dtype_name]
        problem = rollout.make_problem(
            robot, waypoints, duration, dt=dt, settle=0.0, newton_iterations=newton, dtype=dtype
        )
        increments = jnp.zeros((waypoints.shape[0] - 2, waypoints.shape[1]), dtype)
        simulate = jax.jit(rollout.simulate)
        metrics, first_s, run_s = _timed(functools.partial(simulate, problem, increments))
        v_d = float(metrics.residual_elastic_energy)
        e_vib = float(metrics.residual_vibration_energy)
        row = {
            "dtype": dtype_name,
            "newton_iterations": newton,
            "h_ms": problem.step * 1e3,
            "knot_aligned": bool(on_knots) or _aligned(duration, n_intervals, problem.n_steps),
            "V_d": v_d,
            "E_vib": e_vib,
            "rel_err_V_d": _rel(v_d, radau["V_d"]),
            "rel_err_E_vib": _rel(e_vib, radau["E_vib"]),
            "newton_residual_Nm": float(metrics.newton_residual),
            "ok": bool(metrics.ok),
            "compile_s": first_s,
            "run_s": run_s,
        }
        rows.append(row)
        print(_format_row(row), flush=True)
        # Dozens of executables in one process exhaust LLVM's mapped memory (seen: "Unable to
        # allocate section memory"); each case is compiled once anyway.
        jax.clear_caches()
    return rows


def _aligned(duration, n_intervals, n_steps) -> bool:
    return n_steps % n_intervals == 0


def energy_drift(robot, waypoints, cases) -> list[dict]:
    """Max |E(t) − E(T)|/E(T) over a 20 s undamped settle window after each (T, Newton) case."""
    out = []
    for duration, newton in cases:
        problem = rollout.make_problem(
            robot, waypoints, duration, dt=0.002, settle=20.0, newton_iterations=newton
        )
        increments = jnp.zeros((waypoints.shape[0] - 2, waypoints.shape[1]))
        metrics, record = jax.jit(rollout.simulate, static_argnames="record")(
            problem, increments, record=True
        )
        i0 = problem.n_steps

        def energy(d, v, problem=problem):
            return vibration_energy(
                problem.dynamics,
                problem.stiffness,
                problem.target,
                d,
                v,
                problem.target_deflection,
            )

        e = np.asarray(
            jax.jit(jax.vmap(energy))(record.deflection[i0:], record.deflection_rate[i0:])
        )
        row = {
            "T_s": duration,
            "newton_iterations": newton,
            "E_T": float(e[0]),
            "max_rel_drift": float(np.max(np.abs(e - e[0])) / e[0]),
            "final_rel_drift": float((e[-1] - e[0]) / e[0]),
            "newton_residual_Nm": float(metrics.newton_residual),
        }
        print(
            f"  drift T={duration:4.1f} s newton={newton}: E(T)={row['E_T']:.6e} J "
            f"max|ΔE|/E={row['max_rel_drift']:.2e}  final ΔE/E={row['final_rel_drift']:+.2e}  "
            f"Newton residual {row['newton_residual_Nm']:.1e} Nm",
            flush=True,
        )
        out.append(row)
        jax.clear_caches()
    return out


_HEADER = (
    f"  {'dtype':7s} {'newton':>6s} {'h [ms]':>8s} {'knots':>5s} {'V_d [J]':>14s} "
    f"{'err V_d':>9s} {'E_vib [J]':>14s} {'err E_vib':>9s} {'Newton res':>10s} "
    f"{'compile':>8s} {'run':>8s}"
)


def _format_row(r: dict) -> str:
    return (
        f"  {r['dtype']:7s} {r['newton_iterations']:6d} {r['h_ms']:8.4f} "
        f"{'on' if r['knot_aligned'] else 'off':>5s} {r['V_d']:14.8e} {r['rel_err_V_d']:9.2e} "
        f"{r['E_vib']:14.8e} {r['rel_err_E_vib']:9.2e} {r['newton_residual_Nm']:10.1e} "
        f"{r['compile_s']:7.1f}s {r['run_s'] * 1e3:6.0f}ms"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", metavar="PATH", help="write all results as JSON here")
    parser.add_argument("--experiments", nargs="+", default=list(EXPERIMENTS), choices=EXPERIMENTS)
    parser.add_argument("--steps-ms", nargs="+", type=float, default=list(DEFAULT_STEPS_MS))
    parser.add_argument("--newton", nargs="+", type=int, default=[2, 3])
    parser.add_argument("--dtypes", nargs="+", default=list(DTYPES), choices=DTYPES)
    parser.add_argument("--no-aligned", action="store_true", help="skip the knot-aligned rows")
    parser.add_argument("--no-drift", action="store_true", help="skip the energy-drift study")
    args = parser.parse_args(argv)

    robot = load_robot("lbr4")
    waypoints = ref.fast_a_waypoints()
    results = {
        "versions": {
            "python": platform.python_version(),
            "jax": jax.__version__,
            "mujoco": mujoco.__version__,
            "numpy": np.__version__,
            "scipy": scipy.__version__,
        },
        "device": str(jax.devices()[0]),
        "cpu_count": os.cpu_count(),
        "robot": "lbr4",
        "start_deg": list(ref.START_DEG),
        "target_deg": list(ref.TARGET_DEG),
        "n_waypoints": ref.N_WAYPOINTS,
        "experiments": {},
    }
    for name in args.experiments:
        duration = EXPERIMENTS[name]
        print(f"\n== {name}: T = {duration} s ==", flush=True)
        refs = run_references(robot, waypoints, duration)
        rd, mj = refs["radau"], refs["mujoco_rk4"]
        print(
            f"  Radau rtol {rd['rtol']:.0e}: V_d = {rd['V_d']:.10e} J, E_vib = {rd['E_vib']:.10e} J"
            f"  (totals form differs by {rd['E_vib_noise_rel']:.1e} rel; "
            f"{rd['rhs_evaluations']} rhs evals, {rd['wall_s']:.1f} s)",
            flush=True,
        )
        print(
            f"  MuJoCo RK4 {mj['timestep'] * 1e3:.1f} ms: V_d = {mj['V_d']:.10e} J "
            f"({mj['rel_err_V_d_vs_radau']:.1e} vs Radau), E_vib = {mj['E_vib']:.10e} J "
            f"({mj['rel_err_E_vib_vs_radau']:.1e} vs Radau; {mj['wall_s']:.1f} s)",
            flush=True,
        )
        print(_HEADER, flush=True)
        rows = step_study(
            robot,
            waypoints,
            duration,
            args.steps_ms,
            args.newton,
            args.dtypes,
            rd,
            aligned=not args.no_aligned,
        )
        results["experiments"][name] = {"duration_s": duration, **refs, "step_study": rows}
    if not args.no_drift:
        print("\n== energy drift over a 20 s undamped settle window (dt 2 ms, float64) ==")
        cases = [(0.5, 2), (0.5, 3), (0.5, 4), (2.0, 2), (2.0, 3)]
        results["energy_drift"] = energy_drift(robot, waypoints, cases)
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(results, f, indent=2)
        os.replace(tmp, args.json)
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
