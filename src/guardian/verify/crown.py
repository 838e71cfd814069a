"""CROWN: backward linear bound propagation, the bounds of every nonlinear layer's input by CROWN too.

For each activation or max pooling, in topological order, the bounds of its input come from a backward
pass from that node to the network input (or from interval arithmetic where that is exact), and the layer
is replaced by its linear relaxation there; the backward pass from the output gives the output bounds
(`graph.relax`, `graph.backward`). This is auto_LiRPA's `compute_bounds(method="CROWN")`, on any
`Network` graph (a chain is the common case).
"""

from __future__ import annotations

from guardian.nn.network import Network
from guardian.sets import Box
from guardian.verify.graph import backward, prepare, relax, rows_to_box


def crown_bounds(net: Network, box: Box) -> Box:
    """Returns the CROWN box of the flattened outputs (m,) over the flattened input box (n,).

    Jit-able; for a batch of boxes use `jax.vmap(crown_bounds, in_axes=(None, 0))`.
    """
    graph = prepare(net, box)
    result = backward(graph, graph.output, None, relax(graph).relaxations)
    return rows_to_box(result.bound)
