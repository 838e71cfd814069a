"""Random draws of any shape, drawn flat and reshaped: the same bits as `jax.random`'s, faster to compile.

XLA's compile time of a `jax.random` draw grows with the rank of its shape: a uniform draw of shape
(256, 60) compiles in 0.28 s on this project's 2-core test machine, one of shape (256, 2, 5, 6) in 1.9 s,
and one of the same 15,360 values in one dimension in 0.13 s. A draw of shape S equals the flat draw of
prod(S) values reshaped to S, bit for bit, under either threefry mode (`jax_threefry_partitionable`),
eagerly and under jit (tests/test_draws.py); these functions draw that way. Use them for draws of rank 2
or more.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def uniform(key: jax.Array, shape: tuple[int, ...], minval=0.0, maxval=1.0, dtype=jnp.float32) -> jax.Array:
    """Returns `jax.random.uniform(key, shape, dtype, minval, maxval)` (bounds broadcast to `shape`)."""
    shape, size = tuple(shape), math.prod(shape)
    flat = lambda bound: jnp.broadcast_to(jnp.asarray(bound, dtype), shape).reshape(size)
    return jax.random.uniform(key, (size,), dtype, flat(minval), flat(maxval)).reshape(shape)


def normal(key: jax.Array, shape: tuple[int, ...], dtype=jnp.float32) -> jax.Array:
    """Returns `jax.random.normal(key, shape, dtype)`."""
    shape = tuple(shape)
    return jax.random.normal(key, (math.prod(shape),), dtype).reshape(shape)
