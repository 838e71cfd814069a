"""Exact output bounds of a ReLU-type network over an input box by mixed-integer linear programs.

An offline reference and test oracle, never on the per-step path. The network is lowered to its
`AffineChain` (leading Clips applied to the box, Normalizations folded) and encoded with the
variables x (the input box), h_k = σ_k(z_k) for every block k < K, with z_k = W_k h_{k-1} + b_k
substituted (h_{-1} = x), and one binary δ per unstable neuron, l < 0 < u for CROWN's bounds [l, u]
of its z padded outward (by the bound on their float32 rounding and PAD). With a the negative
slope (0 for ReLU), h = max(z, a z) is exactly:
- stable, l >= 0: h = z; stable, u <= 0: h = a z;
- unstable: h >= z, h >= a z, h <= z - (1 - a) l (1 - δ), h <= a z + (1 - a) u δ.
  For a < 1, δ = 1 leaves h = z and forces z >= 0 (from h >= a z); δ = 0 leaves h = a z and
  forces z <= 0 (from h >= z); the remaining row, (1 - a)(u - z) >= 0 or (1 - a)(z - l) >= 0,
  holds on [l, u], so every point of the graph over [l, u] is feasible with δ = [z >= 0].
Each h_k is also bounded by [σ(l), σ(u)]. Output j's minimum and maximum are two MILPs in h_{K-1}
solved by HiGHS (`scipy.optimize.milp`), 2 m in all.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from scipy.optimize import Bounds, LinearConstraint, milp
from scipy.sparse import coo_array

from guardian.nn.network import Activation, Clip, Network
from guardian.sets import Box
from guardian.verify.affine_chain import RELU_TYPES, AffineChain, lower_network, negative_slope
from guardian.verify.rounding import node_rounding_errors

PAD = 1e-6  # relative outward padding of every bound: PAD * (1 + |bound|)


def _padded(lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Returns (lower, upper) moved outward by PAD * (1 + |bound|)."""
    return lower - PAD * (1.0 + np.abs(lower)), upper + PAD * (1.0 + np.abs(upper))


def _float64(array) -> np.ndarray:
    """Returns `array` as a float64 numpy array."""
    return np.asarray(array, dtype=np.float64)


def _block_rows(weight, bias, lower, upper, unstable, slope, columns):
    """Returns ((rows, cols, values), row_lower, row_upper): the constraints of one block, h = σ(W h_prev + b).

    Each row is h_i - s W_i h_prev + m δ_i in [row_lower, row_upper] for the neuron i of that row:
    one row per stable neuron (s = 1 or a, an equality), four per `unstable` one (see the module
    docstring), whose δ are numbered in order. `columns` = (first column of h, of h_prev, of this
    block's δ); rows count from 0.
    """
    h_start, prev_start, delta_start = columns
    open_, stable = np.flatnonzero(unstable), np.flatnonzero(~unstable)
    stable_slope = np.where(lower[stable] >= 0, 1.0, slope)
    ones, inf, gap = np.ones(open_.size), np.full(open_.size, np.inf), 1.0 - slope
    neuron = np.concatenate([stable, open_, open_, open_, open_])
    scale = np.concatenate([stable_slope, ones, slope * ones, ones, slope * ones])
    row_lower = np.concatenate([stable_slope * bias[stable], bias[open_], slope * bias[open_], -inf, -inf])
    row_upper = np.concatenate([stable_slope * bias[stable], inf, inf, bias[open_] - gap * lower[open_],
                                slope * bias[open_]])
    row, n_prev = np.arange(neuron.size), weight.shape[1]
    big_m_rows = stable.size + 2 * open_.size + np.arange(2 * open_.size)
    rows = np.concatenate([row, np.repeat(row, n_prev), big_m_rows])
    cols = np.concatenate([h_start + neuron, np.tile(prev_start + np.arange(n_prev), neuron.size),
                           delta_start + np.tile(np.arange(open_.size), 2)])
    values = np.concatenate([np.ones(neuron.size), (-scale[:, None] * weight[neuron]).ravel(),
                             -gap * lower[open_], -gap * upper[open_]])
    return (rows, cols, values), row_lower, row_upper


def _pre_activation_rounding(net: Network, box: Box) -> list:
    """Returns, per activation of the lowered chain, `rounding_error`'s bound (F + V) at its input node (n_k,) in
    float64: how far CROWN's float32 intermediate bounds can miss the values they bound."""
    errors = node_rounding_errors(net, box)
    leading = next((i for i, layer in enumerate(net.layers) if not isinstance(layer, Clip)), len(net.layers))
    nodes = [i for i, layer in enumerate(net.layers) if isinstance(layer, Activation) and i >= leading]
    return [_float64(errors[i][0] + errors[i][1]).reshape(-1) for i in nodes]


def _program(chain: AffineChain, rounding: list):
    """Returns (constraint, bounds, integrality, first column of h_{K-1}): the MILP of the chain's graph over its box,
    each intermediate bound of the chain moved outward by `rounding` (per activation, (n_k,)).

    Columns: x, h_0, ..., h_{K-1} (starts[k + 1] is h_k's first; h_{K-1} is x when K = 0), then the
    δ of every block in order.
    """
    sizes = [chain.input_lower.shape[0]] + [weight.shape[0] for weight in chain.weights[:-1]]
    starts = np.cumsum([0] + sizes)
    var_lower, var_upper = [_float64(chain.input_lower)], [_float64(chain.input_upper)]
    entries = [(np.zeros(0, int), np.zeros(0, int), np.zeros(0))]
    row_lower, row_upper, num_rows, num_deltas = [np.zeros(0)], [np.zeros(0)], 0, 0
    for k, activation in enumerate(chain.activations):
        lower, upper = _padded(_float64(chain.pre_lower[k]) - rounding[k], _float64(chain.pre_upper[k]) + rounding[k])
        slope, unstable = negative_slope(activation), (lower < 0) & (upper > 0)
        (rows, cols, values), block_lower, block_upper = _block_rows(
            _float64(chain.weights[k]), _float64(chain.biases[k]), lower, upper, unstable, slope,
            (starts[k + 1], starts[k], starts[-1] + num_deltas))
        entries.append((rows + num_rows, cols, values))
        num_rows += block_lower.size
        row_lower.append(block_lower)
        row_upper.append(block_upper)
        num_deltas += int(unstable.sum())
        var_lower.append(np.maximum(lower, slope * lower))
        var_upper.append(np.maximum(upper, slope * upper))
    rows, cols, values = (np.concatenate(parts) for parts in zip(*entries))
    matrix = coo_array((values, (rows, cols)), shape=(num_rows, starts[-1] + num_deltas)).tocsr()
    bounds = Bounds(np.concatenate(var_lower + [np.zeros(num_deltas)]),
                    np.concatenate(var_upper + [np.ones(num_deltas)]))
    integrality = np.concatenate([np.zeros(starts[-1]), np.ones(num_deltas)])
    constraint = LinearConstraint(matrix, np.concatenate(row_lower), np.concatenate(row_upper))
    return constraint, bounds, integrality, starts[-2]


def _minimum(objective, program, fallback: float, options: dict) -> float:
    """Returns a lower bound of min objective (n_{K-1},) · h_{K-1} over the program: what HiGHS proves at
    optimality, the larger of that and `fallback` (CROWN's bound) at a time or iteration limit, else `fallback`.

    HiGHS proves its dual bound at optimality and at a limit alike (the least bound of its open
    nodes; none before it has one), and the optimum where the solved problem has no integer
    variable (it then reports no dual bound); any other status proves nothing. An infeasible or
    unbounded program raises RuntimeError: the box is not empty and every variable is bounded, so
    that is an error in the encoding.
    """
    constraint, bounds, integrality, start = program
    c = np.zeros(integrality.size)
    c[start:start + objective.size] = objective
    result = milp(c, integrality=integrality, bounds=bounds, constraints=constraint, options=options)
    if result.status in (2, 3):
        raise RuntimeError(f"milp: the encoding is {'infeasible' if result.status == 2 else 'unbounded'}: "
                           f"{result.message}")
    proven = -np.inf
    if result.status in (0, 1) and result.mip_dual_bound is not None and np.isfinite(result.mip_dual_bound):
        proven = float(result.mip_dual_bound)
    elif result.status == 0 and not integrality.any():
        proven = float(result.fun)
    if result.status == 0 and np.isfinite(proven):
        return proven
    return max(proven, fallback)


def milp_bounds(net: Network, box: Box, time_limit: float | None = None, mip_rel_gap: float = 1e-9) -> Box:
    """Returns the Box (m,) of the exact min and max of each flattened output over the flattened input `box` (n,).

    Exact up to solver tolerance: the MILPs are solved in float64 on the float32 weights (the
    network itself runs in float32); each bound is HiGHS's dual bound, which at optimality lies
    within HiGHS's absolute gap (1e-6, its default; scipy does not expose it) or `mip_rel_gap`
    of the optimum, and is then padded outward by PAD * (1 + |bound|). The big-M bounds are CROWN's
    float32 intermediate bounds moved outward by `rounding.node_rounding_errors` (F + V) and PAD.
    `time_limit` (seconds) applies to each of the 2 m MILPs; one stopped by it gives the tighter of
    HiGHS's dual bound and CROWN's (each sound), CROWN's where HiGHS has none; so does any other
    status but optimality. An infeasible encoding raises RuntimeError.
    ValueError for activations other than ReLU and LeakyReLU (Sigmoid, Tanh, a Clip after the
    leading ones).
    """
    chain = lower_network(net, box)
    for activation in chain.activations:
        if not isinstance(activation, RELU_TYPES):
            raise ValueError(f"milp: exact bounds need piecewise-linear ReLU-type activations, "
                             f"got {type(activation).__name__}")
    program = _program(chain, _pre_activation_rounding(net, box))
    options = {"mip_rel_gap": mip_rel_gap} | ({} if time_limit is None else {"time_limit": time_limit})
    weight, bias = _float64(chain.weights[-1]), _float64(chain.biases[-1])
    crown_lower, crown_upper = _float64(chain.crown.lower), _float64(chain.crown.upper)
    lower = np.array([_minimum(w, program, lo - b, options) + b for w, b, lo in zip(weight, bias, crown_lower)])
    upper = np.array([b - _minimum(-w, program, b - hi, options) for w, b, hi in zip(weight, bias, crown_upper)])
    lower, upper = _padded(lower, upper)
    return Box(jnp.asarray(lower, jnp.float32), jnp.asarray(upper, jnp.float32))
