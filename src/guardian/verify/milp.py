"""Exact output bounds of a piecewise-linear network over an input box by mixed-integer linear programs.

An offline reference and test oracle, never on the per-step path. The network's graph (`graph.prepare`:
leading Clips applied to the box, Normalizations folded) is encoded node by node, each layer by its
rule (`operators.rule(layer).encode`): one column per entry of every node (the input's bounded by the
box), linear layers as equalities with their Jacobians, ReLU-type layers by the exact big-M encoding
with one binary per unstable neuron, max pooling by the standard encoding of max with one binary per
input that can be a window's maximum. The big-M bounds are CROWN's bounds of each nonlinear layer's
input padded outward (by the bound on their float32 rounding and PAD); each such layer's output is also
bounded by [f(l), f(u)]. Output j's minimum and maximum are two MILPs solved by HiGHS
(`scipy.optimize.milp`), 2 m in all, and each optimal solution gives an input that attains its value.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import Bounds, LinearConstraint, milp
from scipy.sparse import coo_array

from guardian.nn.network import MaxPool2d, Network
from guardian.sets import Box
from guardian.verify.graph import BoundGraph, backward, prepare, relax, rows_to_box
from guardian.verify.operators import RELU_TYPES, rule
from guardian.verify.rounding import node_rounding_errors

PAD = 1e-6  # relative outward padding of every bound: PAD * (1 + |bound|)


def _padded(lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Returns (lower, upper) moved outward by PAD * (1 + |bound|)."""
    return lower - PAD * (1.0 + np.abs(lower)), upper + PAD * (1.0 + np.abs(upper))


def _float64(array) -> np.ndarray:
    """Returns `array` as a float64 numpy array."""
    return np.asarray(array, dtype=np.float64)


@jax.jit
def _crown_inputs(graph: BoundGraph, net: Network, box: Box) -> tuple[dict, Box, dict]:
    """Returns, for `graph` (`prepare(net, box)`) over the flattened input `box` (n,), CROWN's bounds (lower, upper)
    of each nonlinear layer's input by layer index, CROWN's box of the flattened outputs (m,), and per nonlinear
    layer `rounding_error`'s bound (F + V) at its input node (flat): how far CROWN's float32 intermediate bounds
    can miss the values they bound. One program per network structure (the weights are arguments)."""
    relaxed = relax(graph)
    crown = rows_to_box(backward(graph, graph.output, None, relaxed.relaxations).bound)
    errors = node_rounding_errors(net, box)
    rounding = {i: sum(errors[graph.origin[graph.inputs[i][0]]]).reshape(-1) for i in graph.nonlinear}
    return relaxed.bounds, crown, rounding


class Program(NamedTuple):
    """A MILP over the graph: the constraint, the variable bounds, integrality, and each node's first column."""

    constraint: LinearConstraint
    bounds: Bounds
    integrality: np.ndarray
    starts: np.ndarray


def _program(graph: BoundGraph, bounds: dict, rounding: dict) -> Program:
    """Returns the MILP of `graph` over its box, with the bounds (lower, upper) of each nonlinear layer's input
    (by layer index) moved outward by `rounding` (flat, per layer) and PAD.

    Columns: every node's entries (node k from starts[k]), then the binaries of the layers in order.
    """
    sizes = [math.prod(shape) for shape in graph.shapes]
    starts = np.cumsum([0] + sizes)
    var_lower, var_upper = np.full(starts[-1], -np.inf), np.full(starts[-1], np.inf)
    var_lower[:sizes[0]], var_upper[:sizes[0]] = _float64(graph.lower).ravel(), _float64(graph.upper).ravel()
    parts, num_rows, num_binaries = [], 0, 0
    for i, (layer, sources) in enumerate(zip(graph.layers, graph.inputs)):
        in_columns, in_shapes = [starts[j] for j in sources], [graph.shapes[j] for j in sources]
        extra = {}
        if i in bounds:
            lower, upper = _padded(_float64(bounds[i][0]).ravel() - rounding[i], _float64(bounds[i][1]).ravel() + rounding[i])
            source = slice(starts[sources[0]], starts[sources[0] + 1])
            var_lower[source], var_upper[source] = np.maximum(var_lower[source], lower), np.minimum(var_upper[source], upper)
            low_image, high_image = (_float64(layer(jnp.asarray(v, jnp.float32).reshape(in_shapes[0]))).ravel()
                                     for v in (lower, upper))
            out = slice(starts[i + 1], starts[i + 2])
            var_lower[out], var_upper[out] = _padded(low_image, high_image)
            extra = {"lower": lower, "upper": upper, "first_binary": starts[-1] + num_binaries}
        rows = rule(layer).encode(layer, starts[i + 1], in_columns, in_shapes, **extra)
        parts.append(rows._replace(rows=rows.rows + num_rows))
        num_rows += rows.row_lower.size
        num_binaries += rows.binaries
    matrix = coo_array((np.concatenate([p.values for p in parts]),
                        (np.concatenate([p.rows for p in parts]), np.concatenate([p.cols for p in parts]))),
                       shape=(num_rows, starts[-1] + num_binaries)).tocsr()
    constraint = LinearConstraint(matrix, np.concatenate([p.row_lower for p in parts]),
                                  np.concatenate([p.row_upper for p in parts]))
    integrality = np.concatenate([np.zeros(starts[-1]), np.ones(num_binaries)])
    variable_bounds = Bounds(np.concatenate([var_lower, np.zeros(num_binaries)]),
                             np.concatenate([var_upper, np.ones(num_binaries)]))
    return Program(constraint, variable_bounds, integrality, starts)


def _minimum(objective, program: Program, fallback: float, options: dict) -> tuple[float, np.ndarray | None]:
    """Returns (a lower bound of min objective (m,) · output over the program, the input (n,) of the solution HiGHS
    found, None if none): what HiGHS proves at optimality, the larger of that and `fallback` (CROWN's bound) at a
    time or iteration limit, else `fallback`.

    HiGHS proves its dual bound at optimality and at a limit alike (the least bound of its open
    nodes; none before it has one), and the optimum where the solved problem has no integer
    variable (it then reports no dual bound); any other status proves nothing. An infeasible or
    unbounded program raises RuntimeError: the box is not empty and every variable is bounded, so
    that is an error in the encoding.
    """
    constraint, bounds, integrality, starts = program
    c = np.zeros(integrality.size)
    c[starts[-2]:starts[-1]] = objective
    result = milp(c, integrality=integrality, bounds=bounds, constraints=constraint, options=options)
    if result.status in (2, 3):
        raise RuntimeError(f"milp: the encoding is {'infeasible' if result.status == 2 else 'unbounded'}: "
                           f"{result.message}")
    proven = -np.inf
    if result.status in (0, 1) and result.mip_dual_bound is not None and np.isfinite(result.mip_dual_bound):
        proven = float(result.mip_dual_bound)
    elif result.status == 0 and not integrality.any():
        proven = float(result.fun)
    found = None if result.x is None else result.x[:starts[1]]
    if result.status == 0 and np.isfinite(proven):
        return proven, found
    return max(proven, fallback), found


class MilpRange(NamedTuple):
    """The exact range `box` (m,) and, per output, the inputs (m, n) at which HiGHS found its minimum and maximum
    (NaN where it found none)."""

    box: Box
    argmin: np.ndarray
    argmax: np.ndarray


def milp_range(net: Network, box: Box, time_limit: float | None = None, mip_rel_gap: float = 1e-9) -> MilpRange:
    """Returns the `MilpRange` of each flattened output of `net` over the flattened input `box` (n,).

    Exact up to solver tolerance: the MILPs are solved in float64 on the float32 weights (the
    network itself runs in float32); each bound is HiGHS's dual bound, which at optimality lies
    within HiGHS's absolute gap (1e-6, its default; scipy does not expose it) or `mip_rel_gap`
    of the optimum, and is then padded outward by PAD * (1 + |bound|). The big-M bounds are CROWN's
    float32 intermediate bounds moved outward by `rounding.node_rounding_errors` (F + V) and PAD.
    `time_limit` (seconds) applies to each of the 2 m MILPs; one stopped by it gives the tighter of
    HiGHS's dual bound and CROWN's (each sound), CROWN's where HiGHS has none; so does any other
    status but optimality. An infeasible encoding raises RuntimeError. ValueError for layers with
    no exact encoding (Sigmoid, Tanh, a Clip after the leading ones).
    """
    graph = prepare(net, box)
    for i in graph.nonlinear:
        if not isinstance(graph.layers[i], RELU_TYPES + (MaxPool2d,)):
            raise ValueError(f"milp: exact bounds need piecewise-linear layers (ReLU-type activations and max pooling), "
                             f"got {type(graph.layers[i]).__name__}")
    bounds, crown, rounding = _crown_inputs(graph, net, box)
    program = _program(graph, bounds, {i: _float64(r) for i, r in rounding.items()})
    options = {"mip_rel_gap": mip_rel_gap} | ({} if time_limit is None else {"time_limit": time_limit})
    size, n = crown.lower.shape[0], net.input_size
    lows, highs, argmin, argmax = np.zeros(size), np.zeros(size), np.full((size, n), np.nan), np.full((size, n), np.nan)
    for j, (low, high) in enumerate(zip(_float64(crown.lower), _float64(crown.upper))):
        objective = np.eye(size)[j]
        lows[j], found_min = _minimum(objective, program, low, options)
        neg_high, found_max = _minimum(-objective, program, -high, options)
        highs[j] = -neg_high
        for target, found in ((argmin, found_min), (argmax, found_max)):
            if found is not None:
                target[j] = found
    lower, upper = _padded(lows, highs)
    return MilpRange(Box(jnp.asarray(lower, jnp.float32), jnp.asarray(upper, jnp.float32)), argmin, argmax)


def milp_bounds(net: Network, box: Box, time_limit: float | None = None, mip_rel_gap: float = 1e-9) -> Box:
    """Returns the Box (m,) of the exact min and max of each flattened output over the flattened input `box` (n,)
    (`milp_range`'s box)."""
    return milp_range(net, box, time_limit, mip_rel_gap).box
