"""Lane-major batch simulation (experimental): one step of a batch as elementwise lane arithmetic.

``simulate_batch`` and ``simulate_batch_pallas`` return what ``jax.vmap(simulate)`` returns (the
same Gauss–Legendre step, frozen Newton matrix, predictor and metrics; equal to round-off,
tests/test_lanes.py), computed differently. Under ``vmap`` every step's small matrix products,
reductions and the batched LU of the Newton matrix become separate kernels (dozens per step on a
GPU), each reading and writing the batch's intermediates from memory. Here every scalar of one
lane (a joint angle, one entry of M(q), one entry of the LU factors) is an array over the lanes,
so the step is one elementwise program without reductions; model constants (zero axis
components, identity rotations, the tableau, h) are folded while tracing, so only the arithmetic
that depends on the lane is left (6,054 operations per GL3 step for ``lbr4``,
benchmarks/bench_triton_compile.py).

The Newton system is solved as ``gauss_step`` solves it (``integrate.NEWTON_SOLVER``): by
default in A's eigenbasis, one real and one complex n × n LU for gl3 (complex numbers as (re, im)
pairs of lane scalars); the stages and Newton iterations can be loops inside the step
(``loop``), so that a program holds one stage's arithmetic, not s of them.

Measured (benchmarks/RESULTS.md): as an XLA scan with the stages unrolled, the program is fast
for one joint (11× the vmapped scan on the CPU) and pathological for four (XLA splits the step
into a dozen fusions that each recompute the shared values: 500× slower). As one Pallas kernel,
the time loop inside and the lanes' state in registers: session 4's version took more than
2 minutes to compile through Triton on an H100. Its compile is now measured without a GPU
(benchmarks/bench_triton_compile.py: lowered for CUDA here, compiled by upstream Triton for
sm_90): one tensor load and one store per program instead of one per row, the stages looped and
the eigenbasis solve took it from minutes to seconds. Its GPU throughput is not measured yet.
CP-PSO runs it with ``simulation.kernel = "pallas"`` (the default is the vmapped scan).

Two layouts (``layout``): "lanes", one thread per lane, which issues the whole step (s stage
evaluations in series); "stages" (``gauss_step_stages``), one thread per (lane, stage), so a
thread issues about one stage evaluation a step (2.4× fewer operations for gl3) and the lanes'
count of threads is multiplied by S: for batches too small to fill the device (CP-PSO
``simulation.kernel = "pallas-stages"``).

Values here are *lane scalars*: a Python ``float`` (a constant, folded) or an array of the batch
shape (e.g. (B,)). Vectors are 3-tuples, matrices 3-tuples of rows, n-vectors Python lists.

References: Cao et al. 2019, eqs. (7), (9)–(10); flexjax DESIGN §2–3; Hairer & Wanner, Solving
ODEs II, §IV.8 (simplified Newton).
"""

from __future__ import annotations

import operator
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from flexjax import integrate, rollout
from flexjax.dynamics import ChainModel, _ancestor_mask, _joint_body
from flexjax.integrate import _eigenbasis, _extrapolation_matrix, tableau_for_stages

# --------------------------------------------------------------------------- lane-scalar algebra


def _const(x) -> bool:
    return isinstance(x, float)


#: Whether :func:`_binary` binds ``lax`` primitives directly where it can (off: ``jnp``'s
#: operators throughout; the traced program is the same, tests/test_cpu_kernel.py).
LAX_FAST_PATH = True


def _binary(primitive, fallback, a, b):
    """``fallback(a, b)`` of two lane scalars, as ``primitive`` (``lax.add``, ...) bound
    directly where ``jnp`` would bind just that: a Python float with a floating JAX array (a
    tracer, while tracing), the float made a scalar of the array's dtype as ``jnp`` makes it
    (``lax`` would make it float64), or two JAX arrays of one shape and dtype. Two floats,
    NumPy values and anything that broadcasts or promotes go through ``fallback``. Why: a step
    is thousands of these, and skipping ``jnp``'s dispatch traces experiment A's lane program
    in 0.6 s instead of 1.0 s."""
    if LAX_FAST_PATH:
        if _const(a):
            if isinstance(b, jax.Array) and b.dtype.kind == "f":
                return primitive(np.asarray(a, b.dtype), b)
        elif _const(b):
            if isinstance(a, jax.Array) and a.dtype.kind == "f":
                return primitive(a, np.asarray(b, a.dtype))
        elif (isinstance(a, jax.Array) and isinstance(b, jax.Array) and a.shape == b.shape
              and a.dtype == b.dtype):
            return primitive(a, b)
    return fallback(a, b)


def add(a, b):
    if _const(a) and a == 0.0:
        return b
    if _const(b) and b == 0.0:
        return a
    return _binary(lax.add, operator.add, a, b)


def sub(a, b):
    if _const(b) and b == 0.0:
        return a
    if _const(a) and a == 0.0:
        return -b
    return _binary(lax.sub, operator.sub, a, b)


def mul(a, b):
    if _const(b) and not _const(a):
        a, b = b, a  # the constant first, so one set of folds serves both orders
    if _const(a):
        if a == 0.0:
            return 0.0
        if a == 1.0:
            return b
        if a == -1.0:
            return -b
    return _binary(lax.mul, operator.mul, a, b)


def total(terms):
    """Σ terms, constants folded (0.0 for an empty sum)."""
    out = 0.0
    for t in terms:
        out = add(out, t)
    return out


def vadd(a, b):
    return tuple(add(x, y) for x, y in zip(a, b))


def vsub(a, b):
    return tuple(sub(x, y) for x, y in zip(a, b))


def vscale(s, v):
    return tuple(mul(s, x) for x in v)


def dot(a, b):
    return total(mul(x, y) for x, y in zip(a, b))


def cross(a, b):
    return (
        sub(mul(a[1], b[2]), mul(a[2], b[1])),
        sub(mul(a[2], b[0]), mul(a[0], b[2])),
        sub(mul(a[0], b[1]), mul(a[1], b[0])),
    )


def matvec(m, v):
    return tuple(dot(row, v) for row in m)


def transpose(m):
    return tuple(tuple(m[r][c] for r in range(3)) for c in range(3))


def matmul(a, b):
    bt = transpose(b)
    return tuple(tuple(dot(row, col) for col in bt) for row in a)


ZERO3 = (0.0, 0.0, 0.0)
EYE3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def _entries(x, shape):
    """An array as nested tuples of lane scalars of ``shape``: Python floats when the array is
    concrete (so they fold), 0-d traced scalars when it is traced (e.g. batched over problems)."""
    if not isinstance(x, jax.core.Tracer):
        x = np.asarray(x, dtype=np.float64)

    def at(idx):
        if len(idx) == len(shape):
            return x[idx] if isinstance(x, jax.core.Tracer) else float(x[idx])
        return tuple(at(idx + (i,)) for i in range(shape[len(idx)]))

    return at(())


def _axis_angle(axis, c, s):
    """Rodrigues' rotation about the unit axis (3-tuple) with cos c and sin s of the angle."""
    x, y, z = axis
    C = sub(1.0, c)
    return (
        (add(c, mul(mul(x, x), C)), sub(mul(mul(x, y), C), mul(z, s)),
         add(mul(mul(x, z), C), mul(y, s))),
        (add(mul(mul(y, x), C), mul(z, s)), add(c, mul(mul(y, y), C)),
         sub(mul(mul(y, z), C), mul(x, s))),
        (sub(mul(mul(z, x), C), mul(y, s)), add(mul(mul(z, y), C), mul(x, s)),
         add(c, mul(mul(z, z), C))),
    )


# --------------------------------------------------------------------------- rigid-body terms


class LaneChain:
    """A ``ChainModel`` read once for lane-scalar evaluation (constants folded where concrete)."""

    def __init__(self, cm: ChainModel):
        self.cm = cm
        self.nb = len(cm.parent)
        self.n = cm.n_joints
        nb, n = self.nb, self.n
        self.body_pos = _entries(cm.body_pos, (nb, 3))
        self.body_rot = _entries(cm.body_rot, (nb, 3, 3))
        self.com = _entries(cm.com, (nb, 3))
        self.inertia = _entries(cm.inertia, (nb, 3, 3))
        self.axis = _entries(cm.axis, (nb, 3))
        self.anchor = _entries(cm.anchor, (nb, 3))
        self.mass = _entries(cm.mass, (nb,))
        self.armature = _entries(cm.armature, (n,))
        self.gravity = _entries(cm.gravity, (3,))
        self.tip_pos = _entries(cm.tip_pos, (3,))
        self.mask = _ancestor_mask(cm)
        self.joint_body = _joint_body(cm)

    def kinematics(self, q):
        """World pose of every body and joint axes/anchors, from joint angles q (list of n)."""
        cm = self.cm
        pos, rot, axw, anw = [None] * self.nb, [None] * self.nb, [None] * self.nb, [None] * self.nb
        for b in range(self.nb):
            p = cm.parent[b]
            ppos, prot = (ZERO3, EYE3) if p < 0 else (pos[p], rot[p])
            x = vadd(ppos, matvec(prot, self.body_pos[b]))
            r = matmul(prot, self.body_rot[b])
            j = cm.dof[b]
            if j >= 0:
                a_w = matvec(r, self.axis[b])
                o_w = vadd(x, matvec(r, self.anchor[b]))
                r = matmul(r, _axis_angle(self.axis[b], jnp.cos(q[j]), jnp.sin(q[j])))
                x = vsub(o_w, matvec(r, self.anchor[b]))
            else:
                a_w, o_w = ZERO3, x
            pos[b], rot[b], axw[b], anw[b] = x, r, a_w, o_w
        return pos, rot, axw, anw

    def tip_position(self, q):
        pos, rot, _, _ = self.kinematics(q)
        tb = self.cm.tip_body
        return vadd(pos[tb], matvec(rot[tb], self.tip_pos))

    def terms(self, q, qd):
        """M(q) (n × n nested lists) and bias C(q, q̇) q̇ + g(q) (list of n) [Nm]; the same
        Jacobian and Newton–Euler formulas as ``dynamics.chain_terms``, per lane."""
        cm, nb, n = self.cm, self.nb, self.n
        pos, rot, axw, anw = self.kinematics(q)
        jb = self.joint_body
        com_w = [vadd(pos[b], matvec(rot[b], self.com[b])) for b in range(nb)]
        inertia_w = [matmul(matmul(rot[b], self.inertia[b]), transpose(rot[b])) for b in range(nb)]
        a_j = [axw[jb[j]] for j in range(n)]
        o_j = [anw[jb[j]] for j in range(n)]
        jv = [[cross(a_j[j], vsub(com_w[b], o_j[j])) if self.mask[b, j] else ZERO3
               for j in range(n)] for b in range(nb)]
        jw = [[a_j[j] if self.mask[b, j] else ZERO3 for j in range(n)] for b in range(nb)]
        mass = [[0.0] * n for _ in range(n)]
        for j in range(n):
            for k in range(j, n):
                terms = []
                for b in range(nb):
                    if not (self.mask[b, j] and self.mask[b, k]):
                        continue
                    terms.append(mul(self.mass[b], dot(jv[b][j], jv[b][k])))
                    terms.append(dot(jw[b][j], matvec(inertia_w[b], jw[b][k])))
                m_jk = total(terms)
                if j == k:
                    m_jk = add(m_jk, self.armature[j])
                mass[j][k] = mass[k][j] = m_jk

        omega, alpha, acc = [None] * nb, [None] * nb, [None] * nb
        for b in range(nb):
            p = cm.parent[b]
            if p < 0:
                w_p, al_p, a_p, x_p = ZERO3, ZERO3, tuple(-g for g in self.gravity), ZERO3
            else:
                w_p, al_p, a_p, x_p = omega[p], alpha[p], acc[p], pos[p]
            r_o = vsub(anw[b], x_p)
            a_o = vadd(vadd(a_p, cross(al_p, r_o)), cross(w_p, cross(w_p, r_o)))
            j = cm.dof[b]
            if j >= 0:
                z = vscale(qd[j], axw[b])
                w = vadd(w_p, z)
                al = vadd(al_p, cross(w_p, z))
            else:
                w, al = w_p, al_p
            r_x = vsub(pos[b], anw[b])
            omega[b], alpha[b] = w, al
            acc[b] = vadd(vadd(a_o, cross(al, r_x)), cross(w, cross(w, r_x)))
        bias = [0.0] * n
        for b in range(nb):
            r_c = vsub(com_w[b], pos[b])
            acc_c = vadd(vadd(acc[b], cross(alpha[b], r_c)), cross(omega[b], cross(omega[b], r_c)))
            force = vscale(self.mass[b], acc_c)
            iw = matvec(inertia_w[b], omega[b])
            torque = vadd(matvec(inertia_w[b], alpha[b]), cross(omega[b], iw))
            for j in range(n):
                if self.mask[b, j]:
                    bias[j] = add(bias[j], add(dot(jv[b][j], force), dot(jw[b][j], torque)))
        return mass, bias


# --------------------------------------------------------------------------- linear algebra


def _cmul(a, b):
    """(re, im) · (re, im) of lane scalars (Triton has no complex type)."""
    return (sub(mul(a[0], b[0]), mul(a[1], b[1])), add(mul(a[0], b[1]), mul(a[1], b[0])))


def _crecip(a):
    r = 1.0 / add(mul(a[0], a[0]), mul(a[1], a[1]))
    return (mul(a[0], r), mul(-1.0, mul(a[1], r)))


def _csub(a, b):
    return (sub(a[0], b[0]), sub(a[1], b[1]))


class _Field(NamedTuple):
    """The arithmetic the LU needs, on real lane scalars or on (re, im) pairs of them."""

    sub: Callable
    mul: Callable
    recip: Callable
    is_zero: Callable  # a folded zero: elimination skips it


REAL = _Field(sub, mul, lambda a: 1.0 / a, lambda a: _const(a) and a == 0.0)
COMPLEX = _Field(_csub, _cmul, _crecip, lambda a: all(_const(x) and x == 0.0 for x in a))


def lu_factor(a, field: _Field = REAL):
    """Doolittle LU without pivoting of a (m × m nested lists) → (L below the diagonal, U on and
    above it, 1/U_pp). The Newton matrix I⊗M̄ + h²A²⊗K + hA⊗D is dominated by its SPD block
    diagonal I⊗M̄ at the steps flexjax takes, so elimination in natural order is stable there
    (tests/test_lanes.py checks it against the pivoted LU up to h²K/M = 20); so are the
    eigenbasis blocks, whose Hermitian part is M̄ plus positive diagonals."""
    m = len(a)
    u = [list(row) for row in a]
    inv = [None] * m
    for p in range(m):
        inv[p] = field.recip(u[p][p])
        for r in range(p + 1, m):
            if field.is_zero(u[r][p]):
                continue
            f = field.mul(u[r][p], inv[p])
            u[r][p] = f
            for c in range(p + 1, m):
                u[r][c] = field.sub(u[r][c], field.mul(f, u[p][c]))
    return u, inv


def lu_solve(factors, rhs, field: _Field = REAL):
    """x with L U x = rhs, for ``factors`` = :func:`lu_factor` (same ``field``)."""
    u, inv = factors
    m = len(rhs)
    y = list(rhs)
    for r in range(m):
        for c in range(r):
            y[r] = field.sub(y[r], field.mul(u[r][c], y[c]))
    x = [None] * m
    for r in range(m - 1, -1, -1):
        acc = y[r]
        for c in range(r + 1, m):
            acc = field.sub(acc, field.mul(u[r][c], x[c]))
        x[r] = field.mul(acc, inv[r])
    return x


def newton_factor_lanes(tab, h: float, mbar, stiffness, damping):
    """``integrate.newton_factor`` on lane scalars: I⊗M̄ + h²A²⊗K + hA⊗D [kg m²] factorised in
    A's real eigenbasis, one real n × n LU per real eigenvalue of A and one complex one per
    pair (for gl3 and n = 4: a real and a complex 4 × 4 instead of one 12 × 12)."""
    n = len(mbar)
    _, _, blocks = _eigenbasis(tab)
    hk = [mul(float(h * h), k) for k in stiffness]
    hd = [mul(float(h), d) for d in damping]
    out = []
    for blk in blocks:
        if blk[0] == "r":
            lam = blk[1]
            m = [[add(mbar[j][k], add(mul(lam * lam, hk[j]), mul(lam, hd[j])))
                  if j == k else mbar[j][k] for k in range(n)] for j in range(n)]
            out.append(lu_factor(m))
        else:
            al, be = blk[1], blk[2]
            m = [[(add(mbar[j][k], add(mul(al * al - be * be, hk[j]), mul(al, hd[j]))),
                   mul(-1.0, add(mul(2.0 * al * be, hk[j]), mul(be, hd[j]))))
                  if j == k else (mbar[j][k], 0.0) for k in range(n)] for j in range(n)]
            out.append(lu_factor(m, COMPLEX))
    return out


def newton_solve_lanes(tab, factors, r):
    """N⁻¹ r for the stage residuals r (s × n lane scalars) [Nm] → (s × n) [rad/s²], N as
    factorised by :func:`newton_factor_lanes` (``integrate.newton_solve``)."""
    w, w_inv, blocks = _eigenbasis(tab)
    s, n = len(r), len(r[0])
    u = [[total(mul(float(w_inv[i, k]), r[k][j]) for k in range(s)) for j in range(n)]
         for i in range(s)]
    rows, i = [], 0
    for blk, f in zip(blocks, factors):
        if blk[0] == "r":
            rows.append(lu_solve(f, u[i]))
            i += 1
        else:
            z = lu_solve(f, [(u[i][j], u[i + 1][j]) for j in range(n)], COMPLEX)
            rows += [[x[0] for x in z], [x[1] for x in z]]
            i += 2
    return [[total(mul(float(w[i, k]), rows[k][j]) for k in range(s)) for j in range(n)]
            for i in range(s)]


# --------------------------------------------------------------------------- the step


def _select(i, items, like):
    """``items[i]`` for a stage index ``i`` (an int: indexed; traced: chosen by selects). Items
    are lane scalars; all-equal constants stay a Python float, so the lane arithmetic still
    folds them. Constants are selected as lane arrays shaped like ``like``, not as 0-d ones:
    Pallas's Triton lowering mistypes a select between scalars."""
    if isinstance(i, int):
        return items[i]
    if all(_const(x) for x in items):
        if all(x == items[0] for x in items):
            return items[0]
        items = [jnp.full_like(like, x) for x in items]
    out = items[-1]
    for k in range(len(items) - 2, -1, -1):
        out = jnp.where(i == k, items[k], out)
    return out


def _stage_residual(chain, stiffness, damping, h, tab, d0, v0, acc, drive_i, i):
    """Stage i's residual r_i (list of n) [Nm] and M at the stage, eq. (10): the stage
    deflections from the accelerations ``acc`` (s × n) and the drive (θ, θ̇, θ̈) at the stage.
    ``i`` is an int (stages unrolled) or a traced index (stages looped); tableau entries and
    the stage's accelerations are chosen by ``_select`` either way."""
    n, s = chain.n, tab.b.size
    a, a2, c = tab.a, tab.a @ tab.a, tab.c
    like = d0[0]

    def column(x):  # a column of a tableau matrix, as Python floats
        return [float(v) for v in x]

    hc = _select(i, column(h * c), like)
    acc_i = [_select(i, [acc[k][j] for k in range(s)], like) for j in range(n)]
    ha2 = [_select(i, column(h * h * a2[:, k]), like) for k in range(s)]
    ha = [_select(i, column(h * a[:, k]), like) for k in range(s)]
    delta = [add(add(d0[j], mul(hc, v0[j])), total(mul(ha2[k], acc[k][j]) for k in range(s)))
             for j in range(n)]
    rate = [add(v0[j], total(mul(ha[k], acc[k][j]) for k in range(s))) for j in range(n)]
    return _residual(chain, stiffness, damping, delta, rate, drive_i, acc_i)


def _residual(chain, stiffness, damping, delta, rate, drive_i, acc_i):
    """Eq. (10)'s residual r (list of n) [Nm] and M (n × n) at a stage, from the stage's
    deflections δ, rates δ̇ and accelerations δ̈ (lists of n) and the drive (θ, θ̇, θ̈) there:
    r = M(q)(θ̈ − δ̈) − (Kδ + Dδ̇ − bias(q, q̇)), q = θ − δ. Lane scalars of either layout."""
    n = chain.n
    pos, vel, acc_cmd = drive_i
    q = [sub(pos[j], delta[j]) for j in range(n)]
    qd = [sub(vel[j], rate[j]) for j in range(n)]
    m_i, bias = chain.terms(q, qd)
    r = []
    for j in range(n):
        inertial = total(mul(m_i[j][m], sub(acc_cmd[m], acc_i[m])) for m in range(n))
        spring = add(mul(stiffness[j], delta[j]), mul(damping[j], rate[j]))
        r.append(sub(inertial, sub(spring, bias[j])))
    return r, m_i


def gauss_step_lanes(chain: LaneChain, stiffness, damping, h: float, tab, state, drive, iterations,
                     loop: bool = False):
    """``integrate.gauss_step`` on lane scalars.

    Args:
      stiffness, damping: lists of n lane scalars, K [Nm/rad] and D [Nm s/rad].
      state: (δ list n, δ̇ list n, stage accelerations s × n, M̄ n × n).
      drive: ``drive(i)`` → (θ, θ̇, θ̈) at stage i, each a list of n lane scalars; ``i`` is an int
        or, when ``loop``, a traced stage index.
      loop: evaluate the stages and Newton iterations in ``fori_loop``s instead of unrolled: the
        same arithmetic in a program a stage's size (what the Pallas kernel compiles), the
        stages' residuals gathered with selects.

    Returns:
      (new state, max |r| of the last iteration's residual [Nm]); the new state's M̄ is M at
      the last stage (eqs. (9)–(10), DESIGN §3).
    """
    n, s = chain.n, tab.b.size
    a, a2 = tab.a, tab.a @ tab.a
    ba, b = tab.b @ tab.a, tab.b
    d0, v0, prev, mbar = state

    eigen = integrate.NEWTON_SOLVER == "eigen"  # as gauss_step solves it (read at trace time)
    if eigen:
        factors = newton_factor_lanes(tab, h, mbar, stiffness, damping)
    else:
        newton = [[0.0] * (s * n) for _ in range(s * n)]
        for i in range(s):
            for k in range(s):
                for j in range(n):
                    for m in range(n):
                        e = mbar[j][m] if i == k else 0.0
                        if j == m:
                            e = add(e, add(mul(float(h * h * a2[i, k]), stiffness[j]),
                                           mul(float(h * a[i, k]), damping[j])))
                        newton[i * n + j][k * n + m] = e
        factors = lu_factor(newton)
    if loop:  # loop carries must be lane arrays of one shape, not folded Python floats
        zero = jnp.zeros_like(d0[0])
        mbar_lanes = [[add(zero, x) for x in row] for row in mbar]

    def stages(acc):
        """Residuals (s × n) and M at the last stage."""
        if not loop:
            out = [_stage_residual(chain, stiffness, damping, h, tab, d0, v0, acc, drive(i), i)
                   for i in range(s)]
            return [r for r, _ in out], out[-1][1]

        def one(i, carry):
            rs, m_last = carry
            r, m_i = _stage_residual(chain, stiffness, damping, h, tab, d0, v0, acc, drive(i), i)
            rs = [[jnp.where(i == k, r[j], rs[k][j]) for j in range(n)] for k in range(s)]
            m_last = [[jnp.where(i == s - 1, m_i[j][m], m_last[j][m]) for m in range(n)]
                      for j in range(n)]
            return rs, m_last

        return jax.lax.fori_loop(0, s, one, ([[zero] * n for _ in range(s)], mbar_lanes))

    def iterate(acc):
        rs, m_last = stages(acc)
        r = [x for row in rs for x in row]
        res = jnp.abs(r[0])
        for x in r[1:]:
            res = jnp.maximum(res, jnp.abs(x))
        if eigen:
            corr = newton_solve_lanes(tab, factors, rs)
        else:
            flat = lu_solve(factors, r)
            corr = [flat[i * n: (i + 1) * n] for i in range(s)]
        acc = [[add(acc[i][j], corr[i][j]) for j in range(n)] for i in range(s)]
        return acc, res, m_last

    extrap = _extrapolation_matrix(tab.c)
    acc = [[total(mul(float(extrap[i, k]), prev[k][j]) for k in range(s)) for j in range(n)]
           for i in range(s)]
    if loop:
        init = ([[add(zero, x) for x in row] for row in acc], zero, mbar_lanes)
        acc, residual, m_last = jax.lax.fori_loop(0, iterations, lambda _, c: iterate(c[0]), init)
    else:
        for _ in range(iterations):
            acc, residual, m_last = iterate(acc)
    new_d = [add(add(d0[j], mul(h, v0[j])),
                 total(mul(float(h * h * ba[i]), acc[i][j]) for i in range(s))) for j in range(n)]
    new_v = [add(v0[j], total(mul(float(h * b[i]), acc[i][j]) for i in range(s)))
             for j in range(n)]
    return (new_d, new_v, acc, m_last), residual


# --------------------------------------------------------------------------- stages in parallel
#
# The lane-major step above leaves each lane's whole step to one thread: s stage evaluations in
# series. In the *stages* layout a lane's s stage evaluations of a Newton iteration (independent
# given the accelerations, eq. (10)) run side by side: stage values are (B, S) arrays, S = s
# padded to a power of two (Triton's block sizes), one thread per (lane, stage) in the kernel.
# The tableau couplings and the eigenbasis solve read every stage, so they go through (B,)
# lane scalars, picked from the stage axis by reductions. The padding stage has a zero tableau
# row and is never picked: its evaluation is wasted work, not a wrong value.


class _StageAxis:
    """The stage axis of the stages layout, for one step's program: the stage masks and the
    constant stage vectors are made once and reused (each is a handful of selects)."""

    def __init__(self, stages: int, dtype):
        self.width, self.dtype = _pow2(stages), dtype
        iota = jax.lax.broadcasted_iota(jnp.int32, (1, self.width), 1)
        self.masks = [iota == k for k in range(self.width)]
        self.live = iota < stages
        self._vecs = {}

    def vec(self, values):
        """(1, S) array of the Python floats ``values`` (one per stage, 0 on the padding); a
        Python float when all S are equal, so the lane arithmetic folds it."""
        vals = tuple(float(v) for v in values) + (0.0,) * (self.width - len(values))
        if all(v == vals[0] for v in vals):
            return vals[0]
        if vals not in self._vecs:
            out = jnp.full((1, self.width), vals[-1], self.dtype)
            for k in range(self.width - 2, -1, -1):
                out = jnp.where(self.masks[k], vals[k], out)
            self._vecs[vals] = out
        return self._vecs[vals]

    def spread(self, values, like):
        """(B, S) array with ``values[k]`` (lane scalars) at stage k, 0 on the padding; ``like``
        a (B, S) array of the shape."""
        out = jnp.zeros_like(like)
        for k, v in enumerate(values):
            out = jnp.where(self.masks[k], _col(v), out)
        return out

    def pick(self, x, k):
        """Stage k of a (B, S) stage array → (B,) lane scalar (a reduction over the stage
        axis)."""
        if _const(x):
            return x
        return jnp.sum(jnp.where(self.masks[k], x, 0.0), axis=1)

    def mix(self, picked, mat):
        """Σ_k mat[i, k] x_k for every stage i, from the picked stage values x_k ((B,) each)
        → (B, S): a tableau matrix applied across the stages."""
        return total(mul(self.vec(mat[:, k]), _col(x)) for k, x in enumerate(picked))


def _col(x):
    """(B,) lane scalar → (B, 1), to broadcast against (B, S) stage arrays."""
    return x if _const(x) else x[:, None]


def gauss_step_stages(chain: LaneChain, stiffness, damping, h: float, tab, state, drive,
                      iterations, loop: bool = False):
    """``gauss_step_lanes`` in the stages layout: the same Gauss–Legendre step, frozen Newton
    matrix and predictor (equal to round-off), with a lane's s stage evaluations side by side.

    Args:
      state: (δ list n of (B,), δ̇ list n of (B,), stage accelerations list n of (B, S),
        M̄ n × n of (B,)).
      drive: (θ, θ̇, θ̈) at the stages, each a list of n (B, S) arrays.
      loop: Newton iterations in a ``fori_loop``.

    Returns:
      (new state, max |r| of the last iteration's residual [Nm], (B,)); the new M̄ is M at the
      last stage (eqs. (9)–(10), DESIGN §3).
    """
    n, s = chain.n, tab.b.size
    a, a2 = tab.a, tab.a @ tab.a
    ba, b = tab.b @ tab.a, tab.b
    d0, v0, prev, mbar = state
    ax = _StageAxis(s, d0[0].dtype)
    vec, mix, pick = ax.vec, ax.mix, ax.pick

    if integrate.NEWTON_SOLVER != "eigen":
        raise ValueError("the stages layout solves the Newton system in the eigenbasis "
                         "(integrate.NEWTON_SOLVER = 'eigen')")
    hc = vec(h * tab.c)
    d0c, v0c = [_col(x) for x in d0], [_col(x) for x in v0]

    def iterate(acc):
        picked = [[pick(acc[j], i) for i in range(s)] for j in range(n)]  # n × s (B,)
        delta = [add(add(d0c[j], mul(hc, v0c[j])), mix(picked[j], h * h * a2))
                 for j in range(n)]
        rate = [add(v0c[j], mix(picked[j], h * a)) for j in range(n)]
        r, m_i = _residual(chain, stiffness, damping, delta, rate, drive, acc)
        res = jnp.abs(r[0])  # max over the joints first: one reduction over the stages
        for x in r[1:]:
            res = jnp.maximum(res, jnp.abs(x))
        res = jnp.max(jnp.where(ax.live, res, 0.0), axis=1)
        # Factorised here, after the residual, not before it: M̄'s n² entries stay live across
        # the stage evaluation instead of the factors' (for gl3, 48 lane scalars).
        factors = newton_factor_lanes(tab, h, mbar, stiffness, damping)
        corr = newton_solve_lanes(tab, factors, [[pick(r[j], i) for j in range(n)]
                                                 for i in range(s)])
        acc = [add(acc[j], ax.spread([corr[i][j] for i in range(s)], acc[j])) for j in range(n)]
        last = {}
        m_last = [[last.setdefault(id(x), pick(x, s - 1)) for x in row] for row in m_i]
        return acc, res, m_last

    extrap = _extrapolation_matrix(tab.c)
    acc = [mix([pick(prev[j], i) for i in range(s)], extrap) for j in range(n)]
    if loop:
        zero = jnp.zeros_like(d0[0])
        like = jnp.zeros(d0[0].shape + (ax.width,), zero.dtype)
        init = ([add(like, x) for x in acc], zero, [[add(zero, x) for x in row] for row in mbar])
        acc, residual, m_last = jax.lax.fori_loop(0, iterations, lambda _, c: iterate(c[0]), init)
    else:
        for _ in range(iterations):
            acc, residual, m_last = iterate(acc)
    new_d = [add(add(d0[j], mul(h, v0[j])),
                 jnp.sum(mul(vec(h * h * ba), acc[j]), axis=1)) for j in range(n)]
    new_v = [add(v0[j], jnp.sum(mul(vec(h * b), acc[j]), axis=1))
             for j in range(n)]
    return (new_d, new_v, acc, m_last), residual


# --------------------------------------------------------------------------- the batch simulation


#: How a step's work is laid out: "lanes", one thread per lane (the whole step in series);
#: "stages", one thread per (lane, stage), the s stage evaluations side by side.
LAYOUTS = ("lanes", "stages")


class _Setup:
    """What one lane-major simulation needs besides the lanes themselves."""

    def __init__(self, problem: rollout.Problem, tip: bool, loop: bool = False,
                 layout: str = "lanes"):
        if problem.dynamics.backend != "chain":
            raise ValueError("the lane-major simulation needs the 'chain' dynamics backend")
        self.chain = LaneChain(problem.dynamics.chain)
        self.n = problem.n_joints
        self.P = problem.n_waypoints + 2
        self.s = problem.stages
        self.tab = tableau_for_stages(self.s)
        self.h = problem.step
        self.n_motion = problem.n_steps
        self.n_total = problem.basis_pos.shape[0]
        self.iterations = problem.newton_iterations
        self.tip = tip
        self.loop = loop
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        self.layout = layout
        self.width = _pow2(self.s)  # S, the stage axis of the stages layout


def _initial_mass(st: _Setup, wl, start):
    """M(θ₀ − δ*(start)) (n × n lane scalars) [kg m²]: M̄ of the first step."""
    return st.chain.terms([sub(wl[0][j], start[j]) for j in range(st.n)], [0.0] * st.n)[0]


def _initial_carry(st: _Setup, wl, start, full, m0=None):
    """Carry at rest: δ = δ*(start), δ̇ = 0, zero stage accelerations, M̄ = M(θ₀ − δ) (``m0``
    when given); ``full(x)`` makes a lane array of the batch shape from a lane scalar."""
    n, s = st.n, st.s
    d0 = [full(start[j]) for j in range(n)]
    if m0 is None:
        m0 = _initial_mass(st, wl, start)
    zero = full(0.0)
    if st.layout == "stages":
        stage_zero = jnp.zeros(zero.shape + (st.width,), zero.dtype)
        accs = [stage_zero] * n
    else:
        accs = [[zero] * n for _ in range(s)]
    state = (d0, [zero] * n, accs,
             [[full(m0[j][k]) for k in range(n)] for j in range(n)])
    return (state, (d0, [zero] * n), zero, zero, zero)


def _drive(st: _Setup, wl, basis):
    """A step's drive θ, θ̇, θ̈ (which = 0, 1, 2) [rad, rad/s, rad/s²] from the lanes' waypoints
    ``wl`` (P lists of n lane scalars) and the step's basis: ``basis(which, i, r)`` the scalar
    weight of waypoint row r at stage i; in the stages layout ``basis(which, r)`` that row at
    every stage, (1, S), 0 on the padding. Returns, in the stages layout, 3 lists of n (B, S)
    arrays; in the lanes layout, a function of the stage i giving 3 lists of n (B,) arrays
    (``gauss_step_stages``' and ``gauss_step_lanes``' ``drive``). θ = Σ_r basis_r w_r in the
    order of r (trajectory.evaluate's matrix product, written out)."""
    n, P = st.n, st.P
    if st.layout == "stages":
        return tuple([total(mul(basis(which, r), _col(wl[r][j])) for r in range(P))
                      for j in range(n)] for which in range(3))

    def drive(i):
        return tuple([total(mul(basis(which, i, r), wl[r][j]) for r in range(P))
                      for j in range(n)] for which in range(3))
    return drive


def _step(st: _Setup, k, damping, static, wl, tip_star, index, drive, carry, full):
    """One step of the scan with the step's ``drive`` (:func:`_drive`'s form); ``wl`` the lanes'
    waypoints (P lists of n; read for the tip's target only)."""
    n, P = st.n, st.P
    state, at_t, torque_max, tip_max, res_max = carry
    if st.layout == "stages":
        state, res = gauss_step_stages(st.chain, k, damping, st.h, st.tab, state, drive,
                                       st.iterations, loop=st.loop)
        accs = list(state[2])
    else:
        state, res = gauss_step_lanes(st.chain, k, damping, st.h, st.tab, state, drive,
                                      st.iterations, loop=st.loop)
        accs = [[full(x) for x in row] for row in state[2]]
    new_d, new_v = state[0], state[1]
    arrived = index + 1 == st.n_motion
    at_t = tuple([jnp.where(arrived, x, y) for x, y in zip(new, old)]
                 for new, old in zip((new_d, new_v), at_t))
    torque = jnp.abs(mul(k[0], sub(new_d[0], static[0])))
    for j in range(1, n):
        torque = jnp.maximum(torque, jnp.abs(mul(k[j], sub(new_d[j], static[j]))))
    settling = index + 1 >= st.n_motion
    torque_max = jnp.where(settling, jnp.maximum(torque_max, torque), torque_max)
    if st.tip:
        target = wl[P - 1]
        p = st.chain.tip_position([sub(target[j], new_d[j]) for j in range(n)])
        e = vsub(p, tip_star)
        tip_max = jnp.where(settling, jnp.maximum(tip_max, jnp.sqrt(dot(e, e))), tip_max)
    state = (new_d, new_v, accs, [[full(x) for x in row] for row in state[3]])
    return (state, at_t, torque_max, tip_max, jnp.maximum(res_max, res))


def _tip_star(st: _Setup, wl, static):
    if not st.tip:
        return None
    target = wl[st.P - 1]
    return st.chain.tip_position([sub(target[j], static[j]) for j in range(st.n)])


def _metrics(problem, w, d_t, v_t, torque_max, tip_max, newton_residual):
    """``rollout.metrics_at_arrival`` of each lane: states at T (B, n), running maxima (B,)."""
    return jax.vmap(lambda *a: rollout.metrics_at_arrival(problem, *a))(
        w[:, -1, :], d_t, v_t, torque_max, tip_max, newton_residual)


def lane_waypoints(problem: rollout.Problem, increments, multiple: int = 1):
    """The waypoints of a batch of increments (B, N, n) [rad], checked: (w (B, P, n), w_in
    (B', P, n)), B' = B rounded up to a multiple of ``multiple`` with copies of the last lane
    (padding that a kernel's programs or vectors compute and the caller drops)."""
    increments = jnp.asarray(increments, problem.stiffness.dtype)
    if increments.ndim != 3:
        raise ValueError(f"increments must be (B, N, n), got {increments.shape}")
    w = rollout.waypoints(problem, increments)
    batch = w.shape[0]
    padded = -(-batch // multiple) * multiple
    return w, jnp.pad(w, ((0, padded - batch), (0, 0), (0, 0)), mode="edge")


def simulate_batch(problem: rollout.Problem, increments: jax.Array, tip: bool = True,
                   loop: bool = False, layout: str = "lanes"):
    """``jax.vmap(lambda x: simulate(problem, x, tip=tip))(increments)``, lane-major, as an XLA
    scan: the kernel body of :func:`simulate_batch_pallas` run as ordinary JAX. Faster than
    ``vmap`` for one or two joints on a CPU, far slower for four (see the module docstring).

    Args:
      problem: a ``Problem`` with the ``chain`` dynamics backend.
      increments: (B, N, n) waypoint increments [rad].
      tip: compute the tip amplitude over the settle window (static).
      loop: stages and Newton iterations as loops inside the step (``gauss_step_lanes``).
      layout: "lanes" (``gauss_step_lanes``) or "stages" (``gauss_step_stages``).

    Returns:
      ``Metrics`` with (B,) fields.
    """
    st = _Setup(problem, tip, loop, layout)
    dtype = problem.stiffness.dtype
    w, _ = lane_waypoints(problem, increments)  # (B, P, n)
    batch = w.shape[:1]
    n = st.n
    wl = [[w[:, r, j] for j in range(n)] for r in range(st.P)]
    k = list(_entries(problem.stiffness, (n,)))
    damping = list(_entries(problem.damping, (n,)))
    static = [problem.target_deflection[j] for j in range(n)]
    start = [problem.start_deflection[j] for j in range(n)]

    def full(x):
        return jnp.broadcast_to(jnp.asarray(x, dtype), batch)

    tip_star = _tip_star(st, wl, static)

    tables = (problem.basis_pos, problem.basis_vel, problem.basis_acc)  # (steps, s, P) each
    if st.layout == "stages":  # (steps, S, P), 0 on the padding stages: padded once, here
        tables = tuple(jnp.pad(t, ((0, 0), (0, st.width - st.s), (0, 0))) for t in tables)

    def body(carry, rows):
        index, *step_tables = rows
        if st.layout == "stages":
            basis = lambda which, r: step_tables[which][:, r][None, :]  # noqa: E731
        else:
            basis = lambda which, i, r: step_tables[which][i, r]  # noqa: E731
        return _step(st, k, damping, static, wl, tip_star, index, _drive(st, wl, basis),
                     carry, full), None

    rows = (jnp.arange(st.n_total), *tables)
    carry, _ = jax.lax.scan(body, _initial_carry(st, wl, start, full), rows)
    _, at_t, torque_max, tip_max, res_max = carry
    return _metrics(problem, w, jnp.stack(at_t[0], axis=-1), jnp.stack(at_t[1], axis=-1),
                    torque_max, tip_max, res_max)


def model_is_concrete(problem: rollout.Problem) -> bool:
    """Whether the Pallas kernel can be built for ``problem``: the chain backend with a robot
    model known at trace time (not batched over problems, not a jit argument)."""
    return problem.dynamics.backend == "chain" and not any(
        isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(problem.dynamics.chain))


#: Threads of an NVIDIA warp: the Pallas kernel's default program size and Triton's warp count.
WARP = 32


def _pow2(x: int) -> int:
    return 1 << max(0, int(x - 1).bit_length())


def stack_lane_rows(rows, gpu: bool):
    """``jnp.stack(rows)``: a kernel's per-lane inputs as one (rows, B) array; on a GPU
    (``gpu``) behind an optimisation barrier. Unguarded, XLA:GPU fuses the rows' expressions
    (M̄ of the first step) into the stack, and a concatenate fusion emits each operand's
    expression on its own, M(q)'s shared subexpressions again for every entry: for lbr4 at a
    swarm of 64, 3.6-6.6 MB of PTX that ptxas took minutes over (the 72-81 s GPU compile of
    session 21; benchmarks/bench_gpu_compile_parts.py --deviceless). XLA:CPU does not fuse so,
    and there the program stays as it was, to the bit."""
    if gpu:
        rows = jax.lax.optimization_barrier(rows)
    return jnp.stack(rows)


def _pad_to_pow2(x):
    """Zero-padded along its first axis to a power-of-two length (Triton's block sizes)."""
    return jnp.pad(x, ((0, _pow2(x.shape[0]) - x.shape[0]),) + ((0, 0),) * (x.ndim - 1))


def _basis_input(problem: rollout.Problem, st: _Setup):
    """The kernels' basis input and, in the stages layout, its rows a step (else None)."""
    basis = jnp.stack([problem.basis_pos, problem.basis_vel, problem.basis_acc], axis=1)
    if st.layout != "stages":
        return _pad_to_pow2(basis.reshape(-1)), None  # index ((step·3 + which)·s + i)·P + r
    # One (R, S) tensor load a step, R = 3·P padded: row which·P + r is the basis of waypoint
    # row r at every stage (0 on the padding), as the stage arrays want it. (Scalar loads
    # would be 3·s·P a step, each a memory op for Triton's coalescing pass to walk.)
    P, s = st.P, st.s
    basis_rows = _pow2(3 * P)
    basis = jnp.swapaxes(basis, 2, 3).reshape(st.n_total, 3 * P, s)
    basis = jnp.pad(basis, ((0, 0), (0, basis_rows - 3 * P), (0, st.width - s)))
    return _pad_to_pow2(basis.reshape(st.n_total * basis_rows, st.width)), basis_rows


def _params_input(problem: rollout.Problem):
    """K, D, δ*, δ(0) and a zero (the stages layout's load offset), padded to a power of two."""
    return _pad_to_pow2(jnp.concatenate([problem.stiffness, problem.damping,
                                         problem.target_deflection, problem.start_deflection,
                                         jnp.zeros(1)]).astype(problem.stiffness.dtype))


def _lane_params(params_ref, n: int):
    """Inside a kernel: K, D, δ* and δ(0) (lists of n scalars) from ``_params_input``'s array."""
    return tuple([params_ref[q * n + j] for j in range(n)] for q in range(4))


def _store_rows(out_ref, values):
    """Inside a kernel: ``values`` (lane scalars of the block, or folded constants) as the rows
    of the program's (rows, block) output, in one tensor store (Triton's coalescing pass walks
    the program once per memory access)."""
    rows, block = out_ref.shape
    row = jax.lax.broadcasted_iota(jnp.int32, (rows, block), 0)
    out = jnp.zeros((rows, block), out_ref.dtype)
    for r, v in enumerate(values):
        v = jnp.broadcast_to(jnp.asarray(v, out_ref.dtype), (block,))
        out = jnp.where(row == r, v[None, :], out)
    out_ref[...] = out


def _step_inputs(st: _Setup, w_ref, basis_ref, params_ref, wl, index, basis_rows, block):
    """Inside a kernel: the waypoints and the ``basis`` function of step ``index`` (``_step``'s
    ``wl`` and ``basis``)."""
    from jax.experimental import pallas as pl

    n, P, s = st.n, st.P, st.s
    if st.layout != "stages":
        base = index * (3 * s * P)

        def basis(which, i, r):
            return basis_ref[base + (which * s + i) * P + r]
        return wl, basis
    # The waypoints re-read every step (from cache) instead of held: in float64 their P·n lane
    # scalars took a third of the registers, and the step spilled
    # (benchmarks/bench_triton_compile.py). The offset is a zero read from memory, which the
    # compiler cannot prove constant, so it keeps the load in the loop.
    off = params_ref[4 * n].astype(jnp.int32) * index
    rows_w = w_ref.shape[0]
    w_rows = jnp.split(w_ref[pl.ds(off, rows_w), :], rows_w, axis=0)
    wl_step = [[w_rows[r * n + j].reshape(block) for j in range(n)] for r in range(P)]
    rows = jnp.split(basis_ref[pl.ds(index * basis_rows, basis_rows), :], basis_rows, axis=0)

    def basis(which, r):  # (1, S) each
        return rows[which * P + r]
    return wl_step, basis


def _compiler_params(st: _Setup, block: int, num_warps, interpret: bool) -> dict:
    """``pallas_call``'s Triton compiler parameters: one thread per lane, or per (lane, stage)."""
    if interpret:
        return {}
    from jax.experimental.pallas import triton as plt

    threads = block * (st.width if st.layout == "stages" else 1)
    return {"compiler_params": plt.CompilerParams(num_warps=num_warps or max(1, threads // WARP))}


def _check_kernel_problem(problem: rollout.Problem, name: str, interpret) -> bool:
    """Refuses a problem the kernels cannot fold; ``interpret`` resolved (off on a GPU)."""
    if not model_is_concrete(problem):
        raise ValueError(f"{name} needs the chain backend and a concrete robot model (not a jit "
                         "argument nor batched over problems)")
    return jax.default_backend() != "gpu" if interpret is None else interpret


def _default_block(st: _Setup, block):
    if block is not None and (block < 1 or block & (block - 1)):
        raise ValueError(f"block must be a power of two, got {block}")
    if block is None:
        block = max(1, WARP // st.width) if st.layout == "stages" else WARP
    return block


def simulate_batch_pallas(problem: rollout.Problem, increments: jax.Array, tip: bool = True,
                          block: int | None = None, num_warps: int | None = None,
                          interpret: bool | None = None, loop: bool = True,
                          layout: str = "lanes"):
    """``simulate_batch`` as one Pallas kernel: each program keeps ``block`` lanes' state in
    registers for the whole horizon (a ``fori_loop`` over the steps inside the kernel), so a
    step costs its arithmetic and no memory traffic but the basis row, which every program
    reads from cache. On a GPU it compiles through Triton; elsewhere (``interpret``, default:
    when the default backend is not a GPU) Pallas runs the same kernel body as ordinary JAX.

    Args:
      problem: a ``Problem`` with the ``chain`` backend whose model arrays are concrete (the
        model's zero and unit entries are folded into the kernel); K, D and the static
        deflections enter as kernel inputs.
      increments: (B, N, n) waypoint increments [rad]; B is padded to a multiple of ``block``
        with copies of the last lane.
      block: lanes per program (a power of two); default: one warp of threads per program, 32
        lanes in the lanes layout, 32 / S in the stages layout (8 for gl3). With a small batch
        one warp a program spreads the lanes over the most SMs and keeps the stage reductions
        inside a warp: experiment A, 64 particles, ``"pallas-stages"`` on an H100 ran 2.14 s at
        block 8, 2.45 s at 16, 2.59 s at 32, 2.50 s at 4 (benchmarks/RESULTS.md, session 23).
      num_warps: Triton warps per program (default: one thread per lane, or per (lane, stage)
        in the stages layout).
      loop: stages and Newton iterations as loops inside the step, so the kernel's loop body is
        one stage's arithmetic (a third of it unrolled for gl3), which Triton compiles in a
        fraction of the time (benchmarks/bench_triton_compile.py).
      layout: "lanes" (a lane's step in one thread) or "stages" (a lane's stage evaluations in
        S threads, so a step's serial chain is about one stage long: for small batches, where
        the lanes are too few to fill the device and each lane's serial step is the bound).

    Returns:
      ``Metrics`` with (B,) fields.
    """
    from jax.experimental import pallas as pl

    interpret = _check_kernel_problem(problem, "simulate_batch_pallas", interpret)
    st = _Setup(problem, tip, loop, layout)
    n, P = st.n, st.P
    block = _default_block(st, block)
    dtype = problem.stiffness.dtype
    w, w_in = lane_waypoints(problem, increments, block)  # (B, P, n), (padded, P, n)
    batch, padded = w.shape[0], w_in.shape[0]
    # What the lanes need once, computed here as ordinary JAX so that the kernel holds the step
    # alone: the waypoints (P·n rows), M̄ of the first step (n·n) and the tip's static target
    # (3), all in one (rows, padded) array that each program reads with a single load.
    wl_all = [[w_in[:, r, j] for j in range(n)] for r in range(P)]
    static_all = [problem.target_deflection[j] for j in range(n)]
    m0 = _initial_mass(st, wl_all, [problem.start_deflection[j] for j in range(n)])
    rows_in = [x for row in wl_all for x in row]
    rows_in += [jnp.broadcast_to(jnp.asarray(x, dtype), (padded,)) for row in m0 for x in row]
    if tip:
        rows_in += [jnp.broadcast_to(jnp.asarray(x, dtype), (padded,))
                    for x in _tip_star(st, wl_all, static_all)]
    lanes_in = _pad_to_pow2(stack_lane_rows(rows_in, gpu=not interpret))  # (rows, padded)
    basis, basis_rows = _basis_input(problem, st)
    params = _params_input(problem)
    rows_w = lanes_in.shape[0]
    rows_out = _pow2(2 * n + 3)

    def kernel(w_ref, basis_ref, params_ref, out_ref):
        # One tensor load and one tensor store per program: Triton's coalescing pass walks the
        # whole program once per tensor memory access, so ~40 of them cost minutes of compile.
        rows = [x.reshape(block) for x in jnp.split(w_ref[...], rows_w, axis=0)]
        wl = [[rows[r * n + j] for j in range(n)] for r in range(P)]
        # M̄ is symmetric: both halves read the upper triangle's row, so the step loop carries
        # n(n+1)/2 distinct values, not n² (each a register, two in float64).
        m0 = [[rows[P * n + min(j, m) * n + max(j, m)] for m in range(n)] for j in range(n)]
        tip_star = tuple(rows[P * n + n * n + a] for a in range(3)) if tip else None
        k, damping, static, start = _lane_params(params_ref, n)

        def full(x):
            return jnp.broadcast_to(jnp.asarray(x, dtype), (block,))

        def body(index, carry):
            wl_step, basis = _step_inputs(st, w_ref, basis_ref, params_ref, wl, index,
                                          basis_rows, block)
            return _step(st, k, damping, static, wl_step, tip_star, index,
                         _drive(st, wl_step, basis), carry, full)

        carry = jax.lax.fori_loop(0, st.n_total, body,
                                  _initial_carry(st, wl, start, full, m0))
        _, at_t, torque_max, tip_max, res_max = carry
        _store_rows(out_ref, [*at_t[0], *at_t[1], torque_max, tip_max, res_max])

    extra = _compiler_params(st, block, num_warps, interpret)
    out = pl.pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct((rows_out, padded), dtype),
        grid=(padded // block,),
        in_specs=[
            pl.BlockSpec((rows_w, block), lambda i: (0, i)),
            pl.BlockSpec(basis.shape, lambda i: (0,) * basis.ndim),
            pl.BlockSpec(params.shape, lambda i: (0,)),
        ],
        out_specs=pl.BlockSpec((rows_out, block), lambda i: (0, i)),
        interpret=interpret,
        **extra,
    )(lanes_in, basis, params)
    out = out[:, :batch]
    return _metrics(problem, w, out[:n].T, out[n: 2 * n].T, out[2 * n], out[2 * n + 1],
                    out[2 * n + 2])


def _drive_row(problem: rollout.Problem, layout: str):
    """A row of :func:`segment_drive`'s table: its shape (R, S) in the stages layout, (R,) in
    the lanes layout, and the part of it the drive fills, (3n, s) or (3sn,) (R and S padded to
    powers of two). Static shapes only: ``problem`` may be traced."""
    n, s = problem.n_joints, problem.stages
    if layout == "stages":
        return (_pow2(3 * n), _pow2(s)), (3 * n, s)
    return (_pow2(3 * s * n),), (3 * s * n,)


def segment_drive_bytes(problem: rollout.Problem, windows: int, steps: int, groups: int,
                        layout: str = "stages") -> int:
    """Bytes of :func:`segment_drive`'s table for ``windows`` windows of ``steps`` steps and
    ``groups`` waypoint groups."""
    row, _ = _drive_row(problem, layout)
    return (windows * steps * groups * int(np.prod(row))
            * np.dtype(problem.stiffness.dtype).itemsize)


def segment_drive(problem: rollout.Problem, w, starts, steps: int, layout: str = "stages"):
    """The drive of every window's steps for :func:`simulate_segments_pallas`, as ordinary JAX
    outside the kernel: θ, θ̇, θ̈ of waypoint group g at step ``starts[k] + t`` of window k, the
    same sums in the same order as the kernel's own (:func:`_drive`), so a lane's arithmetic is
    unchanged.

    Why outside: the kernel then reads one row a step instead of its waypoints and basis and
    the 3·n·P products that contract them, and Triton's coalescing pass, which walks the whole
    step once per memory access in the step (quadratic in the step's operations), has a
    smaller step and one access there instead of two. The cost is memory: W·steps·G·R·S
    values (experiment A's 64 particles at 29 windows: 52 MB in float64, in either layout),
    growing with the particles where the kernel's own contraction held nothing.

    Args:
      w: (W, G, P, n) waypoints [rad] of G lane groups a window.
      starts: (W,) numpy ints, each window's first step; ``steps`` rows a window (the longest
        window; rows past the motion repeat its last step's basis and are never run).

    Returns:
      (W·steps·G, R, S) in the stages layout, row (k·steps + t)·G + g, entry (which·n + j, i)
      the drive ``which`` (0: θ, 1: θ̇, 2: θ̈) of joint j at stage i (0 on the padding; R =
      3n and S = s padded to powers of two); (W·steps·G, R) in the lanes layout, entry
      (which·s + i)·n + j (R = 3sn padded).
    """
    W, G, P = w.shape[:3]
    idx = np.minimum(np.asarray(starts)[:, None] + np.arange(steps)[None, :],
                     problem.basis_pos.shape[0] - 1)
    basis = jnp.stack([t[idx] for t in (problem.basis_pos, problem.basis_vel,
                                        problem.basis_acc)], axis=2)  # (W, T, 3, s, P)
    w = jnp.asarray(w, basis.dtype)
    if layout == "stages":  # (W, T, G, 3, n, s)
        b = basis[:, :, None, :, None, :, :]
        x = jnp.moveaxis(w, 2, -1)[:, None, :, None, :, None, :]
    else:  # (W, T, G, 3, s, n)
        b = basis[:, :, None, :, :, None, :]
        x = jnp.moveaxis(w, 2, -1)[:, None, :, None, None, :, :]
    drive = total(mul(b[..., r], x[..., r]) for r in range(P))
    row, filled = _drive_row(problem, layout)
    drive = drive.reshape((W * idx.shape[1] * G,) + filled)
    return jnp.pad(drive, ((0, 0),) + tuple((0, a - b) for a, b in zip(row, filled)))


def simulate_segments_pallas(problem: rollout.Problem, w, state, starts, lengths, steps: int,
                             block: int | None = None, num_warps: int | None = None,
                             interpret: bool | None = None, layout: str = "stages"):
    """Segments of the horizon as one Pallas kernel (``windows.Segment``): lane l of window k
    starts from ``state`` at step ``starts[k]`` and runs ``lengths[k]`` steps of
    ``simulate_batch_pallas``'s step (the same arithmetic, the drive included: a window that
    starts at rest at step 0 and runs the whole motion ends where that kernel's lane does). A
    program's lanes share a window, so its loop runs that window's length; each step reads
    its lanes' rows of :func:`segment_drive`'s table (lanes of one group share a row).

    Args:
      problem: as for ``simulate_batch_pallas`` (``rollout.motion_only``'s, typically).
      w: (W, G, P, n) waypoints [rad] of G lane groups a window; lane l takes group l mod G
        (G divides the lanes a window, L).
      state: ``windows.SegmentState`` of (W, L, ...) arrays: δ, δ̇ (n), the predictor's stage
        accelerations (s, n), M̄ (n, n; symmetric, its upper triangle is read).
      starts, lengths: (W,) int numpy arrays, each window's first step and step count.
      steps: the longest window.
      block, num_warps, interpret, layout: as for ``simulate_batch_pallas``.

    Returns:
      (``windows.SegmentState`` after each lane's window, (W, L) max Newton residual [Nm]).
    """
    from jax.experimental import pallas as pl

    from flexjax.windows import SegmentState

    interpret = _check_kernel_problem(problem, "simulate_segments_pallas", interpret)
    st = _Setup(problem, False, True, layout)
    block = _default_block(st, block)
    n, s = st.n, st.s
    dtype = problem.stiffness.dtype
    W, L = state.deflection.shape[:2]
    G = w.shape[1]
    if w.shape[0] != W or L % G:
        raise ValueError(f"waypoints {w.shape} do not group the {W} × {L} lanes of the state")
    Lp = -(-L // block) * block  # each window's lanes padded to whole programs

    def flat(x):
        x = jnp.pad(jnp.asarray(x, dtype), ((0, 0), (0, Lp - L)) + ((0, 0),) * (x.ndim - 2),
                    mode="edge")
        return x.reshape((W * Lp,) + x.shape[2:])

    d0, v0, a0, m0 = (flat(x) for x in state)
    rows_x = [d0[:, j] for j in range(n)] + [v0[:, j] for j in range(n)]
    rows_x += [a0[:, i, j] for i in range(s) for j in range(n)]
    rows_x += [m0[:, j, m] for j in range(n) for m in range(n)]
    state_in = _pad_to_pow2(stack_lane_rows(rows_x, not interpret))  # (rows, W·Lp)
    drive_in = segment_drive(problem, w, starts, steps, layout)
    params = _params_input(problem)
    seg = _pad_to_pow2(jnp.asarray(np.stack([np.asarray(starts), np.asarray(lengths)], axis=1)
                                   .reshape(-1), jnp.int32))
    per_window = Lp // block
    rows_s, rows_d = state_in.shape[0], drive_in.shape[1]
    n_out = 2 * n + s * n + n * n + 1
    rows_out = _pow2(n_out)

    def kernel(x_ref, drive_ref, params_ref, seg_ref, out_ref):
        rows = [x.reshape(block) for x in jnp.split(x_ref[...], rows_s, axis=0)]
        d = rows[:n]
        v = rows[n: 2 * n]
        acc = [rows[2 * n + i * n: 2 * n + (i + 1) * n] for i in range(s)]
        o = 2 * n + s * n
        mbar = [[rows[o + min(j, m) * n + max(j, m)] for m in range(n)] for j in range(n)]
        k, damping, static, _ = _lane_params(params_ref, n)
        program = pl.program_id(0)
        window = program // per_window
        k0, length = seg_ref[2 * window], seg_ref[2 * window + 1]
        lane = (program % per_window) * block + jax.lax.broadcasted_iota(jnp.int32, (block,), 0)
        row0 = window * (steps * G) + jnp.minimum(lane, L - 1) % G  # (block,), step 0's rows

        def full(x):
            return jnp.broadcast_to(jnp.asarray(x, dtype), (block,))

        if layout == "stages":
            ax = _StageAxis(s, dtype)
            like = jnp.zeros((block, ax.width), dtype)
            accs = [ax.spread([acc[i][j] for i in range(s)], like) for j in range(n)]
        else:
            accs = acc
        zero = full(0.0)
        carry = ((d, v, accs, mbar), (d, v), zero, zero, zero)

        def body(i, carry):
            got = jnp.split(drive_ref[row0 + i * G], rows_d, axis=1)  # one load a step
            if layout == "stages":  # (block, 1, S) each → (block, S)
                vals = [x.reshape(block, st.width) for x in got]
                drive = tuple(vals[which * n: (which + 1) * n] for which in range(3))
            else:
                vals = [x.reshape(block) for x in got]

                def drive(i):  # i traced where the stages are a loop (st.loop)
                    return tuple([_select(i, [vals[(which * s + q) * n + j] for q in range(s)],
                                          zero) for j in range(n)] for which in range(3))
            return _step(st, k, damping, static, None, None, k0 + i, drive, carry, full)

        (d, v, accs, mbar), _, _, _, res = jax.lax.fori_loop(0, length, body, carry)
        if layout == "stages":
            acc = [[ax.pick(accs[j], i) for j in range(n)] for i in range(s)]
        else:
            acc = accs
        _store_rows(out_ref, [*d, *v, *[x for row in acc for x in row],
                              *[x for row in mbar for x in row], res])

    out = pl.pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct((rows_out, W * Lp), dtype),
        grid=(W * per_window,),
        in_specs=[
            pl.BlockSpec((rows_s, block), lambda i: (0, i)),
            pl.BlockSpec(drive_in.shape, lambda i: (0,) * drive_in.ndim),
            pl.BlockSpec(params.shape, lambda i: (0,)),
            pl.BlockSpec(seg.shape, lambda i: (0,)),
        ],
        out_specs=pl.BlockSpec((rows_out, block), lambda i: (0, i)),
        interpret=interpret,
        **_compiler_params(st, block, num_warps, interpret),
    )(state_in, drive_in, params, seg)
    out = out[:n_out].reshape(n_out, W, Lp)[:, :, :L]  # (values, W, L)
    mv = lambda x: jnp.moveaxis(x, 0, -1)  # noqa: E731
    o = 2 * n + s * n
    new = SegmentState(mv(out[:n]), mv(out[n: 2 * n]),
                       mv(out[2 * n: o]).reshape(W, L, s, n),
                       mv(out[o: o + n * n]).reshape(W, L, n, n))
    return new, out[-1]
