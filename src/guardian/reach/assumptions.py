"""The paper's Assumptions 1 and 2, checked on the grid: where Theorem 1's guarantee applies.

Offline (Assumption 1): at each node x and for each input i, the safe-control direction is the
sign of ∇V(f(x, u, d))ᵀ g_i(x) (g_i the i-th column of g) over the successors of a control
lattice and the vertices of D: +1 or -1 where it is the same for all of them, 0 where it
vanishes for all, and MIXED otherwise. For m = 1 this is the paper's cone K ∈ {R≥0, R≤0, R};
for m >= 2 the cone checked is the orthant (a product of those per input), a sufficient
condition of the same form (the paper states its theorem for scalar u). The neighbourhood
N(∂Ω*) is the set of nodes with a consistent direction for every input; the check reports
whether every node next to ∂Ω* is in it.

At runtime (Assumption 2, at an intervention): X̄ ⊂ N(∂Ω*) ∪ Ω̄*, and the part of X̄ outside Ω̄*
has one safe direction per input. Both are checked on the grid nodes inside X̄ (a check at grid
resolution, not a proof; V is only piecewise smooth between nodes).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from guardian.reach.invariance import one_step_invariant_mask
from guardian.reach.solver import control_lattice
from guardian.reach.value_function import ValueFunction
from guardian.sets import Box
from guardian.systems.base import ControlAffineSystem

MIXED = 2  # the safe-control direction is not the same for every successor
GRADIENT_TOLERANCE = 1e-6  # |∇V·g| below this counts as zero
NODE_CHUNK = 2**20  # (node, control, disturbance vertex) triples per batch of the offline direction map (memory)


@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True)
class AssumptionMaps:
    """Per-node labels on V's grid: `direction` (grid shape + (m,), per input) in {-1, 0, 1, MIXED},
    `one_step` (grid shape, node in Ω̄*)."""

    value_fn: ValueFunction
    direction: jax.Array
    one_step: jax.Array

    def tree_flatten(self):
        return (self.value_fn, self.direction, self.one_step), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(*children)

    def summary(self) -> dict:
        """Returns node counts and whether N(∂Ω*) covers the nodes next to the boundary ∂Ω*."""
        values = np.asarray(self.value_fn.values)
        direction = np.asarray(self.direction)
        safe = values >= 0
        boundary = np.zeros_like(safe)
        for axis in range(values.ndim):
            change = np.diff(safe.astype(int), axis=axis) != 0
            boundary |= np.pad(change, [(0, 1) if a == axis else (0, 0) for a in range(values.ndim)])
            boundary |= np.pad(change, [(1, 0) if a == axis else (0, 0) for a in range(values.ndim)])
        in_neighbourhood = np.all(direction != MIXED, axis=-1)
        return {
            "nodes": int(values.size),
            "nodes_in_neighbourhood": int(in_neighbourhood.sum()),
            "nodes_in_one_step_set": int(np.asarray(self.one_step).sum()),
            "boundary_nodes": int(boundary.sum()),
            "boundary_nodes_in_neighbourhood": int((boundary & in_neighbourhood).sum()),
            "assumption_1_holds_at_boundary": bool(np.all(in_neighbourhood[boundary])),
        }

    def assumption_2(self, state_set: Box) -> jax.Array:
        """Returns whether X̄ ⊂ N ∪ Ω̄* with one safe direction per input outside Ω̄* (at the nodes in X̄)."""
        grid = self.value_fn.grid
        nodes = grid.nodes()
        inside = jnp.all((nodes >= state_set.lower) & (nodes <= state_set.upper), axis=-1)
        outside_one_step = (inside & ~self.one_step)[..., None]
        direction = self.direction
        node_axes = tuple(range(direction.ndim - 1))
        covered = jnp.all(jnp.where(outside_one_step, direction != MIXED, True))
        no_up = jnp.all(jnp.where(outside_one_step, direction != 1, True), axis=node_axes)
        no_down = jnp.all(jnp.where(outside_one_step, direction != -1, True), axis=node_axes)
        on_grid = grid.box.contains_box(state_set) & state_set.is_valid()
        return on_grid & covered & jnp.all(no_up | no_down)


def _gradient_interpolant(value_fn: ValueFunction):
    """Returns x ↦ ∇V(x) from central differences of the node values, interpolated."""
    grads = np.gradient(np.asarray(value_fn.values), *value_fn.grid.spacing)
    grads = list(grads) if isinstance(grads, (list, tuple)) else [grads]
    fields = [ValueFunction(value_fn.grid, jnp.asarray(g)) for g in grads]
    return lambda x: jnp.stack([f._interpolate_inside(x) for f in fields])


def assumption_maps(system: ControlAffineSystem, value_fn: ValueFunction, num_controls: int = 11) -> AssumptionMaps:
    """Returns the per-node, per-input safe-control direction and Ω̄* membership of V (offline;
    `num_controls` per input in the control lattice)."""
    grid = value_fn.grid
    nodes = grid.nodes().reshape(-1, grid.ndim)
    gradient = _gradient_interpolant(value_fn)
    controls = control_lattice(system, num_controls)
    disturbances = system.disturbance.vertices()

    def node_direction(x):
        def dot(u, d):  # ∇Vᵀ g_i for each input i, shape (m,)
            return gradient(system.step(x, u, d)) @ system.control_gain(x)
        dots = jax.vmap(lambda u: jax.vmap(lambda d: dot(u, d))(disturbances))(controls)
        dots = dots.reshape(-1, system.control_dim)
        positive = jnp.all(dots > GRADIENT_TOLERANCE, axis=0)
        negative = jnp.all(dots < -GRADIENT_TOLERANCE, axis=0)
        zero = jnp.all(jnp.abs(dots) <= GRADIENT_TOLERANCE, axis=0)
        return jnp.where(positive, 1, jnp.where(negative, -1, jnp.where(zero, 0, MIXED)))

    batch = max(1, NODE_CHUNK // (controls.shape[0] * disturbances.shape[0]))
    direction = jax.jit(lambda n: jax.lax.map(node_direction, n, batch_size=batch))(nodes)
    direction = direction.reshape(grid.shape + (system.control_dim,))
    one_step = one_step_invariant_mask(system, value_fn, nodes).reshape(grid.shape)
    return AssumptionMaps(value_fn, direction.astype(jnp.int32), one_step)
