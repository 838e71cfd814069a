"""Forward-mode linear bounds for networks with few inputs, with input splitting and refinement of the loosest pieces.

Every node's value is bounded by two linear functions of the n network inputs over the box,

    L(x) = A_l x + b_l  <=  node(x)  <=  A_u x + b_u = U(x),

carried forward node by node of the prepared graph (`graph.prepare`; symbolic intervals with linear
relaxations: Neurify, DeepPoly's forward form, auto_LiRPA's forward mode), each layer by its rule's
`forms` (`operators`). A form is an array (n + 1, *node_shape): rows 0..n-1 the coefficients, row n
the constant. Through an affine layer W the forms map exactly, W⁺L + W⁻U <= W z <= W⁺U + W⁻L; through
an activation or max pooling the concrete input bounds [l, u] (the forms' extremes over the box,
intersected with interval arithmetic) give its linear relaxation, whose lines are composed with the forms.

The cost per box is (n + 1) forward passes, so for n <= ~10 inputs it is far cheaper than CROWN's
backward passes for intermediate bounds; the bounds tighten as the box shrinks, which is what
splitting the input box buys: `forward_bounds(..., splits=k)` is the hull over k^n sub-boxes, and
`rounds`/`batch` then bisect the few pieces whose looseness sets the hull (on the runway generator a
handful of 256 pieces set the bounds of all 128 outputs), along the input that contributes most to their spread.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from guardian.nn.network import Network
from guardian.sets import Box
from guardian.verify.graph import prepare
from guardian.verify.ibp import input_bounds
from guardian.verify.operators import rule


def _concretize(form, center, radius):
    """Returns the (lower, upper) of the linear form (n + 1, *shape) over the box center ± radius."""
    coefficients, constant = form[:-1], form[-1]
    middle = constant + jnp.tensordot(center, coefficients, axes=1)
    spread = jnp.tensordot(radius, jnp.abs(coefficients), axes=1)
    return middle - spread, middle + spread


def _propagate(net: Network, lower, upper) -> tuple[list, tuple]:
    """Returns (the (lower, upper) bounds of every node of `net`'s prepared graph (`graph.prepare`), input first,
    each the forms' extremes over the input box [lower, upper] (shape `net.input_shape`) intersected with interval
    arithmetic; the output's forms)."""
    graph = prepare(net, Box.tree_unflatten(None, (lower.reshape(-1), upper.reshape(-1))))
    center, radius = (0.5 * (graph.upper + graph.lower)).reshape(-1), (0.5 * (graph.upper - graph.lower)).reshape(-1)
    n = center.shape[0]
    identity = jnp.concatenate([jnp.eye(n, dtype=center.dtype), jnp.zeros((1, n), center.dtype)])
    form = identity.reshape((n + 1,) + tuple(graph.shapes[0]))
    forms, bounds = [(form, form)], [(graph.lower, graph.upper)]
    for layer, sources in zip(graph.layers, graph.inputs):
        layer_rule = rule(layer)
        interval = layer_rule.interval(layer, [bounds[j] for j in sources])
        out = layer_rule.forms(layer, [forms[j] for j in sources], [bounds[j] for j in sources])
        low, _ = _concretize(out[0], center, radius)
        _, high = _concretize(out[1], center, radius)
        forms.append(out)
        bounds.append((jnp.maximum(low, interval[0]), jnp.minimum(high, interval[1])))
    return bounds, forms[-1]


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


def _piece_bounds(net: Network, lower: jax.Array, upper: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Returns the forward bounds (k, m) of the flattened outputs over each piece [lower, upper] (k, n), and each
    input's share of the output spread (k, n): its width times the forms' coefficients on it, summed over outputs."""
    def one(lo, hi):
        bounds, (lower_form, upper_form) = _propagate(net, lo.reshape(net.input_shape), hi.reshape(net.input_shape))
        out_lower, out_upper = bounds[-1]
        coefficients = (jnp.abs(lower_form[:-1]) + jnp.abs(upper_form[:-1])).reshape(lo.shape[0], -1)
        return out_lower.reshape(-1), out_upper.reshape(-1), coefficients.sum(1) * (hi - lo)
    return jax.vmap(one)(lower, upper)


def _excess(out_lower, out_upper, active):
    """Returns how far each piece's bounds (P, m) stretch the hull past the hull of the pieces' centres ± the mean
    width (summed over outputs): the pieces whose looseness sets the hull score highest; inactive ones -inf."""
    weight = active[:, None]
    width = jnp.sum(jnp.where(weight, out_upper - out_lower, 0.0), 0) / jnp.maximum(active.sum(), 1)
    center = 0.5 * (out_lower + out_upper)
    ref_lower = jnp.min(jnp.where(weight, center - 0.5 * width, jnp.inf), 0)
    ref_upper = jnp.max(jnp.where(weight, center + 0.5 * width, -jnp.inf), 0)
    score = jnp.sum(jnp.maximum(ref_lower - out_lower, 0.0) + jnp.maximum(out_upper - ref_upper, 0.0), 1)
    return jnp.where(active, score + jnp.sum(out_upper - out_lower, 1) * 1e-6, -jnp.inf)


def forward_bounds(net: Network, box: Box, splits=1, rounds: int = 0, batch: int = 4) -> Box:
    """Returns the forward-mode box of the flattened outputs (m,) over the flattened input box (n,): the hull of
    the bounds over pieces of the box — `split_box(box, splits)` (`splits` per input dimension), then `rounds`
    times the `batch` pieces whose looseness stretches the hull most bisected along the input with the largest share of
    their output spread (width times the forms' coefficients); a half keeps within its parent's bounds, so refining
    never loosens the hull. The budget counts pieces: prod(splits) + 2 · rounds · batch forward passes of n + 1 rows each.

    Jit-able and vmap-able; meant for networks with few inputs.
    """
    lower, upper = input_bounds(net, box)
    root = Box.tree_unflatten(None, (lower.reshape(-1), upper.reshape(-1)))
    pieces = split_box(root, splits)
    start = pieces.lower.shape[0]
    out_lower, out_upper, share = _piece_bounds(net, pieces.lower, pieces.upper)
    if rounds:
        total = start + 2 * rounds * batch
        grow = lambda a, fill: jnp.concatenate([a, jnp.full((total - start,) + a.shape[1:], fill, a.dtype)])
        lo, hi = grow(pieces.lower, 0.0), grow(pieces.upper, 0.0)
        out_lower, out_upper, share = grow(out_lower, jnp.inf), grow(out_upper, -jnp.inf), grow(share, 0.0)
        active = jnp.arange(total) < start

        def refine(r, state):
            lo, hi, out_lower, out_upper, share, active = state
            chosen = jax.lax.top_k(_excess(out_lower, out_upper, active), batch)[1]
            fresh = start + 2 * r * batch + jnp.arange(2 * batch)
            piece_lo, piece_hi = lo[chosen], hi[chosen]
            axis = jax.nn.one_hot(jnp.argmax(share[chosen], 1), lo.shape[1], dtype=bool)
            middle = 0.5 * (piece_lo + piece_hi)
            halves_lo = jnp.concatenate([piece_lo, jnp.where(axis, middle, piece_lo)])
            halves_hi = jnp.concatenate([jnp.where(axis, middle, piece_hi), piece_hi])
            new_lower, new_upper, new_share = _piece_bounds(net, halves_lo, halves_hi)
            parent_lower, parent_upper = jnp.tile(out_lower[chosen], (2, 1)), jnp.tile(out_upper[chosen], (2, 1))
            new_lower, new_upper = jnp.maximum(new_lower, parent_lower), jnp.minimum(new_upper, parent_upper)
            retired = active.at[chosen].set(False)
            return (lo.at[fresh].set(halves_lo), hi.at[fresh].set(halves_hi), out_lower.at[fresh].set(new_lower),
                    out_upper.at[fresh].set(new_upper), share.at[fresh].set(new_share), retired.at[fresh].set(True))

        state = (lo, hi, out_lower, out_upper, share, active)
        _, _, out_lower, out_upper, _, active = jax.lax.fori_loop(0, rounds, refine, state)
        out_lower = jnp.where(active[:, None], out_lower, jnp.inf)
        out_upper = jnp.where(active[:, None], out_upper, -jnp.inf)
    return Box.tree_unflatten(None, (out_lower.min(0), out_upper.max(0)))
