"""CP-PSO sharded across devices (GPUs of one host, or of several hosts) with `jax.sharding`.

The swarm's particle axis, or the leading seed/task batch axis of a batched swarm, is split over
a one-dimensional device mesh (axis name `AXIS`). The PSO update is `pso.step` itself, compiled
as one SPMD program by sharded `jit`:

* the state is pinned to its `NamedSharding` with `jax.lax.with_sharding_constraint` after every
  iteration, so it never leaves its devices;
* r1, r2 are drawn by `pso.step` from the state's key for the *whole* (S, D) swarm, exactly as
  in the unsharded run; with JAX's partitionable threefry (the default since JAX 0.5) each
  device computes only its own block of those numbers;
* the fitness is wrapped in `jax.shard_map`, so each device simulates only its own particles;
* the personal bests stay local, and the global best is reduced across devices every iteration:
  XLA's SPMD partitioner turns `pso.step`'s ``argmin`` and ``best_position[leader]`` into a
  cross-device reduction (an all-gather of the S personal-best fitnesses, the S × D personal-best
  positions and each device's local winner, then the same first-index argmin everywhere). Each
  device receives S · (D + 1) numbers per iteration, e.g. 86 MB for 4 × 65,536 particles in 40
  float64 dimensions: a fraction of a millisecond at NVLink bandwidth (not measured here),
  against seconds of simulation.

Layouts (`layout=`):

* ``"particles"`` (default): the particle axis S is split, for one swarm (S, D) or a batch
  (B, S, D) as `flexjax.experiments.run_pso` makes (vmapped over seeds, optionally one task
  each: ``tasks=``). For swarms too big for one device.
* ``"batch"``: the leading batch axis B of a batched swarm is split; each device runs whole
  swarms, so no reduction crosses devices. For many seeds or tasks of moderate size.

Sizes must be divisible by the device count: a `ValueError` is raised otherwise, rather than
padding, because padding would change the shape of the (S, D) draws of r1 and r2 and hence every
random number, and the sharded run would no longer reproduce the unsharded one.

Equality with the unsharded run. The sharding itself changes no bit: every particle's update is
the same sequence of IEEE operations on the same random numbers, and the cross-device reduction
is a min/argmin, which is exact and independent of order. So the result is bitwise that of
`pso.run` (and `pso.init`) compiled the same way (``params`` passed as a jit argument; a jit that
closes over them as constants lets XLA fold them differently, about 1e-14 after 30 iterations on
the sphere), provided the fitness of a particle does not depend on how many particles are
evaluated together. The sphere's does not; the flexjax simulator's does on XLA CPU, in the last
bits (XLA compiles the vmapped rollout differently for a batch of S and for blocks of
S / n_devices): the sharded run then equals bitwise the unsharded one whose fitness is evaluated
in the same blocks, and the plain unsharded one to about 4e-15 relative (tests/test_sharding.py).

Several hosts: call `initialize_multihost` first thing in every process, then use the same
calls; `make_mesh` spans the devices of all processes (see the README, "Running on several GPUs
and several hosts").

References: JAX documentation, "Distributed arrays and automatic parallelization",
"Manual parallelism with shard_map" and "Multi-process environments"; flexjax DESIGN §6.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from flexjax.optim import pso

#: Name of the single mesh axis the particle (or batch) axis is split over.
AXIS = "particles"
#: The layouts `run_sharded` accepts.
LAYOUTS = ("particles", "batch")

# Fields of SwarmState that carry the particle axis S; the others are per swarm.
_PER_PARTICLE = frozenset({"position", "velocity", "best_position", "best_fitness"})


def _shard_map(f, mesh: Mesh, in_specs, out_specs):
    # jax.shard_map is public from JAX 0.6.1 (check_vma); older releases have the experimental
    # one (check_rep). The replication check is off: outputs here are sharded, never claimed
    # replicated, and user fitness code may use primitives without replication rules.
    if hasattr(jax, "shard_map"):
        return jax.shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs,
                             check_vma=False)
    from jax.experimental.shard_map import shard_map

    return shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_rep=False)


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A one-dimensional device mesh with axis `AXIS` ("particles").

    Args:
      devices: the devices to spread over, in order; default `jax.devices()`, i.e. every device
        of every process (after `initialize_multihost`, those of all hosts).

    Returns:
      Mesh of shape (len(devices),).
    """
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("sharding: make_mesh needs at least one device")
    return Mesh(np.asarray(devices, dtype=object), (AXIS,))


def _check_layout(layout: str) -> None:
    if layout not in LAYOUTS:
        raise ValueError(f"sharding: layout must be one of {LAYOUTS}, got {layout!r}")


def _batch_ndim(state: pso.SwarmState) -> int:
    ndim = len(state.position.shape)
    if ndim not in (2, 3):
        raise ValueError(
            "sharding: expected a swarm (S, D) or a batch of swarms (B, S, D), got position "
            f"of shape {tuple(state.position.shape)}"
        )
    return ndim - 2


def _check_divisible(size: int, n_devices: int, what: str) -> None:
    if size % n_devices:
        lower = size // n_devices * n_devices
        choices = f"{lower} or {lower + n_devices}" if lower else f"{n_devices}"
        raise ValueError(
            f"sharding: {what} {size} is not divisible by the {n_devices} devices of the mesh; "
            f"use a multiple of {n_devices} ({choices}) or a mesh of fewer devices. (Not padded: "
            "padding would change the random draws, so the run would differ from the unsharded "
            "one.)"
        )


def state_sharding(state: pso.SwarmState, mesh: Mesh, layout: str = "particles"):
    """The `NamedSharding` of every field of ``state`` for ``layout``.

    Args:
      state: a SwarmState (or its `jax.eval_shape`), unbatched (S, D) or batched (B, S, D).
      mesh: a mesh from `make_mesh`.
      layout: ``"particles"`` splits S; ``"batch"`` splits B (batched states only).

    Returns:
      A SwarmState whose leaves are NamedShardings: per-particle fields split on S (or B),
      per-swarm fields (global best, key, counters) replicated (or split on B).

    Raises:
      ValueError: for an unknown layout, a bad rank, or a size not divisible by the mesh.
    """
    _check_layout(layout)
    batch = _batch_ndim(state)
    n_devices = mesh.devices.size
    if layout == "batch":
        if not batch:
            raise ValueError("sharding: layout 'batch' needs a batched swarm (B, S, D)")
        _check_divisible(state.position.shape[0], n_devices, "batch size")
        split = NamedSharding(mesh, P(AXIS))
        return pso.SwarmState(*(split for _ in pso.SwarmState._fields))
    _check_divisible(state.position.shape[batch], n_devices, "swarm size")
    split = NamedSharding(mesh, P(*([None] * batch), AXIS))
    whole = NamedSharding(mesh, P())
    return pso.SwarmState(
        *(split if name in _PER_PARTICLE else whole for name in pso.SwarmState._fields)
    )


def _put(tree, shardings):
    """`jax.device_put`, also from a process's local arrays onto a mesh spanning several hosts."""

    def put(x, sharding):
        if isinstance(x, jax.Array) and x.sharding.is_equivalent_to(sharding, x.ndim):
            return x
        if jax.process_count() > 1 and isinstance(x, jax.Array) and x.is_fully_addressable:
            # device_put refuses a committed local array for a global sharding; from host memory
            # it checks that every process holds the same value, then keeps its own blocks.
            x = np.asarray(x)
        return jax.device_put(x, sharding)

    if isinstance(shardings, jax.sharding.Sharding):
        return jax.tree.map(lambda x: put(x, shardings), tree)
    return jax.tree.map(put, tree, shardings)


def shard_state(state: pso.SwarmState, mesh: Mesh, layout: str = "particles") -> pso.SwarmState:
    """``state`` placed on the devices of ``mesh`` (`state_sharding`); a no-op if it already is.

    With several processes, every process must pass the same values (e.g. the same `pso.init`
    from the same key); `init_sharded` avoids the transfer altogether.
    """
    return _put(state, state_sharding(state, mesh, layout))


def shard_fitness(fitness_fn, mesh: Mesh, with_task: bool = False):
    """``fitness_fn`` evaluated shard-locally: each device simulates only its block of particles.

    Args:
      fitness_fn: (S, D) → (S,), a pure JAX function of the positions; with ``with_task``,
        (task, (S, D)) → (S,) where ``task`` is a pytree (e.g. a `rollout.Problem`), given
        whole to every device.
      mesh: a mesh from `make_mesh`; S must be divisible by its size.
      with_task: whether ``fitness_fn`` takes a task first.

    Returns:
      A function with the same signature, for use inside a jit over ``mesh``; under `jax.vmap`
      (a batch of swarms) the batch axis stays whole on every device.
    """
    if with_task:
        return _shard_map(fitness_fn, mesh, in_specs=(P(), P(AXIS)), out_specs=P(AXIS))
    return _shard_map(fitness_fn, mesh, in_specs=P(AXIS), out_specs=P(AXIS))


def _replicate(tree, mesh: Mesh):
    return _put(tree, NamedSharding(mesh, P()))


def _params_batched(params: pso.PSOParams) -> bool:
    return len(params.lower.shape) == 2


def _check_tasks(tasks, batch: int | None) -> None:
    if tasks is None:
        return
    if batch is None:
        raise ValueError("sharding: tasks need a batch of swarms (B, S, D), one task each")
    sizes = {leaf.shape[0] if leaf.ndim else None for leaf in jax.tree.leaves(tasks)}
    if sizes != {batch}:
        raise ValueError(f"sharding: every leaf of tasks needs the leading batch axis {batch}")


def _place_inputs(params, tasks, mesh: Mesh, layout: str):
    # Per-batch inputs are split on B for "batch"; everything else is replicated.
    split = NamedSharding(mesh, P(AXIS))
    if layout == "batch" and _params_batched(params):
        params = _put(params, split)
    else:
        params = _replicate(params, mesh)
    if tasks is not None:
        tasks = _put(tasks, split) if layout == "batch" else _replicate(tasks, mesh)
    return params, tasks


def _fitness_of(fitness_fn, task, tasks):
    # The (S, D) → (S,) fitness of one swarm, given its task when there are tasks.
    return fitness_fn if tasks is None else functools.partial(fitness_fn, task)


@functools.partial(jax.jit, static_argnames=("fitness_fn", "n_iterations", "mesh", "layout"))
def _run(params, state, tasks, fitness_fn, n_iterations, mesh, layout):
    shardings = state_sharding(state, mesh, layout)
    params_axis = 0 if _params_batched(params) else None
    task_axis = None if tasks is None else 0
    batched = _batch_ndim(state) == 1

    if layout == "batch":
        # Whole swarms per device: the unsharded vmapped run, on each device's block of B.
        def local_run(params, state, tasks):
            return jax.vmap(
                lambda p, s, t: pso.run(p, s, _fitness_of(fitness_fn, t, tasks), n_iterations),
                in_axes=(params_axis, 0, task_axis),
            )(params, state, tasks)

        params_spec = P(AXIS) if params_axis == 0 else P()
        return _shard_map(
            local_run, mesh, in_specs=(params_spec, P(AXIS), P(AXIS)),
            out_specs=(P(AXIS), P(AXIS)),
        )(params, state, tasks)

    local_fitness = shard_fitness(fitness_fn, mesh, with_task=tasks is not None)

    def step(params, state, task):
        return pso.step(params, state, _fitness_of(local_fitness, task, tasks))

    if batched:
        step = jax.vmap(step, in_axes=(params_axis, 0, task_axis))

    def body(carry, _):
        carry = jax.lax.with_sharding_constraint(step(params, carry, tasks), shardings)
        return carry, carry.global_best_fitness

    state = jax.lax.with_sharding_constraint(state, shardings)
    state, history = jax.lax.scan(body, state, None, length=n_iterations)
    # (n, B) → (B, n), as vmap(pso.run) returns it.
    return state, (history.T if batched else history)


def run_sharded(
    params: pso.PSOParams,
    state: pso.SwarmState,
    fitness_fn,
    n_iterations: int,
    mesh: Mesh,
    layout: str = "particles",
    tasks=None,
) -> tuple[pso.SwarmState, jax.Array]:
    """`pso.run` with the swarm split over the devices of ``mesh``.

    Compiled once per (fitness_fn, n_iterations, mesh, layout, shapes); running in chunks gives
    the same state as one long run, as for `pso.run`.

    Args:
      params: PSO coefficients and search box, shared (D,) or one per batch member (B, D).
      state: the swarm, (S, D) or a batch (B, S, D) as from ``jax.vmap(pso.init)``; moved to
        its sharding first if it is not there yet (`shard_state`).
      fitness_fn: (S, D) → (S,) fitness to minimise; with ``tasks``, (task, (S, D)) → (S,)
        such as `flexjax.experiments.Optimisation.fitness_of`. Static: hashed by identity.
      n_iterations: number of steps (static Python int, ≥ 0).
      mesh: a mesh from `make_mesh`.
      layout: ``"particles"`` (split S, reduce the global best across devices every
        iteration) or ``"batch"`` (split B, whole swarms per device).
      tasks: optional pytree with leading axis B, one task per batch member (e.g. stacked
        `rollout.Problem`s, as `flexjax.experiments.run_pso` takes them); each swarm is scored
        by ``fitness_fn(its task, x)``. Replicated for ``"particles"``, split for ``"batch"``.

    Returns:
      (final state, history) with history the global best fitness after each step, (n,) or
      (B, n); the state keeps its sharding, the history is replicated (split on B for
      ``"batch"``). Bitwise equal to ``jax.jit(pso.run)`` (vmapped over B if batched) with
      ``params`` passed as an argument, up to the fitness's own dependence on its batch size
      (module docstring).

    Raises:
      ValueError: for an unknown layout, a bad rank, S (or B) not divisible by the mesh, or
        tasks without a matching batch axis.
    """
    state = shard_state(state, mesh, layout)
    _check_tasks(tasks, state.position.shape[0] if _batch_ndim(state) else None)
    params, tasks = _place_inputs(params, tasks, mesh, layout)
    return _run(params, state, tasks, fitness_fn, n_iterations, mesh, layout)


@functools.partial(jax.jit, static_argnames=("fitness_fn", "swarm_size", "mesh", "layout"))
def _init(key, params, include, tasks, fitness_fn, swarm_size, mesh, layout):
    params_axis = 0 if _params_batched(params) else None
    task_axis = None if tasks is None else 0
    batched = len(key.shape) == 2

    def init(fitness):
        def swarm(key, params, task):
            return pso.init(key, params, _fitness_of(fitness, task, tasks), swarm_size,
                            include=include)

        return jax.vmap(swarm, in_axes=(0, params_axis, task_axis)) if batched else swarm

    if layout == "batch":
        params_spec = P(AXIS) if params_axis == 0 else P()
        return _shard_map(
            init(fitness_fn), mesh, in_specs=(P(AXIS), params_spec, P(AXIS)), out_specs=P(AXIS)
        )(key, params, tasks)
    local_fitness = shard_fitness(fitness_fn, mesh, with_task=tasks is not None)
    state = init(local_fitness)(key, params, tasks)
    return jax.lax.with_sharding_constraint(state, state_sharding(state, mesh, layout))


def init_sharded(
    key: jax.Array,
    params: pso.PSOParams,
    fitness_fn,
    swarm_size: int,
    mesh: Mesh,
    include: jax.Array | None = None,
    layout: str = "particles",
    tasks=None,
) -> pso.SwarmState:
    """`pso.init` (vmapped over keys if batched) created directly in its sharding.

    The initial fitness is evaluated shard-locally; nothing crosses devices or hosts but the
    reduction to the first global best. Bitwise equal to ``jax.jit(pso.init)`` (same proviso
    as `run_sharded`).

    Args:
      key: raw PRNG key (2,), or (B, 2) for a batch of swarms (one key per seed).
      params: PSO coefficients and search box, (D,) fields or (B, D) for a batch.
      fitness_fn: as in `run_sharded` (static: hashed by identity).
      swarm_size: S (static), divisible by the mesh size for ``"particles"``.
      mesh: a mesh from `make_mesh`.
      include: optional (k, D) positions used as the first k particles (as in `pso.init`).
      layout: ``"particles"`` or ``"batch"`` (B divisible by the mesh size), as in
        `run_sharded`.
      tasks: optional pytree with leading axis B, as in `run_sharded`.

    Returns:
      The SwarmState, sharded as `state_sharding` says.

    Raises:
      ValueError: for an unknown layout, a size not divisible by the mesh, or tasks without a
        matching batch axis.
    """
    _check_layout(layout)
    key = jnp.asarray(pso._raw_key(key))
    n_devices = mesh.devices.size
    if layout == "batch":
        if key.ndim != 2:
            raise ValueError("sharding: layout 'batch' needs a batch of keys (B, 2)")
        _check_divisible(key.shape[0], n_devices, "batch size")
    else:
        _check_divisible(swarm_size, n_devices, "swarm size")
    _check_tasks(tasks, key.shape[0] if key.ndim == 2 else None)
    params, tasks = _place_inputs(params, tasks, mesh, layout)
    key = _put(key, NamedSharding(mesh, P(AXIS) if layout == "batch" else P()))
    if include is not None:
        include = _replicate(jnp.asarray(include), mesh)
    return _init(key, params, include, tasks, fitness_fn, swarm_size, mesh, layout)


#: flexjax's own names for an explicit multi-host launch (JAX itself reads the first).
COORDINATOR_ENV = "JAX_COORDINATOR_ADDRESS"
NUM_PROCESSES_ENV = "JAX_NUM_PROCESSES"
PROCESS_ID_ENV = "JAX_PROCESS_ID"


def initialize_multihost(environ=None) -> bool:
    """Calls `jax.distributed.initialize` when the environment describes a multi-process job.

    Call it first thing in every process, before any other JAX call (it must precede the first
    use of a device). Recognised, in order:

    1. ``JAX_COORDINATOR_ADDRESS`` (``host:port`` of process 0), ``JAX_NUM_PROCESSES`` and
       ``JAX_PROCESS_ID`` all set: passed to `jax.distributed.initialize` explicitly (any
       launcher; ``JAX_LOCAL_DEVICE_IDS`` is read by JAX itself).
    2. SLURM with more than one task (``SLURM_JOB_ID``, ``SLURM_NTASKS`` > 1, ...) or Open MPI's
       ``mpirun`` (``OMPI_MCA_orte_hnp_uri``): `jax.distributed.initialize()` with JAX's own
       detection of address, process count and id.

    Otherwise (a single process) it does nothing. Calling it again is harmless.

    Args:
      environ: the environment to read; default `os.environ`.

    Returns:
      True if JAX's distributed runtime is (now) initialised, False for a single process.

    Raises:
      ValueError: if only some of the three ``JAX_*`` variables of (1) are set, or they are not
        integers.
    """
    env = os.environ if environ is None else environ
    if jax.distributed.is_initialized():
        return True
    explicit = (COORDINATOR_ENV, NUM_PROCESSES_ENV, PROCESS_ID_ENV)
    present = [name for name in explicit if env.get(name)]
    if present and len(present) < len(explicit):
        missing = [name for name in explicit if name not in present]
        raise ValueError(
            f"sharding: multi-host launch needs all of {', '.join(explicit)}; "
            f"missing {', '.join(missing)}"
        )
    if present:
        try:
            num_processes = int(env[NUM_PROCESSES_ENV])
            process_id = int(env[PROCESS_ID_ENV])
        except ValueError:
            raise ValueError(
                f"sharding: {NUM_PROCESSES_ENV} and {PROCESS_ID_ENV} must be integers, got "
                f"{env[NUM_PROCESSES_ENV]!r} and {env[PROCESS_ID_ENV]!r}"
            ) from None
        jax.distributed.initialize(
            coordinator_address=env[COORDINATOR_ENV],
            num_processes=num_processes,
            process_id=process_id,
        )
        return True
    slurm = "SLURM_JOB_ID" in env and int(env.get("SLURM_NTASKS", "1") or "1") > 1
    if slurm or "OMPI_MCA_orte_hnp_uri" in env:
        jax.distributed.initialize()
        return True
    return False
