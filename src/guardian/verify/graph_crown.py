"""CROWN on a graph of layers: skip connections, joins (Add, Sub, Concat) and max pooling.

The algorithm is `crown`'s (auto_LiRPA's `compute_bounds(method="CROWN")`), over the graph: for
each activation or max pooling, in topological order, the bounds of its input node come from a
backward pass from that node to the network input, and the layer is replaced by its linear
relaxation (`relaxations`). Two shortcuts: interval arithmetic where it is exact (a path of linear
layers with at most one that mixes coordinates), and for the output of an activation or max
pooling, the image [f(lower), f(upper)] of its input's bounds (f is monotone; per neuron this is
never looser than a backward pass through f's relaxation, so on a chain with two activations
back to back the result can be tighter than `crown`'s). A backward pass carries, per node, the stacked lower and upper
linear bounds of the start node in terms of that node; a layer read by several others receives
the sum of their coefficients (the branches sum), and a layer of several inputs hands each its
part (`transpose_inputs`). Max pooling relaxes each output by the window's input with the
largest lower bound, so its coefficients go back onto those inputs (`_unpool`).

Chains of linear layers and activations take `crown`'s fast path instead (`is_layer_chain`).
"""

from __future__ import annotations

import jax.numpy as jnp

from guardian.nn.network import Activation, LinearLayer, MaxPool2d, Network
from guardian.sets import Box
from guardian.verify.ibp import input_bounds, interval_step
from guardian.verify.linear_bounds import (contract, identity, interval_exact, signed_magnitude, transpose_inputs,
                                          transpose_linear)
from guardian.verify.relaxations import RELAXATIONS, halves, max_pool_relaxation


def is_layer_chain(net: Network) -> bool:
    """Returns whether `net` is a chain of linear layers and elementwise activations (`crown`'s fast path)."""
    return net.is_chain and all(isinstance(layer, (LinearLayer, Activation)) for layer in net.layers)


def _path_from_input(net: Network, node: int) -> list | None:
    """Returns the layers computing `node` when each of its ancestors reads one node (a path from the input), else None."""
    path = []
    while node > 0:
        if len(net.inputs[node - 1]) != 1:
            return None
        path.append(net.layers[node - 1])
        node = net.inputs[node - 1][0]
    return path[::-1]


def _relax(layer, lower, upper):
    """Returns (choice, halves): max pooling's chosen window inputs (else None) and the layer's relaxation as `halves`."""
    if isinstance(layer, MaxPool2d):
        choice, relaxation = max_pool_relaxation(layer, lower, upper)
        return choice, halves(relaxation, 0.0)
    return None, halves(RELAXATIONS[type(layer)](layer, lower, upper), 0.0)


def _unpool(layer: MaxPool2d, coeffs, choice, in_shape, ndim: int):
    """Returns coeffs (*lead, *out_shape) of max pooling's outputs moved onto their chosen inputs: (*lead, *in_shape).

    The chosen input is `choice` · patches(x), linear in x, so the coefficients go back through the
    transpose of the window extraction (a transposed convolution).
    """
    slotted = coeffs[..., None] * choice
    return transpose_linear(layer.patches, [in_shape], ndim + 1, slotted)[0]


def _backward(net: Network, shapes, relaxed: dict, start: int, center, radius):
    """Returns CROWN's (lower, upper) bounds of node `start` (shape shapes[start]) over the box center +- radius.

    `relaxed` maps the index of every activation and max pooling before `start` to `_relax`'s output.
    """
    eye = identity(shapes[start])
    coeffs = {start: jnp.stack([eye, eye])}
    const = jnp.zeros((2, eye.shape[0]), jnp.float32)
    for i in reversed(range(start)):
        bound = coeffs.pop(i + 1, None)
        if bound is None:  # node i + 1 does not reach `start`
            continue
        layer, sources, ndim = net.layers[i], net.inputs[i], len(shapes[i + 1])
        if isinstance(layer, LinearLayer):
            const = const + contract(bound, layer.offset(), ndim)
            parts = transpose_inputs(layer, [shapes[j] for j in sources], ndim, bound)
        else:
            choice, (slope_mean, slope_gap, intercept_mean, intercept_gap) = relaxed[i]
            magnitude = signed_magnitude(bound)
            const = const + contract(bound, intercept_mean, ndim) + contract(magnitude, intercept_gap, ndim)
            bound = bound * slope_mean + magnitude * slope_gap
            parts = [bound if choice is None else _unpool(layer, bound, choice, shapes[sources[0]], ndim)]
        for j, part in zip(sources, parts):
            coeffs[j] = coeffs[j] + part if j in coeffs else part
    if 0 in coeffs:
        ndim = len(shapes[0])
        const = const + contract(coeffs[0], center, ndim) - contract(signed_magnitude(coeffs[0]), radius, ndim)
    return const[0].reshape(shapes[start]), const[1].reshape(shapes[start])


def graph_relaxations(net: Network, box: Box) -> tuple:
    """Returns (center, radius, shapes, relaxed, input_bounds): CROWN's relaxation (`_relax`) of every
    activation and max pooling of any `net` over the flat input `box`, by layer index, and the bounds
    (lower, upper) of each such layer's input node from which it was made."""
    lower, upper = input_bounds(net, box)
    shapes = net.node_shapes
    relaxed, node_bounds, layer_bounds = {}, {}, {}
    center, radius = 0.5 * (upper + lower), 0.5 * (upper - lower)
    for i, layer in enumerate(net.layers):
        if isinstance(layer, LinearLayer):
            continue
        source = net.inputs[i][0]
        if source not in node_bounds:
            path = _path_from_input(net, source)
            producer = net.layers[source - 1] if source > 0 else None
            if producer is not None and not isinstance(producer, LinearLayer):  # monotone: the image of its input's box
                pre_lower, pre_upper = interval_step(producer, *node_bounds[net.inputs[source - 1][0]])
            elif path is not None and interval_exact(path):
                pre_lower, pre_upper = lower, upper
                for linear in path:
                    pre_lower, pre_upper = interval_step(linear, pre_lower, pre_upper)
            else:
                pre_lower, pre_upper = _backward(net, shapes, relaxed, source, center, radius)
            node_bounds[source] = (pre_lower, pre_upper)
        layer_bounds[i] = node_bounds[source]
        relaxed[i] = _relax(layer, *node_bounds[source])
    return center, radius, shapes, relaxed, layer_bounds


def graph_crown_bounds(net: Network, box: Box) -> Box:
    """Returns the CROWN box of the flattened outputs (m,) of any `net` over the flattened input box (n,); jit-able."""
    center, radius, shapes, relaxed, _ = graph_relaxations(net, box)
    out_lower, out_upper = _backward(net, shapes, relaxed, len(net.layers), center, radius)
    return Box.tree_unflatten(None, (out_lower.reshape(-1), out_upper.reshape(-1)))
