"""flexjax against its GPU peers on one card, at the same accuracy (issue 5, target 2).

One process, one card. Experiment A's simulation (lbr4, T = 20 s, 10 interior waypoints); a
batch is the initial trajectory (lane 0) plus CP-PSO-like random increments in ±4° (lanes 1 on,
``peers.swarm_increments``). Accuracy target: V_d and E_vib of lanes 0-7 within 0.5 % of SciPy
Radau at rtol 1e-11 in float64; the reference values come from ``benchmarks/gpu_reference.json``
(made on the CPU machine by ``--make-reference``, from the same cache ``bench_cpu_peers.py`` uses),
so the GPU machine need not run Radau.

1. flexjax (``rollout.simulate`` vmapped, jitted) at (dt, Newton iterations, dtype, integrator)
   settings: accuracy of lanes 0-7, then simulations/s against batch size for the cheapest
   setting that meets the target (least steps × stages × Newton iterations), and float32 at
   the same step for comparison.
2. MJX: the exported model (position actuators kp = K, ``ctrl`` = θ at each step's midpoint, as
   the MuJoCo C peer), ``mjx.step`` RK4 under ``lax.scan``, vmapped, float64; accuracy at steps
   1, 2, 3 ms, throughput at the largest step that meets the target.
3. diffrax ``Kvaerno5`` vmapped (``peers.DiffraxPeer``) at rtol 1e-8 on a small batch.

Every timing: AOT-compiled first, ``block_until_ready``, median of repeats. Ratios are taken at
each peer's best batch against flexjax's best batch, and at equal batch.

Usage::

    python benchmarks/bench_gpu_peers.py --json OUT.json [--quick]
    python benchmarks/bench_gpu_peers.py --make-reference      # on the CPU machine
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import peers  # noqa: E402
from bench_gpu import _median_time, _peak_bytes  # noqa: E402

import flexjax as fj  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
REFERENCE_FILE = os.path.join(HERE, "gpu_reference.json")
LANES = peers.ACCURACY_LANES  # accuracy is checked on lanes 0 .. LANES-1


def make_reference() -> None:
    robot, w0 = peers.experiment_a()
    inc = peers.swarm_increments(LANES)
    out = []
    for lane in range(LANES):
        w = peers.with_increments(w0, inc[lane])
        r = peers.tight_reference(robot, w, peers.PAPER_DURATION)
        out.append({"lane": lane, "waypoints": w.tolist(), "V_d": r["energies"][0],
                    "E_vib": r["energies"][1], "radau_wall_s": r["wall_s"]})
        print(f"lane {lane}: V_d {r['energies'][0]:.10g} J, E_vib {r['energies'][1]:.6g} J "
              f"(cached {r['cached']})")
    with open(REFERENCE_FILE, "w") as f:
        json.dump({"duration_s": peers.PAPER_DURATION, "rtol": peers.REFERENCE_RTOL,
                   "lanes": out}, f, indent=1)
        f.write("\n")


def _reference():
    with open(REFERENCE_FILE) as f:
        data = json.load(f)
    robot, w0 = peers.experiment_a()
    inc = peers.swarm_increments(LANES)
    refs = []
    for lane in data["lanes"]:
        w = peers.with_increments(w0, inc[lane["lane"]])
        assert np.array_equal(np.asarray(lane["waypoints"]), w), "reference lanes differ"
        refs.append(peers.Energies(lane["V_d"], lane["E_vib"]))
    return robot, w0, refs


def _swarm(batches):
    """Increments for the largest batch, and at least the accuracy lanes 0 .. LANES-1."""
    return peers.swarm_increments(max(max(batches), LANES))


def _accuracy(energies, refs) -> float:
    return max(peers.relative_error(e, r) for e, r in zip(energies, refs))


# ---------------------------------------------------------------------------------------------
# flexjax


def _time_batches(fn, inc_all, batches, dtype, label, log):
    """Rows {batch, sims_per_s, median_s, times_s, compile_s, peak_bytes} of ``fn`` (a jitted
    function of a (B, N, n) increment batch), AOT-compiled per batch, median of repeats."""
    rows = []
    for b in batches:
        x = jnp.asarray(inc_all[:b], dtype)
        t0 = time.perf_counter()
        c = fn.lower(x).compile()
        compile_s = time.perf_counter() - t0
        t, ts = _median_time(c, x, repeats=3 if b <= 16384 else 2)
        rows.append({"batch": b, "sims_per_s": b / t, "median_s": t, "times_s": ts,
                     "compile_s": compile_s, "peak_bytes": _peak_bytes()})
        log(f"{label} batch {b:6d}: {b / t:10.1f} sims/s ({t:.3f} s, compile "
            f"{compile_s:.1f} s)")
    return rows


def flexjax_section(robot, w0, refs, settings, batches, log):
    inc_all = _swarm(batches)
    out = {"settings": [], "throughput": {}}
    best = None
    for dt, newton, dtype_name, integrator in settings:
        dtype = jnp.float64 if dtype_name == "float64" else jnp.float32
        # settle = 0: the PSO fitness needs only the energies at T
        problem = fj.make_problem(robot, w0, peers.PAPER_DURATION, dt=dt, settle=0.0,
                                  newton_iterations=newton, dtype=dtype, integrator=integrator)
        fn = jax.jit(jax.vmap(lambda x, p=problem: fj.simulate(p, x, tip=False)))
        x = jnp.asarray(inc_all[:LANES], dtype)
        m = jax.device_get(fn(x))
        e = peers.lane_energies(m, LANES)
        acc = _accuracy(e, refs)
        cost = problem.n_steps * problem.stages * newton
        row = {"dt": dt, "newton": newton, "dtype": dtype_name, "integrator": integrator,
               "accuracy": acc, "meets": acc <= peers.ACCURACY, "cost": cost}
        log(f"flexjax {integrator} dt {dt * 1e3:g} ms, {newton} Newton, {dtype_name}: accuracy "
            f"{acc:.2e}")
        out["settings"].append(row)
        if row["meets"] and dtype_name == "float64" and (best is None or cost < best[-1]):
            best = (dt, newton, dtype_name, integrator, problem, cost)
    out["fastest_accurate"] = None if best is None else list(best[:4])
    timed = {} if best is None else {"accurate": best[4]}
    timed["float32"] = fj.make_problem(robot, w0, peers.PAPER_DURATION,
                                       dt=best[0] if best else 0.004, settle=0.0,
                                       newton_iterations=1, dtype=jnp.float32,
                                       integrator=best[3] if best else "gl2")
    for label, problem in timed.items():
        dtype = problem.basis_pos.dtype
        fn = jax.jit(jax.vmap(lambda x, p=problem: fj.simulate(p, x, tip=False)))
        out["throughput"][label] = _time_batches(fn, inc_all, batches, dtype,
                                                 f"flexjax {label}", log)
    return out


def block_entry(entry: str) -> tuple[str, int]:
    """(layout, lanes per program) of a ``--pallas-blocks`` entry: "32" is the lanes layout
    with 32 lanes a program, "stages:8" the stages layout with 8, "llvm:64" the LLVM-compiled
    CUDA kernel (``flexjax.gpu_kernel``) with 64 threads a block, "llvm128:64" the same with at
    most 128 registers a thread, "llvmo2:64" with the NVPTX back end at -O2."""
    layout, _, size = entry.rpartition(":")
    return layout or "lanes", int(size)


def pallas_section(robot, w0, refs, setting, batches, blocks, log):
    """The lane-major Pallas kernel (``lanes.simulate_batch_pallas``) at the fastest accurate
    setting: accuracy of lanes 0-7 (and agreement with the vmapped scan), then simulations/s
    against batch for each block size (lanes per program)."""
    from flexjax import lanes

    dt, newton, dtype_name, integrator = setting
    dtype = jnp.float64 if dtype_name == "float64" else jnp.float32
    problem = fj.make_problem(robot, w0, peers.PAPER_DURATION, dt=dt, settle=0.0,
                              newton_iterations=newton, dtype=dtype, integrator=integrator)
    inc_all = _swarm(batches)
    out = {"setting": list(setting), "throughput": {}}
    x = jnp.asarray(inc_all[:LANES], dtype)
    ref = jax.device_get(jax.jit(jax.vmap(lambda v: fj.simulate(problem, v, tip=False)))(x))
    for entry in blocks:
        layout, block = block_entry(entry)
        if layout.startswith("llvm"):  # the NVPTX-compiled lane program, `block` threads
            from flexjax import gpu_kernel  # a block; "llvm168o2:64": at most 168 registers,
            #                                 the back end at -O2
            regs, _, level = layout[4:].partition("o")
            os.environ["FLEXJAX_GPU_BLOCK"] = str(block)
            os.environ["FLEXJAX_GPU_MAXREG"] = regs or "0"
            os.environ["FLEXJAX_GPU_OPT"] = level or str(gpu_kernel.CODEGEN_OPT)
            fn = jax.jit(lambda v: gpu_kernel.simulate_batch_gpu(problem, v, tip=False))
        else:
            fn = jax.jit(lambda v, b=block, lo=layout: lanes.simulate_batch_pallas(
                problem, v, tip=False, block=b, layout=lo))
        t0 = time.perf_counter()
        try:
            m = jax.device_get(fn(x))
        except Exception as exc:  # a kernel that does not compile: recorded, not fatal
            log(f"pallas block {entry} {dtype_name}: failed: {type(exc).__name__}: "
                f"{str(exc)[:2000]}")
            out["throughput"][entry] = {"error": f"{type(exc).__name__}: {str(exc)[:2000]}"}
            continue
        first_s = time.perf_counter() - t0
        e = peers.lane_energies(m, LANES)
        acc = _accuracy(e, refs)
        agree = float(np.max(np.abs(m.residual_vibration_energy - ref.residual_vibration_energy)
                             / np.abs(ref.residual_vibration_energy)))
        log(f"pallas block {entry} {dtype_name}: accuracy {acc:.2e}, vs vmap {agree:.1e}, "
            f"ok {bool(np.all(m.ok))}, first call {first_s:.1f} s")
        rows = _time_batches(fn, inc_all, batches, dtype, f"pallas block {entry}", log)
        out["throughput"][entry] = {"accuracy": acc, "agreement_vs_vmap": agree,
                                         "first_call_s": first_s, "rows": rows}
    # The named baseline in the same run: the vmapped scan at the largest batch.
    b = max(batches)
    xb = jnp.asarray(inc_all[:b], dtype)
    fn = jax.jit(jax.vmap(lambda v: fj.simulate(problem, v, tip=False)))
    t0 = time.perf_counter()
    c = fn.lower(xb).compile()
    compile_s = time.perf_counter() - t0
    t, ts = _median_time(c, xb, repeats=2)
    out["vmap_baseline"] = {"batch": b, "sims_per_s": b / t, "median_s": t, "times_s": ts,
                            "compile_s": compile_s}
    log(f"vmap baseline batch {b:6d}: {b / t:10.1f} sims/s ({t:.3f} s, compile {compile_s:.1f} s)")
    return out


# ---------------------------------------------------------------------------------------------
# MJX


class MjxPeer:
    """``mjx.step`` (RK4) of the exported model under ``lax.scan``, vmapped over lanes."""

    def __init__(self, robot, duration: float, timestep: float):
        import mujoco
        from mujoco import mjx

        self.cpu = peers.MujocoPeer(robot, duration, timestep)  # model, controls, energies
        mj = self.cpu.model
        mj.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
        self.mx = mjx.put_model(mj)
        self.n_steps = self.cpu.n_steps
        self._basis = jnp.asarray(self.cpu._basis)  # (S, N+2): θ at step midpoints

        def one(w, qpos0):
            d = mjx.make_data(self.mx).replace(qpos=qpos0)

            def body(d, row):
                return mjx.step(self.mx, d.replace(ctrl=row @ w)), None

            d, _ = jax.lax.scan(body, d, self._basis)
            return d.qpos, d.qvel

        self.run = jax.jit(jax.vmap(one))

    def prepare(self, waypoints_batch):
        w = np.asarray(waypoints_batch, dtype=np.float64)
        q0 = np.stack([wi[0] - self.cpu.energetics.static(wi[0]) for wi in w])
        return jnp.asarray(w), jnp.asarray(q0)

    def energies(self, target, qpos, qvel) -> peers.Energies:
        qpos, qvel = np.asarray(qpos, np.float64), np.asarray(qvel, np.float64)
        return self.cpu.energetics(target, np.asarray(target) - qpos, -qvel)


def mjx_section(robot, w0, refs, steps_ms, batches, log):
    inc_all = _swarm(batches)
    ws = np.stack([peers.with_increments(w0, i) for i in inc_all])
    out = {"steps": [], "throughput": []}
    best = None
    for ms in steps_ms:
        peer = MjxPeer(robot, peers.PAPER_DURATION, ms * 1e-3)
        w, q0 = peer.prepare(ws[:LANES])
        qpos, qvel = jax.device_get(peer.run(w, q0))
        e = [peer.energies(ws[i][-1], qpos[i], qvel[i]) for i in range(LANES)]
        acc = _accuracy(e, refs)
        out["steps"].append({"timestep_ms": ms, "accuracy": acc, "meets": acc <= peers.ACCURACY})
        log(f"MJX RK4 {ms:g} ms: accuracy {acc:.2e}")
        if acc <= peers.ACCURACY:
            best = (ms, peer)
    if best is None:
        log("MJX: no step met the accuracy target; throughput at the finest step")
        best = (steps_ms[0], MjxPeer(robot, peers.PAPER_DURATION, steps_ms[0] * 1e-3))
    out["timestep_ms"] = best[0]
    peer = best[1]
    for b in batches:
        w, q0 = peer.prepare(ws[:b])
        t0 = time.perf_counter()
        c = peer.run.lower(w, q0).compile()
        compile_s = time.perf_counter() - t0
        t, ts = _median_time(c, w, q0, repeats=2)
        out["throughput"].append({"batch": b, "sims_per_s": b / t, "median_s": t, "times_s": ts,
                                  "compile_s": compile_s, "peak_bytes": _peak_bytes()})
        log(f"MJX batch {b:6d}: {b / t:10.2f} sims/s ({t:.3f} s, compile {compile_s:.1f} s)")
    return out


# ---------------------------------------------------------------------------------------------
# diffrax


def diffrax_section(robot, w0, refs, batches, rtol, log, repeats=2):
    inc_all = _swarm(batches)
    ws = np.stack([peers.with_increments(w0, i) for i in inc_all])
    peer = peers.DiffraxPeer(robot, peers.PAPER_DURATION, rtol=rtol, atol=rtol * 1e-4)
    out = {"rtol": rtol, "throughput": []}
    prepared = peer.prepare(ws[:LANES])
    y, steps, code = jax.device_get(peer.compile(prepared)(*prepared))
    e = [peer.energies(ws[i][-1], y[i]) for i in range(LANES)]
    out["accuracy"] = _accuracy(e, refs)
    out["steps_per_solve"] = np.asarray(steps).tolist()
    out["result_codes"] = np.asarray(code).tolist()
    log(f"diffrax Kvaerno5 rtol {rtol:g}: accuracy {out['accuracy']:.2e}, steps {steps}")
    for b in batches:
        prepared = peer.prepare(ws[:b])
        t0 = time.perf_counter()
        c = peer.compile(prepared)
        compile_s = time.perf_counter() - t0
        t, ts = _median_time(c, *prepared, repeats=repeats)
        out["throughput"].append({"batch": b, "sims_per_s": b / t, "median_s": t, "times_s": ts,
                                  "compile_s": compile_s})
        log(f"diffrax batch {b:5d}: {b / t:10.3f} sims/s ({t:.3f} s, compile {compile_s:.1f} s)")
    return out


def _best(rows):
    return max(rows, key=lambda r: r["sims_per_s"]) if rows else None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", metavar="PATH")
    p.add_argument("--quick", action="store_true", help="small batches (a smoke run, e.g. CPU)")
    p.add_argument("--make-reference", action="store_true")
    p.add_argument("--batches", help="flexjax batches, comma-separated")
    p.add_argument("--mjx-batches", help="MJX batches")
    p.add_argument("--diffrax-batches", help="diffrax batches")
    p.add_argument("--mjx-steps-ms", default="1,2,3")
    p.add_argument("--diffrax-rtol", type=float, default=1e-8)
    p.add_argument("--diffrax-repeats", type=int, default=2, help="timed runs after the warm-up")
    p.add_argument("--skip", default="", help="comma-separated: flexjax, pallas, mjx, diffrax")
    p.add_argument("--pallas-batches", help="batches for the Pallas kernel")
    p.add_argument("--pallas-blocks",
                   help="lanes per program, one thread a lane; 'stages:B' for the stages "
                        "layout (B lanes a program, a thread per lane and stage); 'llvm:B' "
                        "for the LLVM CUDA kernel (B threads a block; 'llvmRoK:B' at most R "
                        "registers, the NVPTX back end at -OK)")
    p.add_argument("--pallas-dtypes", default="float64,float32")
    p.add_argument("--pallas-setting", default="0.0125,1,gl3",
                   help="dt,Newton,integrator of the Pallas runs")
    args = p.parse_args(argv)
    if args.make_reference:
        make_reference()
        return 0

    def ints(text, default):
        return [int(x) for x in (text or default).split(",")]

    q = args.quick
    batches = ints(args.batches, "1,4" if q else "1,64,1024,4096,16384,65536")
    mjx_batches = ints(args.mjx_batches, "2" if q else "64,1024,4096")
    diffrax_batches = ints(args.diffrax_batches, "2" if q else "64,256")
    settings = ([(0.004, 1, "float64", "gl2"), (0.0125, 1, "float64", "gl3")] if q else
                [(0.003, 1, "float64", "gl2"), (0.004, 1, "float64", "gl2"),
                 (0.008, 1, "float64", "gl3"), (0.01, 1, "float64", "gl3"),
                 (0.0125, 1, "float64", "gl3"), (0.0125, 1, "float32", "gl3")])
    dev = jax.devices()[0]
    t_start = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t_start:7.1f} s] {msg}", flush=True)

    out = {"device": f"{dev.platform}:{dev.device_kind}", "jax": jax.__version__,
           "date": datetime.date.today().isoformat(), "accuracy_target": peers.ACCURACY}
    try:
        import mujoco

        out["mujoco"] = mujoco.__version__
    except ImportError:
        pass

    def save():
        if args.json:
            with open(args.json, "w") as f:
                json.dump(out, f, indent=2)

    robot, w0, refs = _reference()
    skip = set(args.skip.split(","))
    steps_ms = [float(x) for x in args.mjx_steps_ms.split(",")]
    if "flexjax" not in skip:
        out["flexjax"] = flexjax_section(robot, w0, refs, settings, batches, log)
        save()
    if "pallas" not in skip:
        dt, newton, integ = args.pallas_setting.split(",")
        out["pallas"] = {}
        for dtype_name in args.pallas_dtypes.split(","):
            out["pallas"][dtype_name] = pallas_section(
                robot, w0, refs, (float(dt), int(newton), dtype_name, integ),
                ints(args.pallas_batches, "1,4" if q else "1024,16384,65536"),
                (args.pallas_blocks or ("4,llvm:64" if q else "32,64,128,llvm:64,llvm:128")
                 ).split(","), log)
            save()
    if "mjx" not in skip:
        out["mjx"] = mjx_section(robot, w0, refs, steps_ms, mjx_batches, log)
        save()
    if "diffrax" not in skip:
        out["diffrax"] = diffrax_section(robot, w0, refs, diffrax_batches, args.diffrax_rtol,
                                         log, args.diffrax_repeats)
        save()
    fx = out.get("flexjax", {}).get("throughput", {}).get("accurate", [])
    summary = {}
    if fx:
        summary["flexjax_best"] = _best(fx)
        by_batch = {r["batch"]: r["sims_per_s"] for r in fx}
        for name in ("mjx", "diffrax"):
            rows = out.get(name, {}).get("throughput", [])
            if rows:
                pb = _best(rows)
                summary[f"speedup_vs_{name}_best_batches"] = (
                    summary["flexjax_best"]["sims_per_s"] / pb["sims_per_s"])
                summary[f"speedup_vs_{name}_equal_batch"] = {
                    r["batch"]: by_batch[r["batch"]] / r["sims_per_s"]
                    for r in rows if r["batch"] in by_batch}
    # The same ratios with the lane kernel: its best accurate float64 row, any block.
    kernel_rows = [dict(r, block=entry) for entry, t in
                   out.get("pallas", {}).get("float64", {}).get("throughput", {}).items()
                   if t.get("accuracy", np.inf) <= peers.ACCURACY for r in t.get("rows", [])]
    if kernel_rows:
        summary["kernel_best"] = _best(kernel_rows)
        for name in ("mjx", "diffrax"):
            rows = out.get(name, {}).get("throughput", [])
            if rows:
                summary[f"kernel_speedup_vs_{name}_best_batches"] = (
                    summary["kernel_best"]["sims_per_s"] / _best(rows)["sims_per_s"])
    out["summary"] = summary
    log(f"summary: {json.dumps(summary, default=float)}")
    save()
    return 0


if __name__ == "__main__":
    sys.exit(main())
