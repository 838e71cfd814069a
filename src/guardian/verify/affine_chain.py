"""The network lowered for the optimizing verifiers: dense affine blocks between elementwise activations.

After `prepared_layers` (leading Clips applied to the input box, Normalizations folded) a chain
network is z_0 = W_0 x + b_0, h_k = σ_k(z_k), z_{k+1} = W_{k+1} h_k + b_{k+1}, output z_K: every run
of linear layers is composed into one dense block (its Jacobian; exact, the run is affine) and
every activation acts on a flat vector. α-CROWN, branch-and-bound and the MILP work on this form,
with CROWN's bounds of each z_k (k < K) as the intermediate bounds.

`backward` is the parametric CROWN pass they share: given lower-relaxation slopes for the
ReLU-type neurons (α) and, for branch-and-bound, split signs s_k ∈ {-1, 0, +1} with Lagrange
multipliers β_k >= 0 for the split constraints s_k z_k >= 0 (β-CROWN, Wang et al. 2021), it
returns a lower bound of objective · output over the box that is valid on the subdomain for any
α in [negative slope, 1] and any β >= 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from guardian.nn.network import Activation, Dense, LeakyReLU, ReLU, apply_layers
from guardian.sets import Box
from guardian.verify.crown import _backward, pre_activation_bounds, prepared_layers
from guardian.verify.relaxations import RELAXATIONS

RELU_TYPES = (ReLU, LeakyReLU)


def negative_slope(activation) -> float:
    """Returns the slope of a ReLU-type activation below 0 (0 for ReLU)."""
    return activation.negative_slope if isinstance(activation, LeakyReLU) else 0.0


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class AffineChain:
    """z_0 = W_0 x + b_0, z_{k+1} = W_{k+1} σ_k(z_k) + b_{k+1}; output z_K, over the box [input_lower, input_upper].

    weights[k] (n_k, n_{k-1}) with n_{-1} the input size; biases[k] (n_k,); activations[k] (K of
    them, parameters flattened to (n_k,)); pre_lower[k], pre_upper[k] (n_k,), CROWN's bounds of z_k
    over the box; crown (a Box of the output), CROWN's output bounds.
    """

    weights: tuple
    biases: tuple
    activations: tuple
    pre_lower: tuple
    pre_upper: tuple
    input_lower: jax.Array
    input_upper: jax.Array
    crown: Box

    @property
    def depth(self) -> int:
        """Returns K, the number of activations."""
        return len(self.activations)

    def __call__(self, x: jax.Array) -> jax.Array:
        """Returns the output z_K (m,) for a flat input x (n,) in the box."""
        z = self.weights[0] @ x + self.biases[0]
        for activation, weight, bias in zip(self.activations, self.weights[1:], self.biases[1:]):
            z = weight @ activation(z) + bias
        return z


def _affine_block(layers, in_shape) -> tuple[jax.Array, jax.Array]:
    """Returns (W, b) with W x + b = the linear `layers` applied to x (flattened, shape in_shape)."""
    if len(layers) == 1 and isinstance(layers[0], Dense):
        return layers[0].weight, layers[0].bias
    size = 1
    for s in in_shape:
        size *= s

    def block(x):
        return apply_layers(layers, x.reshape(in_shape)).reshape(-1)

    zero = jnp.zeros((size,), jnp.float32)
    return jax.jacfwd(block)(zero), block(zero)


def lower_network(net, box: Box) -> AffineChain:
    """Returns `net` over the flat input `box` as an AffineChain with CROWN's intermediate and output bounds."""
    layers, shapes, lower, upper = prepared_layers(net, box)
    relaxations, bounds = pre_activation_bounds(layers, shapes, lower, upper)
    out_lower, out_upper = _backward(layers, shapes, relaxations, 0.5 * (upper + lower), 0.5 * (upper - lower))
    cuts = [j for j, layer in enumerate(layers) if isinstance(layer, Activation)]
    starts, ends = [0] + [j + 1 for j in cuts], cuts + [len(layers)]
    weights, biases = zip(*(_affine_block(layers[a:b], shapes[a]) for a, b in zip(starts, ends)))
    activations = tuple(jax.tree_util.tree_map(lambda a, j=j: jnp.broadcast_to(a, shapes[j]).reshape(-1), layers[j])
                        for j in cuts)
    return AffineChain(tuple(weights), tuple(biases), activations,
                       tuple(bounds[j][0].reshape(-1) for j in cuts), tuple(bounds[j][1].reshape(-1) for j in cuts),
                       lower.reshape(-1), upper.reshape(-1),
                       Box.tree_unflatten(None, (out_lower.reshape(-1), out_upper.reshape(-1))))


def relaxation(activation, lower, upper, lower_slope=None):
    """Returns (lower slope, lower intercept, upper slope, upper intercept) of `activation` on [lower, upper] (n,).

    CROWN's relaxation; for ReLU-type activations the lower slope of the unstable neurons
    (lower < 0 < upper) is `lower_slope` (..., n) where given (α, clipped to [negative slope, 1]).
    """
    lower_slope_, lower_intercept, upper_slope, upper_intercept = RELAXATIONS[type(activation)](activation, lower, upper)
    if lower_slope is not None and isinstance(activation, RELU_TYPES):
        unstable = (lower < 0) & (upper > 0)
        alpha = jnp.clip(lower_slope, negative_slope(activation), 1.0)
        lower_slope_ = jnp.where(unstable, alpha, lower_slope_)
    return lower_slope_, lower_intercept, upper_slope, upper_intercept


def initial_slopes(chain: AffineChain, rows: int) -> tuple:
    """Returns CROWN's lower slopes per activation, (rows, n_k), for the ReLU-type ones (None for others)."""
    return tuple(
        jnp.broadcast_to(relaxation(act, lo, hi)[0], (rows,) + lo.shape) if isinstance(act, RELU_TYPES) else None
        for act, lo, hi in zip(chain.activations, chain.pre_lower, chain.pre_upper))


class Backward(NamedTuple):
    """A backward pass's lower bounds (r,), the box point minimizing each final linear bound (r, n), the
    coefficients of each h_k = σ_k(z_k) (r, n_k) and those of the input (r, n)."""

    bound: jax.Array
    minimizer: jax.Array
    coefficients: list
    input_coefficients: jax.Array


def backward(chain: AffineChain, objective, pre_lower, pre_upper, lower_slopes=None, splits=None, betas=None,
             depth: int | None = None) -> Backward:
    """Returns the `Backward` of lower bounds of objective (r, n_out) · z over the chain's input box.

    z is the chain's output, or z_{depth-1} when `depth` blocks are used (intermediate bounds).
    pre_lower/pre_upper are the bounds of z_k used for the relaxations; lower_slopes per activation
    (r, n_k) or None (CROWN's); splits (n_k,) in {-1, 0, +1} with betas (r, n_k) >= 0 add the
    Lagrangian term -β s z_k (valid on the subdomain where s z_k >= 0).
    """
    depth = len(chain.weights) if depth is None else depth
    coeffs, const = objective @ chain.weights[depth - 1], objective @ chain.biases[depth - 1]
    coefficients = [None] * (depth - 1)
    for k in reversed(range(depth - 1)):
        slope = None if lower_slopes is None else lower_slopes[k]
        lower_slope, lower_intercept, upper_slope, upper_intercept = relaxation(
            chain.activations[k], pre_lower[k], pre_upper[k], slope)
        coefficients[k] = coeffs
        positive = coeffs >= 0
        const = const + jnp.sum(coeffs * jnp.where(positive, lower_intercept, upper_intercept), axis=-1)
        coeffs = coeffs * jnp.where(positive, lower_slope, upper_slope)
        if betas is not None:
            coeffs = coeffs - betas[k] * splits[k]
        const = const + coeffs @ chain.biases[k]
        coeffs = coeffs @ chain.weights[k]
    center = 0.5 * (chain.input_upper + chain.input_lower)
    radius = 0.5 * (chain.input_upper - chain.input_lower)
    bound = const + coeffs @ center - jnp.abs(coeffs) @ radius
    return Backward(bound, center - radius * jnp.sign(coeffs), coefficients, coeffs)


def objective_rows(size: int) -> jax.Array:
    """Returns [I; -I] (2 size, size): lower bounds of these rows are the lower bounds and negated upper bounds."""
    eye = jnp.eye(size, dtype=jnp.float32)
    return jnp.concatenate([eye, -eye])


def rows_to_box(bounds: jax.Array, size: int) -> Box:
    """Returns the Box from lower bounds (2 size,) of the `objective_rows` objectives."""
    return Box.tree_unflatten(None, (bounds[:size], -bounds[size:]))
