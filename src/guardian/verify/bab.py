"""Branch-and-bound over ReLU splits (β-CROWN style): anytime sound bounds, the exact range with enough budget.

Each of the 2m objectives (every output's minimum and maximum) runs its own search, vmapped. A
subdomain is the input box with some unstable ReLU-type neurons fixed: active (z >= 0, s = +1) or
inactive (z <= 0, s = -1). It is bounded by α-β-CROWN (`affine_chain.backward` with the split
neurons linear and the Lagrangian term -β s z, α and β >= 0 optimized by projected Adam, warm-
started from the parent), after its intermediate bounds are recomputed by CROWN under the splits
and intersected with the parent's (an empty intersection proves the subdomain empty: bound +inf).

Each round takes the `batch` subdomains with the lowest bounds, splits each on the unsplit unstable
neuron with the largest |coefficient| · u(-l)/(u - l) (the height of its triangle relaxation,
weighted as in BaBSR's intercept score), bounds both children in one vmapped call (a child keeps
its parent's bound where that is higher: it holds on every part of the parent) and drops every
subdomain whose bound is not below the best output value found so far (the objective at the
minimizer of each subdomain's linear bound, a point of the box). A subdomain with no unstable
neuron left is re-optimized instead of split. The bound returned is min(open subdomains' bounds,
best value found): sound after any number of rounds, and the exact minimum once the open
subdomains' bounds reach the best value. The budget is `rounds` × `batch` (static), so results
are deterministic; jit-able and vmappable.

Complete for networks whose activations are all ReLU-type (ReLU, LeakyReLU); other activations
keep CROWN's relaxation and are never split (sound, not complete).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from guardian.sets import Box
from guardian.verify.affine_chain import (RELU_TYPES, AffineChain, backward, initial_slopes, lower_network, objective_rows,
                                          rows_to_box)
from guardian.verify.alpha_crown import LEARNING_RATE, optimize_slopes

ROUNDS, BATCH, ITERATIONS, ROOT_ITERATIONS = 8, 8, 10, 20


def _split_layers(chain: AffineChain, flat: jax.Array) -> list:
    """Returns the per-activation pieces (n_k,) of a vector over all neurons (N,)."""
    sizes = [lo.shape[0] for lo in chain.pre_lower]
    offsets = [sum(sizes[:k]) for k in range(len(sizes) + 1)]
    return [flat[..., offsets[k]:offsets[k + 1]] for k in range(len(sizes))]


def subdomain_bounds(chain: AffineChain, splits: list) -> tuple[list, list, jax.Array]:
    """Returns (lower, upper, empty): the bounds of each z_k (n_k,) on the subdomain with split signs
    `splits` (CROWN under the splits, intersected with the chain's), and whether they prove it empty."""
    lows, highs, empty = [], [], jnp.asarray(False)
    for k, (lower, upper) in enumerate(zip(chain.pre_lower, chain.pre_upper)):
        if k > 0:
            bound, _, _ = backward(chain, objective_rows(lower.shape[0]), lows, highs, depth=k + 1)
            tight = rows_to_box(bound, lower.shape[0])
            lower, upper = jnp.maximum(lower, tight.lower), jnp.minimum(upper, tight.upper)
        lower = jnp.where(splits[k] > 0, jnp.maximum(lower, 0.0), lower)
        upper = jnp.where(splits[k] < 0, jnp.minimum(upper, 0.0), upper)
        empty = empty | jnp.any(lower > upper)
        lows.append(lower)
        highs.append(jnp.maximum(upper, lower))
    return lows, highs, empty


def _branch_scores(chain: AffineChain, lows, highs, splits, coefficients) -> jax.Array:
    """Returns the branching score of every neuron (N,): |coefficient| · u(-l)/(u - l) for unsplit unstable
    ReLU-type neurons, 0 elsewhere."""
    scores = []
    for activation, lower, upper, split, coeffs in zip(chain.activations, lows, highs, splits, coefficients):
        unstable = (lower < 0) & (upper > 0) & (split == 0) & isinstance(activation, RELU_TYPES)
        height = upper * -lower / jnp.where(unstable, upper - lower, 1.0)
        scores.append(jnp.where(unstable, jnp.abs(coeffs[0]) * height, 0.0))
    return jnp.concatenate(scores)


def bound_subdomain(chain: AffineChain, objective, splits_flat, slopes_flat, betas_flat, iterations: int,
                    learning_rate: float):
    """Returns (bound, slopes (N,), betas (N,), branch neuron or -1, value found) for one objective (m,)
    on the subdomain `splits_flat` (N,); bound is +inf for a subdomain proved empty."""
    splits = _split_layers(chain, splits_flat)
    lows, highs, empty = subdomain_bounds(chain, splits)
    slopes = tuple(None if not isinstance(act, RELU_TYPES) else s[None]
                   for act, s in zip(chain.activations, _split_layers(chain, slopes_flat)))
    betas = tuple(b[None] for b in _split_layers(chain, betas_flat))
    bound, slopes, betas, minimizer, coefficients = optimize_slopes(
        chain, objective[None], lows, highs, slopes, iterations, learning_rate, splits, betas)
    scores = _branch_scores(chain, lows, highs, splits, coefficients)
    branch = jnp.where(jnp.max(scores) > 0, jnp.argmax(scores), -1)
    flat = lambda pieces: jnp.concatenate([jnp.zeros_like(lo) if p is None else p[0]
                                           for p, lo in zip(pieces, chain.pre_lower)])
    return (jnp.where(empty, jnp.inf, bound[0]), flat(slopes), flat(betas), branch,
            objective @ chain(minimizer[0]))


def minimum_by_branching(chain: AffineChain, objective, rounds: int, batch: int, iterations: int,
                         root_iterations: int, learning_rate: float) -> tuple[jax.Array, jax.Array]:
    """Returns (lower bound, best value found) of min over the box of objective (m,) · output."""
    num = sum(lo.shape[0] for lo in chain.pre_lower)
    size = 1 + max(rounds, 1) * batch  # top_k needs at least `batch` slots
    root_slopes = jnp.concatenate([jnp.zeros_like(lo) if s is None else s[0]
                                   for s, lo in zip(initial_slopes(chain, 1), chain.pre_lower)])
    zeros = jnp.zeros((num,), jnp.float32)
    bound, slopes, betas, branch, found = bound_subdomain(chain, objective, zeros, root_slopes, zeros,
                                                          root_iterations, learning_rate)
    pool = {
        "splits": jnp.zeros((size, num), jnp.float32).at[0].set(0.0),
        "slopes": jnp.zeros((size, num), jnp.float32).at[0].set(slopes),
        "betas": jnp.zeros((size, num), jnp.float32).at[0].set(betas),
        "bound": jnp.full((size,), jnp.inf).at[0].set(bound),
        "branch": jnp.full((size,), -1, jnp.int32).at[0].set(branch),
    }
    bound_children = jax.vmap(lambda s, a, b: bound_subdomain(chain, objective, s, a, b, iterations, learning_rate))

    def one_round(r, state):
        pool, best = state
        open_bounds = jnp.where(pool["bound"] < best, pool["bound"], jnp.inf)
        _, chosen = jax.lax.top_k(-open_bounds, batch)
        valid = jnp.isfinite(open_bounds[chosen])
        neuron = pool["branch"][chosen]
        splits = pool["splits"][chosen]
        at_neuron = jax.nn.one_hot(neuron, num, dtype=jnp.float32)  # all zero where neuron = -1 (re-optimize)
        children = jnp.concatenate([splits + at_neuron, splits - at_neuron])
        slopes = jnp.tile(pool["slopes"][chosen], (2, 1))
        betas = jnp.tile(pool["betas"][chosen] * (1.0 - at_neuron), (2, 1))
        bounds, new_slopes, new_betas, branches, found = bound_children(children, slopes, betas)
        bounds = jnp.maximum(bounds, jnp.tile(pool["bound"][chosen], 2))  # the parent's bound holds on its children
        keep = jnp.concatenate([valid, valid & (neuron >= 0)])
        best = jnp.minimum(best, jnp.min(jnp.where(keep, found, jnp.inf)))
        slots = jnp.concatenate([chosen, 1 + r * batch + jnp.arange(batch)])
        slots = jnp.where(keep, slots, size)  # out of range: dropped
        pool = {
            "splits": pool["splits"].at[slots].set(children, mode="drop"),
            "slopes": pool["slopes"].at[slots].set(new_slopes, mode="drop"),
            "betas": pool["betas"].at[slots].set(new_betas, mode="drop"),
            "bound": pool["bound"].at[slots].set(bounds, mode="drop"),
            "branch": pool["branch"].at[slots].set(branches, mode="drop"),
        }
        return pool, best

    pool, best = jax.lax.fori_loop(0, rounds, one_round, (pool, found))
    open_bounds = jnp.where(pool["bound"] < best, pool["bound"], jnp.inf)
    return jnp.minimum(jnp.min(open_bounds), best), best


def bab_bounds(net, box: Box, rounds: int = ROUNDS, batch: int = BATCH, iterations: int = ITERATIONS,
               root_iterations: int = ROOT_ITERATIONS, learning_rate: float = LEARNING_RATE) -> Box:
    """Returns the branch-and-bound box of the flattened outputs (m,) over the flattened input box (n,), within CROWN's.

    Budget: `rounds` rounds of `batch` subdomains per objective, each bounded with `iterations`
    α-β steps (the root with `root_iterations`); 2m (1 + 2 rounds batch) subdomain bounds in all.
    """
    chain = lower_network(net, box)
    size = chain.crown.lower.shape[0]
    lower, _ = jax.vmap(lambda c: minimum_by_branching(chain, c, rounds, batch, iterations, root_iterations,
                                                       learning_rate))(objective_rows(size))
    return rows_to_box(lower, size).intersect(chain.crown)
