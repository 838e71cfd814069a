"""Large batches of rollouts across the local JAX devices: the rollout (leading) axis is sharded.

Inside a jitted function, `constrain(rollout_sharding(devices))` marks arrays whose leading axis
counts rollouts; XLA then splits the batch across the devices (uneven sizes are padded by XLA).
With the partitionable threefry RNG (JAX's default since 0.5) a draw does not depend on the
sharding, so the sharded result is the single-device one. One device: nothing changes.
"""

from __future__ import annotations

from typing import Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def rollout_sharding(devices=None) -> NamedSharding | None:
    """Returns the sharding of an array's leading (rollout) axis across `devices` (default: every
    local device), or None for a single device."""
    devices = jax.local_devices() if devices is None else list(devices)
    if len(devices) < 2:
        return None
    return NamedSharding(Mesh(np.array(devices), ("rollouts",)), PartitionSpec("rollouts"))


def constrain(sharding: NamedSharding | None) -> Callable[[jax.Array], jax.Array]:
    """Returns array ↦ the array constrained to `sharding` inside jit (None: the identity)."""
    if sharding is None:
        return lambda array: array
    return lambda array: jax.lax.with_sharding_constraint(array, sharding)
