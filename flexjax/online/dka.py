"""Three-section DKA modified trajectory: decelerate, keep low velocity, accelerate (paper III.B.2).

When the vibration criterion fires at ``t_sd0``, each joint leaves its initial trajectory and
follows, on the remaining time ``T_sd = T - t_sd0``:

* **smooth deceleration** on ``[t_sd0, t_lvk0]``, ``t_lvk0 - t_sd0 = K_t1 T_sd`` (eq. 18): three
  sections of eq. (19) split at equal thirds ``t_sd2``, ``t_sd3``; the first and third carry a
  quintic term ``lambda_f (t - t_sd2)^3 (t - t_sd0)^2`` / ``lambda_f (t - t_sd3)^3 (t - t_lvk0)^2``
  so that the 14 conditions of eq. (20) (state of the initial trajectory at ``t_sd0``; position,
  velocity and acceleration continuous through the junctions; velocity
  ``thetadot_sdd = K_v thetadot_sd0`` (eq. 17) and zero acceleration at ``t_lvk0``) fix its 14
  coefficients;
* **low velocity** on ``[t_lvk0, t_a0]``, ``t_a0 - t_lvk0 = K_t2 T_sd`` (eq. 21):
  ``theta = theta_lvk0 + thetadot_sdd (t - t_lvk0)`` (eq. 22);
* **acceleration** on ``[t_a0, T]``: the quintic of eq. (23) from the end of the low-velocity
  section (its position, ``thetadot_sdd``, zero acceleration) to the *target* at rest at ``T``.
  Eq. (24) writes ``theta_a(T) = theta_lvk0``; that is a typo for the target angle (DESIGN.md §7).

Decision on the junction positions ("interpolation points" ``theta_sd2``, ``theta_sd3``,
``theta_lvk0``). The paper says only that they are "generated with the initial joint trajectory".
Sampling the initial trajectory itself there would force the joint to keep its speed through the
deceleration, which contradicts the section's purpose. flexjax takes them from a *reference
deceleration*: the velocity blends from ``thetadot_sd0`` to ``thetadot_sdd`` by a smoothstep over
the section,

    v_ref(t) = v0 + (v_sdd - v0) s(tau),       s(tau) = 3 tau^2 - 2 tau^3,
    theta_ref(t) = theta_sd0 + D [v0 tau + (v_sdd - v0)(tau^3 - tau^4 / 2)],

with ``v0 = thetadot_sd0``, ``v_sdd = thetadot_sdd``, ``tau = (t - t_sd0) / D``,
``D = t_lvk0 - t_sd0``, and ``theta_sd2 = theta_ref(t_sd0 + D/3)``, ``theta_sd3 =
theta_ref(t_sd0 + 2D/3)``, ``theta_lvk0 = theta_ref(t_lvk0) = theta_sd0 + D (v0 + v_sdd) / 2``.
The reference starts at the initial trajectory's position and velocity and ends at zero
acceleration, so the spline corrects only for the initial acceleration. It also makes the low
velocity section start where a smooth slow-down would have brought the joint, not ahead of it.

Closed form. In normalised time ``tau`` the 14 x 14 condition matrix of eq. (20) is a constant; its
inverse is computed once, in numpy float64, at import. A plan is then one (14 x 6) matvec per joint
and a rescaling of coefficient ``j`` by ``D^-j``; the quintic is written out in closed form.

Feasibility is returned as a value (``status``), never raised: infeasible joints keep the
unmodified (fallback) trajectory, and every intermediate stays finite (safe denominators), so
values and gradients contain no NaN.

References:
    Cao et al., "Trajectory modified in joint space for vibration suppression of manipulator",
    IEEE Access 2019, section III.B.2, eqs. (17)-(24).
"""

from __future__ import annotations

import importlib.util
from fractions import Fraction
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from flexjax.errors import check_number

__all__ = [
    "OK",
    "ZERO_VELOCITY",
    "TOO_LITTLE_TIME",
    "BAD_FACTOR",
    "BAD_INPUT",
    "STATUS_NAMES",
    "DKAPlan",
    "dka_plan",
    "dka_evaluate",
    "DKAPlanner",
]

# Status codes, ordered by precedence: a joint gets the largest code that applies, and the
# overall status of a plan is the largest over its joints.
OK = 0  # modified trajectory planned
ZERO_VELOCITY = 1  # |thetadot_sd0| < min_speed: nothing to decelerate
TOO_LITTLE_TIME = 2  # T - t_sd0 < min_time (or not a number)
BAD_FACTOR = 3  # K_v, K_t1, K_t2 not in (0, 1), or K_t1 + K_t2 >= 1
BAD_INPUT = 4  # a non-finite time or state
STATUS_NAMES = ("OK", "ZERO_VELOCITY", "TOO_LITTLE_TIME", "BAD_FACTOR", "BAD_INPUT")


# --------------------------------------------------------------------------------------------
# The constant condition matrix of eq. (20) in normalised time tau = (t - t_sd0) / D.
# Unknowns, in the paper's names (normalised: a_ij = lambda_ij D^j, a_fi = lambda_fi D^5):
#   x = [a10, a11, a12, a13, af1,  a20, a21, a22, a23,  a30, a31, a32, a33, af3]
# --------------------------------------------------------------------------------------------
_TAU2, _TAU3 = 1.0 / 3.0, 2.0 / 3.0
# Power of D that divides each normalised coefficient to give the paper's lambda (eq. 19).
_DEC_POWERS = np.array([0, 1, 2, 3, 5, 0, 1, 2, 3, 0, 1, 2, 3, 5])
# The constant terms (a10, a20, a30): solved as offsets from theta_sd0, which is added back.
_DEC_POSITION_ROWS = (0, 5, 9)


def _section1_rows(tau: float) -> np.ndarray:
    """Value, d/dtau, d2/dtau2 of [1, tau, tau^2, tau^3, (tau - 1/3)^3 tau^2]: shape (3, 5)."""
    w = tau - _TAU2
    return np.array(
        [
            [1.0, tau, tau**2, tau**3, w**3 * tau**2],
            [0.0, 1.0, 2 * tau, 3 * tau**2, 3 * w**2 * tau**2 + 2 * w**3 * tau],
            [0.0, 0.0, 2.0, 6 * tau, 6 * w * tau**2 + 12 * w**2 * tau + 2 * w**3],
        ]
    )


def _section2_rows(tau: float) -> np.ndarray:
    """Value, d/dtau, d2/dtau2 of [1, s, s^2, s^3], s = tau - 1/3: shape (3, 4)."""
    s = tau - _TAU2
    return np.array([[1.0, s, s**2, s**3], [0.0, 1.0, 2 * s, 3 * s**2], [0.0, 0.0, 2.0, 6 * s]])


def _section3_rows(tau: float) -> np.ndarray:
    """Value, d/dtau, d2/dtau2 of [1, w, w^2, w^3, w^3 e^2], w = tau - 2/3, e = tau - 1."""
    w, e = tau - _TAU3, tau - 1.0
    return np.array(
        [
            [1.0, w, w**2, w**3, w**3 * e**2],
            [0.0, 1.0, 2 * w, 3 * w**2, 3 * w**2 * e**2 + 2 * w**3 * e],
            [0.0, 0.0, 2.0, 6 * w, 6 * w * e**2 + 12 * w**2 * e + 2 * w**3],
        ]
    )


def _condition_matrix() -> np.ndarray:
    """The 14 conditions of eq. (20), one row each, in normalised time: shape (14, 14)."""
    s1, s2, s3 = slice(0, 5), slice(5, 9), slice(9, 14)
    m = np.zeros((14, 14))
    m[0:3, s1] = _section1_rows(0.0)  # state of the initial trajectory at t_sd0
    r1, r2 = _section1_rows(_TAU2), _section2_rows(_TAU2)
    m[3, s1] = r1[0]  # theta_sd1(t_sd2) = theta_sd2
    m[4, s2] = r2[0]  # theta_sd2(t_sd2) = theta_sd2
    m[5:7, s1], m[5:7, s2] = r1[1:], -r2[1:]  # velocity, acceleration continuous at t_sd2
    r2, r3 = _section2_rows(_TAU3), _section3_rows(_TAU3)
    m[7, s2] = r2[0]  # theta_sd2(t_sd3) = theta_sd3
    m[8, s3] = r3[0]  # theta_sd3(t_sd3) = theta_sd3
    m[9:11, s2], m[9:11, s3] = r2[1:], -r3[1:]  # velocity, acceleration continuous at t_sd3
    m[11:14, s3] = _section3_rows(1.0)  # theta_lvk0, thetadot_sdd, zero acceleration
    return m


def _data_to_rhs() -> np.ndarray:
    """Maps the data [D v0, D^2 a0, th2, th3, th_lvk0, D v_sdd] to the rhs of eq. (20): (14, 6).

    Positions are offsets from theta_sd0 (its own row has rhs 0), which keeps digits.
    """
    b = np.zeros((14, 6))
    b[1, 0] = 1.0  # D thetadot_sd0
    b[2, 1] = 1.0  # D^2 thetaddot_sd0
    b[3, 2] = b[4, 2] = 1.0  # theta_sd2
    b[7, 3] = b[8, 3] = 1.0  # theta_sd3
    b[11, 4] = 1.0  # theta_lvk0
    b[12, 5] = 1.0  # D thetadot_sdd
    return b


_DEC_MATRIX = _condition_matrix()
_DEC_INVERSE = np.linalg.inv(_DEC_MATRIX)
# Checked constant (STYLE: method coefficients as checked constants): the inverse must be exact
# to rounding; the matrix is well conditioned (cond ~ 1e3), so this holds with a wide margin.
assert np.linalg.cond(_DEC_MATRIX) < 1e5
assert np.max(np.abs(_DEC_INVERSE @ _DEC_MATRIX - np.eye(14))) < 1e-12


def _snap_rational(x: np.ndarray, max_denominator: int = 100) -> np.ndarray:
    """Rounds entries that are small-denominator rationals to the nearest double, exactly.

    The gains are exact rationals (denominators 2, 5, 15); snapping them makes structural zeros
    exactly zero and removes the inversion's rounding. Checked: nothing moves by more than 1e-12.
    """
    snapped = np.array(
        [float(Fraction(v).limit_denominator(max_denominator)) for v in x.ravel()]
    ).reshape(x.shape)
    assert np.max(np.abs(snapped - x)) < 1e-12
    return snapped


# Normalised coefficients = data @ _DEC_GAIN, data [D v0, D^2 a0, th2, th3, th_lvk0, D v_sdd].
_DEC_GAIN = _snap_rational((_DEC_INVERSE @ _data_to_rhs()).T)  # (6, 14)


class DKAPlan(NamedTuple):
    """A planned DKA trajectory, per joint (a pytree; joint shape ``J``, usually ``(n,)``).

    Coefficients are the paper's, in physical time (eqs. 19, 22, 23): section 1 is a polynomial in
    ``t - t_sd0``, section 2 in ``t - t_sd2``, section 3 in ``t - t_sd3``, the quintic in
    ``t - t_a0``. Fields of infeasible joints are finite but meaningless; evaluation ignores them.
    """

    t_sd0: jax.Array  # J, s: trigger time, start of deceleration
    t_sd2: jax.Array  # J, s: end of deceleration section 1
    t_sd3: jax.Array  # J, s: end of deceleration section 2
    t_lvk0: jax.Array  # J, s: end of deceleration, start of low velocity
    t_a0: jax.Array  # J, s: end of low velocity, start of acceleration
    t_end: jax.Array  # J, s: arrival time T
    dec_coef: jax.Array  # J + (14,): [l10, l11, l12, l13, lf1, l20..l23, l30..l33, lf3], rad/s^j
    pos_lvk0: jax.Array  # J, rad: theta_lvk0, start of the low-velocity section
    vel_low: jax.Array  # J, rad/s: thetadot_sdd = K_v thetadot_sd0
    acc_coef: jax.Array  # J + (6,): [la0, ..., la5] of eq. (23), rad/s^j
    target: jax.Array  # J, rad: target angle reached at rest at T
    status: jax.Array  # J, int32: OK, ZERO_VELOCITY, TOO_LITTLE_TIME, BAD_FACTOR or BAD_INPUT
    overall_status: jax.Array  # (), int32: the largest status over the joints


def _feasibility(t_sd0, t_end, pos0, vel0, acc0, target, k_v, k_t1, k_t2, min_time, min_speed):
    """Status per joint; comparisons are written so that NaN lands in the failing branch."""
    finite = (
        jnp.isfinite(t_sd0)
        & jnp.isfinite(t_end)
        & jnp.isfinite(pos0)
        & jnp.isfinite(vel0)
        & jnp.isfinite(acc0)
        & jnp.isfinite(target)
    )
    factors_ok = (
        (k_v > 0)
        & (k_v < 1)
        & (k_t1 > 0)
        & (k_t1 < 1)
        & (k_t2 > 0)
        & (k_t2 < 1)
        & (k_t1 + k_t2 < 1)
    )
    time_ok = (t_end - t_sd0) >= min_time
    moving = jnp.abs(vel0) >= min_speed
    # Lowest precedence first: each later failure overrides the code.
    status = jnp.zeros(jnp.shape(pos0), jnp.int32)
    for failed, code in (
        (~moving, ZERO_VELOCITY),
        (~time_ok, TOO_LITTLE_TIME),
        (~factors_ok, BAD_FACTOR),
        (~finite, BAD_INPUT),
    ):
        status = jnp.where(failed, code, status)
    return status.astype(jnp.int32)


def _check_limits(min_time, min_speed) -> None:
    for name, value, ok, what in (("min_time", min_time, lambda x: x > 0, "> 0 [s]"),
                                  ("min_speed", min_speed, lambda x: x >= 0, ">= 0 [rad/s]")):
        if isinstance(value, (int, float, np.number)):  # traced values are the caller's
            check_number(name, value, ok, what)


def dka_plan(
    t_sd0,
    T,
    pos0,
    vel0,
    acc0,
    target,
    k_v=0.6,
    k_t1=0.2,
    k_t2=0.2,
    *,
    min_time=0.05,
    min_speed=1e-9,
) -> DKAPlan:
    """Plans the three-section DKA trajectory for every joint, in closed form.

    Pure and traceable: wrap in ``jax.jit`` / ``jax.vmap`` at the call site (or use
    :class:`DKAPlanner`). Every argument broadcasts (explicitly) to the joint shape of ``pos0``.

    Args:
        t_sd0: trigger time, s; scalar or joint-shaped.
        T: arrival time of the initial trajectory, s; scalar or joint-shaped.
        pos0, vel0, acc0: the initial trajectory's angle (rad), velocity (rad/s) and acceleration
            (rad/s^2) at ``t_sd0``; joint shape ``J``, e.g. ``(n,)``.
        target: target angle, rad; joint-shaped.
        k_v: decelerating velocity factor K_v of eq. (17), in (0, 1).
        k_t1: decelerating time factor K_t1 of eq. (18), in (0, 1).
        k_t2: low-velocity time factor K_t2 of eq. (21), in (0, 1), with K_t1 + K_t2 < 1.
        min_time: smallest remaining time ``T - t_sd0`` that is planned, s.
        min_speed: smallest ``|thetadot_sd0|`` that is decelerated, rad/s.

    Returns:
        A :class:`DKAPlan`; joints whose status is not ``OK`` keep the initial trajectory.

    References:
        Cao et al. 2019, eqs. (17)-(24); junction positions: see the module docstring.

    Raises:
        ValueError: for a ``min_time`` not > 0 or a ``min_speed`` not >= 0 (Python numbers;
            a plan with no time left would divide by zero, or run its sections backwards).
    """
    _check_limits(min_time, min_speed)
    pos0 = jnp.asarray(pos0)
    dtype = jnp.result_type(pos0.dtype, float)
    shape = pos0.shape

    def joint(x):
        return jnp.broadcast_to(jnp.asarray(x, dtype=dtype), shape)

    t_sd0, t_end, pos0, vel0, acc0, target = map(joint, (t_sd0, T, pos0, vel0, acc0, target))
    k_v, k_t1, k_t2 = map(joint, (k_v, k_t1, k_t2))
    status = _feasibility(
        t_sd0, t_end, pos0, vel0, acc0, target, k_v, k_t1, k_t2, min_time, min_speed
    )
    ok = status == OK

    # Safe values for infeasible joints keep every intermediate finite (values and gradients).
    one = jnp.ones_like(pos0)
    remaining = jnp.where(ok, t_end - t_sd0, one)  # T_sd
    k_t1 = jnp.where(ok, k_t1, 0.2 * one)
    k_t2 = jnp.where(ok, k_t2, 0.2 * one)
    safe = lambda x: jnp.where(ok, x, jnp.zeros_like(x))  # noqa: E731
    t_sd0_s, pos0_s, vel0_s, acc0_s, target_s = map(safe, (t_sd0, pos0, vel0, acc0, target))

    dec = k_t1 * remaining  # D = t_lvk0 - t_sd0 (eq. 18)
    low = k_t2 * remaining  # t_a0 - t_lvk0 (eq. 21)
    acc_dur = remaining - dec - low  # T - t_a0 > 0
    vel_sdd = jnp.where(ok, k_v, 0.6 * one) * vel0_s  # eq. (17)

    # Reference deceleration (module docstring), as offsets from theta_sd0.
    dv = vel_sdd - vel0_s

    def ref_offset(tau):
        return dec * (vel0_s * tau + dv * (tau**3 - 0.5 * tau**4))

    off_lvk0 = 0.5 * dec * (vel0_s + vel_sdd)  # = ref_offset(1)
    data = (
        dec * vel0_s,
        dec * dec * acc0_s,
        ref_offset(_TAU2),
        ref_offset(_TAU3),
        off_lvk0,
        dec * vel_sdd,
    )
    # The (6 x 14) matvec unrolled with the gains as scalar constants: joint-shaped elementwise
    # ops that XLA fuses. (A dot, or a (n, 14) broadcast against a constant array, measured
    # 3-20x slower on CPU for n = 7, with millisecond p99 from thread-pool hand-offs.)
    inv_dec = 1.0 / dec
    inv_pow = {p: inv_dec**p for p in set(_DEC_POWERS.tolist())}
    coefs = []
    for i in range(14):
        normalised = sum(float(_DEC_GAIN[k, i]) * data[k] for k in range(6) if _DEC_GAIN[k, i])
        coef = normalised * inv_pow[int(_DEC_POWERS[i])] if _DEC_POWERS[i] else normalised
        coefs.append(coef + pos0_s if i in _DEC_POSITION_ROWS else coef)  # offsets
    dec_coef = jnp.stack(coefs, axis=-1)

    # Accelerating quintic (eqs. 23-24) in sigma = (t - t_a0) / acc_dur, closed form for
    # p(0) = 0, p'(0) = v, p''(0) = 0, p(1) = h, p'(1) = p''(1) = 0 (offsets from theta_a0).
    off_a0 = off_lvk0 + vel_sdd * low
    h = (target_s - pos0_s) - off_a0
    v = acc_dur * vel_sdd
    inv_acc = 1.0 / acc_dur
    zeros = jnp.zeros_like(pos0_s)
    acc_coef = jnp.stack(
        [
            pos0_s + off_a0,
            vel_sdd,
            zeros,
            (10.0 * h - 6.0 * v) * inv_acc**3,
            (-15.0 * h + 8.0 * v) * inv_acc**4,
            (6.0 * h - 3.0 * v) * inv_acc**5,
        ],
        axis=-1,
    )

    return DKAPlan(
        t_sd0=t_sd0,
        t_sd2=t_sd0_s + dec * _TAU2,
        t_sd3=t_sd0_s + dec * _TAU3,
        t_lvk0=t_sd0_s + dec,
        t_a0=t_sd0_s + dec + low,
        t_end=t_end,
        dec_coef=dec_coef,
        pos_lvk0=pos0_s + off_lvk0,
        vel_low=vel_sdd,
        acc_coef=acc_coef,
        target=target,
        status=status,
        overall_status=jnp.max(status),
    )


def _section_with_quintic(c0, c1, c2, c3, cf, u, w, e):
    """Value and two derivatives of c0 + c1 u + c2 u^2 + c3 u^3 + cf w^3 e^2.

    Section 1 of eq. (19) is (u, w, e) = (t - t_sd0, t - t_sd2, t - t_sd0); section 3 is
    (t - t_sd3, t - t_sd3, t - t_lvk0).
    """
    pos = ((c3 * u + c2) * u + c1) * u + c0 + cf * (w**3 * e**2)
    vel = (3.0 * c3 * u + 2.0 * c2) * u + c1 + cf * (3.0 * w**2 * e**2 + 2.0 * w**3 * e)
    acc = 6.0 * c3 * u + 2.0 * c2 + cf * (6.0 * w * e**2 + 12.0 * w**2 * e + 2.0 * w**3)
    return pos, vel, acc


def dka_evaluate(plan: DKAPlan, t, fallback_pos, fallback_vel, fallback_acc):
    """Angle, velocity and acceleration of the DKA trajectory at time(s) ``t``.

    Args:
        plan: from :func:`dka_plan`, joint shape ``J``.
        t: time(s), s; any shape ``S`` (a scalar or a vector of times).
        fallback_pos, fallback_vel, fallback_acc: the initial trajectory at ``t``, shape
            ``S + J``; returned before ``t_sd0`` and, at every time, for joints that are not OK.

    Returns:
        ``(pos, vel, acc)``, each of shape ``S + J`` (rad, rad/s, rad/s^2). At and after ``T`` a
        planned joint is at rest at its target.
    """
    t = jnp.asarray(t, dtype=plan.t_sd0.dtype)
    jnd = plan.t_sd0.ndim
    tb = t.reshape(t.shape + (1,) * jnd)

    def lift(x):  # joint-shaped -> S-rank-padded, so every operation has equal rank
        return x.reshape((1,) * t.ndim + x.shape)

    c = [lift(plan.dec_coef[..., i]) for i in range(14)]
    a = [lift(plan.acc_coef[..., i]) for i in range(6)]
    ok = lift(plan.status) == OK
    # Infeasible joints may carry non-finite times; keep even their unselected branch finite.
    t_sd0 = jnp.where(ok, lift(plan.t_sd0), 0.0)
    t_end = jnp.where(ok, lift(plan.t_end), 1.0)
    t_sd2, t_sd3 = lift(plan.t_sd2), lift(plan.t_sd3)
    t_lvk0, t_a0 = lift(plan.t_lvk0), lift(plan.t_a0)

    u1 = tb - t_sd0
    sec1 = _section_with_quintic(c[0], c[1], c[2], c[3], c[4], u1, tb - t_sd2, u1)
    s2 = tb - t_sd2
    sec2 = (
        ((c[8] * s2 + c[7]) * s2 + c[6]) * s2 + c[5],
        (3.0 * c[8] * s2 + 2.0 * c[7]) * s2 + c[6],
        6.0 * c[8] * s2 + 2.0 * c[7],
    )
    u3 = tb - t_sd3
    sec3 = _section_with_quintic(c[9], c[10], c[11], c[12], c[13], u3, u3, tb - t_lvk0)
    vel_low = lift(plan.vel_low)
    zero = jnp.zeros_like(vel_low * tb)
    low = (lift(plan.pos_lvk0) + vel_low * (tb - t_lvk0), vel_low + zero, zero)
    s = tb - t_a0
    acc = (
        ((((a[5] * s + a[4]) * s + a[3]) * s + a[2]) * s + a[1]) * s + a[0],
        (((5.0 * a[5] * s + 4.0 * a[4]) * s + 3.0 * a[3]) * s + 2.0 * a[2]) * s + a[1],
        ((20.0 * a[5] * s + 12.0 * a[4]) * s + 6.0 * a[3]) * s + 2.0 * a[2],
    )
    rest = (lift(plan.target) + zero, zero, zero)

    pre = (tb < t_sd0) | ~ok
    in1, in2, in3 = tb < t_sd2, tb < t_sd3, tb < t_lvk0
    in_low, in_acc = tb < t_a0, tb < t_end

    # Latest section first, so each earlier one overrides for the times before its end.
    sections = ((in_acc, acc), (in_low, low), (in3, sec3), (in2, sec2), (in1, sec1))

    def select(fallback, k):
        value = rest[k]
        for inside, section in sections:
            value = jnp.where(inside, section[k], value)
        return jnp.where(pre, fallback, value)

    return (
        select(jnp.asarray(fallback_pos), 0),
        select(jnp.asarray(fallback_vel), 1),
        select(jnp.asarray(fallback_acc), 2),
    )


# Rows of the packed (31, n) output of the compiled planner: DKAPlan's fields, then the status
# per joint and the overall status (broadcast over the joints).
_PACKED_FIELDS = (
    ("t_sd0", 1), ("t_sd2", 1), ("t_sd3", 1), ("t_lvk0", 1), ("t_a0", 1), ("t_end", 1),
    ("dec_coef", 14), ("pos_lvk0", 1), ("vel_low", 1), ("acc_coef", 6), ("target", 1),
    ("status", 1), ("overall_status", 1),
)  # fmt: skip
_PACKED_ROWS = sum(w for _, w in _PACKED_FIELDS)
_PACK_CHUNK = 8  # rows per fused block, see _packed_plan


def _packed_index():
    """(row index or slice, is_block) of each float field in _PACKED_FIELDS, in order."""
    index, row = [], 0
    for name, width in _PACKED_FIELDS[:-2]:
        index.append((row, False) if width == 1 else (slice(row, row + width), True))
        row += width
    return tuple(index)


_PACKED_INDEX = _packed_index()


def _packed_plan(inputs, factors, min_time, min_speed):
    """dka_plan on a packed (6, n) input [t_sd0, T, pos0, vel0, acc0, target] -> (31, n).

    Shaped for XLA:CPU latency, measured on a 2-core machine: rows are built in blocks of
    ``_PACK_CHUNK`` behind optimization barriers, so the program is a handful of fused loops.
    XLA's thunk executor runs a program sequentially only if it has <= 8 thunks (or all its
    buffers are <= 512 bytes); otherwise it spreads independent kernels over its thread pool,
    and for n = 7 the hand-offs cost 4x the arithmetic (37 us instead of 8 us).
    """
    plan = dka_plan(
        *(inputs[i] for i in range(6)), *factors, min_time=min_time, min_speed=min_speed
    )
    rows = []
    for name, width in _PACKED_FIELDS:
        x = getattr(plan, name).astype(inputs.dtype)
        if name == "overall_status":  # () -> J: one row like the others
            x = jnp.broadcast_to(x, inputs.shape[1:])
        rows += [x] if width == 1 else [x[..., i] for i in range(width)]
    blocks = [
        jax.lax.optimization_barrier(jnp.stack(rows[i : i + _PACK_CHUNK]))
        for i in range(0, len(rows), _PACK_CHUNK)
    ]
    return jax.lax.optimization_barrier(jnp.concatenate(blocks))


class DKAPlanner:
    """Low-latency numpy-in / numpy-out DKA planning for a fixed number of joints.

    The factors are fixed at construction and the plan is compiled once, for one packed (6, n)
    input and one packed (31, n) output, so a call is one copy in and one compiled call. Two
    compiled forms of the same closed form (:func:`dka_plan`) are available:

    * ``backend="numba"`` (the default, ``"auto"``, when Numba is installed): the plan compiled by
      Numba (``flexjax.online._dka_host``). A call costs about 2 us, so it is the one to put in a
      1 kHz control loop.
    * ``backend="xla"``: :func:`dka_plan` AOT-compiled by JAX
      (``jax.jit(...).lower(...).compile()``); about 10 us per call, nearly all of it JAX's
      dispatch. For it, start JAX with ``jax.config.update("jax_cpu_enable_async_dispatch",
      False)`` (before the first computation): otherwise XLA:CPU runs any program it estimates
      above 1000 flops (7 joints are) on a worker thread, and the round trip dominates the call.

    Both give the same plan to rounding (checked in ``tests/test_dka.py``).

    Example::

        planner = DKAPlanner(7)
        plan = planner(t_sd0, T, pos0, vel0, acc0, target)  # numpy arrays of shape (7,)
        if plan.overall_status != OK: ...

    Args:
        n_joints: number of joints n.
        k_v, k_t1, k_t2, min_time, min_speed: as in :func:`dka_plan`.
        dtype: float dtype; float64 needs ``jax_enable_x64`` (else float32 is used).
        backend: ``"auto"``, ``"numba"`` or ``"xla"``.
    """

    def __init__(
        self,
        n_joints: int,
        k_v: float = 0.6,
        k_t1: float = 0.2,
        k_t2: float = 0.2,
        *,
        min_time: float = 0.05,
        min_speed: float = 1e-9,
        dtype=np.float64,
        backend: str = "auto",
    ):
        if isinstance(n_joints, bool) or not isinstance(n_joints, (int, np.integer)) \
                or n_joints < 1:
            raise ValueError(f"n_joints: must be an integer >= 1, got {n_joints!r}")
        self.n_joints = int(n_joints)
        self.factors = (float(k_v), float(k_t1), float(k_t2))
        if not (0 < self.factors[0] <= 1 and self.factors[1] > 0 and self.factors[2] > 0
                and self.factors[1] + self.factors[2] < 1):
            raise ValueError(f"k_v, k_t1, k_t2: need 0 < k_v <= 1, k_t1 > 0, k_t2 > 0 and "
                             f"k_t1 + k_t2 < 1 (eqs. 17-21), got {k_v}, {k_t1}, {k_t2}")
        self.min_time, self.min_speed = float(min_time), float(min_speed)
        _check_limits(self.min_time, self.min_speed)
        if np.dtype(dtype) not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise ValueError(f"dtype: must be float32 or float64, got {np.dtype(dtype).name}")
        self.dtype = np.dtype(jax.dtypes.canonicalize_dtype(dtype))
        if backend not in ("auto", "numba", "xla"):
            raise ValueError(f"backend must be 'auto', 'numba' or 'xla', not {backend!r}")
        if backend == "auto":
            backend = "numba" if importlib.util.find_spec("numba") is not None else "xla"
        self.backend = backend
        self._inputs = np.empty((6, self.n_joints), dtype=self.dtype)

        if backend == "numba":
            from flexjax.online._dka_host import host_kernel

            kernel = host_kernel()
            args = (*self.factors, self.min_time, self.min_speed)
            self._compiled = lambda inputs: kernel(inputs, *args)
        else:

            def packed(inputs):
                return _packed_plan(inputs, self.factors, self.min_time, self.min_speed)

            spec = jax.ShapeDtypeStruct((6, self.n_joints), self.dtype)
            self._compiled = jax.jit(packed).lower(spec).compile()
        # Compile (Numba) and touch every code path once, so the first real call is warm.
        self._inputs[:] = 1.0
        self._compiled(self._inputs)

    def replan(self, t_sd0, T, pos0, vel0, acc0, target) -> PackedPlan:
        """The low-latency call: numpy inputs (times scalar or (n,), states (n,); a scalar or a
        length-1 array broadcasts to every joint, numpy's rule) to the packed (31, n) numpy
        plan, wrapped in a :class:`PackedPlan` whose fields are views taken on access. One copy
        in, one compiled call, no per-field work; another shape is a ValueError naming it."""
        inputs = self._inputs
        try:
            inputs[0], inputs[1] = t_sd0, T
            inputs[2], inputs[3], inputs[4], inputs[5] = pos0, vel0, acc0, target
        except (ValueError, TypeError):  # checked only when the copy fails: no cost otherwise
            self._raise_bad_input(t_sd0, T, pos0, vel0, acc0, target)
        # Refilling the buffer next call is safe even if jax aliased it: np.asarray waits for
        # the result, and the computation reads its input only before producing it.
        return PackedPlan(np.asarray(self._compiled(inputs)))

    def _raise_bad_input(self, *args):
        names = ("t_sd0", "T", "pos0", "vel0", "acc0", "target")
        for name, x in zip(names, args):
            try:
                np.broadcast_to(np.asarray(x, dtype=self.dtype), (self.n_joints,))
            except (ValueError, TypeError):
                shape = np.shape(x) if isinstance(x, (list, tuple, np.ndarray)) else repr(x)
                raise ValueError(f"{name}: must be a number or ({self.n_joints},) numbers, "
                                 f"got {shape}") from None
        raise ValueError("replan: inputs must be numbers or (n,) arrays")  # not reached

    def __call__(self, t_sd0, T, pos0, vel0, acc0, target) -> DKAPlan:
        """Plans from numpy inputs (times scalar or (n,), states (n,)); returns numpy fields.

        Field shapes as in :class:`DKAPlan` with J = (n,); the arrays are views of one buffer.
        ``replan`` is the same without building the named tuple (about half the latency).
        """
        return self.replan(t_sd0, T, pos0, vel0, acc0, target).to_plan()


class PackedPlan:
    """A plan as the compiled planner returns it: one (31, n) numpy array (rows: DKAPlan's
    fields in order, coefficient blocks row by row, then the status per joint and the overall
    status). Attributes give DKAPlan's fields as numpy views (status as int32)."""

    __slots__ = ("array",)

    def __init__(self, array: np.ndarray):
        self.array = array

    @property
    def overall_status(self) -> int:
        """The largest status over the joints (``OK`` = 0 when every joint is feasible)."""
        return int(self.array[-1, 0])

    @property
    def status(self) -> np.ndarray:
        """(n,) int32 status per joint."""
        return self.array[-2].astype(np.int32)

    def to_plan(self) -> DKAPlan:
        """The fields as a :class:`DKAPlan` of numpy arrays (views of ``array``)."""
        floats = (getattr(self, name) for name, _ in _PACKED_FIELDS[:-2])
        return DKAPlan(*floats, status=self.status, overall_status=np.int32(self.overall_status))


def _packed_field(rows, block):
    return property(lambda self: self.array[rows].T if block else self.array[rows])


for (_name, _), (_rows, _block) in zip(_PACKED_FIELDS, _PACKED_INDEX):
    setattr(PackedPlan, _name, _packed_field(_rows, _block))
