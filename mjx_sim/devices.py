"""Data parallelism over devices: a 1-D mesh over a batch axis, padding to its size, multi-host.

A batch (runs of the exploration, interactions of a rollout) is split along its leading axis over
a 1-D `jax.sharding.Mesh` whose one axis is `AXIS`; arrays shared by every batch element (the
interaction pool, the physics model) are replicated. Every device runs the same vmapped program
on its own slice (`shard_map`, no communication between devices). Exploration results are
bit-identical to one device's when each device holds as many runs as the one device did
(tests/test_sharding.py); MJX rollouts agree to float32 rounding,
since XLA's SPMD compile of a multi-device program rewrites a few float ops differently from the
single-device compile (docs/multi_host.md). A batch
is padded to a multiple of the device count by repeating its first element; the padding is
dropped from the results. Lives in `mjx_sim` so that `im` can import it without the data flow
(mjx_sim -> latent -> im -> experiments) running backwards.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "runs"


def runs_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis `AXIS` over `devices` (None: all of `jax.devices()`, every host)."""
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("need at least one device")
    return Mesh(np.asarray(devices, dtype=object), (AXIS,))


def padded_size(n: int, multiple: int) -> int:
    """The smallest multiple of `multiple` that is >= n (0 stays 0)."""
    if n < 0 or multiple < 1:
        raise ValueError(f"need n >= 0 and multiple >= 1, got n={n}, multiple={multiple}")
    return -(-n // multiple) * multiple


MIN_BUCKET = 16


def bucket(n: int, steps: int = 1) -> int:
    """The padded batch length for n items: the next multiple of 1/steps of the next power of
    two, in steps of at least MIN_BUCKET (few shapes, few compiles; for n >= steps MIN_BUCKET
    the padding is below 2 n / steps)."""
    power = 1 << max(int(n) - 1, 0).bit_length()
    quantum = max(power // steps, MIN_BUCKET)
    return max(-(-int(n) // quantum) * quantum, MIN_BUCKET)


def pad_rows(a, size: int) -> np.ndarray:
    """a (numpy) with its first row repeated up to `size` rows: `pad_batch` on the host for one
    array, which compiles nothing (eager jnp ops compile a program per shape)."""
    a = np.asarray(a)
    return np.concatenate([a, np.repeat(a[:1], size - len(a), axis=0)]) if len(a) < size else a


def batch_size(tree) -> int:
    """The common leading-axis length of every leaf of `tree`."""
    sizes = {np.shape(a)[0] for a in jax.tree.leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"leaves disagree on the batch size: {sorted(sizes)}")
    return sizes.pop()


def pad_batch(tree, size: int):
    """Pads the leading axis of every leaf to `size` by repeating its first element.

    Works under jit (shapes are static) and on typed PRNG key arrays.
    """
    n = batch_size(tree)
    if size < n:
        raise ValueError(f"cannot pad a batch of {n} down to {size}")
    if size == n:
        return tree
    if n == 0:
        raise ValueError("cannot pad an empty batch (no first element to repeat)")
    return jax.tree.map(
        lambda a: jnp.concatenate([a, jnp.repeat(a[:1], size - n, axis=0)]), tree)


def unpad(tree, n: int):
    """The first `n` elements of the leading axis of every leaf (drops the padding)."""
    return tree if batch_size(tree) == n else jax.tree.map(lambda a: a[:n], tree)


def batched_as(tree, flag):
    """tree with every leaf made a function of `flag` (a bool scalar computed from a batched
    input, so batched under vmap), its values unchanged: select(c, x, x) is x whatever c, and
    XLA folds it (lax.select, since jnp.where returns an empty array as it is, unbatched).

    For a loop's initial carry: JAX's scan and while batching rules trace the loop body again
    each time they find a carry leaf batched that was not (a fixpoint), so a carry made of
    constants (zeros, an optimiser's moments) that the loop makes batched costs a whole extra
    trace of the body; batched from the start, the body is batched once."""
    return jax.tree.map(lambda x: jax.lax.select(jnp.broadcast_to(flag, jnp.shape(x)), x, x),
                        tree)


def sharded_vmap(fn, mesh: Mesh, in_axes: Sequence[int | None]):
    """shard_map(vmap(fn, in_axes)) over `mesh`: arguments with in_axis 0 are split over `AXIS`
    (their batch must be a multiple of `mesh.size`), those with None replicated; every output
    is split along its leading (batch) axis. Not jitted: call it inside jit, or jit it.

    check_vma is off: the body has no collectives, and its scans/loops start from carries that
    do not depend on the sharded arguments (which the check would reject)."""
    if any(ax not in (0, None) for ax in in_axes):
        raise ValueError(f"in_axes must be 0 or None, got {in_axes}")
    specs = tuple(P(AXIS) if ax == 0 else P() for ax in in_axes)
    return jax.shard_map(jax.vmap(fn, in_axes=tuple(in_axes)), mesh=mesh, in_specs=specs,
                         out_specs=P(AXIS), check_vma=False)


def jit_sharded_vmap(fn, mesh: Mesh, in_axes: Sequence[int | None]):
    """`sharded_vmap`, jitted with the matching input and output shardings: one compile per
    argument shape; arrays committed elsewhere are moved by jit."""
    in_shardings = tuple(NamedSharding(mesh, P(AXIS) if ax == 0 else P()) for ax in in_axes)
    return jax.jit(sharded_vmap(fn, mesh, in_axes), in_shardings=in_shardings,
                   out_shardings=NamedSharding(mesh, P(AXIS)))


def jit_sharded_batch(fn, mesh: Mesh):
    """jit(vmap(fn)) over one batched argument (a pytree), split over `mesh`: inside the jitted
    function the batch is padded to a multiple of `mesh.size`, run with `sharded_vmap` and the
    padding dropped. Input and output are replicated, so the caller sees an unsharded function
    of any batch size (one compile per batch shape), `.lower(...).compile()` included."""
    run_sharded = sharded_vmap(fn, mesh, in_axes=(0,))

    def run(batch):
        n = batch_size(batch)
        return unpad(run_sharded(pad_batch(batch, padded_size(n, mesh.size))), n)

    replicated = NamedSharding(mesh, P())
    return jax.jit(run, in_shardings=replicated, out_shardings=replicated)


def gather_to_host(tree):
    """With several processes (multi-host), every process gets the whole of a batch-sharded
    result (an all-gather); with one process, `tree` is returned unchanged."""
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

    def gather(a):
        if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            data = gather(jax.random.key_data(a))
            return jax.random.wrap_key_data(data, impl=jax.random.key_impl(a))
        return jnp.asarray(multihost_utils.process_allgather(a, tiled=True))

    return jax.tree.map(gather, tree)


def maybe_initialize_distributed(enabled: bool) -> bool:
    """Starts multi-host JAX (`jax.distributed.initialize`) when `enabled`; call it before any
    other JAX use. Returns whether it was started.

    The coordinator comes from JAX_COORDINATOR_ADDRESS ("host:port" of process 0), the number of
    processes and this process's index from JAX_NUM_PROCESSES and JAX_PROCESS_ID; unset ones are
    left to JAX's own detection (SLURM, Open MPI, Kubernetes, Cloud TPU). On CPU, cross-process
    collectives use gloo. See docs/multi_host.md.
    """
    if not enabled:
        return False
    num = os.environ.get("JAX_NUM_PROCESSES")
    pid = os.environ.get("JAX_PROCESS_ID")
    if os.environ.get("JAX_PLATFORMS", "").split(",")[0] == "cpu":
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=os.environ.get("JAX_COORDINATOR_ADDRESS"),
        num_processes=None if num is None else int(num),
        process_id=None if pid is None else int(pid))
    return True
