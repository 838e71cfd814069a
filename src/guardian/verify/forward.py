"""Forward-mode linear bounds for networks with few inputs, and uniform input splitting.

Every node's value is bounded by two linear functions of the n network inputs over the box,

    L(x) = A_l x + b_l  <=  node(x)  <=  A_u x + b_u = U(x),

carried forward node by node (symbolic intervals with linear relaxations: Neurify, DeepPoly's
forward form, auto_LiRPA's forward mode). A form is an array (n + 1, *node_shape): rows 0..n-1
the coefficients, row n the constant. Through an affine layer W the forms map exactly,
W⁺L + W⁻U <= W z <= W⁺U + W⁻L (in mean/half-gap form: W·mean ∓ |W|·gap). Through an activation
the concrete input bounds [l, u] (the forms' extremes over the box, intersected with interval
arithmetic) give its linear relaxation (`RELAXATIONS`), whose lines are composed with the forms.
Max pooling uses CROWN's relaxation of max (`max_pool_relaxation`).

The cost per box is (n + 1) forward passes, so for n <= ~10 inputs it is far cheaper than CROWN's
backward passes for intermediate bounds; the bounds tighten as the box shrinks, which is what
splitting the input box buys (`forward_bounds(..., splits=k)`, the hull over k^n sub-boxes).

A leading `Clip` reading only the input (NNet input clipping) is applied to the box itself, exactly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from guardian.nn.network import Activation, Clip, LinearLayer, MaxPool2d, Network
from guardian.sets import Box
from guardian.verify.ibp import input_bounds, interval_rule
from guardian.verify.relaxations import RELAXATIONS, max_pool_relaxation


def _concretize(form, center, radius):
    """Returns the (lower, upper) of the linear form (n + 1, *shape) over the box center ± radius."""
    coefficients, constant = form[:-1], form[-1]
    middle = constant + jnp.tensordot(center, coefficients, axes=1)
    spread = jnp.tensordot(radius, jnp.abs(coefficients), axes=1)
    return middle - spread, middle + spread


def _map_rows(fn, *forms):
    """Returns fn applied to every row of the forms (n + 1, *shape_j): a form (n + 1, *out_shape)."""
    return jax.vmap(fn)(*forms)


def _linear_forms(layer: LinearLayer, forms):
    """Returns the (lower, upper) forms of an affine layer's output from those of its inputs [(L, U), ...]."""
    means = [0.5 * (lower + upper) for lower, upper in forms]
    gaps = [0.5 * (upper - lower) for lower, upper in forms]
    mean = _map_rows(layer.linear, *means)
    gap = _map_rows(layer.abs_linear, *gaps)
    mean = mean.at[-1].add(jnp.broadcast_to(layer.offset(), mean.shape[1:]).astype(mean.dtype))
    return mean - gap, mean + gap


def _scale(slope, lower_form, upper_form):
    """Returns slope⁺ L + slope⁻ U: a lower form of slope * z for L <= z <= U elementwise (an upper one with L, U swapped)."""
    return jnp.maximum(slope, 0.0) * lower_form + jnp.minimum(slope, 0.0) * upper_form


def _activation_forms(layer, forms, bounds):
    """Returns the forms of an activation's output from its input forms (L, U) and concrete input bounds."""
    lower_form, upper_form = forms
    lower_slope, lower_intercept, upper_slope, upper_intercept = RELAXATIONS[type(layer)](layer, *bounds)
    lower = _scale(lower_slope, lower_form, upper_form).at[-1].add(lower_intercept)
    upper = _scale(upper_slope, upper_form, lower_form).at[-1].add(upper_intercept)
    return lower, upper


def _max_pool_forms(layer: MaxPool2d, forms, bounds):
    """Returns the forms of max pooling's output: y >= the chosen input; y <= it where exact, else its largest upper bound."""
    lower_form, upper_form = forms
    choice, (_, _, upper_slope, upper_intercept) = max_pool_relaxation(layer, *bounds)
    chosen = lambda form: jnp.sum(_map_rows(layer.patches, form) * choice, axis=-1)
    lower = chosen(lower_form)
    upper = (upper_slope * chosen(upper_form)).at[-1].add(upper_intercept)
    return lower, upper


def _input_forms(net: Network, lower, upper):
    """Returns (center, radius, forms of node 0, first layer): the identity forms over the input box,
    with a leading Clip that only the input feeds applied to the box."""
    first = 0
    readers = [i for i, sources in enumerate(net.inputs) if 0 in sources]
    if net.layers and isinstance(net.layers[0], Clip) and readers == [0]:
        lower, upper, first = net.layers[0](lower), net.layers[0](upper), 1
    center, radius = (0.5 * (upper + lower)).reshape(-1), (0.5 * (upper - lower)).reshape(-1)
    n = center.shape[0]
    identity = jnp.concatenate([jnp.eye(n, dtype=center.dtype), jnp.zeros((1, n), center.dtype)])
    form = identity.reshape((n + 1,) + tuple(net.input_shape))
    return center, radius, (form, form), (lower, upper), first


def node_bounds(net: Network, lower: jax.Array, upper: jax.Array) -> list:
    """Returns the forward-mode (lower, upper) bounds of every node of `net` (input first) over the input box
    [lower, upper] (shape `net.input_shape`), each the forms' extremes intersected with interval arithmetic."""
    center, radius, input_forms, input_box, first = _input_forms(net, lower, upper)
    forms, bounds = [input_forms], [input_box]
    if first:
        forms.append(input_forms)
        bounds.append(input_box)
    for layer, sources in zip(net.layers[first:], net.inputs[first:]):
        interval = interval_rule(layer, [bounds[j] for j in sources])
        if isinstance(layer, LinearLayer):
            out = _linear_forms(layer, [forms[j] for j in sources])
        elif isinstance(layer, Activation):
            out = _activation_forms(layer, forms[sources[0]], bounds[sources[0]])
        elif isinstance(layer, MaxPool2d):
            out = _max_pool_forms(layer, forms[sources[0]], bounds[sources[0]])
        else:
            raise ValueError(f"forward bounds: no rule for {type(layer).__name__}")
        low, _ = _concretize(out[0], center, radius)
        _, high = _concretize(out[1], center, radius)
        forms.append(out)
        bounds.append((jnp.maximum(low, interval[0]), jnp.minimum(high, interval[1])))
    return bounds


def split_box(box: Box, splits) -> Box:
    """Returns the uniform grid of sub-boxes of `box` (n,), `splits` per dimension (an int or n ints):
    a batched Box of shape (prod(splits), n) whose union is `box`."""
    n = box.lower.shape[0]
    counts = (int(splits),) * n if isinstance(splits, int) else tuple(int(k) for k in splits)
    if len(counts) != n or min(counts) < 1:
        raise ValueError(f"split_box: splits must be a positive int or {n} positive ints, got {splits}")
    index = jnp.stack(jnp.meshgrid(*(jnp.arange(k) for k in counts), indexing="ij"), -1).reshape(-1, n)
    count = jnp.asarray(counts, box.lower.dtype)
    width = (box.upper - box.lower) / count
    lower = box.lower + index * width
    upper = jnp.where(index == count - 1, box.upper, box.lower + (index + 1) * width)
    return Box.tree_unflatten(None, (lower, upper))


def forward_bounds(net: Network, box: Box, splits=1) -> Box:
    """Returns the forward-mode box of the flattened outputs (m,) over the flattened input box (n,): the
    hull of the bounds over `split_box(box, splits)` (`splits` sub-boxes per input dimension, the budget).

    Jit-able and vmap-able; meant for networks with few inputs (cost ∝ (n + 1) · prod(splits) forward passes).
    """
    lower, upper = input_bounds(net, box)
    if isinstance(splits, int) and splits == 1:
        out_lower, out_upper = node_bounds(net, lower, upper)[-1]
        return Box.tree_unflatten(None, (out_lower.reshape(-1), out_upper.reshape(-1)))
    pieces = split_box(Box.tree_unflatten(None, (lower.reshape(-1), upper.reshape(-1))), splits)
    per_piece = jax.vmap(lambda piece: forward_bounds(net, piece))(pieces)
    return Box.tree_unflatten(None, (per_piece.lower.min(0), per_piece.upper.max(0)))

