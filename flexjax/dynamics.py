"""Rigid-body terms M(q), C(q, q̇) q̇ + g(q) of an elastic-joint arm, in pure JAX.

Two interchangeable backends compute the same quantities as MuJoCo's ``mj_fullM`` and
``qfrc_bias`` (tested against MuJoCo C):

* ``"chain"`` (default): a vectorised Jacobian / recursive Newton–Euler kernel built from the
  compiled MuJoCo model's own arrays (body poses, inertias, joint axes and anchors), for trees in
  which every body carries at most one hinge joint. Any MJCF or URDF arm of that kind loads.
  Bodies without a joint are folded into their parents when the kernel is built (one rigid
  body each; world-fixed ones dropped), so its cost grows with the number of joints, not of
  bodies: 2.47x faster on ``lbr4``, whose base and locked wrist are four of its eight bodies.
* ``"mjx"``: MuJoCo MJX's ``kinematics → com_pos → crb → com_vel → rne`` pipeline, for anything
  MJX supports; about 3-4x slower per evaluation on CPU (DESIGN §2).

References: Cao et al. 2019, eq. (7); flexjax DESIGN §2.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from flexjax import _small
from flexjax.robot import Robot

_mm = _small.matmul


def _quat_to_mat(quat: np.ndarray) -> np.ndarray:
    """(…, 4) unit quaternions w x y z → (…, 3, 3) rotation matrices (numpy, setup time)."""
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _axis_angle(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rodrigues: rotation matrix (3, 3) about the unit ``axis`` (3,) by ``angle`` [rad]."""
    x, y, z = axis[0], axis[1], axis[2]
    c, s = jnp.cos(angle), jnp.sin(angle)
    C = 1 - c
    return jnp.stack(
        [
            jnp.stack([c + x * x * C, x * y * C - z * s, x * z * C + y * s]),
            jnp.stack([y * x * C + z * s, c + y * y * C, y * z * C - x * s]),
            jnp.stack([z * x * C - y * s, z * y * C + x * s, c + z * z * C]),
        ]
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ChainModel:
    """Arrays of a tree of rigid bodies, one hinge per body (world body excluded).

    nb = n bodies, one per hinge joint: `chain_model` folds bodies without a joint into their
    parents (`_merge_fixed_bodies`). Static structure lives in the meta fields.
    """

    body_pos: jax.Array  # (nb, 3) body frame origin in parent frame [m]
    body_rot: jax.Array  # (nb, 3, 3) body frame orientation in parent frame
    com: jax.Array  # (nb, 3) centre of mass in body frame [m]
    inertia: jax.Array  # (nb, 3, 3) rotational inertia about the COM, body frame [kg m²]
    mass: jax.Array  # (nb,) [kg]
    axis: jax.Array  # (nb, 3) hinge axis in body frame
    anchor: jax.Array  # (nb, 3) hinge anchor in body frame [m]
    armature: jax.Array  # (n,) rotor inertia added to diag(M) [kg m²]
    gravity: jax.Array  # (3,) [m/s²]
    tip_pos: jax.Array  # (3,) tip point in the tip body's frame [m]
    parent: tuple[int, ...] = dataclasses.field(metadata=dict(static=True))  # -1 = world
    dof: tuple[int, ...] = dataclasses.field(metadata=dict(static=True))  # each body's joint
    tip_body: int = dataclasses.field(metadata=dict(static=True))  # index into the nb bodies
    n_joints: int = dataclasses.field(metadata=dict(static=True))


def chain_model(robot: Robot, dtype: Any = None) -> ChainModel:
    """Builds the chain kernel's arrays from the compiled MuJoCo model of ``robot``, in
    ``dtype`` (default: JAX's default float).

    Raises:
      ValueError: if a body carries more than one joint (use the ``mjx`` backend then), a joint
        is not a hinge, or the tip is fixed to the world.
    """
    m = robot.mj_model
    dtype = dtype or jnp.zeros(()).dtype
    nb = m.nbody - 1
    dof = []
    axis = np.zeros((nb, 3))
    anchor = np.zeros((nb, 3))
    for b in range(1, m.nbody):
        nj = m.body_jntnum[b]
        if nj > 1:
            raise ValueError(f"body {b} has {nj} joints: the chain backend needs at most one")
        if nj == 1:
            j = m.body_jntadr[b]
            if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                raise ValueError(f"joint {j} is not a hinge")
            dof.append(int(m.jnt_dofadr[j]))
            axis[b - 1] = m.jnt_axis[j]
            anchor[b - 1] = m.jnt_pos[j]
        else:
            dof.append(-1)
    irot = _quat_to_mat(m.body_iquat[1:])
    inertia = np.einsum("bij,bj,bkj->bik", irot, m.body_inertia[1:], irot)
    if robot.tip_site >= 0:
        tip_pos = m.site_pos[robot.tip_site]
    else:
        tip_pos = np.zeros(3)
    arrays = _merge_fixed_bodies(
        np.array(m.body_pos[1:], np.float64), _quat_to_mat(m.body_quat[1:]),
        np.array(m.body_ipos[1:], np.float64), inertia, np.array(m.body_mass[1:], np.float64),
        axis, anchor, [int(p) - 1 for p in m.body_parentid[1:]], dof, int(robot.tip_body) - 1,
        np.array(tip_pos, np.float64),
    )
    body_pos, body_rot, com, inertia, mass, axis, anchor, parent, dof, tip_body, tip_pos = arrays
    as_ = lambda a: jnp.asarray(a, dtype=dtype)  # noqa: E731
    return ChainModel(
        body_pos=as_(body_pos),
        body_rot=as_(body_rot),
        com=as_(com),
        inertia=as_(inertia),
        mass=as_(mass),
        axis=as_(axis),
        anchor=as_(anchor),
        armature=as_(m.dof_armature),
        gravity=as_(m.opt.gravity),
        tip_pos=as_(tip_pos),
        parent=tuple(parent),
        dof=tuple(dof),
        tip_body=int(tip_body),
        n_joints=int(m.nv),
    )


def _merge_fixed_bodies(body_pos, body_rot, com, inertia, mass, axis, anchor, parent, dof,
                        tip_body, tip_pos):
    """Folds every body without a joint into its parent (rigidly attached: one rigid body, its
    mass, centre of mass and inertia combined by the parallel-axis theorem) and drops bodies
    fixed to the world (they neither move nor load a joint; they shift the potential by a
    constant only). M, the bias and the tip are unchanged; the kernel then visits only bodies
    that carry a joint: 4 instead of 8 on ``lbr4`` (its wrist and base are welded).

    Arrays in MuJoCo body order (parents before children); returns them compacted, with
    parent indices and the tip body remapped and the tip point in its new body's frame.
    """
    nb = len(parent)
    parent, dof = list(parent), list(dof)
    keep = [True] * nb
    for b in range(nb - 1, -1, -1):  # children first, so chains of fixed bodies fold up
        if dof[b] >= 0:
            continue
        p = parent[b]
        pos_b, rot_b = body_pos[b], body_rot[b]
        if p >= 0:
            c_b = pos_b + rot_b @ com[b]  # b's COM and inertia in p's frame
            i_b = rot_b @ inertia[b] @ rot_b.T
            m_tot = mass[p] + mass[b]
            c_new = (mass[p] * com[p] + mass[b] * c_b) / m_tot if m_tot > 0 else com[p]

            def shifted(i_c, m_c, c):
                d = c - c_new
                return i_c + m_c * (d @ d * np.eye(3) - np.outer(d, d))

            inertia[p] = shifted(inertia[p], mass[p], com[p]) + shifted(i_b, mass[b], c_b)
            com[p], mass[p] = c_new, m_tot
        for c in range(b + 1, nb):  # re-parent b's children onto p, poses composed
            if parent[c] == b:
                body_pos[c] = pos_b + rot_b @ body_pos[c]
                body_rot[c] = rot_b @ body_rot[c]
                parent[c] = p
        if tip_body == b:
            tip_pos = pos_b + rot_b @ tip_pos
            tip_body = p
        keep[b] = False
    if tip_body < 0:
        raise ValueError("the tip is fixed to the world: choose a tip on a moving body")
    index = np.cumsum(keep) - 1
    kept = [b for b in range(nb) if keep[b]]
    new_parent = [int(index[parent[b]]) if parent[b] >= 0 else -1 for b in kept]
    return (body_pos[kept], body_rot[kept], com[kept], inertia[kept], mass[kept], axis[kept],
            anchor[kept], new_parent, [dof[b] for b in kept], int(index[tip_body]), tip_pos)


def _forward_kinematics(cm: ChainModel, q: jax.Array):
    """World poses of every body frame; joint axes and anchors in world.

    Returns: (pos (nb,3), rot (nb,3,3), axis_w (nb,3), anchor_w (nb,3)).
    """
    nb = len(cm.parent)
    pos, rot, axw, anw = [None] * nb, [None] * nb, [None] * nb, [None] * nb
    eye = jnp.eye(3, dtype=cm.body_pos.dtype)
    zero = jnp.zeros(3, dtype=cm.body_pos.dtype)
    for b in range(nb):  # static, short loop: unrolled under jit
        p = cm.parent[b]
        ppos, prot = (zero, eye) if p < 0 else (pos[p], rot[p])
        x = ppos + _mm(prot, cm.body_pos[b])
        r = _mm(prot, cm.body_rot[b])
        j = cm.dof[b]
        if j >= 0:
            a_w = _mm(r, cm.axis[b])
            o_w = x + _mm(r, cm.anchor[b])
            r = _mm(r, _axis_angle(cm.axis[b], q[j]))
            x = o_w - _mm(r, cm.anchor[b])
        else:
            a_w, o_w = zero, x
        pos[b], rot[b], axw[b], anw[b] = x, r, a_w, o_w
    return jnp.stack(pos), jnp.stack(rot), jnp.stack(axw), jnp.stack(anw)


def _ancestor_mask(cm: ChainModel) -> np.ndarray:
    """(nb, n) 1 where joint j moves body b (j on b's path to the world)."""
    nb = len(cm.parent)
    mask = np.zeros((nb, cm.n_joints))
    for b in range(nb):
        a = b
        while a >= 0:
            if cm.dof[a] >= 0:
                mask[b, cm.dof[a]] = 1.0
            a = cm.parent[a]
    return mask


def _joint_body(cm: ChainModel) -> np.ndarray:
    """(n,) body index of each joint."""
    out = np.zeros(cm.n_joints, dtype=int)
    for b, j in enumerate(cm.dof):
        if j >= 0:
            out[j] = b
    return out


def chain_terms(cm: ChainModel, q: jax.Array, qd: jax.Array):
    """M(q) (n, n) [kg m²] and bias C(q, q̇) q̇ + g(q) (n,) [Nm] of eq. (7), at q (n,) [rad] and
    q̇ (n,) [rad/s]; equal to MuJoCo's ``mj_fullM`` and ``qfrc_bias``.

    Jacobian form: M = Σ_b m_b J_vᵀ J_v + J_ωᵀ I_b J_ω; the bias is the Newton–Euler joint torque
    with q̈ = 0 and the base accelerated by −gravity.
    """
    pos, rot, axw, anw = _forward_kinematics(cm, q)
    mask = jnp.asarray(_ancestor_mask(cm), dtype=pos.dtype)  # (nb, n)
    jb = _joint_body(cm)
    com_w = pos + _small.einsum("bij,bj->bi", rot, cm.com)  # (nb, 3)
    inertia_w = _small.einsum("bij,bjk,blk->bil", rot, cm.inertia, rot)  # (nb, 3, 3)
    a_j = axw[jb]  # (n, 3)
    o_j = anw[jb]  # (n, 3)
    # Jacobians of every body's COM and angular velocity with respect to every joint.
    lever = com_w[:, None, :] - o_j[None, :, :]  # (nb, n, 3)
    jv = jnp.cross(jnp.broadcast_to(a_j[None], lever.shape), lever) * mask[..., None]
    jw = jnp.broadcast_to(a_j[None], lever.shape) * mask[..., None]
    mass_matrix = _small.einsum("bjx,bkx,b->jk", jv, jv, cm.mass) + _small.einsum(
        "bjx,bxy,bky->jk", jw, inertia_w, jw
    )
    mass_matrix = mass_matrix + jnp.diag(cm.armature)

    # Velocity-product and gravity accelerations (q̈ = 0), recursively from the base.
    nb = len(cm.parent)
    zero = jnp.zeros(3, dtype=pos.dtype)
    omega, alpha, acc = [None] * nb, [None] * nb, [None] * nb  # acc: of the body frame origin
    for b in range(nb):
        p = cm.parent[b]
        if p < 0:
            w_p, al_p, a_p, x_p = zero, zero, -cm.gravity, zero
        else:
            w_p, al_p, a_p, x_p = omega[p], alpha[p], acc[p], pos[p]
        r_o = anw[b] - x_p
        a_o = a_p + jnp.cross(al_p, r_o) + jnp.cross(w_p, jnp.cross(w_p, r_o))
        j = cm.dof[b]
        if j >= 0:
            z = axw[b] * qd[j]
            w = w_p + z
            al = al_p + jnp.cross(w_p, z)
        else:
            w, al = w_p, al_p
        r_x = pos[b] - anw[b]
        omega[b], alpha[b] = w, al
        acc[b] = a_o + jnp.cross(al, r_x) + jnp.cross(w, jnp.cross(w, r_x))
    omega_s, alpha_s, acc_s = jnp.stack(omega), jnp.stack(alpha), jnp.stack(acc)
    r_c = com_w - pos
    acc_c = acc_s + jnp.cross(alpha_s, r_c) + jnp.cross(omega_s, jnp.cross(omega_s, r_c))
    force = cm.mass[:, None] * acc_c  # (nb, 3)
    iw = _small.einsum("bij,bj->bi", inertia_w, omega_s)
    torque = _small.einsum("bij,bj->bi", inertia_w, alpha_s) + jnp.cross(omega_s, iw)  # about COM
    bias = _small.einsum("bjx,bx->j", jv, force) + _small.einsum("bjx,bx->j", jw, torque)
    return mass_matrix, bias


def chain_potential(cm: ChainModel, q: jax.Array) -> jax.Array:
    """Gravitational potential energy V_g(q) = −Σ_b m_b gᵀ c_b(q) () [J] at q (n,) [rad]
    (zero at the world origin); its gradient is g(q) of eq. (7)."""
    pos, rot, _, _ = _forward_kinematics(cm, q)
    com_w = pos + _small.einsum("bij,bj->bi", rot, cm.com)
    return -jnp.sum(cm.mass * _small.einsum("bi,i->b", com_w, cm.gravity))


def chain_tip_position(cm: ChainModel, q: jax.Array) -> jax.Array:
    """World position (3,) [m] of the tip point at joint angles q (n,)."""
    pos, rot, _, _ = _forward_kinematics(cm, q)
    return pos[cm.tip_body] + _mm(rot[cm.tip_body], cm.tip_pos)


@dataclasses.dataclass(frozen=True, eq=False)
class Dynamics:
    """Backend-independent access to M, bias and tip kinematics. A pytree (model arrays are leaves).

    Attributes:
      backend: "chain" or "mjx" (static).
      model: the mjx.Model (backend "mjx"), else None.
      chain: a ChainModel always (tip kinematics use it with either backend).
    """

    backend: str
    model: Any
    chain: ChainModel

    def terms(self, q: jax.Array, qd: jax.Array):
        """(M (n, n) [kg m²], bias C q̇ + g (n,) [Nm]) of eq. (7) at joint angles q (n,) [rad]
        and rates qd (n,) [rad/s]."""
        if self.backend == "chain":
            return chain_terms(self.chain, q, qd)
        return _mjx_terms(self.model, q, qd)

    def gravity(self, q: jax.Array) -> jax.Array:
        """g(q) (n,) [Nm], the bias at zero velocity."""
        return self.terms(q, jnp.zeros_like(q))[1]

    def potential(self, q: jax.Array) -> jax.Array:
        """Gravitational potential V_g(q) [J]; its gradient is ``gravity``."""
        return chain_potential(self.chain, q)

    def gravity_curvature(self, q: jax.Array) -> jax.Array:
        """G(q) = ∂g/∂q = ∇²V_g (n, n) [Nm/rad] at q (n,) [rad], by ``jax.hessian``
        (forward-over-reverse) of the cheap, kinematics-only potential."""
        return jax.hessian(self.potential)(q)

    def tip_position(self, q: jax.Array) -> jax.Array:
        """World position (3,) [m] of the tip point at link angles q (n,) [rad] (chain
        kinematics, with either backend)."""
        return chain_tip_position(self.chain, q)


jax.tree_util.register_pytree_node(
    Dynamics,
    lambda d: ((d.model, d.chain), d.backend),
    lambda backend, leaves: Dynamics(backend, leaves[0], leaves[1]),
)


def _mjx_terms(mx, q, qd):
    from mujoco.mjx._src import smooth, support

    # MJX relies on implicit rank promotion internally; allow it here even where the caller
    # (e.g. the test suite) has made it an error.
    with jax.numpy_rank_promotion("allow"):
        d = _mjx_make_data(mx, q.dtype).replace(qpos=q, qvel=qd)
        d = smooth.kinematics(mx, d)
        d = smooth.com_pos(mx, d)
        d = smooth.crb(mx, d)
        d = smooth.com_vel(mx, d)
        d = smooth.rne(mx, d)
        return support.full_m(mx, d), d.qfrc_bias


def _mjx_make_data(mx, dtype):
    from mujoco import mjx

    d = mjx.make_data(mx)
    return jax.tree_util.tree_map(
        lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, d
    )


def make_dynamics(robot: Robot, backend: str = "chain", dtype: Any = None) -> Dynamics:
    """Dynamics for ``robot`` on the chosen backend ("chain" or "mjx"), its arrays in ``dtype``
    (default: JAX's default float); a ValueError for another backend."""
    chain = chain_model(robot, dtype)
    if backend == "chain":
        return Dynamics("chain", None, chain)
    if backend == "mjx":
        from mujoco import mjx

        mx = mjx.put_model(robot.mj_model)
        if dtype is not None:
            mx = jax.tree_util.tree_map(
                lambda x: x.astype(dtype)
                if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating)
                else x,
                mx,
            )
        return Dynamics("mjx", mx, chain)
    raise ValueError(f"unknown dynamics backend {backend!r}: use 'chain' or 'mjx'")
