"""Two-stage Gauss–Legendre (order 4) integration of the deflection dynamics, in ``lax.scan``.

The state is the joint deflection x = (δ, δ̇), δ = θ − q, with the motor angle θ(t) prescribed by
the commanded trajectory (DESIGN §2):

    δ̈ = θ̈ − M(q)⁻¹ (K δ + D δ̇ − C(q, q̇) q̇ − g(q)),   q = θ − δ,  q̇ = θ̇ − δ̇.

Stage equations. Because δ' = δ̇ is linear, the stage slopes of δ are eliminated exactly and only
the two stage accelerations a_i = δ̈(t_n + c_i h) are unknown (2n unknowns rather than 4n):

    δ_i = δ_n + c_i h δ̇_n + h² Σ_j (A²)_ij a_j,    δ̇_i = δ̇_n + h Σ_j A_ij a_j,
    r_i(a) = M(q_i)(θ̈_i − a_i) − (K δ_i + D δ̇_i − bias(q_i, q̇_i)) = 0   [Nm].

Simplified Newton with a frozen matrix N = I⊗M̄ + h² A²⊗K + h A⊗D (its stiff part exact, the
slowly varying M̄ taken from the previous step, the small ∂bias/∂(q, q̇) neglected), factorised once
per step; a fixed number of iterations, so a vmapped batch does no lane-divergent looping. The
force residual of the last iteration is returned so divergence is seen, never silent.

References: Cao et al. 2019, eqs. (9)–(10) (the paper's tableau is garbled; DESIGN §3 gives the
standard one used here); Hairer & Wanner, Solving ODEs II, §IV.8 (simplified Newton).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import lu_factor, lu_solve

from flexjax import _small
from flexjax.dynamics import Dynamics

_mm = _small.matmul


@dataclasses.dataclass(frozen=True)
class ButcherTableau:
    """An implicit Runge–Kutta tableau, checked on construction."""

    a: np.ndarray  # (s, s)
    b: np.ndarray  # (s,)
    c: np.ndarray  # (s,)
    order: int

    def __post_init__(self):
        a, b, c = np.asarray(self.a), np.asarray(self.b), np.asarray(self.c)
        if a.shape != (b.size, b.size) or c.shape != b.shape:
            raise ValueError("tableau shapes disagree")
        if not np.isclose(b.sum(), 1.0, atol=1e-14):
            raise ValueError("b must sum to 1")
        if not np.allclose(a.sum(axis=1), c, atol=1e-14):
            raise ValueError("rows of a must sum to c")


_R3 = np.sqrt(3.0)
#: The 2-stage Gauss–Legendre tableau (order 4, A-stable, symplectic).
GAUSS_LEGENDRE_2 = ButcherTableau(
    a=np.array([[0.25, 0.25 - _R3 / 6], [0.25 + _R3 / 6, 0.25]]),
    b=np.array([0.5, 0.5]),
    c=np.array([0.5 - _R3 / 6, 0.5 + _R3 / 6]),
    order=4,
)


_R15 = np.sqrt(15.0)
#: The 3-stage Gauss–Legendre tableau (order 6, A-stable, symplectic); Hairer & Wanner II,
#: Table IV.5.2. Each step costs 1.5× a 2-stage one, so it pays where it allows steps over 1.5×
#: longer at the same accuracy.
GAUSS_LEGENDRE_3 = ButcherTableau(
    a=np.array(
        [
            [5 / 36, 2 / 9 - _R15 / 15, 5 / 36 - _R15 / 30],
            [5 / 36 + _R15 / 24, 2 / 9, 5 / 36 - _R15 / 24],
            [5 / 36 + _R15 / 30, 2 / 9 + _R15 / 15, 5 / 36],
        ]
    ),
    b=np.array([5 / 18, 4 / 9, 5 / 18]),
    c=np.array([0.5 - _R15 / 10, 0.5, 0.5 + _R15 / 10]),
    order=6,
)


def gauss_legendre_tableau(stages: int) -> ButcherTableau:
    """The s-stage Gauss–Legendre collocation tableau (order 2s), computed: c the roots of the
    shifted Legendre polynomial P_s(2x − 1), a_ij = ∫₀^{c_i} ℓ_j with ℓ_j the Lagrange basis
    polynomials on c, b the Gauss quadrature weights (= ∫₀¹ ℓ_j); Hairer & Wanner II, §IV.5,
    eq. 5.3. For s = 2 and 3 it equals the closed forms above to round-off
    (tests/test_step_variants.py)."""
    x, w = np.polynomial.legendre.leggauss(stages)
    c, b = 0.5 * (x + 1.0), 0.5 * w  # b: the quadrature weights, more exact than ∫₀¹ ℓ_j
    a = np.empty((stages, stages))
    for j in range(stages):
        lj = np.polynomial.Polynomial.fromroots(np.delete(c, j))
        lj = (lj / lj(c[j])).integ()
        a[:, j] = lj(c) - lj(0.0)
    return ButcherTableau(a=a, b=b, c=c, order=2 * stages)


#: The 4-stage Gauss–Legendre tableau (order 8); 4/3 the work of a 3-stage step per Newton
#: iteration. On experiment A its converged step stays within 0.5% of Radau up to 20 ms, where
#: the 3-stage one needs 10 ms (benchmarks/RESULTS.md, ``bench_step_accuracy.py``).
GAUSS_LEGENDRE_4 = gauss_legendre_tableau(4)

#: Integrators by name (``make_problem(integrator=...)``, config ``simulation.integrator``).
TABLEAUS = {"gl2": GAUSS_LEGENDRE_2, "gl3": GAUSS_LEGENDRE_3, "gl4": GAUSS_LEGENDRE_4}


def tableau_for_stages(stages: int) -> ButcherTableau:
    """The Gauss–Legendre tableau with ``stages`` stages (2, 3 or 4)."""
    for tab in TABLEAUS.values():
        if tab.b.size == stages:
            return tab
    raise ValueError(f"no Gauss–Legendre tableau with {stages} stages")


def _extrapolation_matrix(c: np.ndarray) -> np.ndarray:
    """(s, s) P with P @ f(c) = p(1 + c), p the interpolating polynomial of degree s − 1 through
    (c_i, f_i): the predictor of the next step's stage values from this step's."""
    s = c.size
    out = np.empty((s, s))
    for j in range(s):
        for i in range(s):
            others = [k for k in range(s) if k != i]
            out[j, i] = np.prod([(1.0 + c[j] - c[k]) / (c[i] - c[k]) for k in others])
    return out


def _lu_unpivoted(m: jax.Array):
    """(k, k) → (U rows, L multipliers): an LU without pivoting, unrolled over k.

    Elementwise operations on rows and scalars only (no scatter, no LAPACK or cuBLAS call), so
    XLA fuses it with the rest of the step. Safe without pivoting for the Newton blocks here:
    each is M̄ (symmetric positive definite) plus positive multiples of diag(K) and diag(D),
    possibly with an imaginary diagonal part, so its Hermitian part is positive definite.
    """
    k = m.shape[-1]
    rows = [m[i] for i in range(k)]
    lower = [[] for _ in range(k)]
    for j in range(k - 1):
        for i in range(j + 1, k):
            mult = rows[i][j] / rows[j][j]
            lower[i].append(mult)
            rows[i] = rows[i] - mult * rows[j]
    return tuple(rows), tuple(tuple(x) for x in lower)


def _lu_unpivoted_solve(factors, r: jax.Array) -> jax.Array:
    """Solve L U x = r for ``factors`` = :func:`_lu_unpivoted` of a (k, k) matrix, r (k,)."""
    upper, lower = factors
    k = r.shape[-1]
    y = [r[i] for i in range(k)]
    for i in range(1, k):
        for j in range(i):
            y[i] = y[i] - lower[i][j] * y[j]
    x = [None] * k
    for i in range(k - 1, -1, -1):
        acc = y[i]
        for j in range(i + 1, k):
            acc = acc - upper[i][j] * x[j]
        x[i] = acc / upper[i][i]
    return jnp.stack(x)


def _real_block_form(a: np.ndarray):
    """A = W Λ W⁻¹ with W real (s, s) and Λ block diagonal: ("r", λ) for a real eigenvalue,
    ("c", α, β) for the 2×2 block [[α, β], [−β, α]] of a pair α ± iβ (β > 0). Gauss–Legendre
    A: one pair for s = 2, one real and one pair for s = 3."""
    lam, vec = np.linalg.eig(a)
    cols, blocks, used = [], [], np.zeros(lam.size, bool)
    for i in np.argsort(np.abs(lam.imag), kind="stable"):
        if used[i]:
            continue
        used[i] = True
        if abs(lam[i].imag) < 1e-12:
            cols.append(vec[:, i].real)
            blocks.append(("r", float(lam[i].real)))
            continue
        j = next(k for k in range(lam.size) if not used[k] and abs(lam[k] - lam[i].conj()) < 1e-9)
        used[j] = True
        top = i if lam[i].imag > 0 else j
        cols += [vec[:, top].real, vec[:, top].imag]
        blocks.append(("c", float(lam[top].real), float(lam[top].imag)))
    return np.stack(cols, 1), tuple(blocks)


@functools.cache
def _eigenbasis_cached(a_bytes: bytes, s: int):
    w, blocks = _real_block_form(np.frombuffer(a_bytes).reshape(s, s))
    return w, np.linalg.inv(w), blocks


def _eigenbasis(tab: ButcherTableau):
    """(W, W⁻¹, blocks) of :func:`_real_block_form` for ``tab``, computed once per tableau."""
    a = np.ascontiguousarray(tab.a, dtype=np.float64)
    return _eigenbasis_cached(a.tobytes(), a.shape[0])


class NewtonFactors(NamedTuple):
    """The frozen Newton matrix I⊗M̄ + h² A²⊗K + h A⊗D, factorised in A's real eigenbasis."""

    blocks: tuple  # per block of Λ: :func:`_lu_unpivoted` of an (n, n) real or complex block


def newton_factor(tab: ButcherTableau, h: float, mass, stiffness, damping) -> NewtonFactors:
    """Factorise N = I⊗M̄ + h² A²⊗K + h A⊗D [kg m²] block by block.

    With A = W Λ W⁻¹, N = (W⊗I)(I⊗M̄ + Λ²⊗h²K + Λ⊗hD)(W⁻¹⊗I): one real n × n block
    M̄ + λ²h²K + λhD per real eigenvalue and, per pair α ± iβ, one complex n × n block
    P − iQ with P = M̄ + (α² − β²)h²K + αhD and Q = (2αβh²K + βhD) diagonal (the real 2n × 2n
    block [[P, Q], [−Q, P]] acting on (x, y) is P − iQ acting on x + iy). For s = 3, n = 4
    that is one real and one complex 4 × 4 LU instead of a 12 × 12 one.

    Args: ``tab`` the s-stage tableau; h the step [s]; ``mass`` M̄ (n, n) [kg m²]; ``stiffness``
    K (n,) [Nm/rad]; ``damping`` D (n,) [Nm s/rad].
    """
    _, _, blocks = _eigenbasis(tab)
    hk, hd = h * h * stiffness, h * damping
    out = []
    for blk in blocks:
        if blk[0] == "r":
            lam = blk[1]
            out.append(_lu_unpivoted(mass + jnp.diag(lam * lam * hk + lam * hd)))
        else:
            al, be = blk[1], blk[2]
            p = mass + jnp.diag((al * al - be * be) * hk + al * hd)
            q = 2.0 * al * be * hk + be * hd
            out.append(_lu_unpivoted(p - 1j * jnp.diag(q)))
    return NewtonFactors(tuple(out))


def newton_solve(tab: ButcherTableau, factors: NewtonFactors, r: jax.Array) -> jax.Array:
    """N⁻¹ r for r (s, n) [Nm] → (s, n) [rad/s²], N as factorised by :func:`newton_factor`."""
    w, w_inv, blocks = _eigenbasis(tab)
    dtype = r.dtype
    u = _mm(jnp.asarray(w_inv, dtype), r)
    rows, i = [], 0
    for blk, f in zip(blocks, factors.blocks):
        if blk[0] == "r":
            rows.append(_lu_unpivoted_solve(f, u[i]))
            i += 1
        else:
            z = _lu_unpivoted_solve(f, u[i] + 1j * u[i + 1])
            rows += [z.real.astype(dtype), z.imag.astype(dtype)]
            i += 2
    return _mm(jnp.asarray(w, dtype), jnp.stack(rows))


#: How gauss_step solves its Newton system: "eigen" (:func:`newton_factor`, the default) or
#: "lu" (one pivoted LU of the whole (sn, sn) matrix, LAPACK / cuBLAS). Read at trace time.
NEWTON_SOLVER = "eigen"


class DeflectionState(NamedTuple):
    """Integrator carry."""

    deflection: jax.Array  # (n,) δ [rad]
    deflection_rate: jax.Array  # (n,) δ̇ [rad/s]
    stage_accel: jax.Array  # (s, n) last step's stage accelerations: the Newton predictor [rad/s²]
    frozen_mass: jax.Array  # (n, n) M̄ for the Newton matrix [kg m²]


class StageDrive(NamedTuple):
    """Motor angle θ and its derivatives at the s stage times of one step, (s, n) each."""

    pos: jax.Array  # [rad]
    vel: jax.Array  # [rad/s]
    acc: jax.Array  # [rad/s²]


def initial_state(
    dyn: Dynamics, deflection: jax.Array, motor_pos: jax.Array, stages: int = 2
) -> DeflectionState:
    """Carry for an arm at rest: δ̇ = 0, M̄ = M(θ − δ), for an integrator of ``stages`` stages;
    ``deflection`` δ (n,) [rad] and ``motor_pos`` θ (n,) [rad]; stage accelerations (s, n) zero."""
    q = motor_pos - deflection
    mass, _ = dyn.terms(q, jnp.zeros_like(q))
    n = deflection.shape[0]
    return DeflectionState(
        deflection=deflection,
        deflection_rate=jnp.zeros_like(deflection),
        stage_accel=jnp.zeros((stages, n), deflection.dtype),
        frozen_mass=mass,
    )


def gauss_step(
    dyn: Dynamics,
    stiffness: jax.Array,
    damping: jax.Array,
    h: float,
    state: DeflectionState,
    drive: StageDrive,
    newton_iterations: int,
) -> tuple[DeflectionState, jax.Array]:
    """One Gauss–Legendre step of size h [s]; the stage count s (2, 3 or 4) is that of ``drive``.

    With s = 2 it is the paper's integrator (eqs. 9–10), also available as :func:`gl2_step`.

    Args:
      stiffness, damping: (n,) K [Nm/rad] and D [Nm s/rad].
      drive: θ, θ̇, θ̈ at t_n + c_i h, (s, n) each.
      newton_iterations: fixed count (static).

    Returns:
      (new state, residual) where residual () is max |r_i| [Nm] at the iterate entering the last
      Newton iteration (before its correction; with one iteration, the predictor's).
    """
    stages = drive.pos.shape[0]
    tab = tableau_for_stages(stages)
    dtype = state.deflection.dtype
    a = jnp.asarray(tab.a, dtype)
    a2 = jnp.asarray(tab.a @ tab.a, dtype)
    c = jnp.asarray(tab.c, dtype)
    ba = jnp.asarray(tab.b @ tab.a, dtype)
    b = jnp.asarray(tab.b, dtype)
    n = stiffness.shape[0]
    d0, v0 = state.deflection, state.deflection_rate

    # Frozen Newton matrix (sn, sn) = I⊗M̄ + h² A²⊗K + h A⊗D.
    if NEWTON_SOLVER == "eigen":
        factors = newton_factor(tab, h, state.frozen_mass, stiffness, damping)
        solve = lambda r: newton_solve(tab, factors, r)  # noqa: E731
    else:
        eye = jnp.eye(stages, dtype=dtype)
        newton_matrix = (
            jnp.kron(eye, state.frozen_mass)
            + h * h * jnp.kron(a2, jnp.diag(stiffness))
            + h * jnp.kron(a, jnp.diag(damping))
        )
        lu = lu_factor(newton_matrix)
        solve = lambda r: lu_solve(lu, r.reshape(stages * n)).reshape(stages, n)  # noqa: E731

    def stage_residual(acc):
        delta = d0[None, :] + h * c[:, None] * v0[None, :] + h * h * _mm(a2, acc)
        delta_rate = v0[None, :] + h * _mm(a, acc)
        q = drive.pos - delta
        qd = drive.vel - delta_rate
        mass, bias = jax.vmap(dyn.terms)(q, qd)
        spring = stiffness[None, :] * delta + damping[None, :] * delta_rate
        r = _small.einsum("sij,sj->si", mass, drive.acc - acc) - (spring - bias)
        return r, mass

    def newton(acc, _):
        r, mass = stage_residual(acc)
        acc = acc + solve(r)
        return acc, (jnp.max(jnp.abs(r)), mass)

    # Predictor: the polynomial through the last step's stage accelerations, extrapolated to this
    # step's stage times (order s, so one Newton iteration often suffices).
    prev = state.stage_accel
    if stages == 2:  # the linear interpolant, written out (the paper's integrator, bit for bit)
        slope = (prev[1] - prev[0]) / (c[1] - c[0])
        guess = prev[0][None, :] + (1.0 + c - c[0])[:, None] * slope[None, :]
    else:
        guess = _mm(jnp.asarray(_extrapolation_matrix(tab.c), dtype), prev)
    acc, (residuals, masses) = jax.lax.scan(newton, guess, None, length=newton_iterations)
    new_d = d0 + h * v0 + h * h * _mm(ba, acc)
    new_v = v0 + h * _mm(b, acc)
    # M̄ for the next step: the mass matrix at the stage nearest the step's end.
    new_state = DeflectionState(new_d, new_v, acc, masses[-1, stages - 1])
    return new_state, residuals[-1]


#: The paper's 2-stage step: ``gauss_step`` with a (2, n) drive.
gl2_step = gauss_step


def stage_times(
    t0: float, h: float, n_steps: int, tableau: ButcherTableau = GAUSS_LEGENDRE_2
) -> np.ndarray:
    """(n_steps, s) times t_n + c_i h [s], numpy float64."""
    t = t0 + h * np.arange(n_steps)[:, None]
    return t + h * tableau.c[None, :]
