"""The batched projection: ``project_batch`` vmaps ``ProjectionSolver.run`` over a batch of
anchors in one scene, in chunks when asked, and splits the batch across the host CPU
devices (one per core, ``diffproj/_xla.py``) with ``jax.shard_map``."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from ..scene import Scene
from .admm import ProjectionSolver, check_warm_start
from .state import Duals, ProjectionState, SolverState


def _host_shards(batch: int) -> int:
    """How many host CPU devices ``project_batch`` splits a batch of this size across."""
    devices = jax.devices()
    if devices[0].platform != "cpu" or len(devices) < 2 or batch < 2 * len(devices):
        return 1
    return len(devices)


def project_batch(solver: ProjectionSolver, xi_star, scene: Scene, *, lam0=None, xi0=None,
                  iterations: int | None = None, dual0: Duals | None = None,
                  state: SolverState | None = None, ramp: int | None = None) -> ProjectionState:
    """Project a batch of anchors xi* (B, 2n) in one scene (lam0, xi0: (B, 2n); dual0
    batched Duals; or None). ``state`` continues a run as ``run(state=)`` does (passing
    lam0, xi0 or dual0 with it raises ValueError): a SolverState with xi and dual
    batched, and iteration and ramp either batched (B,) or
    scalars shared by the batch (then the penalty factor is one scalar per iteration, as in
    a fresh run, which XLA folds into the loop; batched counts cost a pass per iteration).
    ``ramp`` as in ``run``.
    With ``config.execution.chunk_size`` > 0, larger batches are processed in chunks of that size
    (vmapped within a chunk, sequential across chunks), which bounds memory; on the 2-core
    development machine it was not faster, so it is off by default.

    With ``config.execution.shard_batch`` and several host CPU devices (diffproj asks XLA for one per
    core, ``diffproj/_xla.py``), the batch is split across them (``jax.shard_map``; padded
    to a multiple by repeating its last sample), so that each core runs its part as one
    single-threaded program. The samples are independent, so the answers are those of the
    unsplit batch up to rounding: the per-device program is compiled for a smaller batch
    (``benchmarks/batch_split.py`` counts where the bits differ). jit, grad and vmap compose."""
    check_warm_start(state, lam0, xi0, dual0)
    shared = None
    if state is not None and jnp.ndim(state.iteration) == 0:
        shared = (jnp.asarray(state.iteration, jnp.int32), jnp.asarray(state.ramp, jnp.int32))
        state = state._replace(iteration=None, ramp=None)
    args = (xi_star, lam0, xi0, dual0, state)
    size = xi_star.shape[0]
    shards = _host_shards(size) if solver.config.execution.shard_batch else 1
    if shards == 1:
        return _project_unsplit(solver, scene, args, shared, iterations, ramp)
    pad = -size % shards
    if pad:
        args = jax.tree_util.tree_map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]), args)
    out = _split_projection(solver, iterations, ramp, shards)(args, shared, scene)
    return jax.tree_util.tree_map(lambda a: a[:size], out) if pad else out


@functools.lru_cache(maxsize=32)
def _split_projection(solver: ProjectionSolver, iterations: int | None, ramp: int | None, shards: int):
    """The jitted ``shard_map`` of the unsplit projection over ``shards`` host devices (cached,
    so that eager calls of ``project_batch`` compile once)."""
    mesh = Mesh(np.asarray(jax.devices()[:shards]), ("batch",))
    return jax.jit(jax.shard_map(lambda a, sh, sc: _project_unsplit(solver, sc, a, sh, iterations, ramp), mesh=mesh,
                                 in_specs=(PartitionSpec("batch"), PartitionSpec(), PartitionSpec()),
                                 out_specs=PartitionSpec("batch")))


def _project_unsplit(solver: ProjectionSolver, scene: Scene, args, shared, iterations, ramp):
    """project_batch on one device: vmapped, or in chunks of ``config.execution.chunk_size``;
    ``shared`` None or the (iteration, ramp) scalars of a batched state."""
    def one(a, sh):
        x, l0, x0, d0, st = a
        if sh is not None:
            st = st._replace(iteration=sh[0], ramp=sh[1])
        return solver.run(x, scene, lam0=l0, xi0=x0, iterations=iterations, dual0=d0, state=st, ramp=ramp)

    chunk = solver.config.execution.chunk_size
    if chunk and args[0].shape[0] > chunk:
        return jax.lax.map(lambda a: one(a, shared), args, batch_size=chunk)
    return jax.vmap(one, in_axes=(0, None))(args, shared)
