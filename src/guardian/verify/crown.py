"""CROWN: backward linear bound propagation, every intermediate layer bounded by CROWN too.

For each activation, in order, the bounds of its input are computed by a backward pass from
that layer to the network input; the activation is then replaced by elementwise linear
bounds `lower_slope * x + lower_intercept <= f(x) <= upper_slope * x + upper_intercept`
valid on those bounds (`RELAXATIONS`). The final backward pass from the output gives the
output bounds. This is auto_LiRPA's `compute_bounds(method="CROWN")`.

The work is arranged for the jitted single call and the vmapped batch (the results are the
same as the plain algorithm's):
- the first activation's input bounds come from interval arithmetic, which is exact for one
  affine layer over a box (`_interval_exact`);
- a backward pass carries the lower and the upper bound stacked, so that every product is
  one matrix product, and the relaxations are split into mean and half-gap (`_halves`);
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

import jax
import jax.numpy as jnp

from guardian.nn.network import (Activation, Clip, Dense, Flatten, LeakyReLU, LinearLayer, Network, Normalization, ReLU,
                                 Reshape, Sigmoid, Tanh, layer_shapes)
from guardian.sets import Box
from guardian.verify.ibp import input_bounds, interval_step

_MIN_WIDTH = 1e-5  # below this pre-activation width, S-shaped relaxations fall back to constant bounds
_BISECTION_STEPS = 20


def _leaky_relu_relaxation(negative_slope, lower, upper):
    """Returns (lower slope, lower intercept, upper slope, upper intercept) for leaky ReLU (ReLU: slope 0).

    Upper: the chord from (l, f(l)) to (u, f(u)); lower: through the origin with slope 1
    where u > -l, else `negative_slope` (auto_LiRPA's adaptive choice). Exact when stable.
    """
    lo = jnp.minimum(lower, 0.0)
    hi = jnp.maximum(jnp.maximum(upper, 0.0), lo + 1e-8)
    upper_slope = (hi - negative_slope * lo) / (hi - lo)
    upper_intercept = negative_slope * lo - upper_slope * lo
    lower_slope = jnp.where(upper > -lower, 1.0, negative_slope).astype(lower.dtype)
    return lower_slope, jnp.zeros_like(lower), upper_slope, upper_intercept


def _tangent(f, df, point):
    slope = df(point)
    return slope, f(point) - slope * point


def _tangent_through(f, df, start, end, anchor, above):
    """Returns the tangent point d between start (inflection side) and end that makes the tangent
    at d pass above (above=True) or below the point (anchor, f(anchor)); bisection keeps the valid end."""

    def valid(d):
        at_anchor = f(d) + df(d) * (anchor - d)
        return at_anchor >= f(anchor) if above else at_anchor <= f(anchor)

    def step(_, interval):
        bad, good = interval
        mid = 0.5 * (bad + good)
        ok = valid(mid)
        return jnp.where(ok, bad, mid), jnp.where(ok, mid, good)

    return jax.lax.fori_loop(0, _BISECTION_STEPS, step, (start, end))[1]


def _s_shaped_relaxation(f, df, lower, upper):
    """Returns the linear relaxation of a sigmoid-like f (convex for x < 0, concave for x > 0) on [lower, upper].

    Convex interval: chord above, tangent at the midpoint below; concave: the reverse.
    Crossing zero: the chord where it is sound (f'(u) >= chord slope for the upper bound,
    f'(l) >= chord slope for the lower), else the tangent through the far end point
    (CROWN, Zhang et al. 2018). Intervals narrower than 1e-5 get constant bounds f(l), f(u).
    """
    width = upper - lower
    narrow = width < _MIN_WIDTH
    safe_width = jnp.where(narrow, 1.0, width)
    chord_slope = (f(upper) - f(lower)) / safe_width
    chord_intercept = f(lower) - chord_slope * lower
    mid_slope, mid_intercept = _tangent(f, df, 0.5 * (lower + upper))
    zero = jnp.zeros_like(lower)
    up_point = _tangent_through(f, df, zero, jnp.maximum(upper, 0.0), lower, above=True)
    up_slope, up_intercept = _tangent(f, df, up_point)
    low_point = _tangent_through(f, df, zero, jnp.minimum(lower, 0.0), upper, above=False)
    low_slope, low_intercept = _tangent(f, df, low_point)

    convex, concave = upper <= 0, lower >= 0
    upper_chord = convex | (~concave & (df(upper) >= chord_slope))
    lower_chord = concave | (~convex & (df(lower) >= chord_slope))
    upper_tangent = jnp.where(concave, mid_slope, up_slope), jnp.where(concave, mid_intercept, up_intercept)
    lower_tangent = jnp.where(convex, mid_slope, low_slope), jnp.where(convex, mid_intercept, low_intercept)
    upper_slope = jnp.where(upper_chord, chord_slope, upper_tangent[0])
    upper_intercept = jnp.where(upper_chord, chord_intercept, upper_tangent[1])
    lower_slope = jnp.where(lower_chord, chord_slope, lower_tangent[0])
    lower_intercept = jnp.where(lower_chord, chord_intercept, lower_tangent[1])
    return (
        jnp.where(narrow, zero, lower_slope),
        jnp.where(narrow, f(lower), lower_intercept),
        jnp.where(narrow, zero, upper_slope),
        jnp.where(narrow, f(upper), upper_intercept),
    )


def _sigmoid_derivative(x):
    s = jax.nn.sigmoid(x)
    return s * (1.0 - s)


def _tanh_derivative(x):
    return 1.0 - jnp.tanh(x) ** 2


def _clip_relaxation(layer: Clip, lower, upper):
    """Returns two parallel lines with the chord's slope enclosing clip on [lower, upper] (exact inside the clip range).

    g(x) = clip(x) - s x is piecewise linear, so its extremes over [l, u] lie at l, u or a clip
    limit inside [l, u].
    """
    lower_limit = jnp.broadcast_to(layer.lower, lower.shape)
    upper_limit = jnp.broadcast_to(layer.upper, lower.shape)
    width = upper - lower
    degenerate = width <= 0
    slope = jnp.where(degenerate, 0.0, (layer(upper) - layer(lower)) / jnp.where(degenerate, 1.0, width))
    points = jnp.stack([lower, upper, jnp.clip(lower_limit, lower, upper), jnp.clip(upper_limit, lower, upper)])
    gaps = layer(points) - slope * points
    return slope, gaps.min(axis=0), slope, gaps.max(axis=0)


RELAXATIONS = {
    ReLU: lambda layer, lower, upper: _leaky_relu_relaxation(0.0, lower, upper),
    LeakyReLU: lambda layer, lower, upper: _leaky_relu_relaxation(layer.negative_slope, lower, upper),
    Sigmoid: lambda layer, lower, upper: _s_shaped_relaxation(jax.nn.sigmoid, _sigmoid_derivative, lower, upper),
    Tanh: lambda layer, lower, upper: _s_shaped_relaxation(jnp.tanh, _tanh_derivative, lower, upper),
    Clip: _clip_relaxation,
}


def _transpose(layer, in_shape, coeffs):
    """Returns coeffs (*lead, *out_shape) mapped back through the linear part of `layer`: (*lead, *in_shape)."""
    if isinstance(layer, Dense):
        return coeffs @ layer.weight
    lead = coeffs.shape[: coeffs.ndim - len(layer_shapes([layer], in_shape)[1])]
    back = jax.linear_transpose(layer.linear, jax.ShapeDtypeStruct(in_shape, coeffs.dtype))
    flat = coeffs.reshape((-1,) + coeffs.shape[len(lead):])
    return jax.vmap(lambda row: back(row)[0])(flat).reshape(lead + tuple(in_shape))


def _contract(coeffs, values, ndim):
    """Returns the sum over the trailing `ndim` axes of coeffs (*lead, *shape) * values (broadcast): (*lead,)."""
    return jnp.tensordot(coeffs, jnp.broadcast_to(values, coeffs.shape[coeffs.ndim - ndim:]), axes=ndim)


def _identity(shape):
    """Returns the identity map on `shape` as coefficients (size, *shape)."""
    size = math.prod(shape)
    return jnp.eye(size, dtype=jnp.float32).reshape((size,) + tuple(shape))


def _signed_magnitude(coeffs):
    """Returns |coeffs| for stacked (lower, upper) coefficients (2, ...), negated in the upper bound."""
    return jnp.array([1.0, -1.0], jnp.float32).reshape((2,) + (1,) * (coeffs.ndim - 1)) * jnp.abs(coeffs)


def _halves(relaxation, offset):
    """Returns (slope mean, slope half-gap, intercept mean, intercept half-gap) of an activation's relaxation.

    A linear bound with coefficients M takes the lower line where M is positive and the upper
    line where negative: M+ a + M- b = M (a + b)/2 + |M| (a - b)/2; an upper bound the reverse,
    which flips the sign of the |M| term. The intercepts absorb the `offset` of the linear layer
    before the activation (s (Wx + b) + t = s Wx + (t + s b)), so that layer's offset is skipped.
    """
    lower_slope, lower_intercept, upper_slope, upper_intercept = relaxation
    slope_mean, slope_gap = 0.5 * (lower_slope + upper_slope), 0.5 * (lower_slope - upper_slope)
    return (slope_mean, slope_gap, 0.5 * (lower_intercept + upper_intercept) + slope_mean * offset,
            0.5 * (lower_intercept - upper_intercept) + slope_gap * offset)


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
            coeffs = layer.weight if isinstance(layer, Dense) else _transpose(layer, shapes[i], _identity(out_shape))
        else:
            const = const + _contract(coeffs, layer.offset(), len(out_shape))
            coeffs = _transpose(layer, shapes[i], coeffs)
    return i, _identity(shapes[i]) if coeffs is None else coeffs, const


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

    `relaxations` maps activation indices to `_halves`. The state is the lower and the upper
    linear bound of the output, stacked: coefficients (2, k, *shape) and constants (2, k), in
    terms of the current layer's output; both start as the affine map after the last activation.
    The offset of a linear layer followed by an activation is skipped (see `_halves`).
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
            magnitude = _signed_magnitude(coeffs)
            const = const + _contract(coeffs, intercept_mean, ndim) + _contract(magnitude, intercept_gap, ndim)
            coeffs = coeffs * slope_mean + magnitude * slope_gap
        else:
            if not isinstance(layers[j + 1], Activation):  # else folded into the activation's intercepts
                const = const + _contract(coeffs, layer.offset(), ndim)
            coeffs = _transpose(layer, shapes[j], coeffs)
    ndim = len(shapes[0])
    bounds = const + _contract(coeffs, center, ndim) - _contract(_signed_magnitude(coeffs), radius, ndim)
    return bounds[0].reshape(out_shape), bounds[1].reshape(out_shape)


def _strip_input_clips(layers, lower, upper):
    while layers and isinstance(layers[0], Clip):
        lower, upper = layers[0](lower), layers[0](upper)
        layers = layers[1:]
    return layers, lower, upper


def _interval_exact(layers) -> bool:
    """Returns whether interval arithmetic gives the exact bounds of `layers`' output over a box.

    True for linear layers of which at most one mixes coordinates (Dense, Conv2d): before it
    the set is still a box, after it each coordinate is mapped on its own. CROWN's backward
    pass through such a chain gives the same bounds.
    """
    return all(isinstance(layer, LinearLayer) for layer in layers) and sum(
        not isinstance(layer, (Normalization, Flatten, Reshape)) for layer in layers) <= 1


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
    box (lower, upper of `net.input_shape`) and Normalizations folded; the same function over the box."""
    lower, upper = input_bounds(net, box)
    layers, lower, upper = _strip_input_clips(net.layers, lower, upper)
    layers = _fold_normalizations(layers)
    return layers, layer_shapes(layers, net.input_shape), lower, upper


def pre_activation_bounds(layers, shapes, lower, upper) -> tuple[dict, dict]:
    """Returns (relaxations, bounds): per activation index j of `layers`, CROWN's `_halves` and the
    (lower, upper) bounds of its input over the box [lower, upper] (shape shapes[j])."""
    center, radius = 0.5 * (upper + lower), 0.5 * (upper - lower)
    relaxations, bounds = {}, {}
    for j, layer in enumerate(layers):
        if isinstance(layer, Activation):
            if _interval_exact(layers[:j]):
                pre_lower, pre_upper = lower, upper
                for linear in layers[:j]:
                    pre_lower, pre_upper = interval_step(linear, pre_lower, pre_upper)
            else:
                pre_lower, pre_upper = _backward(layers[:j], shapes, relaxations, center, radius)
            offset = layers[j - 1].offset() if j > 0 and isinstance(layers[j - 1], LinearLayer) else 0.0
            relaxations[j] = _halves(RELAXATIONS[type(layer)](layer, pre_lower, pre_upper), offset)
            bounds[j] = (pre_lower, pre_upper)
    return relaxations, bounds


def crown_bounds(net: Network, box: Box) -> Box:
    """Returns the CROWN box of the flattened outputs (m,) over the flattened input box (n,).

    Jit-able; for a batch of boxes use `jax.vmap(crown_bounds, in_axes=(None, 0))`.
    """
    layers, shapes, lower, upper = prepared_layers(net, box)
    relaxations, _ = pre_activation_bounds(layers, shapes, lower, upper)
    out_lower, out_upper = _backward(layers, shapes, relaxations, 0.5 * (upper + lower), 0.5 * (upper - lower))
    return Box.tree_unflatten(None, (out_lower.reshape(-1), out_upper.reshape(-1)))
