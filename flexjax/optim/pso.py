"""Constriction-factor particle swarm optimisation (CP-PSO's search engine).

Global-best PSO with Clerc's constriction factor. The swarm is an immutable pytree
(`SwarmState`), the numeric coefficients another (`PSOParams`); `step` is pure, `run` scans it.
Both pytrees hold arrays only, so `jax.vmap` over ``(params, state)`` runs many seeds or tasks at
once, and a state can be checkpointed between chunks of iterations.

Update (synchronous, every particle sees the same personal and global bests)::

    v ← φ [v + c1 r1 (p − x) + c2 r2 (g − x)],   v ← clip(v, −v_max, v_max),   x ← x + v,
    φ = 2 / |2 − C − √(C² − 4C)|,   C = c1 + c2 > 4,

with r1, r2 ~ U[0, 1) drawn per particle and dimension. Positions are then clipped to the search
box and the velocity of every clipped component is set to zero ("absorbing" walls), so a particle
does not keep pushing against the wall. Fitness NaN counts as +inf. Personal and global bests are
replaced only on strict improvement (ties keep the old one).

References: Cao et al., "Trajectory Modified in Joint Space for Vibration Suppression of
Manipulator", §III.A, eqs. (13)–(14); M. Clerc and J. Kennedy, "The particle swarm — explosion,
stability, and convergence in a multidimensional complex space", IEEE TEC 6(1), 2002.
flexjax DESIGN §6.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

#: Paper's (and Clerc's) learning factors; φ(2.05, 2.05) ≈ 0.7298.
DEFAULT_C1 = 2.05
DEFAULT_C2 = 2.05
#: Default velocity clamp as a fraction of the box width (used by `make_params`).
DEFAULT_VELOCITY_FRACTION = 0.5
#: Initial velocities are drawn uniformly from ±INIT_VELOCITY_FRACTION · v_max.
INIT_VELOCITY_FRACTION = 0.5

FitnessFn = Callable[[jax.Array], jax.Array]
"""(S, D) positions → (S,) fitness, to be minimised; a pure JAX function (vmap inside it)."""


class PSOParams(NamedTuple):
    """Numeric PSO coefficients (a pytree of arrays, so it can be vmapped over tasks).

    Build with `make_params`, which checks C = c1 + c2 > 4.
    """

    c1: jax.Array  # shape=(), self-learning factor (pull towards the personal best).
    c2: jax.Array  # shape=(), group-learning factor (pull towards the global best).
    lower: jax.Array  # shape=(D,), lower corner of the search box.
    upper: jax.Array  # shape=(D,), upper corner of the search box.
    v_max: jax.Array  # shape=(D,), velocity clamp per dimension (> 0).


class SwarmState(NamedTuple):
    """The changing state of a swarm of S particles in D dimensions (a pytree of arrays)."""

    position: jax.Array  # shape=(S, D), current particle positions.
    velocity: jax.Array  # shape=(S, D), current particle velocities (per iteration).
    best_position: jax.Array  # shape=(S, D), personal best positions p.
    best_fitness: jax.Array  # shape=(S,), fitness at best_position (+inf for NaN).
    global_best_position: jax.Array  # shape=(D,), global best position g.
    global_best_fitness: jax.Array  # shape=(), fitness at global_best_position.
    key: jax.Array  # shape=(2,), dtype=uint32, raw PRNG key (jax.random.PRNGKey style).
    iteration: jax.Array  # shape=(), dtype=int32, number of `step` calls so far.
    evaluations: jax.Array  # shape=(), dtype=int32, fitness evaluations so far (S per step).


def constriction(c1: float, c2: float) -> float:
    """Clerc's constriction factor φ = 2 / |2 − C − √(C² − 4C)|, C = c1 + c2.

    Args:
      c1: self-learning factor (Python float).
      c2: group-learning factor (Python float).

    Returns:
      φ (Python float); 0.7298 for c1 = c2 = 2.05.

    Raises:
      ValueError: if c1 or c2 is negative or not finite, or C = c1 + c2 ≤ 4 (φ is then
        complex or the swarm does not converge).

    References: Cao et al., eq. (14); Clerc & Kennedy 2002.
    """
    for name, x in (("c1", c1), ("c2", c2)):
        if not (math.isfinite(float(x)) and float(x) >= 0):
            raise ValueError(f"pso: {name} must be a finite number >= 0, got {x!r}")
    c = float(c1) + float(c2)
    if not c > 4.0:
        raise ValueError(f"pso: c1 + c2 must exceed 4 for the constriction factor, got {c}")
    return 2.0 / abs(2.0 - c - math.sqrt(c * c - 4.0 * c))


def _constriction(c1: jax.Array, c2: jax.Array) -> jax.Array:
    # Traced twin of `constriction` (params may be batched); validity was checked in make_params.
    c = c1 + c2
    return 2.0 / jnp.abs(2.0 - c - jnp.sqrt(c * c - 4.0 * c))


def make_params(
    lower,
    upper,
    v_max=None,
    *,
    c1: float = DEFAULT_C1,
    c2: float = DEFAULT_C2,
    dtype=None,
) -> PSOParams:
    """Checked `PSOParams` for the box [lower, upper].

    Args:
      lower: (D,) lower corner of the search box (or a scalar, broadcast to D with `upper`).
      upper: (D,) upper corner, > lower.
      v_max: (D,) or scalar velocity clamp; default DEFAULT_VELOCITY_FRACTION · (upper − lower).
      c1: self-learning factor (Python float).
      c2: group-learning factor (Python float); c1 + c2 must exceed 4.
      dtype: floating dtype of the arrays; default JAX's default float.

    Returns:
      PSOParams with c1, c2 of shape () and lower, upper, v_max of shape (D,).

    Raises:
      ValueError: if c1 + c2 ≤ 4, the box is empty or not finite, v_max ≤ 0, shapes disagree
        or ``dtype`` is not floating.
    """
    constriction(c1, c2)
    dtype = jnp.dtype(dtype) if dtype is not None else jnp.zeros(()).dtype
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"pso: dtype must be a floating dtype, got {dtype.name}")
    # Checked on host values: this is configuration, not traced code.
    lower_np = np.asarray(lower, dtype)
    upper_np = np.asarray(upper, dtype)
    if lower_np.ndim > 1 or upper_np.ndim > 1:
        raise ValueError("pso: lower and upper must be scalars or (D,) vectors")
    shape = np.broadcast_shapes(lower_np.shape, upper_np.shape)
    if len(shape) != 1:
        raise ValueError("pso: at least one of lower, upper must be a (D,) vector")
    lower_np = np.broadcast_to(lower_np, shape)
    upper_np = np.broadcast_to(upper_np, shape)
    if shape[0] == 0:
        raise ValueError("pso: the search box needs at least one dimension (D >= 1)")
    if not (np.all(np.isfinite(lower_np)) and np.all(np.isfinite(upper_np))):
        raise ValueError("pso: lower and upper must be finite (the swarm is drawn uniformly in "
                         "the box)")
    if not np.all(upper_np > lower_np):
        raise ValueError("pso: the search box must satisfy upper > lower in every dimension")
    if v_max is None:
        v_max_np = DEFAULT_VELOCITY_FRACTION * (upper_np - lower_np)
    else:
        v_max_np = np.broadcast_to(np.asarray(v_max, dtype), shape)
    if not np.all(v_max_np > 0):
        raise ValueError("pso: v_max must be positive")
    return PSOParams(
        c1=jnp.asarray(c1, dtype),
        c2=jnp.asarray(c2, dtype),
        lower=jnp.asarray(lower_np),
        upper=jnp.asarray(upper_np),
        v_max=jnp.asarray(v_max_np),
    )


def _raw_key(key: jax.Array) -> jax.Array:
    # Typed keys (jax.random.key) are stored as raw uint32 data so orbax can save them.
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key


def _evaluate(fitness_fn: FitnessFn, position: jax.Array, dtype) -> jax.Array:
    fitness = jnp.asarray(fitness_fn(position))
    if fitness.shape != position.shape[:1]:
        raise ValueError(
            f"pso: fitness_fn must map (S, D) to (S,), got {position.shape} -> {fitness.shape}"
        )
    fitness = fitness.astype(dtype)
    return jnp.where(jnp.isnan(fitness), jnp.inf, fitness)


def init_unevaluated(
    key: jax.Array,
    params: PSOParams,
    swarm_size: int,
    include: jax.Array | None = None,
) -> SwarmState:
    """A fresh swarm whose positions are not evaluated yet: the first `step` evaluates them
    (without moving them) and so completes what `init` does.

    Lets a driver run the initial evaluation and the iterations through one fitness call site
    (one `step` in one compiled loop): XLA then compiles the fitness once instead of twice.

    Args: as for `init`, without the fitness.

    Returns:
      SwarmState with iteration = −1, evaluations = 0, every best fitness +inf and the bests'
      positions the initial positions (so an all-NaN first evaluation leaves what `init` leaves).
    """
    if swarm_size < 1:
        raise ValueError(f"pso: swarm_size must be >= 1, got {swarm_size}")
    lower, upper, v_max = params.lower, params.upper, params.v_max
    dim = lower.shape[-1]
    dtype = lower.dtype
    key = _raw_key(key)
    key, key_x, key_v = jax.random.split(key, 3)
    unit_x = jax.random.uniform(key_x, (swarm_size, dim), dtype)
    unit_v = jax.random.uniform(key_v, (swarm_size, dim), dtype, minval=-1.0, maxval=1.0)
    position = lower[None, :] + unit_x * (upper - lower)[None, :]
    velocity = INIT_VELOCITY_FRACTION * unit_v * v_max[None, :]
    if include is not None:
        include = jnp.asarray(include, dtype)
        if include.ndim != 2 or include.shape[1] != dim or include.shape[0] > swarm_size:
            raise ValueError(
                f"pso: include must be (k, {dim}) with k <= swarm_size={swarm_size}, "
                f"got {include.shape}"
            )
        position = position.at[: include.shape[0]].set(include)
        position = jnp.clip(position, lower[None, :], upper[None, :])
    inf = jnp.full((swarm_size,), jnp.inf, dtype)
    return SwarmState(
        position=position,
        velocity=velocity,
        best_position=position,
        best_fitness=inf,
        global_best_position=position[0],
        global_best_fitness=inf[0],
        key=key,
        iteration=jnp.full((), -1, jnp.int32),
        evaluations=jnp.zeros((), jnp.int32),
    )


def init(
    key: jax.Array,
    params: PSOParams,
    fitness_fn: FitnessFn,
    swarm_size: int,
    include: jax.Array | None = None,
) -> SwarmState:
    """A fresh swarm: positions uniform in the box, velocities uniform in ±½ v_max.

    Args:
      key: PRNG key, raw uint32 (2,) as from `jax.random.PRNGKey` (a typed key is converted).
      params: PSO coefficients and search box (D dimensions).
      fitness_fn: (S, D) → (S,) fitness to minimise; evaluated once here.
      swarm_size: number of particles S (static Python int).
      include: optional (k, D) positions, k ≤ S, used as the first k particles (e.g. the zero
        increment = the initial trajectory, so the result is never worse than it). They are
        clipped to the box like every position; their velocities are random like the others.

    Returns:
      SwarmState with iteration = 0 and evaluations = S: `init_unevaluated` and its first
      `step`.

    Raises:
      ValueError: on bad shapes (at trace time).
    """
    return step(params, init_unevaluated(key, params, swarm_size, include), fitness_fn)


def step(params: PSOParams, state: SwarmState, fitness_fn: FitnessFn) -> SwarmState:
    """One synchronous CP-PSO iteration (velocity by eq. 14, position x ← x + v by eq. 13),
    then fitness and best updates.

    A swarm from `init_unevaluated` (iteration −1) is not moved: this step evaluates its
    initial positions and keeps its key (the move is computed and discarded with ``where``, so
    the fitness stays one call site).

    Args:
      params: PSO coefficients and search box.
      state: current swarm.
      fitness_fn: (S, D) → (S,) fitness to minimise.

    Returns:
      The next SwarmState (iteration + 1, evaluations + S).

    References: Cao et al., eq. (14).
    """
    lower = params.lower[None, :]
    upper = params.upper[None, :]
    v_max = params.v_max[None, :]
    dtype = state.position.dtype
    x = state.position
    fresh = state.iteration < 0
    key, key_1, key_2 = jax.random.split(state.key, 3)
    r1 = jax.random.uniform(key_1, x.shape, dtype)
    r2 = jax.random.uniform(key_2, x.shape, dtype)
    phi = _constriction(params.c1, params.c2)
    velocity = phi * (
        state.velocity
        + params.c1 * r1 * (state.best_position - x)
        + params.c2 * r2 * (state.global_best_position[None, :] - x)
    )
    velocity = jnp.clip(velocity, -v_max, v_max)
    unclipped = x + velocity
    position = jnp.clip(unclipped, lower, upper)
    # Absorbing walls: a clipped component stops, instead of pressing on against the wall.
    velocity = jnp.where(position == unclipped, velocity, jnp.zeros_like(velocity))
    position = jnp.where(fresh, x, position)
    velocity = jnp.where(fresh, state.velocity, velocity)
    key = jnp.where(fresh, state.key, key)

    fitness = _evaluate(fitness_fn, position, state.best_fitness.dtype)
    improved = fitness < state.best_fitness  # Strict: ties keep the old personal best.
    best_fitness = jnp.where(improved, fitness, state.best_fitness)
    best_position = jnp.where(improved[:, None], position, state.best_position)
    leader = jnp.argmin(best_fitness)  # First index among equals.
    global_improved = best_fitness[leader] < state.global_best_fitness
    global_best_fitness = jnp.where(
        global_improved, best_fitness[leader], state.global_best_fitness
    )
    global_best_position = jnp.where(
        global_improved, best_position[leader], state.global_best_position
    )
    return SwarmState(
        position=position,
        velocity=velocity,
        best_position=best_position,
        best_fitness=best_fitness,
        global_best_position=global_best_position,
        global_best_fitness=global_best_fitness,
        key=key,
        iteration=state.iteration + 1,
        evaluations=state.evaluations + jnp.asarray(x.shape[0], jnp.int32),
    )


def run(
    params: PSOParams, state: SwarmState, fitness_fn: FitnessFn, n_iterations: int
) -> tuple[SwarmState, jax.Array]:
    """`n_iterations` steps: `advance` with the count static (XLA's loop then has a known trip
    count) and the history exactly n_iterations long.

    Running in chunks (run(a) then run(b)) gives the same state as run(a + b): the PRNG key
    travels in the state.

    Args:
      params: PSO coefficients and search box.
      state: swarm to continue from.
      fitness_fn: (S, D) → (S,) fitness to minimise.
      n_iterations: number of steps (static Python int, ≥ 0).

    Returns:
      (final state, history) where history (n_iterations,) is the global best fitness after each
      step.
    """
    state, history = advance(params, state, fitness_fn, n_iterations, max(n_iterations, 1))
    return state, history[:n_iterations]


def advance(
    params: PSOParams, state: SwarmState, fitness_fn: FitnessFn, n_steps: jax.Array, length: int
) -> tuple[SwarmState, jax.Array]:
    """`n_steps` steps, a count ≤ ``length`` (traced: one ``while`` loop), keeping the global
    best fitness after each.

    One compiled program then serves every chunk size up to ``length`` (a driver's full chunks,
    its last, shorter one, and a first one that also evaluates an `init_unevaluated` swarm), so
    the fitness is compiled once.

    Args:
      n_steps: () int, 0 ≤ n_steps ≤ length (not checked on device: larger counts keep
        stepping, each step past ``length`` overwriting the history's last entry).
      length: size of the history buffer (static Python int ≥ 1).

    Returns:
      (final state, history) with history (length,): the global best fitness after each step,
      +inf after the n_steps-th.
    """
    dtype = state.global_best_fitness.dtype
    hist = jnp.full((length,), jnp.inf, dtype)

    def body(i, carry):
        st, h = carry
        st = step(params, st, fitness_fn)
        return st, jax.lax.dynamic_update_index_in_dim(h, st.global_best_fitness, i, 0)

    return jax.lax.fori_loop(0, n_steps, body, (state, hist))
