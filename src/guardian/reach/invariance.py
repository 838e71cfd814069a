"""Sets derived from V: the safe set Ω* = {V >= 0} and the one-step invariant set Ω̄*.

Ω̄* = {x : min_{u ∈ U, d ∈ D} V(f(x, u, d)) >= 0}. Because f is affine in u, the union over
u ∈ U of the successors f(x, u, D) lies in the hull of the enclosures at U's 2^m corners
(`ControlAffineSystem.enclose_control_box`), so membership is tested soundly on that hull.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from guardian.reach.value_function import ValueFunction
from guardian.sets import Box
from guardian.systems.base import ControlAffineSystem

POINT_CHUNK = 4096  # points per batch of `one_step_invariant_mask` (each reads the grid's faces: memory)


def all_controls_enclosure(system: ControlAffineSystem, state_set: Box) -> Box:
    """Returns a box containing f(s, u, d) for every s in state_set, u in U and d in D."""
    return system.enclose_control_box(state_set, system.control_box)


def one_step_invariant_mask(system: ControlAffineSystem, value_fn: ValueFunction, points) -> jax.Array:
    """Returns, for each point (shape (N, n)), whether it lies in Ω̄* (shape (N,), bool)."""
    def member(x):
        box = all_controls_enclosure(system, Box.tree_unflatten(None, (x, x)))
        return value_fn.min_over_box(box) >= 0
    return jax.jit(lambda p: jax.lax.map(member, p, batch_size=POINT_CHUNK))(jnp.asarray(points, dtype=jnp.float32))


def safe_set_mask(value_fn: ValueFunction, points) -> jax.Array:
    """Returns, for each point (N, n), whether V(x) >= 0 (shape (N,), bool)."""
    return jax.jit(jax.vmap(value_fn.interpolate))(jnp.asarray(points, dtype=jnp.float32)) >= 0


def interval_of(points_1d, mask) -> tuple[float, float] | None:
    """Returns (min, max) of the 1-D points where mask holds, or None if it holds nowhere."""
    points_1d, mask = np.asarray(points_1d).ravel(), np.asarray(mask)
    return (float(points_1d[mask].min()), float(points_1d[mask].max())) if mask.any() else None
