"""Branch-and-bound over ReLU splits and input splits (β-CROWN style): anytime sound bounds, exact in the limit.

Each of the 2m objectives (every output's minimum and maximum) runs its own search, vmapped. A
subdomain is a sub-box of the input box with some unstable ReLU-type neurons fixed: active
(z >= 0, s = +1) or inactive (z <= 0, s = -1). It is bounded by α-β-CROWN (`graph.backward`
with the split neurons linear and the Lagrangian term -β s z, α and β >= 0 optimized by projected
Adam, warm-started from the parent). Its intermediate bounds are the root's with the split signs
applied; with at most INPUT_SPLIT_DIMENSIONS inputs (where input splits shrink the boxes) they are
first recomputed on the subdomain's box under the splits (`graph.relax`) and intersected with the root's. Above that, subdomains keep the root's box until no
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

Neurons of other activations (sigmoid, tanh, clip) and max pooling keep CROWN's relaxation on each
subdomain's bounds and are never split; input splitting still converges for them as the boxes shrink,
only slower. Any `Network` graph (skip connections, joins, max pooling): the neurons are those of every
ReLU-type layer, flattened in layer order.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from guardian.sets import Box
from guardian.verify.alpha_crown import DECAY, LEARNING_RATE, optimize_slopes
from guardian.verify.graph import BoundGraph, Relaxed, backward, crown_slopes, prepare, relax, relu_layers, rows_to_box

ROUNDS, BATCH, ITERATIONS, ROOT_ITERATIONS = 8, 8, 10, 20
INPUT_SPLIT_DIMENSIONS = 8  # up to this many inputs, a stalled ReLU split is followed by an input split


class Root(NamedTuple):
    """The search's start: the prepared graph over the whole box, CROWN's relaxation there and CROWN's output box."""

    graph: BoundGraph
    relaxed: Relaxed
    crown: Box

    @property
    def neurons(self) -> list[tuple[int, tuple]]:
        """Returns (layer index, input shape) of every ReLU-type layer: the neurons that can be split, in order."""
        return [(i, self.graph.shapes[self.graph.inputs[i][0]]) for i in relu_layers(self.graph)]


def _root(net, box: Box) -> Root:
    graph = prepare(net, box)
    relaxed = relax(graph)
    return Root(graph, relaxed, rows_to_box(backward(graph, graph.output, None, relaxed.relaxations).bound))


def _split_layers(root: Root, flat: jax.Array) -> dict:
    """Returns the per-layer pieces (*lead, *shape) of a vector over all neurons (*lead, N)."""
    pieces, offset = {}, 0
    for i, shape in root.neurons:
        size = math.prod(shape)
        pieces[i] = flat[..., offset:offset + size].reshape(flat.shape[:-1] + tuple(shape))
        offset += size
    return pieces


def _flat(root: Root, pieces: dict) -> jax.Array:
    """Returns the vector over all neurons (N,) from per-layer pieces (1, *shape)."""
    return jnp.concatenate([pieces[i][0].reshape(-1) for i, _ in root.neurons] or [jnp.zeros((0,), jnp.float32)])


def _branch(root: Root, relaxed: Relaxed, splits: dict, result, lower, upper) -> tuple[jax.Array, jax.Array]:
    """Returns (neuron, coordinate): the unsplit unstable neuron with the largest intercept score (-1 if
    none), and N + the input coordinate with the largest (|input coefficient| + their mean) × width / root width."""
    scores = []
    for i, _ in root.neurons:
        low, high = relaxed.bounds[i]
        unstable = (low < 0) & (high > 0) & (splits[i] == 0)
        height = high * -low / jnp.where(unstable, high - low, 1.0)
        scores.append(jnp.where(unstable, jnp.abs(result.coefficients[i][0]) * height, 0.0).reshape(-1))
    num = sum(math.prod(shape) for _, shape in root.neurons)
    root_width = jnp.maximum((root.graph.upper - root.graph.lower).reshape(-1), 1e-30)
    coefficients = jnp.abs(result.input_coefficients[0])
    input_scores = (coefficients + jnp.mean(coefficients)) * (upper - lower) / root_width
    if not scores:
        return jnp.asarray(-1), num + jnp.argmax(input_scores)
    scores = jnp.concatenate(scores)
    return jnp.where(jnp.max(scores) > 0, jnp.argmax(scores), -1), num + jnp.argmax(input_scores)


def bound_subdomain(root: Root, objective, lower, upper, splits_flat, slopes_flat, betas_flat,
                    iterations: int, learning_rate, recompute: bool = True):
    """Returns (bound, slopes (N,), betas (N,), neuron, coordinate, value found) for one objective (m,) on the
    subdomain of the input box [lower, upper] (n,) with split signs `splits_flat` (N,); bound +inf if it
    is empty; neuron and coordinate are the `_branch` choices. Without `recompute` (the root itself), the
    intermediate bounds are the root's in any dimension."""
    graph = root.graph.with_box(lower.reshape(root.graph.shapes[0]), upper.reshape(root.graph.shapes[0]))
    splits = _split_layers(root, splits_flat)
    relaxed = relax(graph, within=root.relaxed.bounds, splits=splits,
                    recompute=recompute and lower.shape[0] <= INPUT_SPLIT_DIMENSIONS)
    empty = jnp.asarray(False)
    for low, high in relaxed.bounds.values():
        empty = empty | jnp.any(low > high)
    slopes = {i: s[None] for i, s in _split_layers(root, slopes_flat).items()}
    betas = {i: b[None] for i, b in _split_layers(root, betas_flat).items()}
    result, slopes, betas = optimize_slopes(graph, relaxed, objective.reshape((1,) + graph.shapes[-1]), slopes,
                                            iterations, learning_rate, splits, betas)
    return (jnp.where(empty, jnp.inf, result.bound[0]), _flat(root, slopes), _flat(root, betas),
            *_branch(root, relaxed, splits, result, lower, upper), objective @ graph(result.minimizer[0]))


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


def minimum_by_branching(root: Root, objective, rounds: int, batch: int, iterations: int,
                         root_iterations: int, learning_rate: float, tolerance: float = 0.0) -> tuple[jax.Array, jax.Array]:
    """Returns (lower bound, best value found) of min over the box of objective (m,) · output; the search
    stops once the bound is within `tolerance` × CROWN's width of the objective of the best value found."""
    num = sum(math.prod(shape) for _, shape in root.neurons)
    gap = tolerance * jnp.abs(objective) @ root.crown.width
    input_lower, input_upper = root.graph.lower.reshape(-1), root.graph.upper.reshape(-1)
    size = 1 + max(rounds, 1) * batch  # top_k needs at least `batch` slots
    zeros = jnp.zeros((num,), jnp.float32)
    start = bound_subdomain(root, objective, input_lower, input_upper, zeros,
                            _flat(root, crown_slopes(root.graph, root.relaxed, 1)), zeros, root_iterations, learning_rate,
                            recompute=False)
    fields = ("bound", "slopes", "betas", "branch", "coordinate", "found")
    start = start[:3] + (jnp.where(start[3] < 0, start[4], start[3]),) + start[4:]
    pool = {
        "lower": jnp.tile(input_lower, (size, 1)), "upper": jnp.tile(input_upper, (size, 1)),
        "splits": jnp.zeros((size, num), jnp.float32), "rate": jnp.ones((size,), jnp.float32),
        **{name: jnp.full((size,) + jnp.shape(value), jnp.inf if name == "bound" else 0, jnp.asarray(value).dtype
                          ).at[0].set(value) for name, value in zip(fields, start)},
    }
    bound_children = jax.vmap(lambda lo, hi, s, a, b, rate: bound_subdomain(root, objective, lo, hi, s, a, b,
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

    _, pool, best = jax.lax.while_loop(searching, one_round, (0, pool, start[-1]))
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
    root = _root(net, box)
    if not root.graph.nonlinear:  # an affine network: CROWN's box, M c -+ |M| r + const, is its exact range
        return root.crown
    eye = jnp.eye(root.crown.lower.shape[0], dtype=jnp.float32)
    lower, _ = jax.vmap(lambda c: minimum_by_branching(root, c, rounds, batch, iterations, root_iterations,
                                                       learning_rate, tolerance))(jnp.concatenate([eye, -eye]))
    return rows_to_box(lower).intersect(root.crown)
