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

__all__ = ["batch_mesh", "shard_batch", "cpu_block_size", "CPU_BLOCK_PER_DEVICE"]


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


# Scenarios per device in one call of the simulator on a CPU. The loop's working set is a
# few hundred arrays of batch length; above ~10^4 scenarios per device they fall out of the
# caches and the rate halved (benchmarks/suite.py: 2.0e7 pulse-steps/s at 1,000 scenarios,
# 9.4e6 at 100,000 in one call). 100,000 scenarios in blocks of 2,048 / 4,096 / 8,192 per
# device (2 devices): 1.68e7 / 1.57e7 / 1.31e7 pulse-steps/s.
CPU_BLOCK_PER_DEVICE = 2048


def cpu_block_size(devices=None) -> int | None:
    """The batch size of one simulator call on this platform: cache-sized blocks on a
    CPU, None (the whole batch at once) on an accelerator, which wants the largest batch."""
    devices = jax.local_devices() if devices is None else devices
    if devices[0].platform != "cpu":
        return None
    return CPU_BLOCK_PER_DEVICE * len(devices)
