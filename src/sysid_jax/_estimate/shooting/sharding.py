"""Where the shooting fit's segments live: on the default device, or split along the segment
axis over the devices of a one-axis `jax.sharding.Mesh` (`MultipleShooting.devices`).

`segment_mesh` resolves the setting (None: no mesh, the single-device program); `spread` and
`gather` are the sharding constraints the compiled programs put on per-segment and on
replicated values. Only the placement is ours: XLA partitions the segments' simulations and
Jacobians and sums the parameter-sized parts over the devices.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

#: The mesh axis the segments are split along.
AXIS = "segments"


def as_devices(devices) -> str | tuple | None:
    """`MultipleShooting.devices` checked: None, "all" or a tuple of `jax.Device`s."""
    if devices is None or devices == "all":
        return devices
    if isinstance(devices, str):
        raise ValueError(f"`devices` must be None, 'all' or a sequence of jax devices, got "
                         f"{devices!r}.")
    if not isinstance(devices, Sequence) or not devices:
        raise TypeError(f"`devices` must be None, 'all' or a non-empty sequence of jax "
                        f"devices (`jax.devices()`), got {devices!r}.")
    devices = tuple(devices)
    stray = [d for d in devices if not isinstance(d, jax.Device)]
    if stray:
        raise TypeError(f"`devices` must hold jax devices (`jax.devices()`), got {stray[0]!r}.")
    if len(set(devices)) != len(devices):
        raise ValueError("`devices` names a device twice.")
    return devices


def segment_mesh(devices: str | tuple | None) -> Mesh | None:
    """The one-axis mesh the segments are split over; None for one device ("all" on a machine
    with one, or None): the single-device program, unchanged. "all" is `jax.devices()`, every
    process's devices after `jax.distributed.initialize`."""
    if devices is None:
        return None
    found = tuple(jax.devices()) if devices == "all" else devices
    if len(found) == 1 and devices == "all":
        return None
    return Mesh(np.array(found), (AXIS,))


def spread(mesh: Mesh | None, tree):
    """`tree`'s arrays split along their leading (segment) axis over `mesh` (unchanged
    without a mesh). Inside a traced function a constraint, outside it a placement (every
    process builds the same arrays, and keeps its own devices' rows)."""
    return _put(tree, None if mesh is None else NamedSharding(mesh, PartitionSpec(AXIS)))


def gather(mesh: Mesh | None, tree):
    """`tree`'s arrays whole on every device of `mesh` (unchanged without a mesh), so that
    every process can read them."""
    return _put(tree, None if mesh is None else NamedSharding(mesh, PartitionSpec()))


def _put(tree, sharding: NamedSharding | None):
    if sharding is None:
        return tree

    def one(x):
        if isinstance(x, jax.core.Tracer):
            return jax.lax.with_sharding_constraint(x, sharding)
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree_util.tree_map(one, tree)


__all__ = ["AXIS", "as_devices", "segment_mesh", "spread", "gather"]
