"""``flexjax bench``: run the benchmark scripts of a source checkout's ``benchmarks/``.

The scripts themselves (``benchmarks/bench_*.py``) are the measurement; this module only picks
the set for the device JAX sees, runs each in its own process (one JAX configuration per script,
as each sets ``jax_enable_x64`` and, for the online latency, async dispatch before first use),
streams their output, and prints a summary. Each script writes its records into
``benchmarks/results.json`` and its section of ``benchmarks/RESULTS.md``, or, with ``--out DIR``
other than the checkout's ``benchmarks``, a JSON per script into ``DIR`` and nothing else.

Sets (``--only`` picks a subset by name):

* CPU: ``simulate`` (throughput vs SciPy Radau), ``cpu_peers`` (MuJoCo C, diffrax, pyswarms),
  ``two_cores`` (flexjax's CPU kernel and scan on both cores vs ``mujoco.rollout`` on both),
  ``pso`` (experiment A with CP-PSO's CPU default, the CPU kernel, vs pyswarms + Radau,
  evosax), ``online`` (DKA / monitor latency vs Ruckig), ``roofline`` (the CPU kernel's
  vector instruction rate against this core's measured peak, trigonometry's share), ``ffi``
  (the kernel's cost per call as an FFI call vs a host callback, ``flexjax optimize`` with an
  empty and a filled compilation cache), ``one_shot`` (``flexjax optimize`` cold with the
  evaluation programs at LLVM -O0, as shipped, vs the optimising back end), ``kernel_host``
  (the same with CP-PSO's program around the CPU kernel at -O1 vs XLA's defaults),
  ``background`` (the same with the baselines simulated on a second thread beside CP-PSO vs
  after it), ``lax_trace`` (warm, the lane program traced through ``lax`` vs ``jnp``);
* GPU: ``gpu`` (throughput 1 → 65,536, experiment A at paper scale, per-iteration time vs
  swarm), ``gpu_peers`` (flexjax vs MJX and diffrax at the accuracy target).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from flexjax.errors import ConfigError

#: name -> (script and its fixed arguments, arguments added by --quick, raw JSON kept in
#: benchmarks/ when recording, whether the script takes --no-record)
SCRIPTS = {
    "simulate": ("bench_simulate.py", ["--quick"], None, True),
    "cpu_peers": ("bench_cpu_peers.py", ["--quick"], None, True),
    "two_cores": ("bench_cpu_two_cores.py", ["--batch", "16", "--repeats", "2"], None, True),
    "pso": ("bench_pso.py", ["--quick"], None, True),
    "online": ("bench_online.py", ["--calls", "2000", "--repeats", "2"], "online_cpu.json", True),
    "roofline": ("bench_cpu_roofline.py", ["--batch", "16", "--repeats", "3"],
                 "cpu_roofline_cpu.json", True),
    "ffi": ("bench_cpu_ffi.py", ["--repeats", "3", "--calls", "20"], "cpu_ffi_cpu.json", True),
    "one_shot": ("bench_one_shot.py", ["--repeats", "1"], "one_shot_cpu.json", True),
    "kernel_host": ("bench_one_shot.py --without kernel_host", ["--repeats", "1"],
                    "kernel_host_cpu.json", True),
    "background": ("bench_one_shot.py --without background", ["--repeats", "1"],
                   "background_cpu.json", True),
    "lax_trace": ("bench_one_shot.py --without lax_trace --warm", ["--repeats", "1"],
                  "lax_trace_warm_cpu.json", True),
    "gpu": ("bench_gpu.py", ["--max-batch", "4096", "--swarms", "1,64"], "gpu.json", False),
    "gpu_peers": ("bench_gpu_peers.py", ["--quick"], "gpu_peers.json", False),
}
CPU_SET = ("simulate", "cpu_peers", "two_cores", "pso", "online", "roofline", "ffi",
           "one_shot", "kernel_host", "background", "lax_trace")
GPU_SET = ("gpu", "gpu_peers")


def benchmarks_dir() -> Path:
    """The checkout's ``benchmarks/`` (beside the ``flexjax`` package), or a ConfigError."""
    here = Path(__file__).resolve().parent.parent / "benchmarks"
    if not (here / "_common.py").is_file():
        raise ConfigError(
            "bench", f"no benchmarks/ beside the package ({here}): flexjax bench runs the "
            "scripts of a source checkout (git clone, then pip install -e .)",
        )
    return here


def _platform() -> str:
    import jax

    return jax.default_backend()


def plan(only: str | None, platform: str) -> list[str]:
    """The script names to run: ``only`` (comma-separated) or the set for ``platform``."""
    if only:
        names = [n.strip() for n in only.split(",") if n.strip()]
        bad = [n for n in names if n not in SCRIPTS]
        if bad or not names:
            raise ConfigError("only", f"unknown benchmark {', '.join(bad) or only!r}; "
                              f"allowed: {', '.join(SCRIPTS)}")
        return names
    return list(GPU_SET if platform in ("gpu", "cuda", "rocm") else CPU_SET)


def run_bench(out: str | None = None, quick: bool = False, only: str | None = None) -> int:
    """Runs the selected scripts one after another; returns 0 if all succeeded, else 1.

    Args:
      out: None or the checkout's ``benchmarks/`` (results go into its results.json /
        RESULTS.md, from whatever working directory) or another directory (each script's JSON
        goes there; the checkout's records are left alone).
      quick: smaller, faster variants (smoke runs; their numbers are not the recorded ones).
      only: comma-separated names of ``SCRIPTS``.
    """
    bench = benchmarks_dir()
    names = plan(only, _platform())
    out_path = bench.resolve() if out is None else Path(out).resolve()
    record = out_path == bench.resolve()
    if not record:
        out_path.mkdir(parents=True, exist_ok=True)
    summary = []
    for i, name in enumerate(names, 1):
        command, quick_args, raw_json, takes_no_record = SCRIPTS[name]
        script, *fixed = command.split()
        cmd = [sys.executable, str(bench / script)] + fixed + (quick_args if quick else [])
        if not record:
            cmd += ["--json", str(out_path / f"{name}.json")]
            cmd += ["--no-record"] if takes_no_record else []
        elif raw_json:
            cmd += ["--json", str(bench / raw_json)]
        print(f"flexjax bench [{i}/{len(names)}] {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call(cmd, env=dict(os.environ))
        summary.append((name, rc, time.perf_counter() - t0))
    print("flexjax bench summary:")
    for name, rc, wall in summary:
        print(f"  {name:10s} {'ok' if rc == 0 else f'FAILED (exit {rc})':18s} {wall:8.1f} s")
    where = "benchmarks/results.json and benchmarks/RESULTS.md" if record else str(out_path)
    print(f"flexjax bench: results in {where}")
    return 0 if all(rc == 0 for _, rc, _ in summary) else 1
