"""flexjax on both CPU cores against ``mujoco.rollout`` on both cores (issue 5, target 1).

Two flexjax paths, in the same run: the compiled lane program (``flexjax.cpu_kernel``,
``simulation.kernel = "llvm"``, CP-PSO's default on a CPU since session 10) with its lanes split
over two threads and over one (and, on two threads, one lane per instruction instead of a
vector of them, and the vector kernel with LLVM's sin/cos, a libm call per lane, instead of
libmvec's vector functions), and the vmapped XLA scan as below.

XLA runs one simulation program on one thread (``bench_cpu_peers.py`` measures CPU time / wall
≈ 1.1 for flexjax against 1.9 for MuJoCo's two-thread rollout). Here the host is split into two
XLA CPU devices (``--xla_force_host_platform_device_count=2``, set before JAX starts) and the
batch is sharded over them (``NamedSharding`` on the lane axis), so each core simulates half of
it. Same arm, trajectory and accuracy target as ``bench_cpu_peers.py`` (experiment A, T = 20 s,
lanes from ``peers.swarm_increments``; V_d and E_vib of each of lanes 0-7 within 0.5 % of SciPy
Radau at rtol 1e-11), flexjax at ``--integrator``/``--dt`` (default: the fastest setting meeting
the target in ``bench_cpu_peers.py``), 1 Newton iteration, float64; MuJoCo RK4 at ``--mujoco-ms``
(default: its largest step meeting the target there); interleaved repeats, medians. Both
accuracies are measured and printed here too.

Usage::

    python benchmarks/bench_cpu_two_cores.py [--batch 64] [--repeats 5] [--json PATH] [--no-record]
"""

from __future__ import annotations

import os

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                           + " --xla_force_host_platform_device_count=2").strip()

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from unittest import mock  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common as common  # noqa: E402
import peers  # noqa: E402

import flexjax as fj  # noqa: E402
from flexjax import cpu_kernel  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--no-record", action="store_true")
    p.add_argument("--json", metavar="PATH", help="also write the measurements here")
    p.add_argument("--integrator", default="gl3", choices=("gl2", "gl3"))
    p.add_argument("--dt", type=float, default=0.0125, help="flexjax step [s]")
    p.add_argument("--mujoco-ms", type=float, default=2.0, help="MuJoCo RK4 step [ms]")
    args = p.parse_args(argv)
    B = args.batch
    robot, w0 = peers.experiment_a()
    inc = peers.swarm_increments(B)
    lanes_w = np.stack([peers.with_increments(w0, i) for i in inc])
    refs = [peers.tight_reference(robot, lanes_w[i], peers.PAPER_DURATION)["energies"]
            for i in range(peers.ACCURACY_LANES)]
    devices = jax.devices()
    print(f"{common.device()}; XLA devices {len(devices)}; batch {B}", flush=True)

    problem = fj.make_problem(robot, w0, peers.PAPER_DURATION, dt=args.dt, settle=0.0,
                              newton_iterations=1, dtype=jnp.float64, integrator=args.integrator)
    setting = f"{args.integrator} h {problem.step * 1e3:.4g} ms, 1 Newton, float64"
    sim = jax.vmap(lambda x: fj.simulate(problem, x, tip=False))
    x = jnp.asarray(inc)
    mesh = Mesh(np.array(devices[:2]), ("lanes",))
    lanes = NamedSharding(mesh, PartitionSpec("lanes"))
    x2 = jax.device_put(x, lanes)
    one = jax.jit(sim).lower(x).compile()
    two = jax.jit(sim, in_shardings=lanes, out_shardings=lanes).lower(x2).compile()
    kernel = jax.jit(lambda v: cpu_kernel.simulate_batch_cpu(problem, v, tip=False))
    width = cpu_kernel.default_width(jnp.float64)
    scalar = jax.jit(lambda v: cpu_kernel.simulate_batch_cpu(problem, v, tip=False, width=1))
    jax.block_until_ready(scalar(x))
    libmvec = cpu_kernel.vector_math(width, jnp.float64)
    # the same vector kernel with LLVM's sin/cos intrinsics (one libm call per lane) instead
    # of libmvec's; the switch is read when the kernel compiles, so compile it here
    with mock.patch.dict(os.environ, FLEXJAX_CPU_LIBMVEC="0"):
        libm = jax.jit(lambda v: cpu_kernel.simulate_batch_cpu(problem, v, tip=False)).lower(
            x).compile()
    jax.block_until_ready(libm(x))
    print(f"vector sin/cos: {libmvec or 'none on this host (both variants the same)'}",
          flush=True)
    m1, m2, mk = jax.device_get(one(x)), jax.device_get(two(x2)), jax.device_get(kernel(x))
    errs = []
    for m in (m1, m2, mk):
        e = peers.lane_energies(m, peers.ACCURACY_LANES)
        errs.append(max(peers.relative_error(v, r) for v, r in zip(e, refs)))
    same = float(np.max(np.abs(np.asarray(m2.residual_vibration_energy)
                               / np.asarray(m1.residual_vibration_energy) - 1)))
    same_k = float(np.max(np.abs(np.asarray(mk.residual_vibration_energy)
                                 / np.asarray(m1.residual_vibration_energy) - 1)))
    print(f"accuracy: llvm kernel {errs[2]:.1e}, E_vib vs the scan max rel diff {same_k:.1e}",
          flush=True)
    print(f"accuracy: one device {errs[0]:.1e}, two devices {errs[1]:.1e} (target "
          f"{peers.ACCURACY:g}); E_vib two vs one device max rel diff {same:.1e}", flush=True)

    mp = peers.MujocoPeer(robot, peers.PAPER_DURATION, args.mujoco_ms * 1e-3)
    mj_name = f"mujoco.rollout, 2 threads, RK4 {args.mujoco_ms:g} ms"
    with peers.MujocoBatch(mp, nthread=2) as mb:
        prepared = mb.prepare(lanes_w)
        final = mb.run(prepared)
        mj = [mp.energies(lanes_w[i][-1], final[i]) for i in range(peers.ACCURACY_LANES)]
        mj_err = max(peers.relative_error(v, r) for v, r in zip(mj, refs))
        def kernel_on(n, fn=kernel):
            os.environ["FLEXJAX_CPU_THREADS"] = str(n)
            jax.block_until_ready(fn(x))

        fns = {"flexjax llvm kernel, 2 threads": lambda: kernel_on(2),
               "flexjax llvm kernel, 1 thread": lambda: kernel_on(1),
               "flexjax llvm kernel, scalar, 2 threads": lambda: kernel_on(2, scalar),
               "flexjax llvm kernel, libm sin/cos, 2 threads": lambda: kernel_on(2, libm),
               "flexjax, 2 devices": lambda: jax.block_until_ready(two(x2)),
               "flexjax, 1 device": lambda: jax.block_until_ready(one(x)),
               "mujoco.rollout, 2 threads": lambda: mb.run(prepared)}
        cores: dict = {}
        with mock.patch.dict(os.environ):  # kernel_on's thread counts undone after
            times = common.interleaved(fns, args.repeats, cores=cores)
    rate = {k: B / common.median(v) for k, v in times.items()}
    for k, v in times.items():
        print(f"  {k:44s} {common.spread(v)} per batch → {rate[k]:.3g} sims/s; CPU time / "
              f"wall {cores[k]:.2f}", flush=True)
    ratio = rate["flexjax, 2 devices"] / rate["mujoco.rollout, 2 threads"]
    k_name = "flexjax llvm kernel, 2 threads"
    ratio_k = rate[k_name] / rate["mujoco.rollout, 2 threads"]
    vs_scan = rate[k_name] / rate["flexjax, 2 devices"]
    print(f"MuJoCo accuracy {mj_err:.1e}; flexjax (2 devices) / mujoco.rollout = {ratio:.2f}x "
          f"(target 2x: {'met' if ratio >= 2 else 'missed'}); llvm kernel / mujoco.rollout = "
          f"{ratio_k:.2f}x, / the scan on 2 devices {vs_scan:.2f}x", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": common.device(), "date": common.now(), "batch": B,
                       "sims_per_s": rate, "cpu_time_per_wall": cores, "times_s": times,
                       "accuracy": {"flexjax_1": errs[0], "flexjax_2": errs[1],
                                    "llvm_kernel": errs[2], "mujoco": mj_err},
                       "ratio": ratio, "ratio_llvm_kernel": ratio_k,
                       "llvm_kernel_vs_scan": vs_scan}, f, indent=2)
    if not args.no_record:
        rec = common.record(
            "cpu_speedup_vs_mujoco_two_cores", rate["flexjax, 2 devices"], "sims/s",
            mj_name, rate["mujoco.rollout, 2 threads"],
            ratio=ratio, accuracy={"flexjax": errs[1], "mujoco": mj_err}, batch=B,
            setting=f"{setting}, settle 0, batch sharded over 2 XLA CPU devices",
            one_device_sims_per_s=rate["flexjax, 1 device"], load_average=common.load_average())
        rec_k = common.record(
            "cpu_speedup_vs_mujoco_llvm_kernel", rate[k_name], "sims/s", mj_name,
            rate["mujoco.rollout, 2 threads"], ratio=ratio_k,
            accuracy={"flexjax": errs[2], "mujoco": mj_err}, batch=B,
            setting=f"{setting}, settle 0, simulation.kernel = llvm, lanes over 2 threads, "
                    f"{width} lanes per vector",
            scalar_sims_per_s=rate["flexjax llvm kernel, scalar, 2 threads"],
            scan_two_devices_sims_per_s=rate["flexjax, 2 devices"], vs_scan=vs_scan,
            one_thread_sims_per_s=rate["flexjax llvm kernel, 1 thread"],
            libm_sin_cos_sims_per_s=rate["flexjax llvm kernel, libm sin/cos, 2 threads"],
            vector_math=libmvec, load_average=common.load_average())
        common.update_results_json([rec, rec_k])
        text = (f"## CPU: flexjax on both cores vs `mujoco.rollout` (`bench_cpu_two_cores.py`)\n\n"
                f"{common.device()}, {common.now()[:10]}, batch {B}, experiment A (20 s); "
                f"interleaved, median of {args.repeats}. Accuracy: worst relative error of V_d "
                f"and E_vib over lanes 0-{peers.ACCURACY_LANES - 1} (target 0.5 %).\n\n"
                "| | sims/s | CPU time / wall | accuracy |\n|---|---|---|---|\n"
                + "".join(f"| {k} ({setting}) | {rate[k]:.1f} | {cores[k]:.2f} | {errs[2]:.1e} |\n"
                          for k in (k_name, "flexjax llvm kernel, 1 thread",
                                    "flexjax llvm kernel, scalar, 2 threads",
                                    "flexjax llvm kernel, libm sin/cos, 2 threads")) +
                f"| flexjax, batch sharded over 2 XLA CPU devices ({setting}) | "
                f"{rate['flexjax, 2 devices']:.1f} | {cores['flexjax, 2 devices']:.2f} | "
                f"{errs[1]:.1e} |\n"
                f"| flexjax, 1 device | {rate['flexjax, 1 device']:.1f} | "
                f"{cores['flexjax, 1 device']:.2f} | {errs[0]:.1e} |\n"
                f"| {mj_name} | "
                f"{rate['mujoco.rollout, 2 threads']:.1f} | "
                f"{cores['mujoco.rollout, 2 threads']:.2f} | {mj_err:.1e} |\n\n"
                f"The llvm kernel runs {width} lanes per vector instruction (`scalar`: one), "
                f"sin and cos through {', '.join(sorted(libmvec.values())) or 'libm'} "
                "(`libm sin/cos`: LLVM's intrinsics, one libm call per lane). "
                f"Ratio, the llvm kernel (CP-PSO's CPU default): **{ratio_k:.2f}×** "
                f"({vs_scan:.2f}× the scan on two devices; E_vib equal to the scan's to "
                f"{same_k:.0e} relative). The scan on two devices: "
                f"**{ratio:.2f}×** (target 2×: {'met' if ratio >= 2 else 'missed'}). "
                f"Two devices vs one: E_vib equal to {same:.0e} relative.")
        common.update_results_md("bench_cpu_two_cores", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
