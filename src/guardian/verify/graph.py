"""The one graph every verification method works on, and its one backward pass (CROWN's linear bound propagation).

`prepare(net, box)` returns a `BoundGraph`: the network's graph with leading `Clip` layers on the
input applied to the box itself (clipping is elementwise and monotone, so the clipped box is exactly
the set of clipped inputs) and, on chains, each elementwise Normalization next to a Dense merged into
it; the same function over the box. A chain is a graph whose layer i reads node i.

`backward(graph, start, objective, relaxations, ...)` returns linear lower bounds of objective rows
(r, *node shape) · node `start` over the input box: coefficients go back node by node through each
layer's rule (`operators.rule`); a node read by several layers receives the sum of their coefficients
and a layer of several inputs hands each its part. Nonlinear layers use the relaxation given for them
(CROWN's, or one with optimized slopes α); split ReLU-type neurons (sign s, z s >= 0 on the subdomain)
add the Lagrangian term -β s z (β-CROWN, Wang et al. 2021), valid for any β >= 0. With `objective=None`
the rows are [I; -I] (lower bounds and negated upper bounds of every entry of the node), and a Dense
layer producing the node starts the pass from its weight, without an identity matrix.

`relax(graph, ...)` computes, for each nonlinear layer in topological order, the bounds of its input
node and its relaxation there: interval arithmetic where it is exact (a path from the input of linear
layers, at most one of which mixes coordinates), the image [f(l), f(u)] of the input bounds for the
output of a monotone layer (per neuron never looser than a backward pass through f's relaxation), and a
backward pass from the node otherwise (auto_LiRPA's `compute_bounds(method="CROWN")`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from guardian.nn.network import Clip, Dense, LinearLayer, Network, Normalization, chain_inputs, graph_shapes
from guardian.sets import Box
from guardian.verify.ibp import input_bounds
from guardian.verify.linear_bounds import interval_exact
from guardian.verify.operators import RELU_TYPES, Relaxation, rule


@functools.partial(jax.tree_util.register_dataclass, data_fields=["layers", "lower", "upper"],
                   meta_fields=["inputs", "shapes", "origin"])
@dataclass(frozen=True)
class BoundGraph:
    """`layers` reading `inputs` (node 0 the input, layer i gives node i + 1), node `shapes`, over the input box
    [lower, upper] (shape shapes[0]); `origin[k]` is the node of the original network that node k equals. A pytree:
    the layers and the box are its leaves."""

    layers: tuple
    inputs: tuple
    shapes: tuple
    lower: jax.Array
    upper: jax.Array
    origin: tuple

    @property
    def output(self) -> int:
        """Returns the index of the output node."""
        return len(self.layers)

    @property
    def nonlinear(self) -> list[int]:
        """Returns the indices of the layers that are not linear (activations, max pooling), in order."""
        return [i for i, layer in enumerate(self.layers) if not isinstance(layer, LinearLayer)]

    def with_box(self, lower, upper) -> "BoundGraph":
        """Returns the same graph over the input box [lower, upper] (shape shapes[0])."""
        return BoundGraph(self.layers, self.inputs, self.shapes, lower, upper, self.origin)

    def __call__(self, x: jax.Array) -> jax.Array:
        """Returns the flat output (m,) at a flat input x (n,) of the box."""
        values = [x.reshape(self.shapes[0])]
        for layer, sources in zip(self.layers, self.inputs):
            values.append(layer(*(values[j] for j in sources)))
        return values[-1].reshape(-1)


def _fold_normalizations(layers, origin) -> tuple[list, list]:
    """Returns (layers, origin) of a chain with each elementwise Normalization next to a Dense merged into it.

    s ⊙ x + t before W x + b is (W diag s) x + (W t + b); after it, (diag s W) x + (s ⊙ b + t).
    """
    folded, nodes = [], [origin[0]]
    for layer, node in zip(layers, origin[1:]):
        previous = folded[-1] if folded else None
        if isinstance(layer, Dense) and isinstance(previous, Normalization) and jnp.ndim(previous.scale) <= 1:
            scale = jnp.broadcast_to(previous.scale, layer.weight.shape[1:])
            shift = jnp.broadcast_to(previous.shift, layer.weight.shape[1:])
            folded[-1], nodes[-1] = Dense(layer.weight * scale[None, :], layer.weight @ shift + layer.bias), node
        elif isinstance(layer, Normalization) and isinstance(previous, Dense) and jnp.ndim(layer.scale) <= 1:
            scale = jnp.broadcast_to(layer.scale, previous.bias.shape)
            shift = jnp.broadcast_to(layer.shift, previous.bias.shape)
            folded[-1], nodes[-1] = Dense(scale[:, None] * previous.weight, scale * previous.bias + shift), node
        else:
            folded.append(layer)
            nodes.append(node)
    return folded, nodes


def prepare(net: Network, box: Box) -> BoundGraph:
    """Returns `net` over the flat input `box` as a `BoundGraph` (input Clips applied to the box, Normalizations folded)."""
    lower, upper = input_bounds(net, box)
    layers, inputs, origin = list(net.layers), list(net.inputs), list(range(len(net.layers) + 1))
    while layers and isinstance(layers[0], Clip) and sum(0 in sources for sources in inputs) == 1:
        lower, upper = layers[0](lower), layers[0](upper)
        layers, origin = layers[1:], origin[1:]
        inputs = [tuple(j - 1 for j in sources) for sources in inputs[1:]]
    if tuple(inputs) == chain_inputs(len(layers)):
        layers, origin = _fold_normalizations(layers, origin)
        inputs = list(chain_inputs(len(layers)))
    inputs = tuple(tuple(sources) for sources in inputs)
    return BoundGraph(tuple(layers), inputs, graph_shapes(layers, inputs, net.input_shape), lower, upper, tuple(origin))


class Backward(NamedTuple):
    """A backward pass's lower bounds (r,), the box point minimizing each final linear bound (r, n), the coefficients
    (r, *shape) of each nonlinear layer's output by layer index, and those of the input (r, n)."""

    bound: jax.Array
    minimizer: jax.Array
    coefficients: dict
    input_coefficients: jax.Array


def stacked_identity(shape) -> jax.Array:
    """Returns the objective rows [I; -I] (2 size, *shape) over a node of `shape`."""
    eye = jnp.eye(math.prod(shape), dtype=jnp.float32)
    return jnp.concatenate([eye, -eye]).reshape((-1,) + tuple(shape))


def backward(graph: BoundGraph, start: int, objective, relaxations: dict, splits: dict | None = None,
             betas: dict | None = None) -> Backward:
    """Returns the `Backward` of lower bounds of objective (r, *shapes[start]) · node `start` over the graph's box.

    `relaxations` maps the index of every nonlinear layer before `start` to its `Relaxation`; `splits` maps
    ReLU-type layer indices to signs (*input shape) in {-1, 0, +1}, with `betas` (r, *input shape) >= 0.
    `objective=None` stands for `stacked_identity(shapes[start])`.
    """
    shapes = graph.shapes
    producer = graph.layers[start - 1] if start > 0 else None
    coeffs, const = {}, None
    if objective is None and isinstance(producer, Dense):  # [W; -W]: the rows of [I; -I] mapped back through W
        weight = jnp.concatenate([producer.weight, -producer.weight])
        coeffs[graph.inputs[start - 1][0]] = weight
        const = jnp.concatenate([producer.bias, -producer.bias])
        first = start - 1
    else:
        coeffs[start] = stacked_identity(shapes[start]) if objective is None else objective
        const = jnp.zeros(coeffs[start].shape[:1], jnp.float32)
        first = start
    coefficients = {}
    mirrored = objective is None  # rows [M; -M] until a nonlinear layer is passed (linear layers keep the mirror)
    for i in reversed(range(first)):
        bound = coeffs.pop(i + 1, None)
        if bound is None:  # node i + 1 does not reach `start`
            continue
        layer, sources, ndim = graph.layers[i], graph.inputs[i], len(shapes[i + 1])
        if mirrored and not coeffs and _ends_at_first_dense(graph, i, relaxations, splits, bound):
            coefficients[i] = bound
            return _through_first_dense(graph, bound, const, relaxations[i], graph.layers[sources[0] - 1], coefficients)
        in_shapes = [shapes[j] for j in sources]
        if isinstance(layer, LinearLayer):
            parts, term = rule(layer).backward(layer, bound, in_shapes, ndim)
        else:
            mirrored = False
            coefficients[i] = bound
            parts, term = rule(layer).backward(layer, bound, relaxations[i], in_shapes, ndim)
            if splits is not None and i in splits and betas is not None:
                parts = [parts[0] - betas[i] * splits[i]]
        const = const + term
        for j, part in zip(sources, parts):
            coeffs[j] = coeffs[j] + part if j in coeffs else part
    rows = const.shape[0]
    flat = coeffs.get(0, jnp.zeros((rows,) + tuple(shapes[0]), jnp.float32)).reshape(rows, -1)
    center = 0.5 * (graph.upper + graph.lower).reshape(-1)
    radius = 0.5 * (graph.upper - graph.lower).reshape(-1)
    bound = const + flat @ center - jnp.abs(flat) @ radius
    return Backward(bound, center - radius * jnp.sign(flat), coefficients, flat)


def _ends_at_first_dense(graph: BoundGraph, i: int, relaxations: dict, splits, coeffs) -> bool:
    """Returns whether what is left of a backward pass that reaches layer i with coefficients `coeffs` alone is an
    activation with one line per neuron (no slopes per row, no split), then a Dense layer reading the input, with
    fewer inputs than the pass has rows [M; -M] in M."""
    layer, source = graph.layers[i], graph.inputs[i][0]
    if isinstance(layer, LinearLayer) or relaxations[i].choice is not None or (splits is not None and i in splits):
        return False
    if relaxations[i].lower_slope.ndim != len(graph.shapes[source]) or source == 0:
        return False
    dense = graph.layers[source - 1]
    return (isinstance(dense, Dense) and graph.inputs[source - 1] == (0,) and coeffs.ndim == 2
            and coeffs.shape[0] // 2 > dense.weight.shape[1])  # more rows than inputs: else the plain pass costs less


def _through_first_dense(graph: BoundGraph, coeffs, const, relaxation: Relaxation, dense: Dense,
                         coefficients: dict) -> Backward:
    """Returns the `Backward` of coeffs (r, m) · f(W x + b) + const with f's relaxation and Dense(W, b) reading the
    input, for mirrored rows coeffs = [M; -M] that no nonlinear layer has touched (they depend on the weights alone).

    The lines' slopes s and intercepts t split into mean and half-gap (`Relaxation.halves`: C s_sel = C s_mean +
    |C| s_gap), so the per-box terms scale the weight rows instead
    of the r x m coefficients: C (s_mean W) + |C| (s_gap W). When C is a constant (a later layer's weight, with
    the weights closed over under jit), a vmapped batch is one matrix product with C and |C|, never an (r, m)
    array per box; the products are taken with M alone: ±M (s_mean W) + |M| (s_gap W).
    """
    slope_mean, slope_gap, intercept_mean, intercept_gap = relaxation.halves()
    center = 0.5 * (graph.upper + graph.lower).reshape(-1)
    radius = 0.5 * (graph.upper - graph.lower).reshape(-1)
    half = coeffs[:coeffs.shape[0] // 2]
    magnitude = jnp.abs(half)

    def products(scale):  # rows (n + 1, m) times C^T and |C|^T: the radius-scaled weight columns, then the centre
        at_center = center @ dense.weight.T + dense.bias
        mean = jnp.concatenate([dense.weight.T * scale[:, None] * slope_mean,
                                (at_center * slope_mean + intercept_mean)[None]]) @ half.T
        gap = jnp.concatenate([dense.weight.T * scale[:, None] * slope_gap,
                               (at_center * slope_gap + intercept_gap)[None]]) @ magnitude.T
        return [mean + gap, gap - mean]  # the rows M, then -M

    bound = const + jnp.concatenate([spread[-1] - jnp.sum(jnp.abs(spread[:-1]), axis=0) for spread in products(radius)])
    flat = jnp.concatenate([rows[:-1].T for rows in products(jnp.ones_like(radius))])  # input coefficients (r, n)
    return Backward(bound, center - radius * jnp.sign(flat), coefficients, flat)


def rows_to_box(bounds: jax.Array) -> Box:
    """Returns the Box (m,) from lower bounds (2m,) of the rows [I; -I]."""
    size = bounds.shape[0] // 2
    return Box.tree_unflatten(None, (bounds[:size], -bounds[size:]))


class Relaxed(NamedTuple):
    """Per nonlinear layer index: the (lower, upper) bounds of its input node and its `Relaxation` there."""

    bounds: dict
    relaxations: dict


def _path_from_input(graph: BoundGraph, node: int) -> list | None:
    """Returns the layers computing `node` when each of its ancestors reads one node (a path from the input), else None."""
    path = []
    while node > 0:
        if len(graph.inputs[node - 1]) != 1:
            return None
        path.append(graph.layers[node - 1])
        node = graph.inputs[node - 1][0]
    return path[::-1]


def _interval_along(path, lower, upper):
    for layer in path:
        lower, upper = rule(layer).interval(layer, [(lower, upper)])
    return lower, upper


def relax(graph: BoundGraph, within: dict | None = None, splits: dict | None = None, slopes: dict | None = None,
          recompute: bool = True) -> Relaxed:
    """Returns the `Relaxed` bounds and relaxations of every nonlinear layer of `graph` over its box.

    `within` (a `Relaxed.bounds`) intersects each layer's bounds with known ones; `splits` (ReLU-type layer
    index -> signs) clip the split neurons' bounds to z >= 0 (+1) or z <= 0 (-1); `slopes` (layer index ->
    α) go into the ReLU-type relaxations. Without `recompute`, `within`'s bounds are used as they are.
    """
    bounds, relaxations, nodes = {}, {}, {}
    for i in graph.nonlinear:
        layer, source = graph.layers[i], graph.inputs[i][0]
        if not recompute:
            lower, upper = within[i]
        elif source in nodes:
            lower, upper = nodes[source]
        else:
            producer = source - 1
            path = _path_from_input(graph, source)
            if source > 0 and producer in bounds:  # a monotone layer: the image of its input's bounds
                lower, upper = rule(graph.layers[producer]).interval(graph.layers[producer], [bounds[producer]])
            elif path is not None and interval_exact(path):
                lower, upper = _interval_along(path, graph.lower, graph.upper)
            else:
                result = backward(graph, source, None, relaxations)
                size = result.bound.shape[0] // 2
                lower = result.bound[:size].reshape(graph.shapes[source])
                upper = -result.bound[size:].reshape(graph.shapes[source])
            nodes[source] = (lower, upper)
        if within is not None and recompute:
            lower, upper = jnp.maximum(lower, within[i][0]), jnp.minimum(upper, within[i][1])
        if splits is not None and i in splits:
            lower = jnp.where(splits[i] > 0, jnp.maximum(lower, 0.0), lower)
            upper = jnp.where(splits[i] < 0, jnp.minimum(upper, 0.0), upper)
        bounds[i] = (lower, upper)
        alpha = None if slopes is None else slopes.get(i)
        relaxations[i] = rule(layer).relax(layer, lower, jnp.maximum(upper, lower), alpha)
    return Relaxed(bounds, relaxations)


def with_slopes(graph: BoundGraph, relaxed: Relaxed, slopes: dict) -> dict:
    """Returns `relaxed`'s relaxations with the ReLU-type layers' lower slopes replaced by `slopes` (index -> α)."""
    return {**relaxed.relaxations, **{i: rule(graph.layers[i]).relax(graph.layers[i], *relaxed.bounds[i], alpha)
                                      for i, alpha in slopes.items()}}


def relu_layers(graph: BoundGraph) -> list[int]:
    """Returns the indices of the ReLU-type layers (the ones with optimizable slopes and splits)."""
    return [i for i in graph.nonlinear if isinstance(graph.layers[i], RELU_TYPES)]


def crown_slopes(graph: BoundGraph, relaxed: Relaxed, rows: int) -> dict:
    """Returns CROWN's lower slopes (rows, *input shape) of every ReLU-type layer, by index."""
    return {i: jnp.broadcast_to(relaxed.relaxations[i].lower_slope, (rows,) + graph.shapes[graph.inputs[i][0]])
            for i in relu_layers(graph)}


__all__ = ["Backward", "BoundGraph", "Relaxation", "Relaxed", "backward", "crown_slopes", "prepare", "relax",
           "relu_layers", "rows_to_box", "stacked_identity", "with_slopes"]
