"""Run configuration: one TOML file parsed once into frozen, validated dataclasses.

A config names the robot, the task (a point-to-point move or a Cartesian circle), the simulation
grid, the optimiser, the constraints, checkpointing, the online monitor / DKA planner and the
simulated plant. Everything is checked here, at the edge, so that numerical code receives only
valid static configuration: a bad value raises `ConfigError` with a one-line message
``"<dotted.field>: <what is allowed>"`` (the CLI prints it and exits with status 2).

Built-in configs (``paper_a``, ``fast_a``, ``quick_a``, ``paper_b_case1`` … ``paper_b_case4``,
``paper_c``) ship inside the package as ``flexjax/configs_builtin/*.toml``; ``configs/*.toml`` in
the repository are identical copies for people reading the source (a test keeps them identical).
``load_config("paper_a")`` loads a built-in by name, ``load_config(path)`` a file and
``load_config(None)`` the default (`DEFAULT_CONFIG`).

References: Cao et al., "Trajectory Modified in Joint Space for Vibration Suppression of
Manipulator", §IV (experiments A, B, C); flexjax DESIGN §5–§8.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Mapping, Sequence
from importlib import resources
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

from flexjax.errors import ConfigError
from flexjax.integrate import TABLEAUS
from flexjax.robot import BUILTIN_MODELS

#: The config `load_config(None)` returns: experiment A's move in 2 s, where suppression shows.
DEFAULT_CONFIG = "fast_a"

#: Package folder holding the built-in TOML configs (package data).
BUILTIN_CONFIG_DIR = "configs_builtin"


@dataclasses.dataclass(frozen=True)
class Reach:
    """A necessary reachability bound for a built-in arm's tip.

    The tip stays within ``min_m <= |tip − shoulder_m| <= max_m`` for every joint angle. Bounds
    come from the kinematic chain of the MJCF (the sum of link offsets after the shoulder, and for
    ``lbr4`` the difference of the fixed upper-arm and forearm lengths), so a point outside them is
    certainly unreachable; a point inside may still be (the exact IK check comes later).
    """

    shoulder_m: tuple[float, float, float]  # world position of the first point fixed for all q1
    max_m: float
    min_m: float


#: Reach bounds per built-in model. iiwa14 figures (DESIGN §2): joint 2 sits at z = 0.1575 +
#: 0.2025 = 0.36 m on the base axis whatever q1; after it the chain's offsets are 0.2045, 0.2155,
#: 0.1845, 0.2155, 0.081 m and the flange site 0.045 m, 0.946 m in all. ``lbr4`` locks the wrist
#: straight, so its tip is 0.526 m from joint 4 and joint 4 is 0.42 m from joint 2: the distance
#: lies in [0.106, 0.946] m. ``single``'s tip turns on a circle of 0.8 m about the origin.
REACH: dict[str, Reach] = {
    "lbr4": Reach(shoulder_m=(0.0, 0.0, 0.36), max_m=0.946, min_m=0.106),
    "iiwa7dof": Reach(shoulder_m=(0.0, 0.0, 0.36), max_m=0.946, min_m=0.0),
    "single": Reach(shoulder_m=(0.0, 0.0, 0.0), max_m=0.8, min_m=0.8),
}
#: Slack on the reach bounds [m] (rounding of the figures above).
_REACH_TOL_M = 1e-6

_METHODS = ("cp-pso", "gradient", "hybrid")
_PENALTY_KINDS = ("sign", "smooth")
_OBJECTIVES = ("residual_vibration_energy", "residual_elastic_energy")
_ROBUST_MODES = ("mean", "worst")
_INTEGRATORS = tuple(TABLEAUS)  # "gl2", "gl3", "gl4"
_DTYPES = ("float32", "float64")
_KERNELS = ("auto", "scan", "llvm", "pallas", "pallas-stages")
_MONITOR_MODES = ("any", "norm")


# --------------------------------------------------------------------------------------------
# The dataclasses. Angles in degrees, lengths in metres unless the name says mm, times in s.


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """Which arm, and its elastic-joint parameters (see `flexjax.robot.load_robot`)."""

    model: str = "lbr4"  # built-in name, or an absolute/normalised path to a .xml/.urdf file
    stiffness: tuple[float, ...] | None = None  # (n,) K [Nm/rad] > 0; None: built-in default
    damping: tuple[float, ...] | None = None  # (n,) D [Nm s/rad] >= 0; None: zeros
    joints: tuple[str, ...] | None = None  # names of the active (elastic) joints; None: all hinges
    tip: str | None = None  # tip site name; None: site "tip" or the last body

    @property
    def is_builtin(self) -> bool:
        return self.model in BUILTIN_MODELS

    @property
    def n_joints(self) -> int:
        """Number of active joints (always known after validation)."""
        if self.joints is not None:
            return len(self.joints)
        if self.is_builtin:
            return BUILTIN_MODELS[self.model]
        assert self.stiffness is not None  # required for model files
        return len(self.stiffness)


@dataclasses.dataclass(frozen=True)
class CircleConfig:
    """A closed horizontal circle for the tip (experiment B), traversed from control point 0."""

    center_m: tuple[float, float] = (0.7, 0.0)  # (x, y) of the centre in the horizontal plane
    height_m: float = 0.4  # z of the plane
    radius_m: float = 0.2  # > 0
    control_points: int = 12  # >= 3, uniformly spaced; the circle starts and ends at point 0


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """The move: start and target joint angles, duration and number of interior waypoints."""

    start_deg: tuple[float, ...] | None = None  # (n,) θ(0); None only with a circle (from IK)
    target_deg: tuple[float, ...] | None = None  # (n,) θ(T); None only with a circle (from IK)
    duration_s: float = 20.0  # T > 0
    waypoints: int = 10  # interior waypoints N >= 1; with a circle: control_points − 1
    circle: CircleConfig | None = None  # Cartesian task instead of a joint-space move


@dataclasses.dataclass(frozen=True)
class SimulationConfig:
    """Time grid and integrator settings (Gauss–Legendre with fixed Newton iterations)."""

    dt: float = 0.002  # step h > 0, at most one waypoint interval T/(N+1)
    settle_s: float = 1.0  # window after T for peak residual torque / tip amplitude, >= 0
    newton_iterations: int = 1  # simplified-Newton iterations per step, 1..10
    dtype: str = "float64"  # "float32" | "float64"
    integrator: str = "gl2"  # "gl2" (2 stages, order 4: the paper's) | "gl3" (order 6) | "gl4" (8)
    # How CP-PSO simulates its swarm: "auto" ("llvm" where JAX runs on the CPU, "pallas-stages"
    # on a GPU, each where the problem allows it, else "scan") |
    # "scan" (vmapped lax.scan, XLA) | "llvm" (the lane program compiled by LLVM: for this CPU,
    # the lanes split over threads, flexjax.cpu_kernel; or for an NVIDIA GPU, a lane per
    # thread, flexjax.gpu_kernel) | "pallas" (one Pallas kernel per swarm,
    # the time loop inside, a particle per thread: flexjax.lanes; for GPUs, interpreted
    # elsewhere) | "pallas-stages" (the same kernel with a particle's stage evaluations on
    # parallel threads: a shorter serial step, for swarms too small to fill a GPU)
    kernel: str = "auto"
    # Time-parallel windows of CP-PSO's simulations (flexjax.windows), 1..1024 or "auto": 1
    # simulates each particle's horizon step after step; W > 1 cuts it into W windows run side
    # by side and joined by two correction passes (the same energies to ~1e-4 relative; for
    # small swarms on a GPU, whose SMs one particle a lane leaves idle). W > 1 needs an
    # objective taken at arrival, float64 and the "scan", "pallas" or "pallas-stages" kernel.
    # "auto" (experiments.resolve_windows): on a GPU with a Pallas kernel, float64, an
    # objective at arrival and at most 128 particles, as many windows as fill the device, each
    # at least 50 steps long; else 1. Not the default: windows cost 1.6-2 s more compile, which
    # a 200-iteration run does not win back (benchmarks/RESULTS.md, session 25).
    windows: int | str = 1


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """CP-PSO and gradient optimiser settings, objective and robustness options."""

    method: str = "cp-pso"  # "cp-pso" | "gradient" | "hybrid"
    iterations: int = 200  # PSO iterations m, 1..MAX_ITERATIONS; (m + 1) × swarm < 2**31
    swarm: int = 64  # particles >= 1
    c1: float = 2.05  # self-learning factor >= 0
    c2: float = 2.05  # group-learning factor >= 0; c1 + c2 > 4 for PSO methods
    penalty: float = 100.0  # K_penalty >= 0 (eq. 15)
    penalty_kind: str = "sign"  # "sign" (paper, eq. 25) | "smooth" (squared violation)
    seed: int = 0  # PRNG seed >= 0
    objective: str = "residual_vibration_energy"  # | "residual_elastic_energy" (paper's V_d)
    search_deg: float = 4.0  # half-width of the search box for each increment, > 0
    velocity_clamp_deg: float = 1.0  # per-iteration velocity clamp, > 0
    chunk: int = 10  # iterations per device call (progress / checkpoints), 1..MAX_ITERATIONS
    learning_rate: float = 1e-3  # gradient / hybrid step size, > 0
    gradient_steps: int = 100  # gradient / hybrid steps, >= 1
    hybrid_pso_iterations: int = 50  # hybrid: PSO iterations before the gradient polish, >= 1
    robust_stiffness_rel: float = 0.0  # ± relative stiffness spread, 0 (nominal) .. 0.9
    robust_samples: int = 1  # stiffness samples per fitness evaluation, >= 1
    robust_mode: str = "mean"  # "mean" | "worst" over the samples

    @property
    def robust(self) -> bool:
        """Whether the objective is the robust one (a stiffness spread and several samples)."""
        return self.robust_stiffness_rel > 0 and self.robust_samples > 1


@dataclasses.dataclass(frozen=True)
class ConstraintsConfig:
    """Safety constraints, enforced by penalties (eq. 15) and checked again on the result."""

    max_increment_deg: float | None = None  # |Δθ| bound per waypoint increment; None: no bound
    max_endpoint_error_mm: float | None = None  # tip error bound per control point (circle only)
    joints: tuple[int | str, ...] | None = None  # joints (1-based index or name) the increment
    # bound applies to; None: every joint. Resolve with `constraint_joint_indices`.


@dataclasses.dataclass(frozen=True)
class CheckpointConfig:
    """Orbax checkpoints of the optimiser state."""

    every: int = 20  # iterations between checkpoints >= 1 (rounded up to whole chunks)
    keep: int = 2  # checkpoints kept >= 1


@dataclasses.dataclass(frozen=True)
class OnlineConfig:
    """Vibration prediction (Algorithm 1) and the DKA planner (eqs. 17–24); paper §IV.C."""

    tau_limit_Nm: float = 1.0  # τ_elimit: torque-error peak threshold > 0
    dt_limit_s: float = 1.0  # Δt_limit: max time between counted peaks > 0
    k_limit: int = 5  # peaks of increasing amplitude that fire the criterion, >= 1
    k_v: float = 0.6  # K_v: low-velocity factor, 0 < K_v <= 1
    k_t1: float = 0.2  # K_t1: deceleration time factor > 0
    k_t2: float = 0.2  # K_t2: low-velocity time factor > 0; K_t1 + K_t2 < 1
    sample_rate_hz: float = 1000.0  # control / sensor rate > 0
    mode: str = "any"  # "any": fire on any joint | "norm": on the norm over joints


@dataclasses.dataclass(frozen=True)
class PlantConfig:
    """Simulated plant for the online loop: harmonic-drive excitation and torque sensor noise.

    The excitation is a periodic torque whose frequency is ``excitation_cycles_per_rad · |θ̇|``
    (transmission error of the harmonic drive). Defaults are sized for ``single`` (K = 2000 Nm/rad,
    I = 2 kg m²: f_n = √(K/I)/2π = 5.03 Hz) on paper C's 0 → 40° move in 20 s: its peak speed
    (quintic) is 1.875 · 40°/20 s = 3.75°/s = 0.0654 rad/s, and 5.03 / 0.0654 ≈ 77 cycles/rad
    puts the excitation at resonance there. The amplitude K·ε = 0.2 Nm (ε ≈ 0.006°) makes the
    unmodified move fire the criterion at ≈ 8.3 s and grow to ≈ 6 Nm of torque error while the
    drive's static position error stays below the 0.01° arrival tolerance (flexjax.online.plant).
    """

    excitation_amplitude_Nm: float = 0.2  # K·ε [Nm] >= 0
    excitation_cycles_per_rad: float = 77.0  # ν [1/rad] > 0
    noise_std_Nm: float = 0.05  # torque sensor noise (standard deviation) >= 0
    damping_ratio: float = 0.01  # ζ of each joint's mode when robot.damping is unset, 0 <= ζ < 1
    excitation_joints: tuple[int, ...] | None = None  # 1-based joints excited; None: all
    seed: int = 0  # sensor-noise PRNG seed >= 0


@dataclasses.dataclass(frozen=True)
class BatchTask:
    """One extra point-to-point task optimised in the same call as [task]."""

    start_deg: tuple[float, ...]  # (n,)
    target_deg: tuple[float, ...]  # (n,)
    duration_s: float | None = None  # None: task.duration_s


@dataclasses.dataclass(frozen=True)
class BatchConfig:
    """Extra tasks; the optimize call runs [task] first, then these (see `Config.tasks`)."""

    tasks: tuple[BatchTask, ...] = ()


@dataclasses.dataclass(frozen=True)
class Config:
    """A whole run, validated. Build with `load_config`, `parse_config` or `with_overrides`."""

    robot: RobotConfig = RobotConfig()
    task: TaskConfig = TaskConfig()
    simulation: SimulationConfig = SimulationConfig()
    optimizer: OptimizerConfig = OptimizerConfig()
    constraints: ConstraintsConfig = ConstraintsConfig()
    checkpoint: CheckpointConfig = CheckpointConfig()
    online: OnlineConfig = OnlineConfig()
    plant: PlantConfig = PlantConfig()
    batch: BatchConfig = BatchConfig()

    @property
    def n_joints(self) -> int:
        return self.robot.n_joints

    def tasks(self) -> tuple[TaskConfig, ...]:
        """[task] followed by every [[batch.tasks]] entry, each as a full `TaskConfig`."""
        extra = tuple(
            dataclasses.replace(
                self.task,
                start_deg=b.start_deg,
                target_deg=b.target_deg,
                duration_s=self.task.duration_s if b.duration_s is None else b.duration_s,
            )
            for b in self.batch.tasks
        )
        return (self.task,) + extra


_SECTIONS: dict[str, type] = {
    "robot": RobotConfig,
    "task": TaskConfig,
    "simulation": SimulationConfig,
    "optimizer": OptimizerConfig,
    "constraints": ConstraintsConfig,
    "checkpoint": CheckpointConfig,
    "online": OnlineConfig,
    "plant": PlantConfig,
    "batch": BatchConfig,
}


# --------------------------------------------------------------------------------------------
# Loading.


def builtin_config_names() -> tuple[str, ...]:
    """Names of the configs shipped in the package, sorted (``fast_a``, ``paper_a``, ...)."""
    folder = resources.files("flexjax") / BUILTIN_CONFIG_DIR
    return tuple(
        sorted(p.name[: -len(".toml")] for p in folder.iterdir() if p.name.endswith(".toml"))
    )


def builtin_config_text(name: str) -> str:
    """TOML text of a built-in config (``name`` without ``.toml``)."""
    if name not in builtin_config_names():
        raise ConfigError(
            "config", f"no built-in config {name!r}; built-ins: {', '.join(builtin_config_names())}"
        )
    return (resources.files("flexjax") / BUILTIN_CONFIG_DIR / f"{name}.toml").read_text("utf-8")


#: The most time steps one simulation may take (move plus settle window): 20 s at 4 µs. Its
#: recorded run holds a few (steps, joints) float64 arrays, about 1 GB for 7 joints at this.
MAX_STEPS = 5_000_000
#: The largest PRNG seed: JAX's 32-bit keys keep the low 32 bits only (2**32 would be seed 0).
MAX_SEED = 2**32 - 1
#: The most iterations (or gradient steps, or iterations a chunk) of one run: the swarm's
#: iteration count is an int32 on the device, and each iteration keeps a float of history.
MAX_ITERATIONS = 1_000_000
#: The most fitness evaluations of one CP-PSO run, (iterations + 1) × swarm: the swarm state
#: counts them in an int32.
MAX_EVALUATIONS = 2**31 - 1
#: The most stiffness samples of the robust objective (each multiplies every fitness call).
MAX_ROBUST_SAMPLES = 1024
#: The most interior waypoints of a task (each is N·n search dimensions for the optimiser).
MAX_WAYPOINTS = 1000


def load_config(path: str | os.PathLike[str] | None = None) -> Config:
    """Reads and validates a config.

    Args:
      path: a TOML file; or the name of a built-in config (``"paper_a"``, with or without
        ``.toml``) when no such file exists; or None for the default, `DEFAULT_CONFIG`.
        Relative ``robot.model`` paths in a file are taken relative to the file's folder.

    Returns:
      The validated `Config`.

    Raises:
      ConfigError: ``config`` for a missing file or bad TOML (with the line), else the field.
    """
    if path is None:
        return parse_toml(builtin_config_text(DEFAULT_CONFIG), source=f"built-in {DEFAULT_CONFIG}")
    path = os.fspath(path)
    if os.path.isfile(path):
        try:
            with open(path, encoding="utf-8") as f:
                text = f.read()
        except (OSError, UnicodeDecodeError) as err:
            raise ConfigError("config", f"cannot read {path}: {_one_line(err)}") from None
        base_dir = os.path.dirname(os.path.abspath(path))
        return parse_toml(text, source=path, base_dir=base_dir)
    name = path[: -len(".toml")] if path.endswith(".toml") else path
    if os.path.sep not in path and name in builtin_config_names():
        return parse_toml(builtin_config_text(name), source=f"built-in {name}")
    if os.path.isdir(path):
        raise ConfigError("config", f"{path} is a folder, not a TOML file")
    raise ConfigError(
        "config",
        f"file not found: {path} (built-in configs: {', '.join(builtin_config_names())})",
    )


def parse_toml(text: str, source: str = "config", base_dir: str | None = None) -> Config:
    """Parses TOML text into a validated `Config` (see `parse_config`)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        # tomllib's message ends with "(at line N, column M)" or "(at end of document)".
        message = _one_line(err)
        if "at end of document" in message:
            message = message.replace(
                "at end of document", f"at end of document, line {len(text.splitlines())}"
            )
        raise ConfigError("config", f"invalid TOML in {source}: {message}") from None
    return parse_config(data, base_dir=base_dir)


def parse_config(data: Mapping[str, Any], base_dir: str | None = None) -> Config:
    """Validates a nested mapping (as from TOML or `config_to_dict`) into a `Config`.

    A value of None counts as absent (so `config_to_dict` output parses back).

    Args:
      data: sections ``robot``, ``task``, ``simulation``, ``optimizer``, ``constraints``,
        ``checkpoint``, ``online``, ``plant``, ``batch``; each optional.
      base_dir: folder that relative ``robot.model`` paths are relative to; None: the working
        directory.

    Raises:
      ConfigError: naming the first offending dotted field and what is allowed.
    """
    data = _table(data, "config")
    _check_keys(data, "", _SECTIONS)
    sections = {k: _table(data.get(k), k) for k in _SECTIONS}
    robot = _parse_robot(sections["robot"], base_dir)
    n = robot.n_joints
    task = _parse_task(sections["task"], robot, n)
    simulation = _parse_simulation(sections["simulation"])
    optimizer = _parse_optimizer(sections["optimizer"])
    constraints = _parse_constraints(sections["constraints"], robot, task)
    checkpoint = _parse_checkpoint(sections["checkpoint"])
    online = _parse_online(sections["online"])
    plant = _parse_plant(sections["plant"], robot.n_joints)
    batch = _parse_batch(sections["batch"], task, n)

    durations = [("task.duration_s", task.duration_s)] + [
        (f"batch.tasks[{i}].duration_s", b.duration_s)
        for i, b in enumerate(batch.tasks)
        if b.duration_s is not None
    ]
    for field, duration in durations:
        steps = (duration + simulation.settle_s) / simulation.dt
        if steps > MAX_STEPS:
            blame = "simulation.settle_s" if simulation.settle_s > duration else "simulation.dt"
            raise ConfigError(
                blame,
                f"({field} + simulation.settle_s) / simulation.dt = {steps:.3g} steps of one "
                f"simulation; at most {MAX_STEPS:,} (a larger dt or a shorter settle_s)",
            )
        interval = duration / (task.waypoints + 1)
        if simulation.dt > interval:
            raise ConfigError(
                "simulation.dt",
                f"must be at most one waypoint interval {field}/(waypoints+1) = {interval:g} s, "
                f"got {simulation.dt:g}",
            )
    if (
        optimizer.method == "gradient"
        and optimizer.penalty_kind == "sign"
        and optimizer.penalty > 0
        and (
            constraints.max_increment_deg is not None
            or constraints.max_endpoint_error_mm is not None
        )
    ):
        raise ConfigError(
            "optimizer.penalty_kind",
            "'sign' has zero gradient, so method 'gradient' would ignore the constraints: "
            "use 'smooth' (or method 'hybrid' / 'cp-pso')",
        )
    return Config(
        robot=robot,
        task=task,
        simulation=simulation,
        optimizer=optimizer,
        constraints=constraints,
        checkpoint=checkpoint,
        online=online,
        plant=plant,
        batch=batch,
    )


# --------------------------------------------------------------------------------------------
# Writing and overriding.


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """The config as plain nested dicts/lists/scalars (JSON-ready; None for absent options).

    ``parse_config(config_to_dict(cfg)) == cfg``.
    """

    def plain(value: Any) -> Any:
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, tuple | list):
            return [plain(v) for v in value]
        return value

    return plain(cfg)


def with_overrides(cfg: Config, overrides: Mapping[str, Any]) -> Config:
    """A copy of ``cfg`` with dotted fields replaced, validated again.

    Args:
      cfg: the base config.
      overrides: ``{"optimizer.seed": 3, "task.duration_s": 4.0, ...}``; a value of None removes
        the option (back to its default), e.g. ``{"constraints.max_increment_deg": None}``.

    Raises:
      ConfigError: for an unknown field or an invalid value.
    """
    data = config_to_dict(cfg)
    if cfg.task.circle is not None:
        # Derived from control_points; dropping it lets an override of control_points through.
        data["task"]["waypoints"] = None
    for dotted, value in overrides.items():
        parts = dotted.split(".")
        if not all(parts):
            raise ConfigError(dotted or "override", "expected a dotted field like optimizer.seed")
        node: dict[str, Any] = data
        for depth, part in enumerate(parts[:-1]):
            # Missing or None sub-tables are created; parse_config rejects unknown keys.
            if node.get(part) is None:
                node[part] = {}
            if not isinstance(node[part], dict):
                raise ConfigError(".".join(parts[: depth + 1]), "is not a table")
            node = node[part]
        node[parts[-1]] = value
    return parse_config(data)


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """Parses command-line ``FIELD=VALUE`` items; VALUE is a TOML value, else a plain string.

    ``["optimizer.seed=3", "robot.model=iiwa7dof", "task.start_deg=[0, 0, 0, 0]"]``
    → ``{"optimizer.seed": 3, "robot.model": "iiwa7dof", "task.start_deg": [0, 0, 0, 0]}``.
    """
    out: dict[str, Any] = {}
    for item in items:
        field, sep, raw = item.partition("=")
        field = field.strip()
        if not sep or not field:
            raise ConfigError("override", f"expected FIELD=VALUE, got {item!r}")
        raw = raw.strip()
        try:
            value = tomllib.loads(f"value = {raw}")["value"]
        except tomllib.TOMLDecodeError:
            value = raw
        out[field] = value
    return out


def constraint_joint_indices(cfg: Config, joint_names: Sequence[str]) -> tuple[int, ...]:
    """0-based indices of the joints the increment bound applies to (all joints by default).

    Args:
      cfg: the config.
      joint_names: names of the robot's active joints in order (``Robot.joint_names``).

    Raises:
      ConfigError: ``constraints.joints`` naming a joint the robot does not have.
    """
    n = len(joint_names)
    if cfg.constraints.joints is None:
        return tuple(range(n))
    out = tuple(
        _joint_index("constraints.joints", j, n, tuple(joint_names)) for j in cfg.constraints.joints
    )
    if len(set(out)) != len(out):  # e.g. a name and the index of the same joint
        raise ConfigError("constraints.joints", "lists a joint more than once")
    return out


# --------------------------------------------------------------------------------------------
# Sections.


def _parse_robot(t: dict[str, Any], base_dir: str | None) -> RobotConfig:
    _check_keys(t, "robot", RobotConfig)
    model = _string(t, "robot", "model", "lbr4")
    if model not in BUILTIN_MODELS:
        if not model.lower().endswith((".xml", ".urdf")):
            raise ConfigError(
                "robot.model",
                f"unknown robot {model!r}: use one of {', '.join(BUILTIN_MODELS)} "
                "or a path to an MJCF (.xml) or URDF (.urdf) file",
            )
        model = os.path.expanduser(model)
        if base_dir is not None and not os.path.isabs(model):
            model = os.path.join(base_dir, model)
        model = os.path.normpath(model)
        if not os.path.isfile(model):
            raise ConfigError("robot.model", f"file not found: {model}")
    joints = t.get("joints")
    if joints is not None:
        joints = _string_list("robot.joints", joints)
        if model in BUILTIN_MODELS:
            have = _builtin_joint_names(model)
            for name in joints:
                if name not in have:
                    raise ConfigError(
                        "robot.joints", f"{model} has no joint {name!r} (have: {', '.join(have)})"
                    )
    tip = t.get("tip")
    if tip is not None:
        tip = _string(t, "robot", "tip", "")
        if not tip:
            raise ConfigError("robot.tip", "must be a non-empty site name")
    stiffness_raw = t.get("stiffness")
    if joints is not None:
        n: int | None = len(joints)
        what = "one per joint in robot.joints"
    elif model in BUILTIN_MODELS:
        n = BUILTIN_MODELS[model]
        what = f"one per joint of {model}"
    else:
        if stiffness_raw is None:
            raise ConfigError(
                "robot.stiffness", "required for a model file: one value in Nm/rad per joint"
            )
        n = None
        what = "one per joint"
    stiffness = None
    if stiffness_raw is not None:
        stiffness = _vector("robot.stiffness", stiffness_raw, n, what, gt=0.0)
        n = len(stiffness)
        what = "one per joint, as robot.stiffness"
    damping = None
    if t.get("damping") is not None:
        damping = _vector("robot.damping", t["damping"], n, what, ge=0.0)
    return RobotConfig(model=model, stiffness=stiffness, damping=damping, joints=joints, tip=tip)


def _parse_task(t: dict[str, Any], robot: RobotConfig, n: int) -> TaskConfig:
    _check_keys(t, "task", TaskConfig)
    what = f"{n} angles in degrees, one per joint"
    duration = _number(t, "task", "duration_s", 20.0, gt=0.0)
    circle = None
    if t.get("circle") is not None:
        circle = _parse_circle(_table(t["circle"], "task.circle"), robot)
    start = target = None
    if t.get("start_deg") is not None:
        start = _vector("task.start_deg", t["start_deg"], n, what)
    if t.get("target_deg") is not None:
        target = _vector("task.target_deg", t["target_deg"], n, what)
    if circle is None:
        for key, value in (("start_deg", start), ("target_deg", target)):
            if value is None:
                raise ConfigError(f"task.{key}", f"required unless [task.circle] is given: {what}")
        waypoints = _integer(t, "task", "waypoints", 10, ge=1, le=MAX_WAYPOINTS)
    else:
        for key, value in (("start_deg", start), ("target_deg", target)):
            if value is not None:
                raise ConfigError(f"task.{key}", "not used with [task.circle] (the move starts "
                                  "and ends at the IK solution of control point 0): omit it")
        derived = circle.control_points - 1
        waypoints = _integer(t, "task", "waypoints", derived, ge=1)
        if waypoints != derived:
            raise ConfigError(
                "task.waypoints",
                f"with [task.circle] the interior waypoints are control_points - 1 = {derived}: "
                f"omit it, got {waypoints}",
            )
    return TaskConfig(
        start_deg=start, target_deg=target, duration_s=duration, waypoints=waypoints, circle=circle
    )


def _parse_circle(t: dict[str, Any], robot: RobotConfig) -> CircleConfig:
    p = "task.circle"
    _check_keys(t, p, CircleConfig)
    center = (
        _vector(f"{p}.center_m", t["center_m"], 2, "(x, y) in metres")
        if t.get("center_m") is not None
        else CircleConfig.center_m
    )
    height = _number(t, p, "height_m", CircleConfig.height_m)
    radius = _number(t, p, "radius_m", CircleConfig.radius_m, gt=0.0)
    points = _integer(t, p, "control_points", CircleConfig.control_points, ge=3,
                      le=MAX_WAYPOINTS + 1)
    circle = CircleConfig(
        center_m=(center[0], center[1]), height_m=height, radius_m=radius, control_points=points
    )
    # The bounds hold for every joint angle, so also when some joints are locked (robot.joints).
    reach = REACH.get(robot.model)
    if reach is not None:
        sx, sy, sz = reach.shoulder_m
        planar = math.hypot(center[0] - sx, center[1] - sy)
        dz = height - sz
        far = math.hypot(planar + radius, dz)
        near = math.hypot(abs(planar - radius), dz)
        if far > reach.max_m + _REACH_TOL_M:
            raise ConfigError(
                p,
                f"unreachable: its farthest point is {far:.3f} m from the shoulder of "
                f"{robot.model} at {reach.shoulder_m}, beyond the arm's reach of {reach.max_m} m",
            )
        if near < reach.min_m - _REACH_TOL_M:
            raise ConfigError(
                p,
                f"unreachable: its nearest point is {near:.3f} m from the shoulder of "
                f"{robot.model} at {reach.shoulder_m}, closer than the arm's minimum "
                f"reach of {reach.min_m} m",
            )
    return circle


def _parse_simulation(t: dict[str, Any]) -> SimulationConfig:
    p = "simulation"
    _check_keys(t, p, SimulationConfig)
    d = SimulationConfig()
    return SimulationConfig(
        dt=_number(t, p, "dt", d.dt, gt=0.0),
        settle_s=_number(t, p, "settle_s", d.settle_s, ge=0.0),
        newton_iterations=_integer(t, p, "newton_iterations", d.newton_iterations, ge=1, le=10),
        dtype=_choice(t, p, "dtype", d.dtype, _DTYPES),
        integrator=_choice(t, p, "integrator", d.integrator, _INTEGRATORS),
        kernel=_choice(t, p, "kernel", d.kernel, _KERNELS),
        windows=("auto" if t.get("windows", d.windows) == "auto"
                 else _integer(t, p, "windows", d.windows, ge=1, le=1024, also='or "auto"')),
    )


def _parse_optimizer(t: dict[str, Any]) -> OptimizerConfig:
    p = "optimizer"
    _check_keys(t, p, OptimizerConfig)
    d = OptimizerConfig()
    cfg = OptimizerConfig(
        method=_choice(t, p, "method", d.method, _METHODS),
        iterations=_integer(t, p, "iterations", d.iterations, ge=1, le=MAX_ITERATIONS),
        swarm=_integer(t, p, "swarm", d.swarm, ge=1),
        c1=_number(t, p, "c1", d.c1, ge=0.0, le=10.0),
        c2=_number(t, p, "c2", d.c2, ge=0.0, le=10.0),
        penalty=_number(t, p, "penalty", d.penalty, ge=0.0),
        penalty_kind=_choice(t, p, "penalty_kind", d.penalty_kind, _PENALTY_KINDS),
        seed=_integer(t, p, "seed", d.seed, ge=0, le=MAX_SEED),
        objective=_choice(t, p, "objective", d.objective, _OBJECTIVES),
        search_deg=_number(t, p, "search_deg", d.search_deg, gt=0.0),
        velocity_clamp_deg=_number(t, p, "velocity_clamp_deg", d.velocity_clamp_deg, gt=0.0),
        chunk=_integer(t, p, "chunk", d.chunk, ge=1, le=MAX_ITERATIONS),
        learning_rate=_number(t, p, "learning_rate", d.learning_rate, gt=0.0),
        gradient_steps=_integer(t, p, "gradient_steps", d.gradient_steps, ge=1,
                                le=MAX_ITERATIONS),
        hybrid_pso_iterations=_integer(
            t, p, "hybrid_pso_iterations", d.hybrid_pso_iterations, ge=1, le=MAX_ITERATIONS
        ),
        robust_stiffness_rel=_number(
            t, p, "robust_stiffness_rel", d.robust_stiffness_rel, ge=0.0, le=0.9
        ),
        robust_samples=_integer(t, p, "robust_samples", d.robust_samples, ge=1,
                                le=MAX_ROBUST_SAMPLES),
        robust_mode=_choice(t, p, "robust_mode", d.robust_mode, _ROBUST_MODES),
    )
    pso_count = {"cp-pso": "iterations", "hybrid": "hybrid_pso_iterations"}
    for key in [pso_count[cfg.method]] if cfg.method in pso_count else []:
        evaluations = (getattr(cfg, key) + 1) * cfg.swarm
        if evaluations > MAX_EVALUATIONS:
            raise ConfigError(f"optimizer.{key}", f"({key} + 1) × swarm must be at most "
                              f"{MAX_EVALUATIONS} fitness evaluations (an int32 count), got "
                              f"{evaluations}")
    if cfg.robust_stiffness_rel > 0 and cfg.robust_samples == 1:
        raise ConfigError("optimizer.robust_samples", "must be > 1 with optimizer."
                          "robust_stiffness_rel > 0 (one sample is the nominal objective)")
    if cfg.robust_samples > 1 and cfg.robust_stiffness_rel == 0:
        raise ConfigError("optimizer.robust_stiffness_rel", "must be > 0 with optimizer."
                          "robust_samples > 1 (no spread samples the nominal K only)")
    if cfg.method in ("cp-pso", "hybrid") and not cfg.c1 + cfg.c2 > 4.0:
        raise ConfigError(
            "optimizer.c1",
            f"c1 + c2 must be > 4 for the constriction factor, got {cfg.c1:g} + {cfg.c2:g}",
        )
    return cfg


def _parse_constraints(
    t: dict[str, Any], robot: RobotConfig, task: TaskConfig
) -> ConstraintsConfig:
    p = "constraints"
    _check_keys(t, p, ConstraintsConfig)
    increment = None
    if t.get("max_increment_deg") is not None:
        increment = _number(t, p, "max_increment_deg", 0.0, gt=0.0)
    endpoint = None
    if t.get("max_endpoint_error_mm") is not None:
        endpoint = _number(t, p, "max_endpoint_error_mm", 0.0, gt=0.0)
        if task.circle is None:
            raise ConfigError(
                "constraints.max_endpoint_error_mm",
                "requires a Cartesian task ([task.circle]): "
                "it bounds the tip error at each control point",
            )
    joints = None
    if t.get("joints") is not None:
        raw = t["joints"]
        if not isinstance(raw, list) or not raw:
            raise ConfigError(
                "constraints.joints", "must be a non-empty list of joint indices (1-based) or names"
            )
        if increment is None:
            raise ConfigError("constraints.joints", "requires constraints.max_increment_deg")
        names = _known_joint_names(robot)
        resolved = [_joint_index("constraints.joints", j, robot.n_joints, names) for j in raw]
        known = [i for i in resolved if i >= 0]  # -1: a name of a model file, checked on loading
        if len(set(known)) != len(known) or len(set(raw)) != len(raw):
            raise ConfigError("constraints.joints", "lists a joint more than once")
        joints = tuple(raw)
    return ConstraintsConfig(
        max_increment_deg=increment, max_endpoint_error_mm=endpoint, joints=joints
    )


def _parse_checkpoint(t: dict[str, Any]) -> CheckpointConfig:
    p = "checkpoint"
    _check_keys(t, p, CheckpointConfig)
    d = CheckpointConfig()
    return CheckpointConfig(
        every=_integer(t, p, "every", d.every, ge=1), keep=_integer(t, p, "keep", d.keep, ge=1)
    )


def _parse_online(t: dict[str, Any]) -> OnlineConfig:
    p = "online"
    _check_keys(t, p, OnlineConfig)
    d = OnlineConfig()
    cfg = OnlineConfig(
        tau_limit_Nm=_number(t, p, "tau_limit_Nm", d.tau_limit_Nm, gt=0.0),
        dt_limit_s=_number(t, p, "dt_limit_s", d.dt_limit_s, gt=0.0),
        k_limit=_integer(t, p, "k_limit", d.k_limit, ge=1),
        k_v=_number(t, p, "k_v", d.k_v, gt=0.0, le=1.0),
        k_t1=_number(t, p, "k_t1", d.k_t1, gt=0.0, lt=1.0),
        k_t2=_number(t, p, "k_t2", d.k_t2, gt=0.0, lt=1.0),
        sample_rate_hz=_number(t, p, "sample_rate_hz", d.sample_rate_hz, gt=0.0),
        mode=_choice(t, p, "mode", d.mode, _MONITOR_MODES),
    )
    if not cfg.k_t1 + cfg.k_t2 < 1.0:
        raise ConfigError(
            "online.k_t2",
            f"k_t1 + k_t2 must be < 1 to leave time for the acceleration section, "
            f"got {cfg.k_t1:g} + {cfg.k_t2:g}",
        )
    return cfg


def _parse_plant(t: dict[str, Any], n_joints: int) -> PlantConfig:
    p = "plant"
    _check_keys(t, p, PlantConfig)
    d = PlantConfig()
    return PlantConfig(
        excitation_amplitude_Nm=_number(
            t, p, "excitation_amplitude_Nm", d.excitation_amplitude_Nm, ge=0.0
        ),
        excitation_cycles_per_rad=_number(
            t, p, "excitation_cycles_per_rad", d.excitation_cycles_per_rad, gt=0.0
        ),
        noise_std_Nm=_number(t, p, "noise_std_Nm", d.noise_std_Nm, ge=0.0),
        damping_ratio=_number(t, p, "damping_ratio", d.damping_ratio, ge=0.0, lt=1.0),
        excitation_joints=_plant_joints(t.get("excitation_joints"), n_joints),
        seed=_integer(t, p, "seed", d.seed, ge=0, le=MAX_SEED),
    )


def _plant_joints(value: Any, n_joints: int) -> tuple[int, ...] | None:
    if value is None:
        return None
    field = "plant.excitation_joints"
    if not isinstance(value, list) or not value:
        raise ConfigError(field, "must be a non-empty list of 1-based joint indices")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= n_joints:
            raise ConfigError(field, f"joint indices are integers from 1 to {n_joints} (the "
                              f"robot's joints), got {_describe(v)}")
        if v in out:
            raise ConfigError(field, f"lists joint {v} more than once")
        out.append(v)
    return tuple(out)


def _parse_batch(t: dict[str, Any], task: TaskConfig, n: int) -> BatchConfig:
    _check_keys(t, "batch", BatchConfig)
    raw = t.get("tasks")
    if raw is None:
        return BatchConfig()
    if not isinstance(raw, list) or not all(isinstance(x, Mapping) for x in raw):
        raise ConfigError("batch.tasks", "must be an array of tables ([[batch.tasks]])")
    if raw and task.circle is not None:
        raise ConfigError(
            "batch.tasks", "only point-to-point tasks can be batched, not [task.circle]"
        )
    what = f"{n} angles in degrees, one per joint"
    tasks = []
    for i, entry in enumerate(raw):
        p = f"batch.tasks[{i}]"
        entry = dict(entry)
        _check_keys(entry, p, BatchTask)
        vectors = {}
        for key in ("start_deg", "target_deg"):
            if entry.get(key) is None:
                raise ConfigError(f"{p}.{key}", f"required: {what}")
            vectors[key] = _vector(f"{p}.{key}", entry[key], n, what)
        duration = None
        if entry.get("duration_s") is not None:
            duration = _number(entry, p, "duration_s", 0.0, gt=0.0)
            if duration != task.duration_s:
                raise ConfigError(f"{p}.duration_s", f"must equal task.duration_s = "
                                  f"{task.duration_s:g} s (the tasks of a batch are simulated "
                                  f"in one call, step for step), got {duration!r}")
        tasks.append(BatchTask(vectors["start_deg"], vectors["target_deg"], duration))
    return BatchConfig(tasks=tuple(tasks))


# --------------------------------------------------------------------------------------------
# Field helpers. Each raises ConfigError("<prefix>.<key>", ...) on a bad value.


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def _table(value: Any, field: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(field, f"must be a table, got {_describe(value)}")
    return dict(value)


def _check_keys(table: Mapping[str, Any], prefix: str, allowed: Any) -> None:
    if dataclasses.is_dataclass(allowed):
        names = [f.name for f in dataclasses.fields(allowed)]
    else:
        names = list(allowed)
    for key in table:
        if key not in names:
            field = f"{prefix}.{key}" if prefix else str(key)
            raise ConfigError(field, f"unknown key; allowed: {', '.join(names)}")


def _describe(value: Any) -> str:
    if isinstance(value, bool):
        return f"boolean {str(value).lower()}"
    if isinstance(value, str):
        return f"string {value!r}"
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, list | tuple):
        return "a list"
    return f"{type(value).__name__} {value!r}"


def _bounds_text(gt=None, ge=None, lt=None, le=None) -> str:
    def show(x):  # integers in full (a seed bound of 4294967295, not 4.29497e+09)
        return str(x) if isinstance(x, int) else f"{x:g}"

    parts = []
    if gt is not None:
        parts.append(f"> {show(gt)}")
    if ge is not None:
        parts.append(f">= {show(ge)}")
    if lt is not None:
        parts.append(f"< {show(lt)}")
    if le is not None:
        parts.append(f"<= {show(le)}")
    return " and ".join(parts)


def _in_bounds(x: float, gt=None, ge=None, lt=None, le=None) -> bool:
    return not (
        (gt is not None and not x > gt)
        or (ge is not None and not x >= ge)
        or (lt is not None and not x < lt)
        or (le is not None and not x <= le)
    )


def _as_float(field: str, value: Any, kind: str = "a number") -> float:
    # bool is a subclass of int in Python; a TOML `true` is never a number.
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(field, f"must be {kind}, got {_describe(value)}")
    x = float(value)
    if not math.isfinite(x):
        raise ConfigError(field, f"must be a finite number, got {value!r}")
    return x


def _number(t: Mapping[str, Any], prefix: str, key: str, default: float, **bounds) -> float:
    field = f"{prefix}.{key}"
    value = t.get(key)
    if value is None:
        return float(default)
    bound = _bounds_text(**bounds)
    x = _as_float(field, value, f"a number {bound}".strip())
    if not _in_bounds(x, **bounds):
        raise ConfigError(field, f"must be {bound}, got {x!r}")
    return x


def _integer(t: Mapping[str, Any], prefix: str, key: str, default: int, also: str = "",
             **bounds) -> int:
    """``t[key]`` checked as an integer within ``bounds`` (``default`` where absent); ``also``
    names what else the field takes, for the message."""
    field = f"{prefix}.{key}"
    value = t.get(key)
    if value is None:
        return int(default)
    bound = f"{_bounds_text(**bounds)} {also}".strip()
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(field, f"must be an integer {bound}, got {_describe(value)}".strip())
    if not _in_bounds(value, **bounds):
        raise ConfigError(field, f"must be an integer {bound}, got {value}")
    return int(value)


def _string(t: Mapping[str, Any], prefix: str, key: str, default: str) -> str:
    value = t.get(key)
    if value is None:
        return default
    if not isinstance(value, str):
        raise ConfigError(f"{prefix}.{key}", f"must be a string, got {_describe(value)}")
    return value


def _choice(
    t: Mapping[str, Any], prefix: str, key: str, default: str, allowed: Sequence[str]
) -> str:
    value = _string(t, prefix, key, default)
    if value not in allowed:
        raise ConfigError(
            f"{prefix}.{key}", f"must be one of {', '.join(map(repr, allowed))}, got {value!r}"
        )
    return value


def _vector(field: str, value: Any, n: int | None, what: str, **bounds) -> tuple[float, ...]:
    if not isinstance(value, list | tuple):
        raise ConfigError(field, f"must be a list of numbers ({what}), got {_describe(value)}")
    if n is not None and len(value) != n:
        raise ConfigError(field, f"needs {n} values ({what}), got {len(value)}")
    if n is None and not value:
        raise ConfigError(field, f"must not be empty ({what})")
    out = []
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ConfigError(
                field, f"must be a list of numbers ({what}), got {_describe(v)} at [{i}]"
            )
        x = float(v)
        if not math.isfinite(x):
            raise ConfigError(field, f"values must be finite, got {v!r} at [{i}]")
        if not _in_bounds(x, **bounds):
            raise ConfigError(field, f"values must be {_bounds_text(**bounds)}, got {x:g} at [{i}]")
        out.append(x)
    return tuple(out)


def _string_list(field: str, value: Any) -> tuple[str, ...]:
    if not isinstance(value, list | tuple) or not value:
        raise ConfigError(field, "must be a non-empty list of joint names")
    for v in value:
        if not isinstance(v, str) or not v:
            raise ConfigError(field, f"must list joint names (strings), got {_describe(v)}")
    if len(set(value)) != len(value):
        raise ConfigError(field, "lists a joint more than once")
    return tuple(value)


@functools.cache
def _builtin_joint_names(model: str) -> tuple[str, ...]:
    """Hinge joint names of a built-in MJCF, in file order."""
    import xml.etree.ElementTree as ET

    from flexjax.robot import builtin_path

    root = ET.parse(builtin_path(model)).getroot()
    return tuple(j.get("name", "") for j in root.iter("joint") if j.get("type", "hinge") == "hinge")


def _known_joint_names(robot: RobotConfig) -> tuple[str, ...] | None:
    """Active joint names where they are known before loading the model, else None."""
    if robot.joints is not None:
        return robot.joints
    if robot.is_builtin:
        return _builtin_joint_names(robot.model)
    return None


def _joint_index(field: str, joint: Any, n: int, names: Sequence[str] | None) -> int:
    """0-based index of a joint given as a 1-based index or a name."""
    if isinstance(joint, bool) or not isinstance(joint, int | str):
        raise ConfigError(
            field, f"entries must be 1-based joint indices or names, got {_describe(joint)}"
        )
    if isinstance(joint, int):
        if not 1 <= joint <= n:
            raise ConfigError(field, f"joint {joint} does not exist: indices are 1..{n}")
        return joint - 1
    if names is None:
        return -1  # a model file's names are checked once it is loaded
    if joint not in names:
        raise ConfigError(field, f"no joint named {joint!r} (have: {', '.join(names)})")
    return list(names).index(joint)
