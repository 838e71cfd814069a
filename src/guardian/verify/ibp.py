"""Interval bound propagation (IBP): output box of a network over an input box, node by node of its graph."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from guardian.nn.network import Network
from guardian.sets import Box
from guardian.verify.operators import rule


def input_bounds(net: Network, box: Box) -> tuple[jax.Array, jax.Array]:
    """Returns the box's (lower, upper) reshaped to `net.input_shape`; raises ValueError on a size mismatch."""
    if box.lower.shape != (net.input_size,):
        raise ValueError(f"input box must have shape ({net.input_size},) (flattened {net.input_shape}), got {box.lower.shape}")
    return box.lower.reshape(net.input_shape), box.upper.reshape(net.input_shape)


def interval_step(layer, lower: jax.Array, upper: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Returns the (lower, upper) bounds of a one-input `layer`'s output over its input box [lower, upper]."""
    return interval_rule(layer, [(lower, upper)])


def interval_rule(layer, bounds) -> tuple[jax.Array, jax.Array]:
    """Returns the (lower, upper) bounds of `layer`'s output over the product of its input boxes `bounds`
    [(lower, upper), ...], one per input (`operators.rule(layer).interval`: affine layers in center/radius form,
    as auto_LiRPA does; activations and max pooling are monotone non-decreasing, so [f(lower), f(upper)] exactly)."""
    return rule(layer).interval(layer, bounds)


def node_intervals(net: Network, lower: jax.Array, upper: jax.Array) -> list:
    """Returns the IBP (lower, upper) of every node of `net` (input first) over the input box [lower, upper]."""
    nodes = [(lower, upper)]
    for layer, sources in zip(net.layers, net.inputs):
        nodes.append(interval_rule(layer, [nodes[j] for j in sources]))
    return nodes


def ibp_bounds(net: Network, box: Box) -> Box:
    """Returns the IBP box of the flattened outputs (m,) over the flattened input box (n,).

    Jit-able; for a batch of boxes use `jax.vmap(ibp_bounds, in_axes=(None, 0))`.
    """
    lower, upper = node_intervals(net, *input_bounds(net, box))[-1]
    return Box.tree_unflatten(None, (lower.reshape(-1), upper.reshape(-1)))
