"""α-CROWN: CROWN with the lower-relaxation slopes of the unstable ReLU-type neurons optimized.

Every lower bound α z <= relu(z) with α ∈ [0, 1] (leaky ReLU: [negative slope, 1]) is sound, so
any α gives a valid bound (Xu et al. 2021). Each of the 2m objectives (every output's minimum and
maximum) gets its own α per neuron, initialized at CROWN's choice and improved by projected Adam
steps (optax) on the bound; the best bound seen per objective is kept and intersected with CROWN's
box, so the result is never looser than CROWN. The intermediate bounds are CROWN's (fixed): only
the output bounds are optimized. Other activations keep CROWN's relaxation.

Jit-able and vmappable like `crown_bounds`; the number of iterations is static.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from guardian.sets import Box
from guardian.verify.affine_chain import AffineChain, Backward, backward, initial_slopes, lower_network, objective_rows, rows_to_box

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
    chain = lower_network(net, box)
    size = chain.crown.lower.shape[0]
    objective = objective_rows(size)
    result, _, _ = optimize_slopes(chain, objective, chain.pre_lower, chain.pre_upper,
                                   initial_slopes(chain, 2 * size), iterations, learning_rate)
    return rows_to_box(result.bound, size).intersect(chain.crown)
