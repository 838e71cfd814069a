"""α-CROWN: CROWN with the lower-relaxation slopes of the unstable ReLU-type neurons optimized.

Every lower bound α z <= relu(z) with α ∈ [0, 1] (leaky ReLU: [negative slope, 1]) is sound, so
any α gives a valid bound (Xu et al. 2021). Each of the 2m objectives (every output's minimum and
maximum) gets its own α per neuron, initialized at CROWN's choice and improved by projected Adam
steps (optax) on the bound; the best bound seen per objective is kept and intersected with CROWN's
box, so the result is never looser than CROWN. The intermediate bounds are CROWN's (fixed): only
the output bounds are optimized. Other activations keep CROWN's relaxation.

Any `Network` graph: chains use the lowered dense form (`affine_chain`); other graphs (skip
connections, joins, max pooling) optimize the slopes of graph CROWN's output pass
(`graph_crown._backward`, one slope per bound row and neuron of every ReLU-type layer; max pooling
keeps CROWN's relaxation). Jit-able and vmappable like `crown_bounds`; the number of iterations is static.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import optax

from guardian.sets import Box
from guardian.verify.affine_chain import (RELU_TYPES, AffineChain, Backward, backward, initial_slopes, lower_network,
                                          negative_slope, objective_rows, relaxation, rows_to_box)
from guardian.verify.graph_crown import _backward, graph_relaxations, is_layer_chain
from guardian.verify.relaxations import RELAXATIONS, halves

ITERATIONS, LEARNING_RATE = 20, 0.2
DECAY = 0.1  # the step size falls from learning_rate to DECAY × learning_rate over the iterations


def optimize_slopes(chain: AffineChain, objective, pre_lower, pre_upper, slopes, iterations: int,
                    learning_rate: float, splits=None, betas=None) -> tuple[Backward, tuple, tuple | None]:
    """Returns (the best `Backward` per objective row, its slopes, its betas): projected Adam ascent on the
    `backward` bound (r,) over the slopes (and the betas, kept >= 0, when given).

    The betas are optimized in units of the largest |coefficient| of their layer at the start (the
    scale of a useful multiplier), so that one step size serves objectives of any magnitude.
    """
    start = backward(chain, objective, pre_lower, pre_upper, slopes, splits, betas)
    scales = None if betas is None else tuple(
        jnp.max(jnp.abs(c), axis=-1, keepdims=True) + 1e-6 for c in start.coefficients)

    def bounds(params):
        slopes_, scaled_betas = params
        betas_ = None if betas is None else tuple(b * s for b, s in zip(scaled_betas, scales))
        return backward(chain, objective, pre_lower, pre_upper, slopes_, splits, betas_)

    def loss(params):
        result = bounds(params)
        return -jnp.sum(result.bound), result

    def keep_best(best, candidate, params):
        better = candidate.bound > best[0].bound
        pick = lambda new, old: jnp.where(better.reshape(better.shape + (1,) * (new.ndim - 1)), new, old)
        return jax.tree_util.tree_map(pick, (candidate, params), best)

    def step(_, state):
        params, opt_state, best = state
        grads, candidate = jax.grad(loss, has_aux=True)(params)
        best = keep_best(best, candidate, params)
        updates, opt_state = optimizer.update(grads, opt_state)
        slopes_, betas_ = optax.apply_updates(params, updates)
        slopes_ = tuple(None if s is None else jnp.clip(s, 0.0, 1.0) for s in slopes_)
        betas_ = None if betas_ is None else tuple(jnp.maximum(b, 0.0) for b in betas_)
        return (slopes_, betas_), opt_state, best

    optimizer = optax.adam(optax.exponential_decay(learning_rate, iterations, DECAY))
    params = (slopes, None if betas is None else tuple(b / s for b, s in zip(betas, scales)))
    params, _, best = jax.lax.fori_loop(0, iterations, step, (params, optimizer.init(params), (start, params)))
    result, (slopes, scaled_betas) = keep_best(best, bounds(params), params)
    return result, slopes, None if betas is None else tuple(b * s for b, s in zip(scaled_betas, scales))


def alpha_crown_bounds(net, box: Box, iterations: int = ITERATIONS, learning_rate: float = LEARNING_RATE) -> Box:
    """Returns the α-CROWN box of the flattened outputs (m,) over the flattened input box (n,), within CROWN's box."""
    if not is_layer_chain(net):
        return graph_alpha_crown_bounds(net, box, iterations, learning_rate)
    chain = lower_network(net, box)
    size = chain.crown.lower.shape[0]
    objective = objective_rows(size)
    result, _, _ = optimize_slopes(chain, objective, chain.pre_lower, chain.pre_upper,
                                   initial_slopes(chain, 2 * size), iterations, learning_rate)
    return rows_to_box(result.bound, size).intersect(chain.crown)


def graph_alpha_crown_bounds(net, box: Box, iterations: int = ITERATIONS, learning_rate: float = LEARNING_RATE) -> Box:
    """Returns the α-CROWN box of any graph's flattened outputs (m,): graph CROWN's output pass with the
    lower slopes α (2, m, *node shape) of each ReLU-type layer's unstable neurons optimized by projected
    Adam (the intermediate bounds CROWN's), the best bound per row kept; CROWN's box where nothing improves."""
    center, radius, shapes, relaxed, layer_bounds = graph_relaxations(net, box)
    out = len(net.layers)
    rows = (2, math.prod(shapes[out]))
    relus = [i for i in relaxed if isinstance(net.layers[i], RELU_TYPES)]

    def with_slopes(i, alpha):  # the slopes per row; the intercepts are CROWN's (a ReLU's lower line has none)
        slope_mean, slope_gap, _, _ = halves(relaxation(net.layers[i], *layer_bounds[i], alpha), 0.0)
        return None, (slope_mean, slope_gap) + relaxed[i][1][2:]

    def bounds(alphas):
        alpha_relaxed = {**relaxed, **{i: with_slopes(i, a) for i, a in zip(relus, alphas)}}
        lower, upper = _backward(net, shapes, alpha_relaxed, out, center, radius)
        return lower.reshape(-1), upper.reshape(-1)

    def loss(alphas):
        lower, upper = bounds(alphas)
        return jnp.sum(upper) - jnp.sum(lower), (lower, upper)

    def step(_, state):
        alphas, opt_state, best_lower, best_upper = state
        grads, (lower, upper) = jax.grad(loss, has_aux=True)(alphas)
        updates, opt_state = optimizer.update(grads, opt_state)
        alphas = tuple(jnp.clip(a, negative_slope(net.layers[i]), 1.0)
                       for a, i in zip(optax.apply_updates(alphas, updates), relus))
        return alphas, opt_state, jnp.maximum(best_lower, lower), jnp.minimum(best_upper, upper)

    optimizer = optax.adam(optax.exponential_decay(learning_rate, iterations, DECAY))
    start = tuple(jnp.broadcast_to(RELAXATIONS[type(net.layers[i])](net.layers[i], *layer_bounds[i])[0],
                                   rows + layer_bounds[i][0].shape) for i in relus)  # CROWN's slopes: CROWN's bounds
    crown_lower, crown_upper = bounds(start)
    alphas, _, best_lower, best_upper = jax.lax.fori_loop(0, iterations, step,
                                                          (start, optimizer.init(start), crown_lower, crown_upper))
    lower, upper = bounds(alphas)
    return Box.tree_unflatten(None, (jnp.maximum(best_lower, lower), jnp.minimum(best_upper, upper)))
