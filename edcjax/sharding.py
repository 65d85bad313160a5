"""Spread a batch of scenarios over all local devices with ``jax.sharding``.

XLA's own SPMD partitioner does the work: the batch axis of every leaf is sharded over a
1-D mesh of the local devices, and the jitted, vmapped simulator runs on each shard in
parallel. On a CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (set before
jax is imported) exposes N host devices, one per core.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["batch_mesh", "shard_batch"]


def batch_mesh(devices=None) -> Mesh:
    """A 1-D mesh named ``batch`` over the given (default: all local) devices."""
    devices = jax.local_devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("batch",))


def shard_batch(tree, batch_size: int, devices=None):
    """Pad the leading axis to a multiple of the device count and shard it.

    Padding repeats the last scenario (so it is valid and finite); callers drop the padded
    rows from the results. Returns ``(sharded_tree, padded_size)``. With one device this
    is a no-op.
    """
    devices = jax.local_devices() if devices is None else devices
    n_dev = len(devices)
    if n_dev == 1:
        return tree, batch_size
    padded = -(-batch_size // n_dev) * n_dev
    if padded != batch_size:
        pad = padded - batch_size

        def _pad(x):
            x = jnp.asarray(x)
            tail = jnp.repeat(x[-1:], pad, axis=0)
            return jnp.concatenate([x, tail], axis=0)

        tree = jax.tree.map(_pad, tree)
    sharding = NamedSharding(batch_mesh(devices), PartitionSpec("batch"))
    return jax.device_put(tree, sharding), padded
