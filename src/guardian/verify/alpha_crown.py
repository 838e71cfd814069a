"""α-CROWN: CROWN with the lower-relaxation slopes of the unstable ReLU-type neurons optimized.

Every lower bound α z <= relu(z) with α ∈ [0, 1] (leaky ReLU: [negative slope, 1]) is sound, so
any α gives a valid bound (Xu et al. 2021). Each of the 2m objectives (every output's minimum and
maximum) gets its own α per neuron, initialized at CROWN's choice and improved by projected Adam
steps (optax) on the bound of the one backward pass (`graph.backward`); the best bound seen per
objective is kept and intersected with CROWN's box, so the result is never looser than CROWN. The
intermediate bounds are CROWN's (fixed): only the output bounds are optimized. Other activations and
max pooling keep CROWN's relaxation. Any `Network` graph; jit-able and vmappable like `crown_bounds`;
the number of iterations is static.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from guardian.sets import Box
from guardian.verify.graph import (Backward, BoundGraph, Relaxed, backward, crown_slopes, prepare, relax, rows_to_box,
                                   with_slopes)

ITERATIONS, LEARNING_RATE = 20, 0.2
DECAY = 0.1  # the step size falls from learning_rate to DECAY × learning_rate over the iterations


def optimize_slopes(graph: BoundGraph, relaxed: Relaxed, objective, slopes: dict, iterations: int,
                    learning_rate: float, splits: dict | None = None,
                    betas: dict | None = None) -> tuple[Backward, dict, dict | None]:
    """Returns (the best `Backward` per objective row, its slopes, its betas): projected Adam ascent on the
    `backward` bound (r,) of the output over the slopes (layer index -> α (r, *shape)) and, when given, the
    betas (kept >= 0) of the split neurons.

    The betas are optimized in units of the largest |coefficient| of their layer at the start (the
    scale of a useful multiplier), so that one step size serves objectives of any magnitude.
    """
    def bounds(slopes_, betas_):
        return backward(graph, graph.output, objective, with_slopes(graph, relaxed, slopes_), splits, betas_)

    scales = None
    if betas is not None:
        start = bounds(slopes, betas)
        scales = {i: jnp.max(jnp.abs(start.coefficients[i]).reshape(start.bound.shape[0], -1), axis=-1).reshape(
            (-1,) + (1,) * (b.ndim - 1)) + 1e-6 for i, b in betas.items()}

    def unscaled(params):
        slopes_, scaled_betas = params
        return slopes_, None if betas is None else {i: b * scales[i] for i, b in scaled_betas.items()}

    def loss(params):
        result = bounds(*unscaled(params))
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
        slopes_ = {i: jnp.clip(s, 0.0, 1.0) for i, s in slopes_.items()}
        betas_ = None if betas_ is None else {i: jnp.maximum(b, 0.0) for i, b in betas_.items()}
        return (slopes_, betas_), opt_state, best

    optimizer = optax.adam(optax.exponential_decay(learning_rate, iterations, DECAY))
    params = (slopes, None if betas is None else {i: b / scales[i] for i, b in betas.items()})
    if betas is None:  # no bound yet: the first step's replaces it
        shapes = jax.eval_shape(lambda p: bounds(*unscaled(p)), params)
        start = jax.tree_util.tree_map(lambda leaf: jnp.zeros(leaf.shape, leaf.dtype), shapes)._replace(
            bound=jnp.full(shapes.bound.shape, -jnp.inf, shapes.bound.dtype))
    # step k bounds the slopes after k updates, so iterations + 1 steps bound the start and every kept update
    # (the last step's update is never bounded, so never kept)
    _, _, (result, params) = jax.lax.fori_loop(0, iterations + 1, step, (params, optimizer.init(params), (start, params)))
    return (result, *unscaled(params))


def alpha_crown_bounds(net, box: Box, iterations: int = ITERATIONS, learning_rate: float = LEARNING_RATE) -> Box:
    """Returns the α-CROWN box of the flattened outputs (m,) over the flattened input box (n,), within CROWN's box."""
    graph = prepare(net, box)
    relaxed = relax(graph)
    crown = backward(graph, graph.output, None, relaxed.relaxations)
    slopes = crown_slopes(graph, relaxed, crown.bound.shape[0])
    if not slopes:
        return rows_to_box(crown.bound)
    result, _, _ = optimize_slopes(graph, relaxed, None, slopes, iterations, learning_rate)
    return rows_to_box(jnp.maximum(result.bound, crown.bound))
