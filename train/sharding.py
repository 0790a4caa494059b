"""Data parallel over all local devices: a 1-D mesh, batch sharded on its leading axis, params replicated."""
from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P, SingleDeviceSharding

AXIS = "data"


def make_mesh(num_devices: int | None = None) -> Mesh:
    """A 1-D mesh over the first `num_devices` local devices (all when None)."""
    devices = jax.local_devices()
    n = len(devices) if num_devices in (None, 0) else num_devices
    if n > len(devices):
        raise ValueError(f"asked for {n} devices, only {len(devices)} present ({devices[0].platform})")
    return Mesh(np.array(devices[:n]), (AXIS,))


def replicated(mesh: Mesh):
    return _single(mesh) or NamedSharding(mesh, P())


def batch_sharded(mesh: Mesh):
    return _single(mesh) or NamedSharding(mesh, P(AXIS))


def _single(mesh: Mesh):
    """A 1-device mesh places arrays on its device without SPMD annotations: XLA:CPU (jax 0.10) ran
    the sim_small train step ~7x slower with 1-device NamedSharding inputs than with plain ones."""
    return SingleDeviceSharding(mesh.devices.flat[0]) if mesh.size == 1 else None


def check_batch_size(batch_size: int, mesh: Mesh) -> None:
    if batch_size % mesh.size:
        raise ValueError(f"global batch {batch_size} is not divisible by the {mesh.size} devices of the mesh")


def put_replicated(tree, mesh: Mesh):
    """Copy every leaf of `tree` to all devices of `mesh`."""
    return jax.device_put(tree, replicated(mesh))


def put_batch(batch, mesh: Mesh):
    """Split every leaf of the host `batch` along axis 0 across the devices of `mesh`."""
    return jax.device_put(batch, batch_sharded(mesh))
