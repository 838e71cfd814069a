"""Branch-and-bound over ReLU splits and input splits (β-CROWN style): anytime sound bounds, exact in the limit.

Each of the 2m objectives (every output's minimum and maximum) runs its own search, vmapped. A
subdomain is a sub-box of the input box with some unstable ReLU-type neurons fixed: active
(z >= 0, s = +1) or inactive (z <= 0, s = -1). It is bounded by α-β-CROWN (`affine_chain.backward`
with the split neurons linear and the Lagrangian term -β s z, α and β >= 0 optimized by projected
Adam, warm-started from the parent). Its intermediate bounds are the root's with the split signs
applied; with at most INPUT_SPLIT_DIMENSIONS inputs (where input splits shrink the boxes) they are
first recomputed on the subdomain's box under the splits (interval arithmetic for the first layer,
CROWN after) and intersected with the root's. Above that, subdomains keep the root's box until no
unstable neuron is left, and the recomputation (a third of a round's time on TinyTaxiNet-sized
networks, 128 inputs) tightened the render estimator's median width by under 1 % at a fixed
number of rounds: the β terms of the bound carry the splits. An empty interval proves the subdomain empty (bound +inf).

Each round takes the `batch` subdomains with the lowest bounds and splits each in two:
- on the unsplit unstable neuron with the largest |coefficient| · u(-l)/(u - l) (the height of the
  triangle relaxation, weighted as in BaBSR's intercept score), while one is left and the split that
  made the subdomain raised its bound;
- else (every neuron stable or split: the network is affine on the subdomain, whose exact minimum
  is the LP that the β multipliers solve) on the input coordinate with the largest (|coefficient| +
  the coefficients' mean) × width / the root box's width, at its midpoint: smaller boxes prove more
  split patterns empty and stabilize neurons, and on a box where the network is affine the bound is
  exact. With at most INPUT_SPLIT_DIMENSIONS inputs, a subdomain whose ReLU split did not raise its
  bound (its multipliers are not found yet) is split by input next (in high dimension input splits
  gain little). Children of input splits are optimized with step sizes cycling through 1, DECAY and
  DECAY² times the first (coarse steps move the multipliers far, fine ones settle them), since their
  problem is mostly their parent's.
Both children are bounded in one vmapped call; a child keeps its parent's bound where that is
higher (it holds on every part of the parent). Every subdomain whose bound is not below the best
output value found so far (the objective at the minimizer of each subdomain's linear bound, a
point of the box) is dropped. The bound returned is min(open subdomains' bounds, best value
found): sound after any number of rounds, the exact minimum once they meet. The search stops after
`rounds` rounds, or earlier once no subdomain is open (the bound then equals the best value found;
further rounds would change nothing), or, with a `tolerance`, once the bound is within `tolerance` ×
CROWN's width of the objective of the best value found (so within that of the exact minimum). The
budget is `rounds` × `batch` subdomains (static) and the stopping rules depend on the bounds alone,
so results are deterministic; jit-able and vmappable (under vmap the search runs until every lane
has stopped).

The search on the runway networks is limited by depth, not width (docs/performance.md): the
render estimator's widths at 4 rounds are the same with 8 or 32 subdomains per round, and improve
with more rounds; a round's time grows with the subdomains it bounds (the runway's refinement
budget is 12 rounds × 2, tolerance 0.001).

Neurons of other activations (sigmoid, tanh, clip) keep CROWN's relaxation and are never split;
input splitting still converges for them as the boxes shrink, only slower.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from guardian.nn.network import Dense
from guardian.sets import Box
from guardian.verify.affine_chain import (RELU_TYPES, AffineChain, backward, initial_slopes, lower_network, objective_rows,
                                          rows_to_box)
from guardian.verify.alpha_crown import DECAY, LEARNING_RATE, optimize_slopes
from guardian.verify.ibp import interval_step

ROUNDS, BATCH, ITERATIONS, ROOT_ITERATIONS = 8, 8, 10, 20
INPUT_SPLIT_DIMENSIONS = 8  # up to this many inputs, a stalled ReLU split is followed by an input split


def _split_layers(chain: AffineChain, flat: jax.Array) -> list:
    """Returns the per-activation pieces (n_k,) of a vector over all neurons (N,)."""
    sizes = [lo.shape[0] for lo in chain.pre_lower]
    offsets = [sum(sizes[:k]) for k in range(len(sizes) + 1)]
    return [flat[..., offsets[k]:offsets[k + 1]] for k in range(len(sizes))]


def _flat(chain: AffineChain, pieces) -> jax.Array:
    """Returns the vector over all neurons (N,) from per-activation pieces (1, n_k) (None: zeros)."""
    return jnp.concatenate([jnp.zeros_like(lo) if p is None else p[0] for p, lo in zip(pieces, chain.pre_lower)])


def _intersect(a, b) -> tuple[jax.Array, jax.Array]:
    """Returns the intersection of the intervals a = (lower, upper) and b, elementwise."""
    return jnp.maximum(a[0], b[0]), jnp.minimum(a[1], b[1])


def subdomain_bounds(chain: AffineChain, splits: list, recompute: bool = True) -> tuple[list, list, jax.Array]:
    """Returns (lower, upper, empty): the bounds of each z_k (n_k,) on the subdomain of the chain's input
    box with split signs `splits`, intersected with the chain's, and whether they prove it empty; without
    `recompute`, the chain's bounds with the splits applied."""
    lows, highs, empty = [], [], jnp.asarray(False)
    for k, (lower, upper) in enumerate(zip(chain.pre_lower, chain.pre_upper)):
        if recompute and k == 0:
            lower, upper = _intersect((lower, upper), interval_step(Dense(chain.weights[0], chain.biases[0]),
                                                                    chain.input_lower, chain.input_upper))
        elif recompute:
            bound = backward(chain, objective_rows(lower.shape[0]), lows, highs, depth=k + 1).bound
            lower, upper = _intersect((lower, upper), (bound[:lower.shape[0]], -bound[lower.shape[0]:]))
        lower = jnp.where(splits[k] > 0, jnp.maximum(lower, 0.0), lower)
        upper = jnp.where(splits[k] < 0, jnp.minimum(upper, 0.0), upper)
        empty = empty | jnp.any(lower > upper)
        lows.append(lower)
        highs.append(jnp.maximum(upper, lower))
    return lows, highs, empty


def _branch(chain: AffineChain, lows, highs, splits, result, root_width) -> tuple[jax.Array, jax.Array]:
    """Returns (neuron, coordinate): the unsplit unstable neuron with the largest intercept score (-1 if
    none), and N + the input coordinate with the largest (|input coefficient| + their mean) × width / root width."""
    scores = []
    for activation, lower, upper, split, coeffs in zip(chain.activations, lows, highs, splits, result.coefficients):
        unstable = (lower < 0) & (upper > 0) & (split == 0) & isinstance(activation, RELU_TYPES)
        height = upper * -lower / jnp.where(unstable, upper - lower, 1.0)
        scores.append(jnp.where(unstable, jnp.abs(coeffs[0]) * height, 0.0))
    scores = jnp.concatenate(scores)
    coefficients = jnp.abs(result.input_coefficients[0])
    input_scores = (coefficients + jnp.mean(coefficients)) * (chain.input_upper - chain.input_lower) / root_width
    return jnp.where(jnp.max(scores) > 0, jnp.argmax(scores), -1), scores.shape[0] + jnp.argmax(input_scores)


def bound_subdomain(chain: AffineChain, objective, lower, upper, splits_flat, slopes_flat, betas_flat,
                    iterations: int, learning_rate):
    """Returns (bound, slopes (N,), betas (N,), neuron, coordinate, value found) for one objective (m,) on the
    subdomain of the input box [lower, upper] (n,) with split signs `splits_flat` (N,); bound +inf if it
    is empty; neuron and coordinate are the `_branch` choices."""
    root_width = jnp.maximum(chain.input_upper - chain.input_lower, 1e-30)
    chain = dataclasses.replace(chain, input_lower=lower, input_upper=upper)
    splits = _split_layers(chain, splits_flat)
    lows, highs, empty = subdomain_bounds(chain, splits, recompute=lower.shape[0] <= INPUT_SPLIT_DIMENSIONS)
    slopes = tuple(None if not isinstance(act, RELU_TYPES) else s[None]
                   for act, s in zip(chain.activations, _split_layers(chain, slopes_flat)))
    betas = tuple(b[None] for b in _split_layers(chain, betas_flat))
    result, slopes, betas = optimize_slopes(chain, objective[None], lows, highs, slopes, iterations, learning_rate,
                                            splits, betas)
    return (jnp.where(empty, jnp.inf, result.bound[0]), _flat(chain, slopes), _flat(chain, betas),
            *_branch(chain, lows, highs, splits, result, root_width), objective @ chain(result.minimizer[0]))


def _children(pool, chosen, num_neurons: int):
    """Returns the two children of each chosen subdomain: (lower, upper, splits, slopes, betas, rates), each (2B, ...)."""
    branch = pool["branch"][chosen]
    at_neuron = jax.nn.one_hot(branch, num_neurons, dtype=jnp.float32)  # zero for an input split
    dimension = jax.nn.one_hot(branch - num_neurons, pool["lower"].shape[1], dtype=bool)
    lower, upper = pool["lower"][chosen], pool["upper"][chosen]
    middle = 0.5 * (lower + upper)
    splits = pool["splits"][chosen]
    decayed = DECAY * pool["rate"][chosen]
    rate = jnp.where((branch < num_neurons) | (decayed < DECAY ** 2.5), 1.0, decayed)
    return (jnp.concatenate([lower, jnp.where(dimension, middle, lower)]),
            jnp.concatenate([jnp.where(dimension, middle, upper), upper]),
            jnp.concatenate([splits + at_neuron, splits - at_neuron]),
            jnp.tile(pool["slopes"][chosen], (2, 1)),
            jnp.tile(pool["betas"][chosen] * (1.0 - at_neuron), (2, 1)),
            jnp.tile(rate, 2))


def minimum_by_branching(chain: AffineChain, objective, rounds: int, batch: int, iterations: int,
                         root_iterations: int, learning_rate: float, tolerance: float = 0.0) -> tuple[jax.Array, jax.Array]:
    """Returns (lower bound, best value found) of min over the box of objective (m,) · output; the search
    stops once the bound is within `tolerance` × CROWN's width of the objective of the best value found."""
    num = sum(lo.shape[0] for lo in chain.pre_lower)
    gap = tolerance * jnp.abs(objective) @ chain.crown.width
    size = 1 + max(rounds, 1) * batch  # top_k needs at least `batch` slots
    zeros = jnp.zeros((num,), jnp.float32)
    root = bound_subdomain(chain, objective, chain.input_lower, chain.input_upper, zeros,
                           _flat(chain, initial_slopes(chain, 1)), zeros, root_iterations, learning_rate)
    fields = ("bound", "slopes", "betas", "branch", "coordinate", "found")
    root = root[:3] + (jnp.where(root[3] < 0, root[4], root[3]),) + root[4:]
    pool = {
        "lower": jnp.tile(chain.input_lower, (size, 1)), "upper": jnp.tile(chain.input_upper, (size, 1)),
        "splits": jnp.zeros((size, num), jnp.float32), "rate": jnp.ones((size,), jnp.float32),
        **{name: jnp.full((size,) + jnp.shape(value), jnp.inf if name == "bound" else 0, jnp.asarray(value).dtype
                          ).at[0].set(value) for name, value in zip(fields, root)},
    }
    bound_children = jax.vmap(lambda lo, hi, s, a, b, rate: bound_subdomain(chain, objective, lo, hi, s, a, b,
                                                                             iterations, learning_rate * rate))

    def searching(state):
        r, pool, best = state
        return (r < rounds) & jnp.any(pool["bound"] < best - gap)

    def one_round(state):
        r, pool, best = state
        open_bounds = jnp.where(pool["bound"] < best, pool["bound"], jnp.inf)
        _, chosen = jax.lax.top_k(-open_bounds, batch)
        keep = jnp.tile(jnp.isfinite(open_bounds[chosen]), 2)
        lower, upper, splits, slopes, betas, rates = _children(pool, chosen, num)
        results = dict(zip(fields, bound_children(lower, upper, splits, slopes, betas, rates)))
        inherited = jnp.tile(pool["bound"][chosen], 2)
        stalled = results["bound"] <= inherited  # the split did not help: its multipliers are not found yet
        by_input = (results["branch"] < 0) | (stalled & (lower.shape[1] <= INPUT_SPLIT_DIMENSIONS))
        results["branch"] = jnp.where(by_input, results["coordinate"], results["branch"])
        results["bound"] = jnp.maximum(results["bound"], inherited)
        best = jnp.minimum(best, jnp.min(jnp.where(keep, results["found"], jnp.inf)))
        slots = jnp.where(keep, jnp.concatenate([chosen, 1 + r * batch + jnp.arange(batch)]), size)  # size: dropped
        new = {"lower": lower, "upper": upper, "splits": splits, "rate": rates, **results}
        return r + 1, {name: pool[name].at[slots].set(new[name], mode="drop") for name in pool}, best

    _, pool, best = jax.lax.while_loop(searching, one_round, (0, pool, root[-1]))
    open_bounds = jnp.where(pool["bound"] < best, pool["bound"], jnp.inf)
    return jnp.minimum(jnp.min(open_bounds), best), best


def bab_bounds(net, box: Box, rounds: int = ROUNDS, batch: int = BATCH, iterations: int = ITERATIONS,
               root_iterations: int = ROOT_ITERATIONS, learning_rate: float = LEARNING_RATE,
               tolerance: float = 0.0) -> Box:
    """Returns the branch-and-bound box of the flattened outputs (m,) over the flattened input box (n,), within CROWN's.

    Budget: at most `rounds` rounds of `batch` subdomains per objective, each bounded with `iterations`
    α-β steps (the root with `root_iterations`); at most 2m (1 + 2 rounds batch) subdomain bounds in all.
    With `tolerance` > 0 the searches stop once every bound is within `tolerance` × CROWN's width of that
    output of a value the network attains: each face of the box is then at most that far outside the
    exact range (0: search until the budget is spent or no subdomain is open). A network with no
    activation (affine) gets CROWN's box, its exact range.
    """
    chain = lower_network(net, box)
    if chain.depth == 0:  # an affine network: CROWN's box, M c -+ |M| r + const, is its exact range
        return chain.crown
    size = chain.crown.lower.shape[0]
    lower, _ = jax.vmap(lambda c: minimum_by_branching(chain, c, rounds, batch, iterations, root_iterations,
                                                       learning_rate, tolerance))(objective_rows(size))
    return rows_to_box(lower, size).intersect(chain.crown)
