"""The paper's experiments, driven by configs: simulate a trajectory, optimise one with CP-PSO.

Files are read and written only here and in ``cli``/``io``; the numerical core stays pure.

References: Cao et al. 2019, §IV.A–B; flexjax DESIGN §5, §6, §8.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import functools
import json
import math
import os
import threading
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from flexjax import _small, baselines, cpu_kernel, gpu_kernel, lanes, rollout, windows
from flexjax import objective as obj
from flexjax import trajectory as traj
from flexjax.errors import ConfigError
from flexjax.io import config as cfgmod
from flexjax.io import results as res
from flexjax.optim import pso
from flexjax.robot import Robot, export_mjcf, load_robot

TRAJECTORY_LABELS = ("initial", "quintic", "cycloid")
_KIND = {"initial": "spline", "quintic": "quintic", "cycloid": "cycloid", "optimized": "spline"}

#: Lanes per program of the Pallas fitness (``lanes.simulate_batch_pallas``'s ``block``; None:
#: its default, one warp a program), read when the fitness is traced
#: (benchmarks/bench_gpu.py --pallas-block).
PALLAS_BLOCK = None
#: Triton warps per program of the Pallas fitness (None: one thread per lane, or per (lane,
#: stage)); fewer warps than that give each thread several lanes' work to interleave.
PALLAS_NUM_WARPS = None


@dataclasses.dataclass(frozen=True, eq=False)
class Setup:
    """A config turned into a robot and waypoints (host side, once)."""

    cfg: cfgmod.Config
    robot: Robot
    waypoints: np.ndarray  # (N+2, n) [rad] initial waypoints
    control_points: np.ndarray | None  # (P, 3) [m] Cartesian control positions (circle tasks)
    dtype: Any
    task: cfgmod.TaskConfig  # the task set up: cfg.task, or one of [[batch.tasks]]

    @property
    def duration(self) -> float:
        """T [s], the task's move time."""
        return self.task.duration_s


def make_setup(cfg: cfgmod.Config, task: cfgmod.TaskConfig | None = None) -> Setup:
    """Loads the robot and builds the initial waypoints of ``task`` (default ``cfg.task``).

    Raises:
      ConfigError: for a robot that cannot be loaded or a circle that cannot be reached.
    """
    r = cfg.robot
    robot = load_robot(r.model, r.stiffness, r.damping, r.joints, r.tip)
    cfgmod.constraint_joint_indices(cfg, robot.joint_names)  # names of a model file, checked here
    task = task or cfg.task
    dtype = jnp.float64 if cfg.simulation.dtype == "float64" else jnp.float32
    control_points = None
    if task.circle is not None:
        from flexjax import kinematics
        from flexjax.dynamics import make_dynamics

        dyn = make_dynamics(robot, "chain", jnp.float64)
        posture = kinematics.DEFAULT_IK_POSTURE.get(robot.name)
        every = robot.model_joint_names
        if posture is not None and len(posture) != robot.n_joints and len(posture) == len(every):
            # robot.joints: the posture of the joints kept
            posture = [posture[every.index(j)] for j in robot.joint_names]
        if posture is None or len(posture) != robot.n_joints:
            posture = np.zeros(robot.n_joints)
        w, control_points = kinematics.circle_waypoints(dyn, task.circle, np.asarray(posture))
        w = np.asarray(w, dtype=np.float64)
        control_points = np.asarray(control_points, dtype=np.float64)
    else:
        if len(task.start_deg) != robot.n_joints:
            raise ConfigError(
                "task.start_deg", f"needs {robot.n_joints} angles, got {len(task.start_deg)}"
            )
        if len(task.target_deg) != robot.n_joints:
            raise ConfigError(
                "task.target_deg", f"needs {robot.n_joints} angles, got {len(task.target_deg)}"
            )
        w = traj.initial_waypoints(
            np.deg2rad(task.start_deg), np.deg2rad(task.target_deg), task.waypoints
        )
    return Setup(cfg, robot, w, control_points, dtype, task)


def make_problem(setup: Setup, kind: str = "spline", stiffness=None, dt: float | None = None,
                 settle: float | None = None) -> rollout.Problem:
    """The setup's task as a ``rollout.Problem``, at the config's step and settle window unless
    ``dt`` [s] or ``settle`` [s] are given."""
    s = setup.cfg.simulation
    return rollout.make_problem(
        setup.robot,
        setup.waypoints,
        setup.duration,
        dt=s.dt if dt is None else dt,
        settle=s.settle_s if settle is None else settle,
        kind=kind,
        newton_iterations=s.newton_iterations,
        dtype=setup.dtype,
        stiffness=stiffness,
        integrator=s.integrator,
    )


def metrics_dict(m: rollout.Metrics) -> dict[str, Any]:
    """Metrics in SI units with names carrying the unit; failures as null plus a message (every
    metric of a failed simulation is null: a diverged Newton iteration leaves finite numbers
    that mean nothing; ``newton_residual_Nm`` stays, where finite, as the diagnosis)."""
    ok = bool(m.ok)
    out = {
        "residual_elastic_energy_J": float(m.residual_elastic_energy),
        "residual_vibration_energy_J": float(m.residual_vibration_energy),
        "peak_residual_torque_Nm": float(m.peak_residual_torque),
        "tip_amplitude_mm": 1e3 * float(m.tip_amplitude),
        "newton_residual_Nm": float(m.newton_residual),
        "ok": ok,
    }
    if not ok:
        finite = all(math.isfinite(float(x)) for x in m[:5])
        out["error"] = (
            "numerical failure: the Newton iteration diverged (force residual "
            f"{float(m.newton_residual):.3g} Nm above the tolerance)" if finite else
            "numerical failure: non-finite result (Newton divergence or NaN)")
        for k in list(out):
            if isinstance(out[k], float) and (k != "newton_residual_Nm"
                                              or not math.isfinite(out[k])):
                out[k] = None
    return out


_simulate_recorded = rollout.one_shot_jit(lambda p, inc: rollout.simulate(p, inc, record=True))


def _zero_increments(problem: rollout.Problem) -> jax.Array:
    return jnp.zeros((problem.n_waypoints, problem.n_joints), problem.stiffness.dtype)


def recorded_run(problem: rollout.Problem, increments) -> tuple[rollout.Metrics, rollout.Rollout]:
    m, r = _simulate_recorded(problem, jnp.asarray(increments, problem.stiffness.dtype))
    return jax.device_get(m), jax.device_get(r)


def _write_common(out: res.OutputDir, setup: Setup, problem, kind, increments, rollout_):
    """trajectory.csv (the commanded θ, θ̇, θ̈ at every step) and model.xml."""
    w = np.asarray(rollout.waypoints(problem, jnp.asarray(increments)), dtype=np.float64)
    t = np.asarray(rollout_.time, dtype=np.float64)
    pos, vel, acc = rollout.commanded(kind, w, setup.duration, t)
    res.write_trajectory_csv(out.path("trajectory.csv"), t, pos, vel, acc)
    robot = setup.robot
    with open(out.path("model.xml"), "w") as f:
        f.write(export_mjcf(robot))
    return t, pos, vel, acc


def residual_torque(problem: rollout.Problem, rollout_: rollout.Rollout) -> np.ndarray:
    """K (δ − δ*) (S, n) [Nm] along a recorded rollout."""
    k = np.asarray(problem.stiffness, dtype=np.float64)
    return k * (np.asarray(rollout_.deflection) - np.asarray(problem.target_deflection))


def run_simulate(cfg: cfgmod.Config, trajectory: str, out_dir: str, figures: bool = True) -> dict:
    """``flexjax simulate``: one trajectory of the config, with metrics, CSV, MJCF and figures."""
    if trajectory not in TRAJECTORY_LABELS:
        raise ConfigError("--trajectory", f"must be one of {', '.join(TRAJECTORY_LABELS)}")
    setup = make_setup(cfg)
    kind = _KIND[trajectory]
    problem = make_problem(setup, kind)
    inc = _zero_increments(problem)
    with res.output_dir(out_dir) as out:
        t0 = time.perf_counter()
        m, r = recorded_run(problem, inc)
        wall = time.perf_counter() - t0
        t, pos, vel, acc = _write_common(out, setup, problem, kind, inc, r)
        result = {
            "command": "simulate",
            "trajectory": trajectory,
            **metrics_dict(m),
            "dt_s": problem.step,
            "newton_residual": float(m.newton_residual),
            "duration_s": setup.duration,
            "settle_s": problem.n_settle * problem.step,
            "wall_time_s": wall,
            "joint_names": list(setup.robot.joint_names),
            "versions": res.versions(),
            "config": cfgmod.config_to_dict(cfg),
        }
        if figures:
            _figures_simulate(out, setup, problem, t, {trajectory: (pos, vel, acc)}, r)
        res.write_json(out.path("result.json"), result)
    return result


def _figures_simulate(out, setup, problem, t, trajectories, r):
    try:
        from flexjax.io import plots
    except ImportError:  # figures are optional output
        return
    names = list(setup.robot.joint_names)
    plots.plot_joint_trajectories(out.path("joints"), t, trajectories, names)
    label = next(iter(trajectories))
    plots.plot_residual_torque(
        out.path("residual_torque.png"), t, {label: residual_torque(problem, r)}, names,
        setup.duration,
    )


# ----------------------------------------------------------------------------------------------
# CP-PSO


@dataclasses.dataclass(frozen=True, eq=False)
class Optimisation:
    """A configured CP-PSO problem: fitness, PSO parameters and the constraint checker."""

    setup: Setup
    problem: rollout.Problem
    params: pso.PSOParams
    fitness: Any  # (S, D) -> (S,)
    fitness_of: Any  # (problem, (S, D)) -> (S,): the same for another task of equal shapes
    margins: Any  # (..., N, n) increments -> (..., m) constraint margins (≥ 0 satisfied)
    n_increment_constraints: int
    kernel: str = "scan"  # the simulation.kernel the fitness runs ("auto" resolved)
    windows: int = 1  # the simulation.windows it runs ("auto" resolved)


def _endpoint_fn(setup: Setup):
    from flexjax import kinematics

    cps = jnp.asarray(setup.control_points, setup.dtype)

    def errors(problem, increments):
        w = rollout.waypoints(problem, increments)
        return kinematics.endpoint_errors(problem.dynamics, w, cps)

    return errors


def resolve_kernel(kernel: str, problem: rollout.Problem) -> str:
    """``simulation.kernel`` as run. ``"auto"`` is:

    * ``"llvm"`` (the compiled lane program, several times the vmapped scan's speed on a CPU:
      benchmarks/RESULTS.md) where JAX runs on the CPU and the kernel supports the problem
      (chain dynamics, a concrete model, every primitive of its lane program:
      ``cpu_kernel.supports``);
    * ``"pallas-stages"`` on a GPU where the problem has the chain dynamics and a concrete
      model (``lanes.model_is_concrete``). Session 23, one H100 (benchmarks/RESULTS.md):
      experiment A at paper scale ran 2.13 s against the scan's 30.1 s, its program compiled in
      8.2 s against the scan's 5.8 s, and the default ``flexjax optimize`` took 22.8 s cold and
      8.5 s warm against the scan's 29.2 and 18.2 s;
    * else ``"scan"``."""
    if kernel != "auto":
        return kernel
    if problem.dynamics.backend != "chain":
        return "scan"
    backend = jax.default_backend()
    if backend == "cpu" and cpu_kernel.supports(problem):
        return "llvm"
    if backend == "gpu" and lanes.model_is_concrete(problem):
        return "pallas-stages"
    return "scan"


#: The ``simulation.kernel`` names of the Pallas kernels (``lanes``), which run windows.
PALLAS_KERNELS = ("pallas", "pallas-stages")
#: ``simulation.windows = "auto"``: GPU threads the windows' lanes should come to at most,
#: about twice what an H100 keeps resident at the kernels' 255 registers a thread (256 a
#: multiprocessor × 132). Set when the segments ran the stages layout (4 threads a lane for
#: gl3), where experiment A's 64 particles in 29 windows (66,816 threads) ran fastest (0.585 s,
#: against 0.66–0.72 s at 11 windows and 0.63–0.92 s at 55; benchmarks/RESULTS.md, sessions
#: 24–25); with the lanes layout's thread a lane the shortest window binds first up to 128
#: particles (experiment A: 29 windows, 16,704 threads).
AUTO_WINDOW_THREADS = 67_584
#: ``"auto"``'s most lanes (particles × stiffness samples × tasks): fast_a's time per iteration
#: on an H100 went from 4.91 to 3.08 ms with 9 windows at 64 particles, but from 5.02 to 5.12 ms
#: with 7 at 256 (benchmarks/gpu_h100_s25/call4).
AUTO_WINDOW_MAX_LANES = 128
#: ``"auto"``'s shortest window [steps]: at 50–55 steps the windows' E_vib is within ~3e-5
#: of the serial run's (experiment A at 29 windows, benchmarks/bench_windows.py; fast_a at 10,
#: benchmarks/bench_windows_config.py); shorter windows leave more (fast_a at 18 steps:
#: 2.3e-4). 55, not 50: experiment A's 1,595 steps in 29 windows ran 0.571-0.573 s on an H100,
#: in 31 (51 or 52 steps) 0.596-0.598 s (benchmarks/gpu_h100_s26/call2).
AUTO_WINDOW_MIN_STEPS = 55


#: The layout of the windows' segment kernel, whichever Pallas kernel runs the serial
#: simulation: "lanes", a thread per lane. The windows' lanes (particles × windows × 2n + 1
#: copies) fill the GPU, so the stages layout's extra threads buy little and its Triton build
#: costs more: experiment A at 29 windows on one H100 (benchmarks/gpu_h100_s26/call1) compiled
#: in 7.46 s and ran in 0.581 s with "lanes", 8.97-9.28 s and 0.527-0.531 s with "stages".
SEGMENT_LAYOUT = "lanes"


#: The most bytes of drive table (``lanes.segment_drive``) for which a Pallas kernel's serial
#: simulation of energies at arrival runs as one window of the segment kernel (the kernel's
#: layout) rather than ``lanes.simulate_batch_pallas``: the step then reads one row instead of
#: its waypoints and basis and their products, which Triton builds in a fraction of the time
#: (experiment A's serial CP-PSO program, deviceless for an H100 on this 2-core CPU: HLO
#: passes 1.5-1.7 s against 3.6 s; on one H100, benchmarks/gpu_h100_s26/call5: compile 6.53 s
#: against 7.48 s, run 1.944 s against 2.116-2.137 s, interleaved). The table is
#: steps × particles rows (experiment A's 64: 52 MB); a larger batch, the throughput
#: benchmarks', keeps the kernel that contracts its drive itself.
SERIAL_SEGMENT_TABLE_BYTES = 1 << 30


def resolve_windows(cfg: cfgmod.Config, problem: rollout.Problem, kernel: str) -> int:
    """``simulation.windows`` as run (``kernel`` resolved). ``"auto"`` is 1 but on a GPU with a
    Pallas kernel, float64, an objective at arrival and at most :data:`AUTO_WINDOW_MAX_LANES`
    lanes (particles × stiffness samples × tasks), where it is the most windows that keep the
    threads within :data:`AUTO_WINDOW_THREADS` (each window's 2n + 1 lanes, a thread per lane
    in :data:`SEGMENT_LAYOUT`'s lanes layout) and each window at least
    :data:`AUTO_WINDOW_MIN_STEPS` steps long; 1 where that leaves fewer than 2."""
    windows = cfg.simulation.windows
    if windows != "auto":
        return windows
    o = cfg.optimizer
    swarm_lanes = o.swarm * o.robust_samples * len(cfg.tasks())
    if (jax.default_backend() != "gpu" or kernel not in PALLAS_KERNELS
            or cfg.simulation.dtype != "float64"
            or o.objective not in rollout.AT_ARRIVAL or swarm_lanes > AUTO_WINDOW_MAX_LANES):
        return 1
    threads = swarm_lanes * (2 * problem.n_joints + 1) * (
        lanes._pow2(problem.stages) if SEGMENT_LAYOUT == "stages" else 1)
    w = min(AUTO_WINDOW_THREADS // threads, problem.n_steps // AUTO_WINDOW_MIN_STEPS, 1024)
    return w if w >= 2 else 1


def make_optimisation(setup: Setup, problem: rollout.Problem | None = None) -> Optimisation:
    """Fitness F = f + K_penalty Σ min(0, g_j)² (paper eq. 15) of a whole swarm, vmapped."""
    cfg = setup.cfg
    o, c = cfg.optimizer, cfg.constraints
    problem = problem or make_problem(setup, "spline")
    n, N = problem.n_joints, problem.n_waypoints
    dtype = setup.dtype
    joints = cfgmod.constraint_joint_indices(cfg, setup.robot.joint_names)
    joint_idx = np.asarray(joints if joints else range(n), dtype=int)
    max_inc = None if c.max_increment_deg is None else math.radians(c.max_increment_deg)
    max_err = None if c.max_endpoint_error_mm is None else 1e-3 * c.max_endpoint_error_mm
    endpoint = _endpoint_fn(setup) if max_err is not None else None
    if max_err is not None and setup.control_points is None:
        raise ConfigError("constraints.max_endpoint_error_mm", "needs a [task.circle] task")

    def margins(increments):
        parts = []
        if max_inc is not None:
            parts.append(obj.increment_margins(increments[..., joint_idx], max_inc))
        if endpoint is not None:
            errs = endpoint(problem, increments) if increments.ndim == 2 else jax.vmap(
                lambda x: endpoint(problem, x)
            )(increments)
            parts.append(obj.endpoint_margins(errs, max_err))
        if not parts:
            return jnp.zeros(increments.shape[:-2] + (0,), dtype)
        return jnp.concatenate(parts, axis=-1)

    def penalty(m):
        if m.shape[-1] == 0:
            return jnp.zeros(m.shape[:-1], dtype)
        if o.penalty_kind == "sign":
            return obj.sign_penalty(m, o.penalty)
        scale = []
        if max_inc is not None:
            scale.append(np.full(N * len(joint_idx), max_inc))
        if endpoint is not None:
            scale.append(np.full(setup.control_points.shape[0], max_err))
        return obj.smooth_penalty(m, o.penalty, jnp.asarray(np.concatenate(scale), dtype))

    energy_field = o.objective  # a Metrics field name

    at_arrival = energy_field in rollout.AT_ARRIVAL

    kernel = resolve_kernel(cfg.simulation.kernel, problem)
    n_windows = resolve_windows(cfg, problem, kernel)
    if n_windows > 1:
        if not at_arrival:
            raise ConfigError("simulation.windows", f"> 1 needs an objective taken at arrival "
                              f"({', '.join(rollout.AT_ARRIVAL)}), not {energy_field!r}")
        if cfg.simulation.dtype != "float64":
            raise ConfigError("simulation.windows", "> 1 needs simulation.dtype = 'float64' "
                              "(its forward differences are below float32's resolution)")
        if kernel == "llvm":
            if cfg.simulation.kernel == "llvm":
                raise ConfigError("simulation.windows", "> 1 runs with the 'scan', 'pallas' or "
                                  "'pallas-stages' kernel, not 'llvm'")
            kernel = "scan"  # "auto" on a CPU: the LLVM kernel has no segment entry
    if kernel != "scan" and problem.dynamics.backend != "chain":
        raise ConfigError("simulation.kernel", f"{kernel!r} needs the 'chain' dynamics backend")
    if kernel == "llvm" and jax.default_backend() not in ("cpu", "gpu"):
        raise ConfigError("simulation.kernel", f"'llvm' runs where JAX runs on the CPU or an "
                          f"NVIDIA GPU, not on {jax.default_backend()!r}: use 'auto' or 'scan'")
    if kernel == "llvm" and jax.default_backend() == "gpu":
        try:
            gpu_kernel.device_arch()
        except ValueError:
            raise ConfigError("simulation.kernel", "'llvm' on a GPU needs an NVIDIA (CUDA) "
                              "device: use 'auto' or 'scan'") from None
    llvm_batch = (gpu_kernel.simulate_batch_gpu if jax.default_backend() == "gpu"
                  else cpu_kernel.simulate_batch_cpu)
    layout = "stages" if kernel == "pallas-stages" else "lanes"

    # With a lane kernel on a GPU the contractions left outside it (the endpoint constraints'
    # kinematics, the windows' M̄) are a few per particle: elementwise, XLA fuses them, where
    # as dots each would be a GEMM fusion that XLA autotunes while compiling.
    small_dots = ("elementwise" if kernel != "scan" and jax.default_backend() == "gpu"
                  else None)

    def fitness_of(prob, x):
        with _small.dots(small_dots) if small_dots else contextlib.nullcontext():  # at trace
            return _fitness_of(prob, x)

    def _fitness_of(prob, x):
        inc = x.reshape(x.shape[0], N, n)
        if at_arrival:  # energies at T: the settle window after T is not needed
            prob = rollout.motion_only(prob)
        # Energies at arrival from a Pallas kernel: the serial simulation as one window of the
        # segment kernel where its drive table fits (SERIAL_SEGMENT_TABLE_BYTES).
        serial_segments = (n_windows == 1 and at_arrival and kernel in PALLAS_KERNELS
                           and lanes.segment_drive_bytes(prob, 1, prob.n_steps, x.shape[0], layout)
                           <= SERIAL_SEGMENT_TABLE_BYTES)
        if n_windows > 1 or serial_segments:
            if kernel == "scan":
                segment = windows.segment_scan
            else:
                prob = dataclasses.replace(prob, dynamics=problem.dynamics)
                segment = functools.partial(lanes.simulate_segments_pallas,
                                            layout=SEGMENT_LAYOUT if n_windows > 1 else layout,
                                            block=PALLAS_BLOCK,
                                            num_warps=PALLAS_NUM_WARPS)
            m = windows.simulate_windows(prob, inc, n_windows, segment=segment)
        elif kernel != "scan":
            # The kernel folds the robot model into its code, so it takes the model from the
            # setup (concrete) and the rest of ``prob`` (K, D, the basis: traced) as inputs; the
            # tasks of one batch share the robot (run_optimize_tasks checks it).
            prob = dataclasses.replace(prob, dynamics=problem.dynamics)
            if kernel == "llvm":
                m = llvm_batch(prob, inc, tip=False)
            else:
                m = lanes.simulate_batch_pallas(prob, inc, tip=False, layout=layout,
                                                 block=PALLAS_BLOCK, num_warps=PALLAS_NUM_WARPS)
        else:
            m = jax.vmap(lambda x: rollout.simulate(prob, x, tip=False))(inc)
        f = getattr(m, energy_field)
        total = f + penalty(margins(inc))
        return jnp.where(m.ok, total, jnp.inf)

    def fitness(x):
        return fitness_of(problem, x)

    half = math.radians(o.search_deg)
    vmax = math.radians(o.velocity_clamp_deg)
    D = N * n
    params = pso.make_params(
        -half * np.ones(D), half * np.ones(D), vmax * np.ones(D), c1=o.c1, c2=o.c2, dtype=dtype
    )
    return Optimisation(
        setup, problem, params, fitness, fitness_of, margins,
        N * len(joint_idx) if max_inc is not None else 0, kernel, n_windows,
    )


class _Progress:
    """A tqdm bar on stderr (quiet when disabled)."""

    def __init__(self, total: int, enabled: bool, initial: int = 0):
        self.bar = None
        if enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, initial=initial, desc="CP-PSO", unit="it",
                            dynamic_ncols=True)

    def update(self, n, best, evals_per_s):
        if self.bar is not None:
            self.bar.set_postfix_str(f"best={best:.4g} evals/s={evals_per_s:.0f}")
            self.bar.update(n)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def pso_programs(opt: Optimisation, task_axis: int | None = None, length: int = 1,
                 n_seeds: int | None = None):
    """The two jitted CP-PSO programs of :func:`run_pso`, batched over seeds (axis 0):
    ``init(keys (B, 2))`` → an unevaluated swarm (``pso.init_unevaluated``; the initial
    trajectory is particle 0), and ``advance(state, problem, n)`` → (state, best fitness after
    each step (B, length)) for a traced n ≤ ``length`` steps (``pso.advance``). The fitness
    appears only in ``advance``, so it is compiled once: the first call's extra step evaluates
    the initial swarm. ``task_axis`` 0 when the problem is stacked per seed, None when shared.
    With the CPU kernel ``advance`` is compiled with :func:`rollout.kernel_host_options`.
    With ``n_seeds`` 1 and a shared problem ``advance`` is the unbatched loop, the seed axis
    taken off before it and put back after: the same results to the bit, traced in 0.5 s
    instead of 1.7 s (fast_a; vmap batches the loop's body by interpreting it again, in
    Python)."""
    S = opt.setup.cfg.optimizer.swarm
    D = opt.params.lower.shape[0]
    include = jnp.zeros((1, D), opt.setup.dtype)  # the initial trajectory itself

    init = jax.jit(jax.vmap(
        lambda key: pso.init_unevaluated(key, opt.params, S, include=include)))

    def one(st, prob, n):
        return pso.advance(opt.params, st, lambda x: opt.fitness_of(prob, x), n, length)

    def unbatched(st, prob, n):
        st, hist = one(jax.tree.map(lambda a: a[0], st), prob, n)
        return jax.tree.map(lambda a: a[None], st), hist[None]

    fn = (unbatched if n_seeds == 1 and task_axis is None
          else jax.vmap(one, in_axes=(0, task_axis, None)))
    advance = jax.jit(fn, compiler_options=(rollout.kernel_host_options()
                                            if opt.kernel == "llvm" else None))
    return init, advance


# What a resumed run must share with the checkpointed one to end where an uninterrupted run
# ends: everything that shapes the swarm or its fitness. The iteration count may grow (resume to
# run longer); the checkpoint cadence and the online / plant sections play no part.
_RESUME_SECTIONS = ("robot", "task", "simulation", "optimizer", "constraints")
_RESUME_FREE = {("optimizer", "iterations")}


def _resume_fingerprint(cfg: cfgmod.Config) -> dict:
    """The config values a resumed run must match, as JSON (``section.key`` -> value)."""
    d = json.loads(json.dumps(cfgmod.config_to_dict(cfg)))
    return {f"{section}.{key}": value for section in _RESUME_SECTIONS
            for key, value in d[section].items() if (section, key) not in _RESUME_FREE}


def _ran_on(kernel: str, windows: int = 1) -> dict:
    """Where a run's fitness is computed: a resume elsewhere continues the same swarm, but its
    floating-point sums may differ in the last digits, so it need not end where an uninterrupted
    run would (with other windows, ``simulation.windows = "auto"`` resolved on another
    device, the energies may differ in the fifth digit)."""
    return {"kernel": kernel, **({"windows": windows} if windows > 1 else {}),
            "device": jax.devices()[0].device_kind, "jax": jax.__version__}


def _differing(saved: dict, now: dict) -> list:
    """The keys whose values differ between a checkpoint's record and this run's (``now``'s
    keys in order, then those only the checkpoint has)."""
    keys = list(now) + [k for k in saved if k not in now]
    return [k for k in keys if saved.get(k) != now.get(k)]


def _resume_warning(saved: dict | None, now: dict) -> str | None:
    """One line naming what differs between the checkpoint's `_ran_on` and this run's, or None."""
    if not saved:
        return None
    differ = [f"{k} {saved.get(k)} -> {now.get(k)}" for k in _differing(saved, now)]
    if not differ:
        return None
    return (f"resumed with {', '.join(differ)}: the rest of the run may differ in the last "
            "digits from an uninterrupted run's")


def _restore_for_resume(checkpointer, state_shape, now: dict, seeds: list[int]):
    """The latest checkpoint's (state, metadata), or a ConfigError naming what differs from
    ``now`` (this run's `_resume_fingerprint`)."""
    hint = "resume with the config and seeds it was written with, or run without --resume"
    step = checkpointer.latest_step()
    meta = checkpointer.read_metadata(step)
    if meta.get("seeds") != seeds:
        raise ConfigError("--resume", f"checkpoint has seeds {meta.get('seeds')}, not {seeds}")
    saved = meta.get("run")
    if saved is not None:
        differ = sorted(_differing(saved, now))
        if differ:
            k = differ[0]
            raise ConfigError("--resume", f"the checkpoint was written with {k} = "
                              f"{json.dumps(saved.get(k))}, this run has {json.dumps(now.get(k))}"
                              f"{f' (and {len(differ) - 1} more)' if len(differ) > 1 else ''}; "
                              + hint)
    try:
        return checkpointer.restore(step, state_shape)
    except ValueError as err:  # a checkpoint of an earlier version, without "run"
        raise ConfigError("--resume", f"the checkpoint does not fit this run "
                          f"({str(err).splitlines()[0]}); {hint}") from None


def _device_memory_bytes() -> int | None:
    """The default device's memory [bytes]: the GPU's limit, or this machine's RAM on a CPU."""
    try:
        stats = jax.devices()[0].memory_stats() or {}
        if stats.get("bytes_limit"):
            return int(stats["bytes_limit"])
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def _check_swarm_fits(state_shape, n_seeds: int, swarm: int) -> None:
    """A ConfigError where the swarm state alone outgrows the device (a mistyped swarm size
    would otherwise run until the machine runs out of memory): the state's (S, D) arrays,
    counted three times (the state, its update and the uniform draws of one iteration)."""
    need = 3 * sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(state_shape))
    have = _device_memory_bytes()
    if have is not None and need > have:
        raise ConfigError("optimizer.swarm", f"{swarm} particles ({n_seeds} swarm(s)) need "
                          f"about {need / 2**30:.3g} GiB for the swarm state alone; this "
                          f"device has {have / 2**30:.3g} GiB")


def run_pso(opt: Optimisation, seeds, checkpoint_dir: str | None = None,
            resume: bool = False, progress: bool = True, stop_after: int | None = None,
            problems: rollout.Problem | None = None) -> dict:
    """Runs CP-PSO for every seed at once (a leading batch axis), in chunks of
    ``optimizer.chunk`` iterations, checkpointing every ``checkpoint.every`` iterations.

    Args:
      seeds: sequence of B PRNG seeds; the swarms are independent, evaluated in one batch.
      stop_after: end early after that many iterations (for tests of resumption).
      problems: optional stacked problems (leading axis B, one per seed entry): a batch of tasks
        of equal shapes, each swarm optimising its own task.

    Returns a dict with the final batched ``state`` (leading axis B), ``history`` (B, 1 + iters)
    best fitness per iteration (initial swarm first), ``evaluations`` (total), ``wall_time_s``,
    ``run_time_s``, ``compile_time_s`` and ``resume_warning`` (None, or one line where a resumed
    run's kernel, device or JAX version differs from the checkpoint's).
    """
    seeds = [int(x) for x in seeds]
    o = opt.setup.cfg.optimizer
    ck = opt.setup.cfg.checkpoint
    S = o.swarm
    chunk = o.chunk
    every = max(chunk, int(math.ceil(ck.every / chunk)) * chunk)

    t0 = time.perf_counter()
    keys = jnp.stack([jax.random.PRNGKey(sd) for sd in seeds])
    task_axis = None if problems is None else 0
    probs = opt.problem if problems is None else problems

    # One program for every chunk: ``chunk`` iterations, plus the initial evaluation in the first.
    init_j, advance_j = pso_programs(opt, task_axis, length=chunk + 1, n_seeds=len(seeds))
    state_shape = jax.eval_shape(init_j, keys)
    _check_swarm_fits(state_shape, len(seeds), S)
    compile_time = 0.0

    checkpointer = None
    state = None
    history = [[] for _ in seeds]
    resume_warning = None
    if checkpoint_dir is not None:
        from flexjax.io.checkpoint import Checkpointer

        checkpointer = Checkpointer(checkpoint_dir, keep=ck.keep)
        fingerprint = _resume_fingerprint(opt.setup.cfg)
        ran_on = _ran_on(opt.kernel, opt.windows)
        if resume and checkpointer.latest_step() is not None:
            state, meta = _restore_for_resume(checkpointer, state_shape, fingerprint, seeds)
            history = [list(h) for h in meta["history"]]
            resume_warning = _resume_warning(meta.get("ran_on"), ran_on)
    advance_c = None
    if state is None:
        # A fresh run needs both programs: the initial swarm's XLA compile runs in a thread
        # (XLA releases the GIL) while the loop program is traced and compiled here, so the
        # compile costs the longer of the two, not their sum. Lowered (traced) first, here:
        # tracing reads process-wide settings (_small.SMALL_DOTS) that a second tracing thread
        # could see changed.
        c0 = time.perf_counter()
        init_lowered = init_j.lower(keys)
        with concurrent.futures.ThreadPoolExecutor(1) as pool:
            init_job = pool.submit(init_lowered.compile)
            advance_c = advance_j.lower(state_shape, probs, jnp.int32(0)).compile()
            init_c = init_job.result()
        compile_time += time.perf_counter() - c0
        state = init_c(keys)
    # Iteration −1: the initial swarm, evaluated by the first chunk's first step.
    done = int(np.asarray(state.iteration)[0])
    pending = done < 0
    done = max(done, 0)
    resumed_from = done
    if advance_c is None and (pending or done < o.iterations):  # outside the timed loop
        c0 = time.perf_counter()
        advance_c = advance_j.lower(state_shape, probs, jnp.int32(0)).compile()
        compile_time += time.perf_counter() - c0
    bar = _Progress(o.iterations, progress, initial=done)
    run_start = time.perf_counter()
    try:
        while pending or done < o.iterations:
            n = min(chunk, o.iterations - done)
            steps = n + int(pending)
            t_chunk = time.perf_counter()
            state, hist = advance_c(state, probs, jnp.int32(steps))
            hist = np.asarray(hist)[:, :steps]  # (B, steps); blocks until the chunk is done
            dt = time.perf_counter() - t_chunk
            for b in range(len(seeds)):
                history[b].extend(float(h) for h in hist[b])
            done += n
            pending = False
            best = float(np.min(np.asarray(state.global_best_fitness)))
            bar.update(n, best, steps * S * len(seeds) / max(dt, 1e-9))
            if checkpointer is not None and (done % every == 0 or done == o.iterations):
                checkpointer.save(done, state, {"seeds": seeds, "history": history,
                                                "run": fingerprint, "ran_on": ran_on})
            if stop_after is not None and done >= stop_after:
                break
    finally:
        bar.close()
        if checkpointer is not None:
            checkpointer.close()
    return {
        "state": state,
        "seeds": seeds,
        "history": history,
        "evaluations": int(np.sum(np.asarray(state.evaluations))),
        "wall_time_s": time.perf_counter() - t0,
        "run_time_s": time.perf_counter() - run_start,
        "compile_time_s": compile_time,
        "iterations_done": done,
        "resumed_from_iteration": resumed_from,
        "resume_warning": resume_warning,
    }


def joint_range_report(robot, problem: rollout.Problem, increments) -> dict | None:
    """The commanded motor angles θ(t) of ``increments`` (N, n) [rad] against the model file's
    joint ranges (``Robot.joint_range``), at the start, the target and every integration stage
    of the move and the settle window: ``{"satisfied", "worst_margin_deg", "joint"}`` (the
    worst joint's name; a negative margin is a violation), or None where the file limits no
    joint. θ, not the link angle q = θ − δ: the deflection δ is a fraction of a degree
    (DESIGN §2)."""
    rng = getattr(robot, "joint_range", None)
    if rng is None or not np.isfinite(rng).any():
        return None
    w = np.asarray(rollout.waypoints(problem, jnp.asarray(increments, problem.stiffness.dtype)),
                   np.float64)  # (P, n)
    theta = (np.asarray(problem.basis_pos, np.float64) @ w).reshape(-1, w.shape[1])
    theta = np.concatenate([w[:1], theta, w[-1:]])  # and the start and target themselves
    lo, hi = theta.min(axis=0), theta.max(axis=0)
    margin = np.minimum(lo - rng[:, 0], rng[:, 1] - hi)  # (n,) [rad], inf where unlimited
    j = int(np.argmin(margin))
    return {"satisfied": bool(margin[j] >= 0), "worst_margin_deg": float(np.degrees(margin[j])),
            "joint": robot.joint_names[j]}


def constraint_report(opt: Optimisation, increments: np.ndarray,
                      problem: rollout.Problem | None = None) -> dict:
    """Constraints re-checked on the output trajectory, with the worst margin; and the joint
    ranges of the model file (``joint_range``: reported, not a constraint of the search) along
    ``problem``'s move (default ``opt.problem``: a batch's other tasks pass theirs)."""
    inc = jnp.asarray(increments, opt.setup.dtype)
    m = np.asarray(opt.margins(inc), dtype=np.float64)
    c = opt.setup.cfg.constraints
    out: dict[str, Any] = {"constraints_satisfied": bool(np.all(m >= 0))}
    k = opt.n_increment_constraints
    if c.max_increment_deg is not None:
        out["max_increment_deg"] = c.max_increment_deg
        out["worst_increment_margin_deg"] = float(np.degrees(m[:k].min()))
    if c.max_endpoint_error_mm is not None:
        out["max_endpoint_error_mm_bound"] = c.max_endpoint_error_mm
        out["worst_endpoint_margin_mm"] = float(1e3 * m[k:].min())
    joint_range = joint_range_report(opt.setup.robot, problem or opt.problem, increments)
    if joint_range is not None:
        out["joint_range"] = joint_range
    return out


def run_optimize(cfg: cfgmod.Config, out_dir: str, seed: int | None = None, resume: bool = False,
                 progress: bool = True, figures: bool = True, stop_after: int | None = None,
                 seeds=None, background: bool = True):
    """``flexjax optimize``: CP-PSO on the config's task, with the paper's comparison set.

    ``seeds`` (several) runs independent swarms in one batch and reports each, their median and
    range; the published trajectory is the best seed's. ``background``: the baselines
    (:func:`evaluate_baselines`) are simulated on a second thread while the optimiser runs; the
    result is the same either way.
    """
    if seed is not None:
        cfg = cfgmod.with_overrides(cfg, {"optimizer.seed": seed})
    if cfg.batch.tasks:
        _check_batchable(cfg, resume, seeds)
        return run_optimize_tasks(cfg, out_dir, progress=progress)
    seeds = [cfg.optimizer.seed] if seeds is None else list(seeds)
    setup = make_setup(cfg)
    ckdir = os.path.join(os.path.abspath(out_dir), "checkpoints")
    if resume and not os.path.isdir(ckdir):
        raise ConfigError("--resume", f"no checkpoints in {ckdir}")
    method = cfg.optimizer.method
    if method != "cp-pso" and resume:
        raise ConfigError("--resume", f"only cp-pso runs are checkpointed, not {method!r}")
    if method == "gradient" and len(seeds) > 1:
        raise ConfigError("--seeds", "the gradient method starts from the initial trajectory "
                          "and draws nothing at random: every seed gives the same result")
    problem = make_problem(setup, "spline")
    with contextlib.ExitStack() as stack:
        # The baselines do not depend on the optimum: evaluated beside the optimiser (and the
        # compile of its kernel), unless the run is meant to stop early (``stop_after``, tests)
        # or ``background`` is off.
        baselines_ = (stack.enter_context(_in_background(evaluate_baselines, setup, problem))
                      if background and stop_after is None else None)
        opt = make_optimisation(setup, problem)
        if not resume and os.path.isdir(ckdir):
            import shutil

            shutil.rmtree(ckdir)  # a fresh run must not pick up another run's checkpoints
        from flexjax.optim import robust

        opt = robust.configured(opt)  # the robust objective, where the config asks for it
        with res.output_dir(out_dir) as out:
            if method == "cp-pso":
                run = run_pso(opt, seeds, ckdir, resume, progress, stop_after)
                if run["iterations_done"] < cfg.optimizer.iterations:
                    raise _Stopped()
            else:
                from flexjax.optim.gradient import run_method

                run = run_method(opt, seeds)
            prepared = baselines_.result() if baselines_ is not None else None
            result = evaluate_and_write(out, opt, run, figures, prepared)
    return result


def _check_batchable(cfg: cfgmod.Config, resume: bool, seeds) -> None:
    """A ConfigError for what a batch of tasks ([[batch.tasks]]) does not do, rather than
    running without it: one CP-PSO swarm per task, seeded with optimizer.seed, the nominal
    objective, no checkpoints."""
    why = "a batch of tasks ([[batch.tasks]]) runs"
    if resume:
        raise ConfigError("--resume", f"{why} without checkpoints: run it again without --resume")
    if seeds is not None:
        raise ConfigError("--seeds", f"{why} one swarm per task, seeded with optimizer.seed "
                          "(or --seed)")
    if cfg.optimizer.method != "cp-pso":
        raise ConfigError("optimizer.method", f"{why} cp-pso only, not {cfg.optimizer.method!r}")
    if cfg.optimizer.robust:
        raise ConfigError("optimizer.robust_stiffness_rel", f"{why} the nominal objective only: "
                          "set it to 0 or run the tasks one by one")


def stack_problems(problems: list[rollout.Problem]) -> rollout.Problem:
    """One pytree with a leading task axis; the tasks must share every static size."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *problems)


def run_optimize_tasks(cfg: cfgmod.Config, out_dir: str, progress: bool = True) -> dict:
    """Every task of ``[task]`` + ``[[batch.tasks]]`` optimised in one batched call.

    Each task gets its own swarm (seeded with ``optimizer.seed``) and is simulated in the same
    vmapped fitness call as the others; ``result.json`` holds one entry per task.
    """
    tasks = cfg.tasks()
    setups = [make_setup(cfg, t) for t in tasks]
    problems = [make_problem(s) for s in setups]
    shapes = {(p.n_steps, p.n_settle, p.step, p.basis_pos.shape) for p in problems}
    if len(shapes) != 1:
        raise ConfigError("batch.tasks", "all tasks of one batch need the same duration_s")
    one_model = all(np.array_equal(x, y) for p in problems[1:] for x, y in zip(
        jax.tree_util.tree_leaves(p.dynamics), jax.tree_util.tree_leaves(problems[0].dynamics)))
    if cfg.simulation.kernel == "auto" and not one_model:  # the kernels fold one model in
        setups[0] = dataclasses.replace(setups[0], cfg=cfgmod.with_overrides(
            cfg, {"simulation.kernel": "scan"}))
    elif cfg.simulation.kernel not in ("scan", "auto") and not one_model:
        raise ConfigError("simulation.kernel", f"{cfg.simulation.kernel!r} needs one robot model "
                          "for all tasks of a batch; use 'scan' or 'auto'")
    opt = make_optimisation(setups[0], problems[0])
    stacked = stack_problems(problems)
    seeds = [cfg.optimizer.seed] * len(tasks)
    with res.output_dir(out_dir) as out:
        run = run_pso(opt, seeds, None, False, progress, problems=stacked)
        state = run["state"]
        shape = (opt.problem.n_waypoints, opt.problem.n_joints)
        best = np.asarray(state.global_best_position, dtype=np.float64).reshape(-1, *shape)
        sim = jax.jit(jax.vmap(lambda p, x: rollout.simulate(p, x)))
        zero = jnp.zeros((len(tasks),) + shape, setups[0].dtype)
        m_init = jax.device_get(sim(stacked, zero))
        m_opt = jax.device_get(sim(stacked, jnp.asarray(best, setups[0].dtype)))
        rows = []
        for i, task in enumerate(tasks):
            pick = lambda m: jax.tree_util.tree_map(lambda a: a[i], m)  # noqa: E731
            ini, fin = metrics_dict(pick(m_init)), metrics_dict(pick(m_opt))
            rows.append({
                "task": i,
                "start_deg": list(task.start_deg),
                "target_deg": list(task.target_deg),
                "duration_s": task.duration_s,
                "initial": ini,
                "optimized": fin,
                "vibration_energy_ratio": (
                    fin["residual_vibration_energy_J"] / ini["residual_vibration_energy_J"]
                    if ini["residual_vibration_energy_J"]
                    and fin["residual_vibration_energy_J"] is not None else None),
                "waypoint_increments_deg": np.degrees(best[i]),
                "fitness": float(np.asarray(state.global_best_fitness)[i]),
                "fitness_history": run["history"][i],
                **constraint_report(opt, best[i], problems[i]),
            })
        result = {
            "command": "optimize",
            "tasks": rows,
            "n_tasks": len(tasks),
            "all_constraints_satisfied": all(r["constraints_satisfied"] for r in rows),
            "evaluations": run["evaluations"],
            "wall_time_s": run["wall_time_s"],
            "compile_time_s": run["compile_time_s"],
            "dt_s": opt.problem.step,
            "kernel": opt.kernel,
            "windows": opt.windows,
            "joint_names": list(setups[0].robot.joint_names),
            "versions": res.versions(),
            "config": cfgmod.config_to_dict(cfg),
        }
        r0 = recorded_run(problems[0], best[0])[1]
        _write_common(out, setups[0], problems[0], "spline", best[0], r0)
        res.write_json(out.path("result.json"), result)
    return result


class _Stopped(Exception):
    """Internal: a run stopped early on purpose (tests); leaves only checkpoints."""


class _Cancelled(Exception):
    """Internal: the baselines' evaluation was called off (the run it served failed)."""


def _closed(setup: Setup) -> bool:
    """Whether the task starts and ends at the same pose (no point-to-point move)."""
    return bool(np.allclose(setup.waypoints[0], setup.waypoints[-1]))


def evaluate_baselines(setup: Setup, problem: rollout.Problem, cancelled=lambda: False) -> dict:
    """What :func:`evaluate_and_write` reports that the optimum does not change: the recorded
    runs of the initial trajectory and of the quintic and cycloid baselines (not for a closed
    path: they would not move) and the on-time ZVD baselines (``flexjax.baselines``).

    ``cancelled()`` is asked between simulations; once true, the evaluation stops with
    :class:`_Cancelled`. Returns a dict: ``problems`` (label -> Problem), ``runs`` (label ->
    (Metrics, Rollout)), ``closed`` (:func:`_closed`), ``shaped`` (``baselines.ShapedBaselines``
    or None), ``shaped_report`` (the ``shaped_baselines`` entry of result.json, or None) and
    ``step_checker`` (:func:`step_checker`).
    """
    closed = _closed(setup)
    problems = {"initial": problem}
    if not closed:
        problems["quintic"] = make_problem(setup, "quintic")
        problems["cycloid"] = make_problem(setup, "cycloid")
    zero = np.zeros((problem.n_waypoints, problem.n_joints))
    runs = {}
    for k, p in problems.items():
        if cancelled():
            raise _Cancelled()
        runs[k] = recorded_run(p, zero)
    shaped = report = None
    if not closed:
        shaped = baselines.shaped_problems(setup.robot, setup.waypoints, setup.duration,
                                           problem, setup.cfg.simulation, on_time_only=True)
        if cancelled():
            raise _Cancelled()
        report = _shaped_baselines(shaped)
    if cancelled():
        raise _Cancelled()
    checker = step_checker(setup, problem)
    return {"problems": problems, "runs": runs, "closed": closed, "shaped": shaped,
            "shaped_report": report, "step_checker": checker}


#: The largest relative change of V_d or E_vib at arrival, for the initial and the optimised
#: trajectory, when the step is halved that :func:`step_check` accepts: the accuracy target of
#: the speed benchmarks (0.5 % of a tight-tolerance reference, benchmarks/RESULTS.md). For the
#: order-4 and order-6 Gauss–Legendre steps the change is close to the step's own error.
STEP_CHECK_TOLERANCE = 0.005


def step_checker(setup: Setup, problem: rollout.Problem):
    """The compiled simulation of two trajectories (the initial one and the optimum) at half
    ``problem``'s step, to arrival: (2, N, n) waypoint increments [rad] -> ``Metrics`` with (2,)
    fields. Compiled ahead, so :func:`evaluate_baselines` can build it beside the optimiser.
    None where half the step would take more than ``config.MAX_STEPS`` steps."""
    if setup.duration / (problem.step / 2) > cfgmod.MAX_STEPS:
        return None
    half = rollout.motion_only(make_problem(setup, dt=problem.step / 2, settle=0.0))
    x = jax.ShapeDtypeStruct((2, problem.n_waypoints, problem.n_joints), setup.dtype)
    # a program run once: the one-shot compile (on a CPU 1.9 s instead of 5.0 s for fast_a)
    fn = jax.jit(jax.vmap(lambda inc: rollout.simulate(half, inc, tip=False)),
                 compiler_options=rollout.one_shot_options())
    return fn.lower(x).compile()


def step_check(checker, problem: rollout.Problem, runs: dict, best) -> dict:
    """Whether the step resolves the reported energies: the initial and optimised trajectories
    simulated again at half the step (``checker``: :func:`step_checker`), and the relative
    change of V_d (eq. 12) and E_vib at arrival against ``runs`` (label -> (Metrics, Rollout) at
    the step) — the ``step_check`` entry of result.json. ``ok`` is null where a simulation
    failed or the check did not run (``checker`` None), else whether every change is at most
    :data:`STEP_CHECK_TOLERANCE`."""
    if checker is None:
        return {"dt_s": problem.step, "half_dt_s": problem.step / 2, "ok": None,
                "note": f"not run: half the step would take more than {cfgmod.MAX_STEPS:,} "
                        "steps"}
    dtype = problem.stiffness.dtype
    labels = ("initial", "optimized")
    m_half = jax.device_get(checker(jnp.stack([jnp.zeros(np.shape(best), dtype),
                                               jnp.asarray(best, dtype)])))
    fields = {"residual_elastic_energy": "residual_elastic_energy_rel_change",
              "residual_vibration_energy": "residual_vibration_energy_rel_change"}
    table, worst, failed = {}, 0.0, []
    for i, label in enumerate(labels):
        m = runs[label][0]
        if not (bool(m.ok) and bool(m_half.ok[i])):
            failed.append(label)
            table[label] = dict.fromkeys(fields.values())
            continue
        row = {}
        for field, key in fields.items():
            full, fine = float(getattr(m, field)), float(getattr(m_half, field)[i])
            row[key] = abs(full - fine) / abs(fine) if fine else None
            worst = max(worst, row[key] or 0.0)
        table[label] = row
    return {"dt_s": problem.step, "half_dt_s": problem.step / 2,
            "tolerance_rel": STEP_CHECK_TOLERANCE, "trajectories": table,
            "max_rel_change": None if failed else worst,
            "ok": None if failed else worst <= STEP_CHECK_TOLERANCE,
            **({"failed": failed} if failed else {})}


@contextlib.contextmanager
def _in_background(fn, *args):
    """``fn(*args, cancelled)`` on a second thread, as a future; on leaving, the thread is told
    to stop (if the caller has not taken the result) and waited for.

    Why: the baselines' simulations are compiled (XLA releases the GIL) on the second core while
    the first builds the CPU kernel and traces and compiles CP-PSO's loop: fast_a's ``flexjax
    optimize`` 1.17× faster cold in two runs of 4 pairs (16.5 → 14.1 s, 20.1 → 17.1 s) and
    1.09× and 1.20× warm (3 pairs each), the printed table the same
    (``benchmarks/bench_one_shot.py --without background [--warm]``)."""
    stop = threading.Event()
    pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="flexjax-baselines")
    try:
        yield pool.submit(fn, *args, stop.is_set)
    finally:
        stop.set()
        pool.shutdown(wait=True)


def evaluate_and_write(out, opt: Optimisation, run: dict, figures: bool,
                       prepared: dict | None = None):
    """Evaluates the best seed's trajectory beside the baselines and writes every output.

    ``prepared``: :func:`evaluate_baselines` of ``opt.setup`` and ``opt.problem``, where
    already computed (else it is computed here)."""
    state = run["state"]
    fitness = np.asarray(state.global_best_fitness, dtype=np.float64)
    shape = (opt.problem.n_waypoints, opt.problem.n_joints)
    positions = np.asarray(state.global_best_position, dtype=np.float64).reshape(-1, *shape)
    best_index = int(np.argmin(fitness))
    best = positions[best_index]
    setup = opt.setup
    cfg = setup.cfg
    prepared = prepared if prepared is not None else evaluate_baselines(setup, opt.problem)
    problems = {**prepared["problems"], "optimized": opt.problem}
    zero = np.zeros_like(best)
    incs = {k: zero for k in problems} | {"optimized": best}
    closed = prepared["closed"]
    runs = {**prepared["runs"], "optimized": recorded_run(opt.problem, best)}
    table = {k: metrics_dict(v[0]) for k, v in runs.items()}
    if closed:
        note = "not applicable: the task starts and ends at the same pose (no point-to-point move)"
        table = {"initial": table["initial"], "quintic": {"ok": None, "note": note},
                 "cycloid": {"ok": None, "note": note}, "optimized": table["optimized"]}
    t_opt = runs["optimized"][1]
    _write_common(out, setup, opt.problem, "spline", best, t_opt)
    result: dict[str, Any] = {
        "command": "optimize",
        "trajectories": table,
        "waypoint_increments_deg": np.degrees(best),
        **constraint_report(opt, best),
        "fitness_history": run["history"][best_index],
        "evaluations": run["evaluations"],
        "iterations": int(np.asarray(state.iteration)[0]),
        "wall_time_s": run["wall_time_s"],
        "compile_time_s": run["compile_time_s"],
        "resumed_from_iteration": run["resumed_from_iteration"],
        **({"resume_warning": run["resume_warning"]} if run.get("resume_warning") else {}),
        "method": setup.cfg.optimizer.method,
        "dt_s": opt.problem.step,
        "kernel": opt.kernel,
        "windows": opt.windows,
        "joint_names": list(setup.robot.joint_names),
        "seed": run["seeds"][best_index],
        "versions": res.versions(),
        "config": cfgmod.config_to_dict(cfg),
    }
    if setup.control_points is not None:
        from flexjax import kinematics

        dyn = opt.problem.dynamics
        w_opt = rollout.waypoints(opt.problem, jnp.asarray(best, setup.dtype))
        errs = np.asarray(kinematics.endpoint_errors(dyn, w_opt,
                                                     jnp.asarray(setup.control_points)))
        result["endpoint_errors_mm"] = 1e3 * errs
        result["max_endpoint_error_mm"] = float(1e3 * errs.max())
    result["step_check"] = step_check(prepared["step_checker"], opt.problem, runs, best)
    init_e = table["initial"]["residual_vibration_energy_J"]
    opt_e = table["optimized"]["residual_vibration_energy_J"]
    if init_e and opt_e is not None:
        result["vibration_energy_ratio"] = opt_e / init_e
    shaped = {}  # the ZVD baselines need a point-to-point move
    if not closed:
        result["shaped_baselines"] = prepared["shaped_report"]
        shaped = prepared["shaped"].problems
    o = cfg.optimizer
    if o.robust:
        from flexjax.optim import robust

        result["robustness"] = {
            "stiffness_rel": o.robust_stiffness_rel,
            "evaluation": f"nominal K and the 3^{opt.problem.n_joints} grid of K (1 + r), "
                          f"r in {{-{o.robust_stiffness_rel}, 0, {o.robust_stiffness_rel}}}",
            "trajectories": robust.robustness_report(
                {**{k: (problems[k], incs[k]) for k in problems},
                 **{k: (p, zero) for k, p in shaped.items()}}, o.robust_stiffness_rel),
        }
    if len(run["seeds"]) > 1:
        result["seeds"] = _seed_table(opt, run, positions, fitness, table)
        result["seed_summary"] = _seed_summary(result["seeds"])
    if figures:
        _figures_optimize(out, opt, problems, incs, runs, result)
    res.write_json(out.path("result.json"), result)
    return result


def _shaped_baselines(shaped: baselines.ShapedBaselines) -> dict:
    """Metrics of the on-time ZVD baselines (``flexjax.baselines``), with the modes shaped."""
    out = {"mode_frequencies_hz": shaped.frequency_hz.tolist(),
           "mode_damping_ratios": shaped.damping_ratio.tolist(),
           "shaper_duration_s": shaped.delay_s}
    for name, p in shaped.problems.items():
        # The recorded program: the shaped moves have the quintic's and cycloid's step count,
        # so the program compiled for those serves them too (one XLA compile fewer, 4 s).
        m, _ = recorded_run(p, jnp.zeros((p.n_waypoints, p.n_joints), p.basis_pos.dtype))
        out[name] = {**metrics_dict(m), "arrival_time_s": p.duration}
    return out


def _seed_table(opt, run, positions, fitness, table):
    batch = jax.jit(jax.vmap(lambda x: rollout.simulate(opt.problem, x, tip=False)))
    m = jax.device_get(batch(jnp.asarray(positions, opt.setup.dtype)))
    init = table["initial"]
    rows = []
    for b, sd in enumerate(run["seeds"]):
        rep = constraint_report(opt, positions[b])
        ok = bool(m.ok[b])  # a failed simulation's numbers mean nothing: null, as metrics_dict
        e = float(m.residual_vibration_energy[b]) if ok else None
        v = float(m.residual_elastic_energy[b]) if ok else None
        e0, v0 = init["residual_vibration_energy_J"], init["residual_elastic_energy_J"]
        rows.append({
            "seed": sd,
            "fitness": float(fitness[b]),
            "ok": ok,
            "residual_vibration_energy_J": e,
            "residual_elastic_energy_J": v,
            "vibration_energy_ratio": e / e0 if e is not None and e0 else None,
            "elastic_energy_ratio": v / v0 if v is not None and v0 else None,
            "max_abs_increment_deg": float(np.degrees(np.abs(positions[b]).max())),
            **rep,
            "fitness_history": run["history"][b],
        })
    return rows


def _seed_summary(rows):
    """Median and range over the seeds whose values exist (``failed``: the seeds without)."""
    out = {"n_seeds": len(rows), "failed": sum(1 for r in rows if not r["ok"])}
    for key in ("vibration_energy_ratio", "elastic_energy_ratio", "residual_vibration_energy_J",
                "residual_elastic_energy_J"):
        vals = np.array([r[key] for r in rows if r[key] is not None], dtype=np.float64)
        out[key] = ({"median": float(np.median(vals)), "min": float(vals.min()),
                     "max": float(vals.max())} if vals.size else
                    {"median": None, "min": None, "max": None})
    out["all_constraints_satisfied"] = all(r["constraints_satisfied"] for r in rows)
    return out


def _figures_optimize(out, opt, problems, incs, runs, result):
    try:
        from flexjax.io import plots
    except ImportError:
        return
    setup = opt.setup
    names = list(setup.robot.joint_names)
    t = np.asarray(runs["initial"][1].time, dtype=np.float64)
    mask = t <= setup.duration + 1e-12
    trajs, wps = {}, {}
    for k in problems:
        w = np.asarray(rollout.waypoints(problems[k], jnp.asarray(incs[k])), dtype=np.float64)
        pos, vel, acc = rollout.commanded(_KIND[k], w, setup.duration, t[mask])
        trajs[k] = (pos, vel, acc)
        if k in ("initial", "optimized"):
            wps[k] = w
    plots.plot_joint_trajectories(
        out.path("fig_joint"), t[mask], trajs, names,
        waypoint_times=traj.waypoint_times(setup.duration, opt.problem.n_waypoints),
        waypoints=wps,
    )
    seeds = result.get("seeds")
    history = ({f"seed {r['seed']}": np.asarray(r["fitness_history"]) for r in seeds}
               if seeds else np.asarray(result["fitness_history"]))
    plots.plot_fitness_history(
        out.path("fig_fitness.png"), history,
        ylabel=f"best fitness ({setup.cfg.optimizer.objective}) [J]",
        initial_value=result["trajectories"]["initial"][
            "residual_vibration_energy_J"
            if setup.cfg.optimizer.objective == "residual_vibration_energy"
            else "residual_elastic_energy_J"],
    )
    torques = {k: residual_torque(problems[k], runs[k][1]) for k in ("initial", "optimized")}
    plots.plot_residual_torque(out.path("fig_residual_torque.png"), t, torques, names,
                               setup.duration)
    if setup.control_points is not None:
        dyn = opt.problem.dynamics
        paths = {}
        for k in ("initial", "optimized"):
            w = rollout.waypoints(problems[k], jnp.asarray(incs[k], setup.dtype))
            pos, _, _ = rollout.commanded("spline", np.asarray(w, dtype=np.float64),
                                          setup.duration, t[mask][::5])
            q = jnp.asarray(pos, setup.dtype)
            paths[k] = np.asarray(jax.vmap(dyn.tip_position)(q))
        w_opt = np.asarray(rollout.waypoints(opt.problem, jnp.asarray(incs["optimized"],
                                                                      setup.dtype)))
        cp_opt = np.asarray(jax.vmap(dyn.tip_position)(jnp.asarray(w_opt[:-1], setup.dtype)))
        plots.plot_tip_path(out.path("fig_tip_path.png"), paths, setup.control_points, cp_opt,
                            radius_mm=setup.cfg.constraints.max_endpoint_error_mm or 10.0,
                            title="tip path (top view)")
