"""Where CP-PSO's compile time goes with a lane kernel: the fitness alone, with the problem
closed over (as the throughput benchmarks compile it) or passed in as a jit argument (as
``pso_programs``' loop gets it), each compiled in a fresh process with the persistent cache off.

Session 21 (H200): the whole CP-PSO program with ``kernel = "pallas-stages"`` compiled in
72–81 s, the same simulation alone in 3.7–14 s and the program with the scan in 5.5 s; this
script splits the difference.

``--deviceless`` compiles for an H100 on a machine without a GPU (XLA's deviceless ahead-of-time
compile: ``jax.experimental.topologies.get_topology_desc(platform="cuda", target_config=...)``,
which needs ``pip install "jax-cuda12-plugin[with-cuda]"`` of the installed jax's release but no
GPU or driver): XLA:GPU's whole pipeline, the Triton kernel and ptxas included, runs here; only
autotuning (which runs candidate kernels on a device) is skipped. ``--dump`` reports the largest
PTX module ptxas is given and its kernels (``--xla_dump_to``). ``--baseline REV`` runs every part
also with ``flexjax/`` as of git revision REV, in the same run. Session 22 (this 2-core CPU,
deviceless, fast_a, pallas-stages, float64, benchmarks/RESULTS.md): the CP-PSO loop took 63.0 s
to compile and the simulation alone 343 s, 3.6 and 6.5 MB of PTX in one XLA loop fusion (the
stack of the kernel's lane inputs with M̄'s expressions fused into it); with an optimisation
barrier before the stack, 7.7 s and 6.9 s.

Usage::

    python benchmarks/bench_gpu_compile_parts.py [--config fast_a] [--kernel pallas-stages]
        [--parts closed,argument,simulate,peers,advance] [--timeout 60] [--json OUT.json]
        [--deviceless] [--dump] [--baseline REV] [--set simulation.dt=0.0125]

Parts: ``closed`` (``jax.jit(opt.fitness)``), ``argument`` (``jax.jit(opt.fitness_of)`` with the
problem as an argument), ``simulate`` (``lanes.simulate_batch_pallas`` alone on the fitness's
motion-only problem), ``peers`` (the same on ``bench_gpu_peers.py``'s problem) and ``advance``
(the whole CP-PSO loop of ``experiments.pso_programs``, one seed, ``optimizer.chunk`` steps).
Session 21, H100: ``closed`` and ``argument`` did not compile within 65 s.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import signal
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
import _common as common  # noqa: E402

#: An H100 SXM (80 GB HBM3, 132 SMs, CUDA 12.8) as XLA's GPU target config (the text format of
#: ``xla.gpu.GpuTargetConfigProto``, xla/tools/hlo_opt/gpu_specs): what the deviceless compile
#: builds for. Public figures of the card; XLA's fusion heuristics read the core count, memory
#: and cache sizes, so a compile here matches the card's closely, not to the bit.
H100_TARGET = """gpu_device_info {
  threads_per_block_limit: 1024 threads_per_warp: 32 shared_memory_per_block: 49152
  shared_memory_per_core: 233472 threads_per_core_limit: 2048 core_count: 132
  fpus_per_core: 128 block_dim_limit_x: 2147483647 block_dim_limit_y: 65535
  block_dim_limit_z: 65535 memory_bandwidth: 3352320000000 l2_cache_size: 52428800
  clock_rate_ghz: 1.98 device_memory_size: 84929347584 shared_memory_per_block_optin: 232448
  cuda_compute_capability { major: 9 } registers_per_core_limit: 65536
  registers_per_block_limit: 65536
}
platform_name: "CUDA"
dnn_version_info { major: 9 minor: 7 }
runtime_version { major: 12 minor: 8 patch: 0 }
device_description_str: "NVIDIA H100 80GB HBM3"
"""

CHILD = r"""
import json, os, sys, time
import jax
config, kernel, part, deviceless = sys.argv[1:5]
sharding = None
if deviceless == "1":
    jax.config.update("jax_platforms", "cpu")
    from jax.experimental import topologies
    topo = topologies.get_topology_desc(platform="cuda", topology="1x1x1",
                                        target_config=os.environ["FLEXJAX_TARGET_CONFIG"])
    sharding = jax.sharding.SingleDeviceSharding(topo.devices[0])
    device = topo.devices[0].device_kind + " (deviceless)"
    jax.default_backend = lambda: "gpu"  # what flexjax asks to pick the GPU code paths
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
from flexjax import experiments
from flexjax.io import config as cfgmod
if sharding is None:
    device = jax.devices()[0].device_kind

def spec(a):
    return jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sharding) if hasattr(a, "shape") else a

over = {**json.loads(os.environ.get("FLEXJAX_OVERRIDES", "{}")), "simulation.kernel": kernel}
cfg = cfgmod.with_overrides(cfgmod.load_config(config), over)
from flexjax.optim import robust
# as flexjax optimize builds it: the robust objective where the config asks for it
opt = robust.configured(experiments.make_optimisation(experiments.make_setup(cfg)))
x = spec(jnp.zeros((cfg.optimizer.swarm, opt.params.lower.shape[0]), opt.setup.dtype))
t0 = time.perf_counter()
if part == "closed":
    low = jax.jit(opt.fitness).lower(x)
elif part == "argument":
    low = jax.jit(opt.fitness_of).lower(jax.tree.map(spec, opt.problem), x)
elif part == "advance":
    init, advance = experiments.pso_programs(opt, length=cfg.optimizer.chunk, n_seeds=1)
    state = jax.tree.map(spec, jax.eval_shape(init, jax.ShapeDtypeStruct((1, 2), jnp.uint32)))
    low = advance.lower(state, jax.tree.map(spec, opt.problem),
                        spec(jnp.zeros((), jnp.int32)))
elif part in ("simulate", "peers"):  # the kernel alone: the fitness's problem, or the peers'
    from flexjax import lanes, rollout
    prob = rollout.motion_only(opt.problem)
    if part == "peers":  # bench_gpu_peers.py's problem (experiment A, settle 0): its compile
        sys.path.insert(0, os.path.join(os.environ["FLEXJAX_ROOT"], "benchmarks"))
        import peers  # was 8.6-14.1 s on the H200 (session 21)
        cfgd = cfg.simulation
        prob = peers.move_problem(*peers.experiment_a(), dt=cfgd.dt, newton=cfgd.newton_iterations,
                                  integrator=cfgd.integrator, dtype=opt.setup.dtype)
    layout = "stages" if opt.kernel == "pallas-stages" else "lanes"
    inc = spec(jnp.zeros((x.shape[0], prob.n_waypoints, prob.n_joints), opt.setup.dtype))
    low = jax.jit(lambda v: lanes.simulate_batch_pallas(prob, v, tip=False, layout=layout)
                  ).lower(inc)
else:
    raise SystemExit(f"part must be closed, argument, simulate, peers or advance, got {part!r}")
lower_s = time.perf_counter() - t0
t0 = time.perf_counter()
low.compile()
print(json.dumps({"part": part, "kernel": opt.kernel, "lower_s": lower_s,
                  "compile_s": time.perf_counter() - t0, "device": device,
                  "source": os.path.dirname(os.path.dirname(experiments.__file__))}))
"""


def _largest_ptx(folder: str) -> dict:
    """The largest PTX file XLA dumped for the compiled GPU module: bytes and its kernels."""
    files = glob.glob(os.path.join(folder, "*.ptx"))
    if not files:
        return {}
    big = max(files, key=os.path.getsize)
    with open(big) as f:
        entries = [line.split()[-1].rstrip("(") for line in f if ".entry" in line]
    return {"ptx_bytes": os.path.getsize(big), "ptx_kernels": entries[:5]}


def _flexjax_at(rev: str, into: str) -> str:
    """``flexjax/`` (and ``configs/``) as of git revision ``rev``, extracted under ``into``; the
    path to import."""
    archive = subprocess.run(["git", "-C", ROOT, "archive", rev, "flexjax", "configs"],
                             capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", into], input=archive, check=True)
    return into


def _error_line(stderr: str) -> str:
    """The exception line of a child's traceback (its last line naming an error), cut short."""
    lines = [ln.strip() for ln in stderr.splitlines() if "Error" in ln] or stderr.splitlines()
    return (lines[-1] if lines else "no output")[:300]


def _overrides(pairs) -> dict:
    """``--set KEY=VALUE`` pairs as config overrides (VALUE read as JSON where it parses)."""
    out = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _run(part: str, args, source: str, label: str) -> dict:
    env = dict(os.environ, FLEXJAX_ROOT=ROOT, FLEXJAX_TARGET_CONFIG=H100_TARGET,
               FLEXJAX_OVERRIDES=json.dumps(_overrides(args.set)),
               PYTHONPATH=os.pathsep.join([source, os.environ.get("PYTHONPATH", "")]))
    with tempfile.TemporaryDirectory() as dump:
        if args.dump:
            env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_dump_to={dump}".strip()
        # cwd = the source: ``python -c`` puts the cwd first on sys.path, before PYTHONPATH. A
        # session of its own, so that a timeout also stops the ptxas the child started.
        proc = subprocess.Popen([sys.executable, "-c", CHILD, args.config, args.kernel, part,
                                 "1" if args.deviceless else "0"], cwd=source, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
        try:
            stdout, stderr = proc.communicate(timeout=args.timeout)
            row = (json.loads(stdout.strip().splitlines()[-1]) if proc.returncode == 0
                   else {"part": part, "error": _error_line(stderr)})
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            row = {"part": part, "error": f"not compiled within {args.timeout:g} s"}
        if args.dump:
            row.update(_largest_ptx(dump))
    row["flexjax"] = label
    return row


def _tag(out: dict) -> str:
    """What sets a run apart beyond its config and kernel, for section and record names:
    ``_dt0.0125``-style overrides, and ``_xla_flags`` where XLA_FLAGS were set."""
    over = "".join(f"_{k.split('.')[-1]}{v}" for k, v in out.get("overrides", {}).items())
    return over + ("_xla_flags" if out.get("xla_flags") else "")


def _context(out: dict) -> str:
    """The run's host, versions, date and load (as the JSON keeps them; older JSONs kept no
    date or load: their file's time stands in, said so)."""
    vs = ", ".join(f"{k} {v}" for k, v in (out.get("versions") or common.versions()).items())
    if "date" in out:
        la = "; ".join("/".join(f"{x:.2f}" for x in load) for load in out["load_average"])
        when = f"Date: {out['date']}. Load average (1/5/15 min) at start and end: {la}."
    else:
        when = (f"Date: {out.get('file_time', 'not recorded')} (the JSON's file time: this run "
                "kept no date or load average).")
    said = "Versions" if "versions" in out else "Versions when recorded (the run kept none)"
    return f"Host: {out.get('host', common.device())}. {said}: {vs}. {when}"


def report(out: dict) -> tuple[str, list[dict]]:
    """RESULTS.md's section and results.json's records of a run (``out``: the JSON written)."""
    rows, records = [], []
    by, seen = {}, {}
    for r in out["rows"]:  # a part named twice is run twice: a row per run
        k = seen[(r["part"], r["flexjax"])] = seen.get((r["part"], r["flexjax"]), 0) + 1
        by.setdefault(r["part"] + (f" (run {k})" if k > 1 else ""), {})[r["flexjax"]] = r
    base = out.get("baseline")
    over = _tag(out)

    def cell(r):
        if r is None:
            return "–", "–"
        if "error" in r:
            return str(r["error"]), "–"
        ptx = r.get("ptx_bytes")
        where = f"{ptx / 1e6:.2f} MB ({', '.join(r.get('ptx_kernels', []))})" if ptx else "–"
        return f"{r['compile_s']:.1f}", where

    for part, got in by.items():
        new, old = got.get("working tree"), got.get(base) if base else None
        (t_new, p_new), (t_old, p_old) = cell(new), cell(old)
        ratio = (old["compile_s"] / new["compile_s"]
                 if new and old and "compile_s" in new and "compile_s" in old else None)
        rows.append([part, t_new, p_new] + ([t_old, p_old, f"{ratio:.1f}×" if ratio else "–"]
                                             if base else []))
        if part == "advance" and ratio:  # the first run's
            device = new["device"]
            records.append(common.record(
                f"pso_compile_s_{out['kernel']}_deviceless_{out['config']}{over}",
                new["compile_s"], "s",
                peer=f"flexjax {base}", peer_value=old["compile_s"], ratio=ratio,
                target=device, config=out["config"], overrides=out.get("overrides", {}),
                note=f"the whole CP-PSO loop (one seed) compiled for {device} on this CPU "
                     "(XLA deviceless AOT, autotuning skipped), fresh process each"))
            records[-1]["date"] = out.get("date") or out.get("file_time") or records[-1]["date"]
        elif part == "advance" and not out["deviceless"] and new and "compile_s" in new:
            records.append(common.record(
                f"gpu_pso_loop_compile_s_{out['kernel']}_{out['config']}{over}",
                new["compile_s"], "s", peer="target 10 s (issue 5)", peer_value=10.0,
                ratio=new["compile_s"] / 10.0, config=out["config"],
                overrides=out.get("overrides", {}),
                note="the whole CP-PSO loop (one seed), .compile() in a fresh process, the "
                     "persistent cache off"))
            records[-1]["device"] = f"gpu: {new['device']} (jax {out['versions']['jax']})"
            records[-1]["date"] = out.get("date") or records[-1]["date"]
    where = ("deviceless, for an NVIDIA H100, on this CPU" if out["deviceless"] else
             f"on an {_card(out)}")
    text = "\n".join([
        f"## CP-PSO compile with a lane kernel, {where} (`bench_gpu_compile_parts.py`)",
        "",
        f"Config `{out['config']}` {out.get('overrides') or ''}, kernel `{out['kernel']}`; each "
        "part compiled in a fresh process, the persistent cache off; seconds of `.compile()`; "
        "the largest PTX module XLA handed to ptxas and its kernels (`--dump`)."
        + (f" The baseline is flexjax as of `{base}`, in the same run." if base else "")
        + (f" XLA_FLAGS: `{out['xla_flags']}`." if out.get("xla_flags") else ""),
        "",
        common.md_table(["part", "compile s", "largest PTX"]
                        + ([f"{base} compile s", f"{base} largest PTX", "ratio"] if base else []),
                        rows),
        "",
        _context(out),
    ])
    return text, records


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="fast_a")
    p.add_argument("--kernel", default="pallas-stages")
    p.add_argument("--parts", default="closed,argument,simulate,peers")
    p.add_argument("--timeout", type=float, default=60.0)
    p.add_argument("--json", default=None)
    p.add_argument("--deviceless", action="store_true",
                   help="compile for an H100 here, without a GPU (needs jax-cuda12-plugin)")
    p.add_argument("--dump", action="store_true", help="report the largest PTX module")
    p.add_argument("--baseline", default=None, help="also run flexjax/ as of this git revision")
    p.add_argument("--record", action="store_true",
                   help="write RESULTS.md's section and results.json's records")
    p.add_argument("--from-json", default=None, help="report an earlier run's JSON, no runs")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. simulation.dt=0.0125")
    args = p.parse_args(argv)
    if args.from_json:
        with open(args.from_json) as f:
            out = json.load(f)
        if "date" not in out and "file_time" not in out:
            import datetime

            mtime = os.path.getmtime(args.from_json)
            out["file_time"] = datetime.datetime.fromtimestamp(
                mtime, datetime.UTC).isoformat(timespec="seconds")
        return _finish(out, args)
    start_load = common.load_average()
    rows = []
    with tempfile.TemporaryDirectory() as old:
        sources = [(ROOT, "working tree")]
        if args.baseline:
            sources.append((_flexjax_at(args.baseline, old), args.baseline))
        for part in args.parts.split(","):
            for source, label in sources:
                row = _run(part, args, source, label)
                print(row, flush=True)
                rows.append(row)
    out = {"config": args.config, "overrides": _overrides(args.set), "kernel": args.kernel,
           "deviceless": args.deviceless, "baseline": args.baseline,
           "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": rows,
           "host": common.device(), "versions": common.versions(), "date": common.now(),
           "load_average": [start_load, common.load_average()]}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return _finish(out, args)


def _card(out: dict) -> str:
    """The GPU the rows ran on, as the driver names it."""
    return next((r["device"] for r in out["rows"] if r.get("device")), "unknown device")


def _finish(out: dict, args) -> int:
    text, records = report(out)
    print(text)
    if args.record:
        tag = ("deviceless" if out["deviceless"] else
               "_".join(_card(out).lower().replace("nvidia", "").split()[:1]))
        common.update_results_md(f"compile_parts_{tag}_{out['config']}{_tag(out)}_{out['kernel']}",
                                 text)
        if records:
            common.update_results_json(records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
