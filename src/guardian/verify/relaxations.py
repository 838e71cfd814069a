"""Linear relaxations: per neuron, lines `lower_slope * x + lower_intercept <= f(x) <= upper_slope * x + upper_intercept`
valid for x in [lower, upper], for every activation (`RELAXATIONS`) and for max pooling (`max_pool_relaxation`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from guardian.nn.network import Clip, Elu, LeakyReLU, MaxPool2d, ReLU, Sigmoid, Softplus, Tanh

_MIN_WIDTH = 1e-5  # below this input width, curved relaxations fall back to constant bounds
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


def _convex_relaxation(f, df, lower, upper):
    """Returns the relaxation of a convex, non-decreasing f on [lower, upper]: the chord above, the tangent at the
    midpoint below (any tangent of a convex function lies below it). Intervals narrower than 1e-5 get f(l), f(u)."""
    width = upper - lower
    narrow = width < _MIN_WIDTH
    chord_slope = (f(upper) - f(lower)) / jnp.where(narrow, 1.0, width)
    mid_slope, mid_intercept = _tangent(f, df, 0.5 * (lower + upper))
    zero = jnp.zeros_like(lower)
    return (jnp.where(narrow, zero, mid_slope), jnp.where(narrow, f(lower), mid_intercept),
            jnp.where(narrow, zero, chord_slope), jnp.where(narrow, f(upper), f(lower) - chord_slope * lower))


def _elu_derivative(alpha):
    return lambda x: jnp.where(x > 0, 1.0, alpha * jnp.exp(jnp.minimum(x, 0.0)))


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
    Softplus: lambda layer, lower, upper: _convex_relaxation(jax.nn.softplus, jax.nn.sigmoid, lower, upper),
    Elu: lambda layer, lower, upper: _convex_relaxation(layer, _elu_derivative(layer.alpha), lower, upper),
}


def max_pool_relaxation(layer: MaxPool2d, lower, upper):
    """Returns (choice, relaxation): per output of max pooling over inputs in [lower, upper] (C, H, W), the one-hot
    `choice` (C, out_h, out_w, kh * kw) of the window's input x_s with the largest lower bound, and the relaxation
    of the output in terms of x_s.

    Lower: y >= x_s (slope 1). Upper: y = x_s where x_s's lower bound is at least every other
    input's upper bound (slope 1, exact), else y <= the largest upper bound in the window (slope 0),
    the DeepPoly/CROWN relaxation of max. Padding is never chosen (it counts as -inf).
    """
    inside = layer.patches(jnp.ones_like(lower)) > 0.5
    window_lower = jnp.where(inside, layer.patches(lower), -jnp.inf)
    window_upper = jnp.where(inside, layer.patches(upper), -jnp.inf)
    choice = jax.nn.one_hot(jnp.argmax(window_lower, axis=-1), window_lower.shape[-1], dtype=lower.dtype)
    chosen_lower = jnp.max(window_lower, axis=-1)
    exact = chosen_lower >= jnp.max(jnp.where(choice > 0, -jnp.inf, window_upper), axis=-1)
    one, zero = jnp.ones_like(chosen_lower), jnp.zeros_like(chosen_lower)
    return choice, (one, zero, jnp.where(exact, 1.0, 0.0), jnp.where(exact, 0.0, jnp.max(window_upper, axis=-1)))
