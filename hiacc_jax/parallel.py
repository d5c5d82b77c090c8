"""Devices: the 1-D ``("data",)`` mesh, batch and replicated shardings, host <-> device batches.

Data parallelism only: the batch axis is split over every device of every process, parameters
and optimizer state are replicated; the gradient all-reduce is inserted by XLA. With
``jax.distributed`` each process builds the same (deterministic) global batch and places its own
devices' rows.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

#: The arrays a batch holds for the model (everything else in a reader item stays on the host).
MODEL_KEYS = ("sat", "grd", "K", "pose")


def make_mesh(devices: Sequence[jax.Device] | None = None) -> jax.sharding.Mesh:
    """A 1-D ``("data",)`` mesh over ``devices`` (default: every device of every process, i.e.
    the local ones without ``jax.distributed``).

    The same device list gives the same Mesh object, so the jitted steps and forwards cached per
    mesh (:func:`hiacc_jax.eval.prediction.make_forward`,
    :func:`hiacc_jax.train.make_train_step`) are compiled once per
    process (a Mesh's hash is not a function of its devices alone)."""
    devices = tuple(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("no devices for the mesh")
    return _mesh_for(devices)


@functools.lru_cache(maxsize=8)
def _mesh_for(devices: tuple) -> jax.sharding.Mesh:
    return jax.sharding.Mesh(np.asarray(devices), ("data",))


def batch_sharding(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
    """Leading (batch) axis split over the mesh's ``data`` axis."""
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))


def replicated(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def shard_batch(
    batch: Mapping[str, np.ndarray],
    mesh: jax.sharding.Mesh | None,
    keys: Sequence[str] = MODEL_KEYS,
) -> dict:
    """The model arrays of a host batch on the devices, batch axis sharded over ``mesh``."""
    n_dev = 1 if mesh is None else mesh.devices.size
    out = {}
    for key in keys:
        value = np.asarray(batch[key])
        if value.shape[0] % n_dev:
            raise ValueError(
                f"batch of {value.shape[0]} samples cannot be split over {n_dev} devices; "
                "use a batch size divisible by the device count"
            )
        out[key] = jnp.asarray(value) if mesh is None else global_batch_array(value, mesh)
    return out


def global_batch_array(value: np.ndarray, mesh: jax.sharding.Mesh) -> jax.Array:
    """The global batch ``value`` (every process holds all of it) as one array sharded over the
    mesh's ``data`` axis: each addressable device receives exactly its rows.

    With one process this equals ``jax.device_put(value, batch_sharding(mesh))``; with several
    (``jax.distributed``) each process places only its own devices' rows, so every process must
    build the same global batch (the loaders are deterministic in the seed and the epoch)."""
    value = np.asarray(value)
    sharding = batch_sharding(mesh)
    rows = sharding.addressable_devices_indices_map(value.shape)
    shards = [jax.device_put(value[idx], dev) for dev, idx in rows.items()]
    return jax.make_array_from_single_device_arrays(value.shape, sharding, shards)


def to_host(tree):
    """Device arrays -> numpy, whole (global) arrays also when they span several processes."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


__all__ = [
    "MODEL_KEYS",
    "batch_sharding",
    "global_batch_array",
    "make_mesh",
    "replicated",
    "shard_batch",
    "to_host",
]
