"""Robot models: MJCF/URDF loading, elastic-joint selection, stiffness, MJX model.

References: Cao et al., "Trajectory Modified in Joint Space for Vibration Suppression of
Manipulator", eq. (7) (reduced Spong model); flexjax DESIGN §2.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from importlib import resources

import mujoco
import numpy as np

from flexjax.errors import ConfigError

#: Built-in models: name -> default stiffness K per joint [Nm/rad] (the file: `builtin_path`).
BUILTIN_STIFFNESS: dict[str, tuple[float, ...]] = {
    "lbr4": (10000.0, 10000.0, 5000.0, 5000.0),
    "iiwa7dof": (10000.0, 10000.0, 5000.0, 5000.0, 2000.0, 2000.0, 2000.0),
    "single": (2000.0,),
}
#: Built-in model name -> number of elastic joints.
BUILTIN_MODELS: dict[str, int] = {k: len(v) for k, v in BUILTIN_STIFFNESS.items()}


@dataclasses.dataclass(frozen=True, eq=False)
class Robot:
    """A compiled arm whose selected hinge joints are elastic and driven (Spong model).

    Attributes:
      name: model name (built-in name or file stem).
      mj_model: compiled MuJoCo model holding only the active joints (others welded).
      spec_xml: MJCF text of ``mj_model`` without actuators (for export).
      joint_names: names of the n active joints, in generalised-coordinate order.
      stiffness: (n,) joint stiffness K [Nm/rad].
      damping: (n,) spring-parallel damping D [Nm s/rad] acting on (θ̇ − q̇).
      tip_site: id of the tip site in ``mj_model``, or -1 to use the last body's frame.
      tip_body: id of the body carrying the tip.
      model_joint_names: every hinge joint of the model file, in its order (the active ones and
        those ``joints`` locked).
      joint_range: (n, 2) each active joint's range in the model file [rad] (−inf, inf where
        the file sets none). The simulation ignores it (the Spong model has no limits); the
        optimiser's report checks the commanded trajectory against it.
    """

    name: str
    mj_model: mujoco.MjModel
    spec_xml: str
    joint_names: tuple[str, ...]
    stiffness: np.ndarray
    damping: np.ndarray
    tip_site: int
    tip_body: int
    model_joint_names: tuple[str, ...] = ()
    joint_range: np.ndarray | None = None  # (n, 2) [rad] the file's limits, ±inf where none

    @property
    def n_joints(self) -> int:
        """n, the number of elastic (actuated) joints."""
        return len(self.joint_names)

    def with_stiffness(self, stiffness: Sequence[float]) -> Robot:
        """A copy with K replaced by ``stiffness`` (n,) [Nm/rad]; a ConfigError
        (``robot.stiffness``) unless n finite values > 0."""
        k = _check_vector("robot.stiffness", stiffness, self.n_joints, positive=True)
        return dataclasses.replace(self, stiffness=k)


def _check_vector(field: str, value, n: int, positive: bool = False, nonneg: bool = False):
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(field, f"must be a list of {n} numbers") from None
    if arr.shape[0] != n:
        raise ConfigError(field, f"needs {n} values (one per active joint), got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(field, "values must be finite")
    if positive and np.any(arr <= 0):
        raise ConfigError(field, "values must be > 0")
    if nonneg and np.any(arr < 0):
        raise ConfigError(field, "values must be >= 0")
    return arr


def builtin_path(name: str) -> str:
    """Path of the packaged MJCF file ``models/<name>.xml`` of a built-in robot."""
    return str(resources.files("flexjax") / "models" / f"{name}.xml")


def _joint_ranges(spec) -> dict[str, tuple[float, float]]:
    """Each joint's range [rad] as the file limits it: ``limited="true"``, or ``"auto"`` with a
    range given (MuJoCo's autolimits); (−inf, inf) where it is not limited. Ranges are in the
    file's angle unit (``<compiler angle>``, degrees by default)."""
    scale = np.pi / 180.0 if spec.compiler.degree else 1.0
    out = {}
    for j in spec.joints:
        lo, hi = (float(x) for x in np.asarray(j.range, dtype=np.float64)[:2])
        limited = (j.limited == mujoco.mjtLimited.mjLIMITED_TRUE or (
            j.limited == mujoco.mjtLimited.mjLIMITED_AUTO and spec.compiler.autolimits
            and lo < hi))
        out[j.name] = (lo * scale, hi * scale) if limited else (-np.inf, np.inf)
    return out


def load_robot(
    model: str = "lbr4",
    stiffness: Sequence[float] | None = None,
    damping: Sequence[float] | None = None,
    joints: Sequence[str] | None = None,
    tip: str | None = None,
) -> Robot:
    """Loads a built-in model or an MJCF/URDF file as an elastic-joint arm.

    Args:
      model: built-in name (``lbr4``, ``iiwa7dof``, ``single``) or a path to an MJCF or URDF file.
      stiffness: (n,) K per active joint [Nm/rad]; optional for built-ins.
      damping: (n,) spring-parallel damping [Nm s/rad]; default zeros.
      joints: names of the elastic, driven joints; default every hinge joint. Other hinge joints
        are locked (their body welded to its parent at the joint's reference angle).
      tip: name of the tip site; default the site ``tip`` if present, else the last body's frame.

    Raises:
      ConfigError: naming the field (``robot.model``, ``robot.stiffness``, ...) on bad input.
    """
    if model in BUILTIN_MODELS:
        path, name = builtin_path(model), model
    else:
        if not (model.endswith(".xml") or model.endswith(".urdf") or os.path.sep in model):
            raise ConfigError(
                "robot.model",
                f"unknown robot {model!r}: use one of {', '.join(BUILTIN_MODELS)} "
                "or a path to an MJCF (.xml) or URDF (.urdf) file",
            )
        if not os.path.isfile(model):
            raise ConfigError("robot.model", f"file not found: {model}")
        path, name = model, os.path.splitext(os.path.basename(model))[0]
    try:
        spec = mujoco.MjSpec.from_file(path)
    except Exception as err:  # MuJoCo raises ValueError with a multi-line message
        # MuJoCo's first line may be a bare heading ("XML parse error 14:"): its lines joined.
        text = "; ".join(line.strip() for line in str(err).strip().splitlines() if line.strip())
        text = text.replace(":;", ":") or type(err).__name__
        raise ConfigError("robot.model", f"cannot load {path}: {text}") from None

    all_joints = list(spec.joints)
    for j in all_joints:
        if j.type not in (mujoco.mjtJoint.mjJNT_HINGE,) and (joints is None or j.name in joints):
            if joints is None and j.type == mujoco.mjtJoint.mjJNT_FREE:
                raise ConfigError("robot.model", f"joint {j.name!r} is a free joint: fix the base")
            if joints is not None:
                raise ConfigError("robot.joints", f"joint {j.name!r} is not a hinge joint")
    hinge_names = [j.name for j in all_joints if j.type == mujoco.mjtJoint.mjJNT_HINGE]
    if joints is None:
        active = hinge_names
    else:
        if isinstance(joints, str):
            raise ConfigError("robot.joints", f"must be a list of joint names, got {joints!r}")
        active = list(joints)
        if not active:
            raise ConfigError("robot.joints", "must name at least one hinge joint")
        if len(set(active)) != len(active):
            twice = next(j for j in active if active.count(j) > 1)
            raise ConfigError("robot.joints", f"lists {twice!r} more than once")
        for jn in active:
            if jn not in hinge_names:
                raise ConfigError(
                    "robot.joints", f"no hinge joint named {jn!r} (have: {', '.join(hinge_names)})"
                )
    if not active:
        raise ConfigError("robot.model", "the model has no hinge joint to make elastic")
    for j in all_joints:
        if j.name not in active:
            spec.delete(j)
    ranges = _joint_ranges(spec)  # read before the limits are switched off below
    # The elastic model supplies its own spring and damper; joint-level passive terms, limits and
    # contacts of the file would make MuJoCo's replay differ from the Spong model.
    for j in spec.joints:
        for attr in ("damping", "stiffness", "frictionloss"):
            setattr(j, attr, np.zeros_like(np.asarray(getattr(j, attr), dtype=np.float64)))
        j.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    for a in list(spec.actuators):
        spec.delete(a)
    spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    try:
        mj_model = spec.compile()
    except Exception as err:
        raise ConfigError("robot.model",
                          f"cannot compile {path}: {str(err).splitlines()[0]}") from None
    # Reorder the active list to generalised-coordinate order.
    order = sorted(active, key=lambda jn: mj_model.jnt_dofadr[mj_model.joint(jn).id])
    n = len(order)
    if stiffness is None:
        if model not in BUILTIN_MODELS:
            raise ConfigError("robot.stiffness", f"required for this model: {n} values in Nm/rad")
        defaults = dict(zip(hinge_names, BUILTIN_STIFFNESS[model]))
        stiffness = [defaults[jn] for jn in order]
    k = _check_vector("robot.stiffness", stiffness, n, positive=True)
    d = np.zeros(n) if damping is None else _check_vector("robot.damping", damping, n, nonneg=True)

    if tip is None:
        sid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, "tip")
        tip_body = int(mj_model.site_bodyid[sid]) if sid >= 0 else mj_model.nbody - 1
    else:
        sid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, tip)
        if sid < 0:
            raise ConfigError("robot.tip", f"no site named {tip!r} in the model")
        tip_body = int(mj_model.site_bodyid[sid])
    return Robot(
        name=name,
        mj_model=mj_model,
        spec_xml=spec.to_xml(),
        joint_names=tuple(order),
        stiffness=k,
        damping=d,
        tip_site=int(sid),
        tip_body=int(tip_body),
        model_joint_names=tuple(hinge_names),
        joint_range=np.array([ranges[jn] for jn in order], dtype=np.float64),
    )


def export_mjcf(robot: Robot) -> str:
    """MJCF of the robot with the elastic joints as MuJoCo actuators, for replay in MuJoCo C.

    A ``position`` actuator of kp = K per joint, driven with ctrl = θ(t), applies exactly
    K (θ − q); where damping D > 0, a ``velocity`` actuator of kv = D driven with ctrl = θ̇(t)
    adds D (θ̇ − q̇). Actuator order: all position actuators, then the velocity actuators.
    """
    spec = mujoco.MjSpec.from_string(robot.spec_xml)
    for jn, kp in zip(robot.joint_names, robot.stiffness):
        act = spec.add_actuator(name=f"spring_{jn}", target=jn, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=float(kp))
    for jn, kv in zip(robot.joint_names, robot.damping):
        if kv > 0:
            act = spec.add_actuator(name=f"damper_{jn}", target=jn,
                                    trntype=mujoco.mjtTrn.mjTRN_JOINT)
            act.set_to_velocity(kv=float(kv))
    spec.compile()
    return spec.to_xml()
