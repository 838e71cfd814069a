"""The floating-point padding of every verification method's box: `rounding_error(net, box)`.

The methods bound the network in real arithmetic and compute those bounds in float32. Two
roundings separate their box from what the network outputs: the float32 forward pass `net(x)`
differs from the real one, and the method's own float32 arithmetic moves its bounds. Where large
terms cancel (offsets of 1000 that sum to 0, tiny and ε = 0 boxes) either can be far larger than
|bound|, so `output_bounds` pads each method's box by a bound on both, scaled by the magnitudes of
the terms each layer sums: pad = F + V at the output node.

F, the forward error, is carried through the network with interval arithmetic (the bounds
[l, h] of every node, computed as `ibp` does, in float32). Per node it satisfies: for every x in
the box, the real value v and the float32 value v̂ differ by at most F, and v lies in
[l - F, h + F] (so v̂ lies in [l - 2F, h + 2F] and both have magnitude at most
M = max(|l|, |h|) + 2F). With u = 2^-24 and γ_n = n u / (1 - n u):
- a linear layer with r terms per output (`_fans`: the weights per output and the bias) gives
  F' = |W| F + γ_{r+3} (|W| M + |b|): the dot product rounds by at most γ_r of the sum of its
  terms' magnitudes, in any order and with or without fused multiply-adds (Higham, Accuracy and
  Stability of Numerical Algorithms, §3.1), and interval arithmetic's centre, radius and
  difference add three roundings of the same terms (Lemma 3.3, (1 + γ_j)(1 + γ_k) <= 1 + γ_{j+k});
  reshapes, transposes, padding and concatenation have r = 0;
- an activation f (monotone, its slope at most s on [l - 2F, h + 2F]) gives F' = s F + ε_f M'
  with M' = max(|f(l - 2F)|, |f(h + 2F)|): s is 0 for a ReLU below 0 and a Clip saturated on
  that interval (both values are then the same constant), the negative slope for a LeakyReLU
  below 0, 1/4 for the sigmoid and 1 otherwise; ε_f, the evaluation error, is 0 for ReLU and
  Clip, u for LeakyReLU's product and ELEMENTARY_ERROR for sigmoid, tanh, softplus and ELU
  (XLA's float32 versions err by at most 5 u against float64 on 2.4 · 10^6 points in [-100, 100],
  `tests/test_verify_rounding.py`);
- max pooling is exact: F' = the window maximum of F.
Every node adds UNDERFLOW = 2^-100 (a flushed or subnormal result errs by < 2^-126). This part is
a proof under XLA's float32 semantics on a CPU (dot products and convolutions evaluated as sums of
float32 products). On a GPU, TF32 matrix products (u = 2^-11) or FFT and Winograd convolutions
break its premise; set `jax_default_matmul_precision` to "highest" there.

V, the method's own rounding, is the same recursion with the dot-product lengths of a method's
passes: per linear layer the longer of its map's and its transpose's plus 3 (a backward pass
multiplies coefficients by W over the layer's outputs, a forward pass over its inputs), at the
input the box's size plus 2 (the final contraction with its centre and radius), and per relaxed
neuron of an activation or max pooling (`_relaxed`: a ReLU-type neuron of one sign is exact)
γ_{k+8} of its intercept's size, k the number of relaxed neurons of the layer (the contraction of
the coefficients with the intercepts; the slopes' and intercepts' own roundings). The argument,
for a backward pass (CROWN, α-CROWN, β-CROWN in "bab"): the bound rests on Λ z' = Λ W h + Λ b,
and the computed fl(Λ W) in place of Λ W changes it by at most γ |Λ| |W| |h|, rounding times
the node's actual magnitude M, which the layers above carry like F while the method's
coefficients stay within the products of |W| and slopes in [0, 1] that are 0 on the neurons
interval arithmetic proves inactive; an error in an intermediate bound moves a relaxation by at
most that error, which V carries too. This part is argued, not proved: β multipliers and
forward-mode forms ("forward", whose coefficients multiply the input rather than the node) carry
other coefficients, and an intermediate CROWN bound looser than the interval one can keep a
slope that the mask sets to 0. `tests/test_verify_rounding.py` checks every method on networks
built for cancellation.

The recursion runs in float32 too. It sums non-negative terms, so each computed value is at
least 1 - γ_R times the exact one, R the roundings on its longest path (per linear layer its
terms plus 6, per other layer 6); every γ is scaled by KAPPA = 1.01, which covers that while
1 + 2 γ_R + 8 u <= KAPPA (about R <= 80,000; beyond, the padding is inf), and
`pad_for_rounding` moves each padded bound one more float32 step outward. Jit-able and
vmap-able; the cost is interval arithmetic plus one product with |W| of three stacked vectors per
linear layer.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from guardian.nn.network import (Activation, Clip, Concat, Conv2d, Dense, Flatten, LeakyReLU, LinearLayer, MatMul,
                                 MaxPool2d, Network, Normalization, Pad, ReLU, Reshape, Sigmoid, Transpose)
from guardian.nn.operators import AveragePool2d, GlobalAveragePool
from guardian.sets import Box
from guardian.verify.ibp import input_bounds, interval_rule

UNIT_ROUNDOFF = 2.0 ** -24  # u: float32 round-to-nearest
ELEMENTARY_ERROR = 16 * UNIT_ROUNDOFF  # sigmoid, tanh, softplus, ELU: at most 5 u measured
UNDERFLOW = 2.0 ** -100  # added at every node: covers flushed and subnormal results
KAPPA = 1.01  # scales every γ: covers the recursion's own float32 rounding while 1 + 2 γ_R + 8 u <= KAPPA
_EXACT_LAYERS = (Flatten, Reshape, Transpose, Pad, Concat)
_RELAXATION_ROUNDINGS = 8  # slopes, intercepts and their mean/half-gap form, per activation or max pooling


def gamma(n: int) -> float:
    """Returns γ_n = n u / (1 - n u), the relative error bound of n float32 roundings (inf once n u >= 1/2)."""
    if 2 * n * UNIT_ROUNDOFF >= 1.0:
        return math.inf
    return n * UNIT_ROUNDOFF / (1.0 - n * UNIT_ROUNDOFF)


def _fans(layer: LinearLayer, in_shapes, out_shape) -> tuple[int, int]:
    """Returns (terms per output, outputs per input) of a linear layer: the lengths of the dot products of its
    map (the bias counted) and of its transpose; (0, 0) for the exact ones (reshapes, padding, concatenation)."""
    if isinstance(layer, _EXACT_LAYERS):
        return 0, 0
    if isinstance(layer, Dense):
        out_features, in_features = layer.weight.shape
        return in_features + 1, out_features + 1
    if isinstance(layer, Conv2d):
        out_channels, in_channels, kh, kw = layer.weight.shape
        return in_channels * kh * kw + 1, out_channels * kh * kw + 1
    if isinstance(layer, MatMul):
        rows, cols = layer.weight.shape
        return (cols, rows) if layer.weight_first else (rows, cols)
    if isinstance(layer, Normalization):
        return 2, 2
    if isinstance(layer, AveragePool2d):
        return math.prod(layer.kernel) + 1, math.prod(layer.kernel) + 1
    if isinstance(layer, GlobalAveragePool):
        return math.prod(in_shapes[0][1:]) + 1, 2
    # any other affine map: at most every input entry per output, every output entry per input
    return sum(math.prod(shape) for shape in in_shapes) + 1, math.prod(out_shape) + 1


def _activation_error(layer) -> float:
    """Returns ε_f, the relative float32 evaluation error of an activation."""
    if isinstance(layer, (ReLU, Clip)):
        return 0.0
    if isinstance(layer, LeakyReLU):
        return UNIT_ROUNDOFF
    return ELEMENTARY_ERROR


def _slope_bound(layer, lower, upper):
    """Returns s: a bound on the activation's slope over [lower, upper], elementwise (0 where it is constant there)."""
    if isinstance(layer, ReLU):
        return jnp.where(upper <= 0, 0.0, 1.0)
    if isinstance(layer, LeakyReLU):
        return jnp.where(upper <= 0, layer.negative_slope, 1.0)
    if isinstance(layer, Clip):
        return jnp.where((upper <= layer.lower) | (lower >= layer.upper), 0.0, 1.0)
    if isinstance(layer, Sigmoid):
        return jnp.full_like(lower, 0.25)
    return jnp.ones_like(lower)


def _relaxed(layer, lower, upper):
    """Returns where a method relaxes the layer on inputs in [lower, upper]: everywhere but the ReLU-type neurons
    of one sign there, whose relaxation is exact (slope 1 or the negative slope, intercept 0)."""
    if isinstance(layer, (ReLU, LeakyReLU)):
        return (lower < 0) & (upper > 0)
    return jnp.ones(jnp.shape(lower), bool)


def _linear_step(layer, inputs, bounds):
    """Returns (F, V, roundings) of a linear layer's output from its inputs [((l, h), F, V), ...] and output bounds."""
    fan_in, fan_out = _fans(layer, [f.shape for _, f, _ in inputs], bounds[0].shape)
    stacked = [jnp.stack([f, v, jnp.maximum(jnp.abs(lo), jnp.abs(hi)) + 2 * f]) for (lo, hi), f, v in inputs]
    carried_f, carried_v, local = jax.vmap(layer.abs_linear)(*stacked)  # one product with |W| for all three
    local = local + jnp.abs(layer.offset())
    forward = carried_f + KAPPA * gamma(fan_in + 3) * local + UNDERFLOW
    verifier = carried_v + KAPPA * gamma(max(fan_in, fan_out) + 3) * local + UNDERFLOW
    return forward, verifier, fan_in + 6


def _elementwise_step(layer, node):
    """Returns (F, V, roundings) of an activation's or max pooling's output from its input node ((l, h), F, V)."""
    (lo, hi), f, v = node
    reach_lo, reach_hi = lo - 2 * f, hi + 2 * f  # holds the real and the float32 input
    pre = jnp.maximum(jnp.abs(reach_lo), jnp.abs(reach_hi))
    if isinstance(layer, MaxPool2d):
        slope, f, v, pre, out, error = 1.0, layer(f), layer(v), layer(pre), 0.0, 0.0
        relaxed = jnp.ones(pre.shape, bool)
    else:
        slope, error = _slope_bound(layer, reach_lo, reach_hi), _activation_error(layer)
        out = jnp.maximum(jnp.abs(layer(reach_lo)), jnp.abs(layer(reach_hi)))
        relaxed = _relaxed(layer, reach_lo, reach_hi)
    terms = jnp.sum(relaxed) + _RELAXATION_ROUNDINGS  # the intercepts' contraction has a term per relaxed entry
    relaxing = KAPPA * terms * UNIT_ROUNDOFF / (1.0 - terms * UNIT_ROUNDOFF)
    intercept = pre if isinstance(layer, (ReLU, LeakyReLU)) else pre + out  # a ReLU's intercept is <= min(u, -l)
    forward = slope * f + KAPPA * error * out + UNDERFLOW
    verifier = slope * v + jnp.where(relaxed, relaxing * intercept, 0.0) + UNDERFLOW
    return forward, verifier, 6


def node_rounding_errors(net: Network, box: Box) -> list:
    """Returns, for every node of `net` (input first, each of the node's shape), the pair (F, V) over the flattened
    `box` (n,): the bound on the float32 forward error of the node's value and the one on a method's rounding of
    its bounds (see the module docstring); inf where the network is too large for KAPPA."""
    lower, upper = input_bounds(net, box)
    magnitude = jnp.maximum(jnp.abs(lower), jnp.abs(upper))
    nodes = [((lower, upper), jnp.zeros_like(lower), KAPPA * gamma(magnitude.size + 2) * magnitude)]
    roundings = 0
    for layer, sources in zip(net.layers, net.inputs):
        inputs = [nodes[j] for j in sources]
        bounds = interval_rule(layer, [interval for interval, _, _ in inputs])
        if isinstance(layer, LinearLayer):
            forward, verifier, steps = _linear_step(layer, inputs, bounds)
        elif isinstance(layer, (Activation, MaxPool2d)):
            forward, verifier, steps = _elementwise_step(layer, inputs[0])
        else:
            raise ValueError(f"rounding_error: no rule for {type(layer).__name__}")
        nodes.append((bounds, forward, verifier))
        roundings += steps
    if 1.0 + 2.0 * gamma(roundings) + 8 * UNIT_ROUNDOFF > KAPPA:
        return [(jnp.full_like(f, jnp.inf), jnp.full_like(v, jnp.inf)) for _, f, v in nodes]
    return [(f, v) for _, f, v in nodes]


def rounding_error(net: Network, box: Box) -> jax.Array:
    """Returns the padding (m,) that makes any method's box of the flattened outputs over the flattened `box` (n,)
    hold the float32 output `net(x)` of every float32 x in the box (and the output in real arithmetic): F + V."""
    forward, verifier = node_rounding_errors(net, box)[-1]
    return (forward + verifier).reshape(-1)


def step_outward(x: jax.Array, direction: float) -> jax.Array:
    """Returns x moved one float32 step toward `direction` (±inf), with the identity's gradient (nextafter has none,
    and attacks differentiate through the bounds)."""
    value = jax.lax.stop_gradient(x)
    return x + jnp.where(jnp.isfinite(value), jnp.nextafter(value, direction) - value, 0.0)


def pad_for_rounding(net: Network, box: Box, bounds: Box) -> Box:
    """Returns `bounds` (m,), a method's box of `net`'s flattened outputs over `box`, widened by `rounding_error`
    and then by one float32 step on each side (so that the float32 difference cannot round inward)."""
    pad = rounding_error(net, box)
    lower = step_outward(bounds.lower - pad, -jnp.inf)
    upper = step_outward(bounds.upper + pad, jnp.inf)
    return Box.tree_unflatten(None, (lower, upper))
