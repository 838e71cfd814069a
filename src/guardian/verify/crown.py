"""CROWN: backward linear bound propagation, every intermediate layer bounded by CROWN too (chain fast path).

This module bounds chains of linear layers and activations (`is_layer_chain`), the common case;
other graphs go to `guardian.verify.graph_crown`, which gives the same bounds on a chain.

For each activation, in order, the bounds of its input are computed by a backward pass from
that layer to the network input; the activation is then replaced by elementwise linear
bounds `lower_slope * x + lower_intercept <= f(x) <= upper_slope * x + upper_intercept`
valid on those bounds (`RELAXATIONS`). The final backward pass from the output gives the
output bounds. This is auto_LiRPA's `compute_bounds(method="CROWN")`.

The work is arranged for the jitted single call and the vmapped batch (the results are the
same as the plain algorithm's):
- the first activation's input bounds come from interval arithmetic, which is exact for one
  affine layer over a box (`interval_exact`);
- a backward pass carries the lower and the upper bound stacked, so that every product is
  one matrix product, and the relaxations are split into mean and half-gap (`halves`);
- the offset of the layer before an activation is folded into the activation's intercepts;
- a pass that meets a Dense first layer with fewer inputs than it has rows scales the weight
  rows instead of the coefficients (`_first_dense_transposed`).

Conv layers are never densified except at the start of a backward pass (the Jacobian of
the last conv before the bounded layer, `num_bounded x input_size`): coefficients travel
back through a conv by the transposed convolution (`jax.linear_transpose`). For the
1x8x16 CNN the one Jacobian is 256 x 512 floats (the bounds after conv 2).

Leading `Clip` layers (NNet input clipping) are applied to the input box itself: clipping
is elementwise and monotone, so the clipped box is exactly the set of clipped inputs.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from guardian.nn.network import Activation, Clip, Dense, LinearLayer, Network, Normalization, layer_shapes
from guardian.sets import Box
from guardian.verify.graph_crown import graph_crown_bounds, is_layer_chain
from guardian.verify.ibp import input_bounds, interval_step
from guardian.verify.linear_bounds import contract, identity, interval_exact, signed_magnitude, transpose
from guardian.verify.relaxations import RELAXATIONS, halves


def _affine_tail(layers, shapes):
    """Returns (i, M, const): layers[i:], those after the last activation, as one affine map M (k, *shapes[i]) + const (k,).

    M is their Jacobian, built without an identity matrix when the last layer is Dense.
    """
    i, coeffs, const = len(layers), None, jnp.zeros((math.prod(shapes[len(layers)]),), jnp.float32)
    while i > 0 and not isinstance(layers[i - 1], Activation):
        i -= 1
        layer, out_shape = layers[i], shapes[i + 1]
        if coeffs is None:
            const = const + jnp.broadcast_to(layer.offset(), out_shape).reshape(-1)
            coeffs = layer.weight if isinstance(layer, Dense) else transpose(layer, shapes[i], identity(out_shape))
        else:
            const = const + contract(coeffs, layer.offset(), len(out_shape))
            coeffs = transpose(layer, shapes[i], coeffs)
    return i, identity(shapes[i]) if coeffs is None else coeffs, const


def _first_dense_transposed(mirror, mirror_const, halves, weight, center, radius):
    """Returns the (lower, upper) bounds (k,) over the box of M a + const, for M (k, m) and a the activation
    (relaxed by `halves`) of the first layer, whose `weight` is (m, n).

    The slopes s scale the weight rows instead of the k x m coefficients: rows [r W^T s; (W c) s + t]
    (n + 1, m) @ M^T (m, k) for the means, and likewise @ |M|^T for the half-gaps. The radius r
    folds into the coefficient rows (the spread over the box is then a sum of magnitudes) and the
    last row is the bound's value at the center c. With the weights closed over under jit, M^T and
    |M|^T are constants, and a vmapped batch is one (batch * (n + 1), m) x (m, k) matrix product.
    """
    slope_mean, slope_gap, intercept_mean, intercept_gap = halves
    scaled_t, at_center = weight.T * radius[:, None], center @ weight.T
    mean = jnp.concatenate([scaled_t * slope_mean, (at_center * slope_mean + intercept_mean)[None]]) @ mirror.T
    gap = jnp.concatenate([scaled_t * slope_gap, (at_center * slope_gap + intercept_gap)[None]]) @ jnp.abs(mirror).T
    spread = jnp.sum(jnp.abs(mean[:-1] + gap[:-1]), 0), jnp.sum(jnp.abs(mean[:-1] - gap[:-1]), 0)
    return mirror_const + mean[-1] + gap[-1] - spread[0], mirror_const + mean[-1] - gap[-1] + spread[1]


def _backward(layers, shapes, relaxations, center, radius):
    """Returns CROWN (lower, upper) bounds of the output of `layers` over the box center +- radius.

    `relaxations` maps activation indices to `halves`. The state is the lower and the upper
    linear bound of the output, stacked: coefficients (2, k, *shape) and constants (2, k), in
    terms of the current layer's output; both start as the affine map after the last activation.
    The offset of a linear layer followed by an activation is skipped (see `halves`).
    """
    i, mirror, mirror_const = _affine_tail(layers, shapes)
    out_shape = shapes[len(layers)]
    if i == 2 and isinstance(layers[0], Dense) and mirror.shape[0] > layers[0].weight.shape[1]:
        lower, upper = _first_dense_transposed(mirror, mirror_const, relaxations[1], layers[0].weight, center, radius)
        return lower.reshape(out_shape), upper.reshape(out_shape)
    coeffs, const = jnp.stack([mirror, mirror]), jnp.stack([mirror_const, mirror_const])
    for j in reversed(range(i)):
        layer, ndim = layers[j], len(shapes[j + 1])
        if isinstance(layer, Activation):
            slope_mean, slope_gap, intercept_mean, intercept_gap = relaxations[j]
            magnitude = signed_magnitude(coeffs)
            const = const + contract(coeffs, intercept_mean, ndim) + contract(magnitude, intercept_gap, ndim)
            coeffs = coeffs * slope_mean + magnitude * slope_gap
        else:
            if not isinstance(layers[j + 1], Activation):  # else folded into the activation's intercepts
                const = const + contract(coeffs, layer.offset(), ndim)
            coeffs = transpose(layer, shapes[j], coeffs)
    ndim = len(shapes[0])
    bounds = const + contract(coeffs, center, ndim) - contract(signed_magnitude(coeffs), radius, ndim)
    return bounds[0].reshape(out_shape), bounds[1].reshape(out_shape)


def _strip_input_clips(layers, lower, upper):
    while layers and isinstance(layers[0], Clip):
        lower, upper = layers[0](lower), layers[0](upper)
        layers = layers[1:]
    return layers, lower, upper


def _fold_normalizations(layers) -> list:
    """Returns `layers` with each elementwise Normalization next to a Dense merged into it.

    s ⊙ x + t before W x + b is (W diag s) x + (W t + b); after it, (diag s W) x + (s ⊙ b + t).
    The network is the same function, and CROWN's first-layer and last-layer shortcuts apply.
    """
    folded = []
    for layer in layers:
        previous = folded[-1] if folded else None
        if isinstance(layer, Dense) and isinstance(previous, Normalization) and jnp.ndim(previous.scale) <= 1:
            scale = jnp.broadcast_to(previous.scale, layer.weight.shape[1:])
            shift = jnp.broadcast_to(previous.shift, layer.weight.shape[1:])
            folded[-1] = Dense(layer.weight * scale[None, :], layer.weight @ shift + layer.bias)
        elif isinstance(layer, Normalization) and isinstance(previous, Dense) and jnp.ndim(layer.scale) <= 1:
            scale = jnp.broadcast_to(layer.scale, previous.bias.shape)
            shift = jnp.broadcast_to(layer.shift, previous.bias.shape)
            folded[-1] = Dense(scale[:, None] * previous.weight, scale * previous.bias + shift)
        else:
            folded.append(layer)
    return folded


def prepared_layers(net: Network, box: Box):
    """Returns (layers, shapes, lower, upper): `net`'s layers with leading Clips applied to the input
    box (lower, upper of `net.input_shape`) and Normalizations folded; the same function over the box.

    Raises ValueError unless `net` is a chain of linear layers and activations (`is_layer_chain`).
    """
    if not is_layer_chain(net):
        kinds = sorted({type(layer).__name__ for layer in net.layers if not isinstance(layer, (LinearLayer, Activation))})
        raise ValueError(f"this method needs a chain of linear layers and elementwise activations, got "
                         f"{'a graph (skip connections or joins)' if not net.is_chain else ''}"
                         f"{' and ' if kinds and not net.is_chain else ''}{', '.join(kinds)}; "
                         f"'ibp', 'crown' and 'alpha-crown' bound any guardian.nn network")
    lower, upper = input_bounds(net, box)
    layers, lower, upper = _strip_input_clips(net.layers, lower, upper)
    layers = _fold_normalizations(layers)
    return layers, layer_shapes(layers, net.input_shape), lower, upper


def pre_activation_bounds(layers, shapes, lower, upper) -> tuple[dict, dict]:
    """Returns (relaxations, bounds): per activation index j of `layers`, CROWN's `halves` and the
    (lower, upper) bounds of its input over the box [lower, upper] (shape shapes[j])."""
    center, radius = 0.5 * (upper + lower), 0.5 * (upper - lower)
    relaxations, bounds = {}, {}
    for j, layer in enumerate(layers):
        if isinstance(layer, Activation):
            if interval_exact(layers[:j]):
                pre_lower, pre_upper = lower, upper
                for linear in layers[:j]:
                    pre_lower, pre_upper = interval_step(linear, pre_lower, pre_upper)
            else:
                pre_lower, pre_upper = _backward(layers[:j], shapes, relaxations, center, radius)
            offset = layers[j - 1].offset() if j > 0 and isinstance(layers[j - 1], LinearLayer) else 0.0
            relaxations[j] = halves(RELAXATIONS[type(layer)](layer, pre_lower, pre_upper), offset)
            bounds[j] = (pre_lower, pre_upper)
    return relaxations, bounds


def crown_bounds(net: Network, box: Box) -> Box:
    """Returns the CROWN box of the flattened outputs (m,) over the flattened input box (n,).

    Jit-able; for a batch of boxes use `jax.vmap(crown_bounds, in_axes=(None, 0))`. Graphs (skip
    connections, joins, max pooling) go through `graph_crown_bounds`; chains take this module's fast path.
    """
    if not is_layer_chain(net):
        return graph_crown_bounds(net, box)
    layers, shapes, lower, upper = prepared_layers(net, box)
    relaxations, _ = pre_activation_bounds(layers, shapes, lower, upper)
    out_lower, out_upper = _backward(layers, shapes, relaxations, 0.5 * (upper + lower), 0.5 * (upper - lower))
    return Box.tree_unflatten(None, (out_lower.reshape(-1), out_upper.reshape(-1)))
