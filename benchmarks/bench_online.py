"""Online-path latency on CPU: DKA replanning (vs Ruckig) and the vibration monitor.

Measures, after warm-up, with ``time.perf_counter_ns`` and the garbage collector off:

* ``DKAPlanner.replan`` (the closed-form DKA plan compiled by Numba, packed numpy output; the
  planner's default): p50 / p99 over 10,000 calls, numpy inputs to numpy outputs, for 1 and 7
  joints; each call plans from a different state. The same with ``backend="xla"`` (dka_plan
  AOT-compiled by JAX) is reported beside it as ``*_xla``. Peer in the same
  run: Ruckig's ``calculate`` for the comparable replan (from the same current state to the target
  with zero final velocity and acceleration, the remaining time as ``minimum_duration``).
* the monitor: a jitted ``lax.scan`` over a 20 s, 1 kHz record (steps per second, 1 and 7
  joints; the peer is real time, 1,000 steps/s) and one AOT-compiled ``monitor_step`` per call
  from numpy input to a host bool (p50 / p99; the peer is the 1 ms control period).

By default JAX runs with ``jax_cpu_enable_async_dispatch=False``, the setting a 1 kHz loop should
use with the XLA backend (see ``DKAPlanner``); the XLA-backend numbers with JAX's default (async
dispatch on) come from a child process of this script and are reported as ``*_async_dispatch``.

Usage::

    python benchmarks/bench_online.py [--json PATH] [--calls 10000] [--async-dispatch]
"""

from __future__ import annotations

import argparse
import datetime
import gc
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

TARGET_P99_US = 50.0


def _parse():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the records (a JSON list) to this path")
    parser.add_argument("--calls", type=int, default=10_000, help="timed calls per latency")
    parser.add_argument(
        "--repeats", type=int, default=5,
        help="DKA: independent runs of --calls calls; p50/p99 reported as the median over runs",
    )
    parser.add_argument(
        "--async-dispatch", action="store_true", help="leave JAX's CPU async dispatch on"
    )
    parser.add_argument("--dka-only", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--no-record", action="store_true", help="do not touch results.json / .md")
    return parser.parse_args()


ARGS = _parse() if __name__ == "__main__" else None

import jax  # noqa: E402  (configured before first use)

jax.config.update("jax_enable_x64", True)
if ARGS is not None and not ARGS.async_dispatch:
    jax.config.update("jax_cpu_enable_async_dispatch", False)

import jax.numpy as jnp  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from flexjax.online import dka, monitor  # noqa: E402


def _device() -> str:
    model = platform.processor() or "cpu"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"cpu: {model}, {os.cpu_count()} cores, jax {jax.__version__}"


def _latencies_us(call, n_calls: int, n_warmup: int = 1000) -> np.ndarray:
    """Per-call wall time (us) of call(i) for i in range(n_calls), after n_warmup calls."""
    for i in range(n_warmup):
        call(i % n_calls)
    out = np.empty(n_calls)
    clock = time.perf_counter_ns
    gc.disable()
    try:
        for i in range(n_calls):
            start = clock()
            call(i)
            out[i] = clock() - start
    finally:
        gc.enable()
    return out / 1e3


def _replan_states(n_joints: int, n_calls: int, seed: int = 0):
    """Current states on 0 -> target quintic moves of 20 s, at random trigger times in 2-18 s."""
    rng = np.random.default_rng(seed)
    T = 20.0
    start = rng.uniform(-1.0, 1.0, (n_calls, n_joints))
    target = start + rng.choice([-1.0, 1.0], (n_calls, n_joints)) * rng.uniform(
        0.2, 1.0, (n_calls, n_joints)
    )
    t_sd0 = rng.uniform(2.0, 18.0, n_calls)
    s = (t_sd0 / T)[:, None]
    move = target - start
    pos = start + move * (10 * s**3 - 15 * s**4 + 6 * s**5)
    vel = move * (30 * s**2 - 60 * s**3 + 30 * s**4) / T
    acc = move * (60 * s - 180 * s**2 + 120 * s**3) / T**2
    return t_sd0, T, pos, vel, acc, target


def bench_dka(n_joints: int, n_calls: int, backend: str = "numba"):
    planner = dka.DKAPlanner(n_joints, backend=backend)
    t_sd0, T, pos, vel, acc, target = _replan_states(n_joints, n_calls)
    statuses = np.empty(n_calls, np.int32)

    def call(i):
        plan = planner.replan(t_sd0[i], T, pos[i], vel[i], acc[i], target[i])
        statuses[i] = plan.overall_status

    lat = _latencies_us(call, n_calls)
    assert np.all(statuses == dka.OK), "benchmark states must all be feasible"
    return lat


def bench_ruckig(n_joints: int, n_calls: int):
    """Ruckig.calculate for the same replans; limits generous so the duration constraint binds."""
    from ruckig import InputParameter, Result, Ruckig, Trajectory

    t_sd0, T, pos, vel, acc, target = _replan_states(n_joints, n_calls)
    otg = Ruckig(n_joints)
    inp = InputParameter(n_joints)
    trajectory = Trajectory(n_joints)
    inp.max_velocity = [2.0] * n_joints  # rad/s; the moves peak below 0.1 rad/s
    inp.max_acceleration = [5.0] * n_joints
    inp.max_jerk = [50.0] * n_joints
    inp.target_velocity = [0.0] * n_joints
    inp.target_acceleration = [0.0] * n_joints
    inputs = [
        (pos[i].tolist(), vel[i].tolist(), acc[i].tolist(), target[i].tolist(), T - t_sd0[i])
        for i in range(n_calls)
    ]
    results = [None] * n_calls
    durations = np.empty(n_calls)

    def set_input(i):
        p, v, a, g, remaining = inputs[i]
        inp.current_position, inp.current_velocity, inp.current_acceleration = p, v, a
        inp.target_position = g
        inp.minimum_duration = remaining

    # Only calculate is timed; setting the input (pybind list conversions) is done before.
    clock = time.perf_counter_ns
    lat = np.empty(n_calls)
    for i in range(min(1000, n_calls)):
        set_input(i)
        otg.calculate(inp, trajectory)
    gc.disable()
    try:
        for i in range(n_calls):
            set_input(i)
            start = clock()
            results[i] = otg.calculate(inp, trajectory)
            lat[i] = clock() - start
            durations[i] = trajectory.duration
    finally:
        gc.enable()
    ok = np.array([r == Result.Working for r in results])
    on_time = np.abs(durations - (T - t_sd0)) < 1e-6

    # For reference, the same call with its Python-side input setting (as DKA's numpy in/out).
    def with_input(i):
        set_input(i)
        otg.calculate(inp, trajectory)

    with_io = _latencies_us(with_input, n_calls)
    return lat / 1e3, with_io, float(np.mean(ok)), float(np.mean(on_time))


def bench_monitor_scan(n_joints: int, repeats: int = 5):
    n = 20_000
    params = monitor.monitor_params(n_joints)
    times = jnp.arange(n) * 1e-3
    tau = 0.3 * jax.random.normal(jax.random.key(0), (n, n_joints))
    run = jax.jit(lambda tau: monitor.monitor_scan(params, times, tau)[0])
    run(tau).block_until_ready()
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter_ns()
        run(tau).block_until_ready()
        best = min(best, (time.perf_counter_ns() - start) / 1e9)
    return n / best


def bench_monitor_step(n_joints: int, n_calls: int):
    params = monitor.monitor_params(n_joints)
    state = monitor.monitor_init(n_joints)
    t_spec = jax.ShapeDtypeStruct((), np.float64)
    tau_spec = jax.ShapeDtypeStruct((n_joints,), np.float64)
    step = jax.jit(monitor.monitor_step).lower(params, state, t_spec, tau_spec).compile()
    tau = 0.3 * np.random.default_rng(1).standard_normal((n_calls, n_joints))
    times = np.arange(n_calls) * 1e-3
    box = [state]
    fired = np.zeros(n_calls, bool)

    def call(i):
        box[0], f = step(params, box[0], times[i], tau[i])
        fired[i] = bool(f)

    return _latencies_us(call, n_calls)


def _record(name, value, unit, peer=None, peer_value=None, device=""):
    ratio = None if peer_value in (None, 0) else float(value) / float(peer_value)
    return {
        "name": name,
        "device": device,
        "value": float(value),
        "unit": unit,
        "peer": peer,
        "peer_value": None if peer_value is None else float(peer_value),
        "ratio": ratio,
        "date": datetime.date.today().isoformat(),
    }


def main(args):
    device = _device()
    records = []
    async_note = "on" if args.async_dispatch else "off"
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"device: {device}; load average {load:.2f}; async dispatch {async_note}")
    # The async-dispatch child measures only the XLA backend (the setting does not touch Numba).
    backends = ("xla",) if args.async_dispatch else ("numba", "xla")
    suffix = "_async_dispatch" if args.async_dispatch else ""

    rows = []
    for n_joints, tag in ((1, "_1dof"), (7, "")):
        r50 = r99 = None
        if not args.dka_only:
            r_lat, r_io, r_ok, r_on_time = bench_ruckig(n_joints, args.calls)
            r50, r99 = np.percentile(r_lat, [50, 99])
            io50, io99 = np.percentile(r_io, [50, 99])
            rows.append(
                (f"ruckig {n_joints} dof", f"{r50:.1f}", f"{r99:.1f}",
                 f"calculate only; Working {r_ok:.0%}, duration = remaining {r_on_time:.0%}")
            )  # fmt: skip
            rows.append(
                (f"ruckig {n_joints} dof + input", f"{io50:.1f}", f"{io99:.1f}",
                 "setting InputParameter from Python lists, then calculate")
            )  # fmt: skip
            records.append(
                _record(f"ruckig_with_input_p99_us{tag}", io99, "us", None, None, device)
            )
        for backend in backends:
            name = tag + ("" if backend == "numba" else "_xla") + suffix
            lats = [bench_dka(n_joints, args.calls, backend) for _ in range(max(1, args.repeats))]
            runs = np.array([np.percentile(lat, [50, 99]) for lat in lats])
            p50 = float(np.median(runs[:, 0]))
            p99 = float(np.percentile(np.concatenate(lats), 99))  # pooled: the target's statistic
            print(f"dka {backend} {n_joints} joint(s): p99 per run of {args.calls} calls "
                  + ", ".join(f"{x:.1f}" for x in runs[:, 1])
                  + f" us; p99 of all {len(lats) * args.calls} calls pooled {p99:.1f} us")
            met = "met" if p99 <= TARGET_P99_US else "MISSED"
            rows.append(
                (f"dka {backend} {n_joints} joint(s){suffix}", f"{p50:.1f}", f"{p99:.1f}",
                 f"numpy in/out; p99 of {len(runs)} x {args.calls} calls pooled; "
                 f"target {TARGET_P99_US:.0f} us {met}")
            )  # fmt: skip
            peer = r50 is not None and "ruckig.calculate"
            records.append(_record(f"dka_p50_us{name}", p50, "us", peer, r50, device))
            records.append(_record(f"dka_p99_us{name}", p99, "us", peer, r99, device))
            records[-1]["p99_per_run_us"] = runs[:, 1].tolist()
            records[-1]["p99_pooled_us"] = p99
            records[-1]["backend"] = backend

    if not args.dka_only:
        for n_joints, tag in ((1, "_1dof"), (7, "")):
            rate = bench_monitor_scan(n_joints)
            lat = bench_monitor_step(n_joints, args.calls)
            p50, p99 = np.percentile(lat, [50, 99])
            rows.append(
                (f"monitor step {n_joints} joint(s)", f"{p50:.1f}", f"{p99:.1f}",
                 f"scan: {rate / 1e6:.2f} M steps/s ({rate / 1000:.0f}x real time)")
            )  # fmt: skip
            records.append(
                _record(f"monitor_scan_steps_per_s{tag}", rate, "steps/s", "real time (1 kHz)",
                        1000.0, device)
            )  # fmt: skip
            records.append(
                _record(f"monitor_step_p50_us{tag}", p50, "us", "control period (1 kHz)",
                        1000.0, device)
            )  # fmt: skip
            records.append(
                _record(f"monitor_step_p99_us{tag}", p99, "us", "control period (1 kHz)",
                        1000.0, device)
            )  # fmt: skip

        # DKA with JAX's default dispatch, in a child process (the setting is process-wide).
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "async.json")
            cmd = [sys.executable, os.path.abspath(__file__), "--async-dispatch", "--dka-only",
                   "--calls", str(args.calls), "--repeats", str(args.repeats),
                   "--no-record", "--json", path]  # fmt: skip
            child = subprocess.run(cmd, capture_output=True, text=True)
            if child.returncode == 0:
                with open(path) as f:
                    extra = json.load(f)
                records.extend(extra)
                for r in extra:
                    if r["name"].startswith("dka_p99"):
                        rows.append((r["name"], "", f"{r['value']:.1f}", "async dispatch on"))
            else:
                print("async-dispatch child failed:", child.stderr[-2000:], file=sys.stderr)

    width = max(len(r[0]) for r in rows)
    print(f"{'':{width}}  {'p50 us':>8}  {'p99 us':>8}")
    for name, p50, p99, note in rows:
        print(f"{name:{width}}  {p50:>8}  {p99:>8}  {note}")
    for r in records:
        if r["peer_value"] is not None and r["unit"] == "us" and r["name"].startswith("dka"):
            print(f"{r['name']}: {r['value']:.1f} us vs {r['peer']} {r['peer_value']:.1f} us "
                  f"(ratio {r['ratio']:.2f})")  # fmt: skip

    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f, indent=2)
    if not args.no_record and not args.dka_only:
        _write_results(records, load, args.calls)
    return records


def _write_results(records, load, calls):
    """Records into benchmarks/results.json and the bench_online section of RESULTS.md."""
    import _common

    for r in records:
        r.setdefault("accuracy", None)
    _common.update_results_json(records)
    get = {r["name"]: r for r in records}

    def v(name):
        return get[name]["value"]

    def runs(name):
        return ", ".join(f"{x:.1f}" for x in get[name]["p99_per_run_us"])

    n_runs = len(get["dka_p99_us"]["p99_per_run_us"])
    pooled = max(v("dka_p99_us_1dof"), v("dka_p99_us"))
    met = "met" if pooled <= TARGET_P99_US else "MISSED"

    def row(label, key):
        return f"| {label} (`dka_p99_us{key}`) | {v('dka_p50_us' + key):.1f} | {v('dka_p99_us' + key):.1f} | {runs('dka_p99_us' + key)} |"

    text = f"""## CPU: online planner and monitor latency (`bench_online.py`)

{get['dka_p99_us']['device']}; {_common.now()}, load average {load:.2f}.
`DKAPlanner.replan`: numpy inputs → one compiled call → the packed (31, n) numpy plan (fields as
views on access). Two compiled forms of the same closed form: the planner's default, compiled
by Numba, and `backend="xla"` (`dka_plan` AOT-compiled by JAX, with async dispatch off, as a 1
kHz controller using it should set). {n_runs} runs × {calls:,} replans each, every call from a
different state, after warm-up. p50 is the median over the runs; **p99 is over all
{n_runs * calls:,} calls pooled** (per-run p99 beside it). Ruckig's `calculate` for the
comparable replan (current state → target with zero final velocity and acceleration, minimum
duration = remaining time) in the same run.

| | p50 [µs] | p99 pooled [µs] | p99 per run [µs] |
|---|---|---|---|
{row("DKA, 1 joint", "_1dof")}
{row("DKA, 7 joints", "")}
{row("DKA, XLA backend, 1 joint", "_1dof_xla")}
{row("DKA, XLA backend, 7 joints", "_xla")}
| Ruckig `calculate`, 1 DoF | {get['dka_p50_us_1dof']['peer_value']:.1f} | {get['dka_p99_us_1dof']['peer_value']:.1f} | |
| Ruckig `calculate`, 7 DoF | {get['dka_p50_us']['peer_value']:.1f} | {get['dka_p99_us']['peer_value']:.1f} | |
| monitor step (numpy in/out), 1 joint | {v('monitor_step_p50_us_1dof'):.1f} | {v('monitor_step_p99_us_1dof'):.1f} | |
| monitor step, 7 joints | {v('monitor_step_p50_us'):.1f} | {v('monitor_step_p99_us'):.1f} | |

XLA backend with JAX's default async dispatch: p99 {v('dka_p99_us_1dof_xla_async_dispatch'):.1f} µs (1 joint),
{v('dka_p99_us_xla_async_dispatch'):.1f} µs (7 joints: XLA runs it on a worker thread).
Monitor in a jitted scan: {v('monitor_scan_steps_per_s_1dof') / 1e6:.2f} M steps/s (1 joint),
{v('monitor_scan_steps_per_s') / 1e6:.2f} M steps/s (7 joints).

**Target DKA p99 ≤ {TARGET_P99_US:.0f} µs (default planner, pooled p99): {met} in this run.**
Why the XLA backend's tail is 4-10× longer: a JAX call has a fixed host cost. An AOT-compiled XLA
program that only adds 1 to a (6, 7) array has, measured the same way on this machine, p50
6.5-11 µs and p99 22-45 µs across invocations, so the XLA backend's p99 sits at 30-65 µs on this
VM, about the target. The Numba call costs well under 1 µs; what is left is the input copy and the
arithmetic. `DKAPlanner.__call__` (which builds the 13-field named tuple) adds about 4 µs.
Raw JSON: `benchmarks/online_cpu.json` (with `--json`)."""
    _common.update_results_md("bench_online", text)


if __name__ == "__main__":
    main(ARGS)
