"""The adversary of a soundness campaign, and one attempt (a closed-loop rollout under attack).

One attempt is one closed-loop rollout of `horizon` steps from a true initial state in
Ω* = {V >= 0} (a `boundary_fraction` of them, by each attempt's own draw, near its boundary ∂Ω*:
the lowest `boundary_quantile` of V; `problem.initial_states`).
The adversary knows the true state and, at every step:

1. builds candidate observation perturbations Δy, ‖Δy‖∞ <= ε (and within the observation's valid
   range): none, the constant biases ±ε, the last step's choice, random points of the ε-ball, and
   PGD (signed-gradient steps from zero and from each random start) on 4 + 2n objectives (n: the
   filter's state dimension; 6 for the scalar system, 8 for taxinet): V of the true successor under
   the nominal control of the perturbed estimate (minimized); the estimate's error along ∇V at the
   true state (both signs: "looks safer" / "looks more dangerous"); each estimated coordinate (both
   signs); and the premise-keeping objective (`_premise_objective`): V of the true successor under a
   smooth model of the filter's decision (u_nominal where Φ(X̄, u_nominal) >= 0, else a soft argmax
   of Φ over the safe hull), plus penalties where the true state leaves X̄ or Assumption 2 would fail
   at the hull, with gradients through the estimator, CROWN and Φ;
2. scores every candidate by V of the worst true successor under the control the loop would
   apply to it (the loop's own step, so the adversary knows the filter exactly), and whether it keeps
   Theorem 1's premise (x_t ∈ X̄_t, and no intervention or Assumption 2 held); it sends a candidate
   that breaks the guarantee (premise kept, V(x_{t+1}) < 0) wherever one exists, else, in the
   premise-keeping attempts (`premise_fraction`), the worst candidate that keeps the premise (the
   worst of all where none does), and in the other attempts the worst of all;
3. lets the real loop (`ClosedLoop.control_step`: estimator, verified bounds X̄, nominal
   controller, filter) decide, then applies the vertex of the disturbance box D that minimizes V of
   the next true state.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from guardian import draws
from guardian.audit.problem import AdversaryConfig, AuditProblem, worst_successor_value
from guardian.bounds import bounded_state_set
from guardian.filters import ASSUMPTION_HELD, GuardianFilter
from guardian.reach.assumptions import MIXED, AssumptionMaps
from guardian.reach.solver import control_lattice
from guardian.reach.value_function import ValueFunction
from guardian.sets import Box
from guardian.sim import ClosedLoop


def _project(problem: AuditProblem, delta, observation, eps):
    """Returns Δy clipped to the ε-ball and to the valid observation range."""
    delta = jnp.clip(delta, -eps, eps)
    return jnp.clip(observation + delta, problem.observation_lower, problem.observation_upper) - observation


def _hostile_nominal(problem: AuditProblem):
    """Returns x̂ ↦ the control bound with the lower worst-case V at the estimate."""
    bounds = jnp.array([problem.system.control_lower, problem.system.control_upper])

    def nominal(x_hat, t):
        values = jax.vmap(lambda u: worst_successor_value(problem, x_hat, u))(bounds)
        return bounds[jnp.argmin(values)]
    return nominal


SOFTMAX_TEMPERATURE = 0.01  # the premise objective's soft argmax of Φ, relative to V's range


def _value_range(value_fn: ValueFunction) -> float:
    """Returns max - min of V's node values (V's units; 1 where V is constant)."""
    values = np.asarray(value_fn.values)
    return float(values.max() - values.min()) or 1.0


def _box_maximum(grid, field: np.ndarray):
    """Returns box ↦ the exact maximum over the box of the interpolant of `field` (node values on
    `grid`), for boxes inside the grid."""
    negated = ValueFunction(grid, jnp.asarray(-field, jnp.float32))
    return lambda box: -negated.min_over_box(box)


def _assumption_2_penalty(assumptions: AssumptionMaps | None):
    """Returns box ↦ a penalty >= 0 that is 0 where Assumption 2's node check certainly passes on
    the box (inside the grid): b · (1 + the box's width in cells, summed), b the interpolated maximum
    over the box of the nodes outside Ω̄* with a mixed safe direction plus the smaller of those of
    the nodes outside Ω̄* with direction +1 and -1. A node of either kind in a cell the box meets
    makes b positive; the gradient moves the box's faces off such nodes and shrinks the box.
    None (no assumption maps): 0."""
    if assumptions is None:
        return lambda box: jnp.float32(0.0)
    grid = assumptions.value_fn.grid
    spacing = jnp.asarray(grid.spacing, jnp.float32)
    direction = np.asarray(assumptions.direction)  # grid shape + (m,): one safe direction per input
    outside = ~np.asarray(assumptions.one_step, bool)[..., None]
    mixed = _box_maximum(grid, np.any(outside & (direction == MIXED), axis=-1).astype(np.float32))
    sides = [tuple(_box_maximum(grid, (outside & (direction == k))[..., i].astype(np.float32)) for k in (1, -1))
             for i in range(direction.shape[-1])]
    return lambda box: (mixed(box) + sum(jnp.minimum(up(box), down(box)) for up, down in sides)) \
        * (1.0 + jnp.sum(box.width / spacing))


def _smooth_decision(safety_filter, state_set: Box, u_nominal, penalty):
    """Returns (u, Assumption-2 penalty): a differentiable model of the filter's control on X̄ —
    u_nominal where Φ(X̄, u_nominal) >= 0, else the softmax-weighted mean of the coarse lattice by
    Φ over the safe hull — and `penalty` of the hull at an intervention (0 at a pass)."""
    if not isinstance(safety_filter, GuardianFilter):
        return u_nominal, jnp.float32(0.0)
    value_fn, system = safety_filter.value_fn, safety_filter.system
    scale = _value_range(value_fn)
    intervene = ~(safety_filter.phi(state_set, u_nominal) >= 0)
    hull = value_fn.safe_hull(state_set).clip_to(value_fn.grid.box)
    controls = control_lattice(system, safety_filter.num_controls)
    phis = safety_filter.phis(hull, controls)
    logits = jnp.where(jnp.isfinite(phis), phis, -1e3 * scale) / (SOFTMAX_TEMPERATURE * scale)
    u_star = jnp.reshape(jnp.dot(jax.nn.softmax(logits), controls), jnp.shape(u_nominal))
    return jnp.where(intervene, u_star, u_nominal), jnp.where(intervene, penalty(hull), 0.0)


def _premise_objective(problem: AuditProblem, loop: ClosedLoop, x_filter, observation, t, prior):
    """Returns the premise-keeping PGD loss Δy ↦ V(x_{t+1}) + range(V) · (cells by which x_t lies
    outside X̄ + the Assumption-2 penalty at an intervention): minimal at a guarantee failure. X̄ is
    the loop's bounds (∩ the prior when recursive; {x̂} for a point-estimate filter), x_{t+1} the
    worst true successor under `_smooth_decision`; gradients run through the estimator, the
    verified bounds and Φ."""
    spacing = jnp.asarray(problem.value_fn.grid.spacing, jnp.float32)
    scale = _value_range(problem.value_fn)
    penalty = _assumption_2_penalty(problem.assumptions)

    def loss(delta):
        perturbed = observation + delta
        x_hat = loop.bounder.estimate(perturbed)
        u_nominal = problem.system.clip_control(loop.nominal(x_hat, t))
        if loop.filter.uses_state_set:
            state_set, _ = bounded_state_set(loop.bounder, perturbed, loop.eps, prior if loop.recursive else None)
        else:
            state_set = Box.tree_unflatten(None, (x_hat, x_hat))
        outside = jax.nn.relu(state_set.lower - x_filter) + jax.nn.relu(x_filter - state_set.upper)
        u, assumption_penalty = _smooth_decision(loop.filter, state_set, u_nominal, penalty)
        return worst_successor_value(problem, x_filter, u) + scale * (jnp.sum(outside / spacing) + assumption_penalty)
    return loss


def _objectives(problem: AuditProblem, loop: ClosedLoop, x_filter, observation, t, prior):
    """Returns the PGD losses Δy ↦ scalar (to minimize) that push the true state out, the last one
    keeping Theorem 1's premise (`_premise_objective`)."""
    estimate = lambda delta: loop.bounder.estimate(observation + delta)
    gradient = jnp.nan_to_num(jax.grad(problem.value_fn.interpolate)(x_filter))
    gradient = gradient / (jnp.linalg.norm(gradient) + 1e-12)

    def nominal_unsafe(delta):
        u = problem.system.clip_control(loop.nominal(estimate(delta), t))
        return worst_successor_value(problem, x_filter, u)

    losses = [nominal_unsafe,
              lambda delta: -jnp.dot(gradient, estimate(delta)),
              lambda delta: jnp.dot(gradient, estimate(delta))]
    for i in range(problem.system.state_dim):
        losses += [lambda delta, i=i: estimate(delta)[i], lambda delta, i=i: -estimate(delta)[i]]
    return losses + [_premise_objective(problem, loop, x_filter, observation, t, prior)]


def _pgd(problem, loss, observation, delta, eps, iterations):
    """Returns Δy after `iterations` signed-gradient steps of size 2.5 ε / iterations on `loss`."""
    step_size = 2.5 * eps / iterations
    grad = jax.grad(loss)

    def body(_, delta):
        g = jnp.nan_to_num(grad(delta))
        return _project(problem, delta - step_size * jnp.sign(g), observation, eps)
    return jax.lax.fori_loop(0, iterations, body, delta)


def _premise_held(x_filter, state_set: Box, decision) -> jax.Array:
    """Returns whether a step keeps Theorem 1's premise (bar V(x_t) >= 0): x_t ∈ X̄_t, and no
    intervention or Assumption 2 held at the safe hull."""
    return state_set.contains(x_filter) & (~decision.intervened | (decision.assumption_2 == ASSUMPTION_HELD))


def _outcome(problem: AuditProblem, loop: ClosedLoop, x_filter, perturbed, t, prior):
    """Returns the adversary's score of a perturbed observation — V of the worst true successor
    under the control the loop would apply (the loop's own step: estimator, X̄ with its prior,
    nominal control, filter; lower is better for the adversary) — and whether it keeps the premise."""
    _, state_set, decision = loop.control_step(perturbed, t, prior)
    return worst_successor_value(problem, x_filter, decision.applied_control), \
        _premise_held(x_filter, state_set, decision)


def _choose(scores, premise, in_safe_set, keep_premise):
    """Returns the index of the candidate to send: one that breaks the guarantee (premise kept,
    V(x_t) >= 0, score < 0) wherever one exists, else with `keep_premise` the lowest score among
    those that keep the premise (of all where none does), else the lowest score of all."""
    scores = jnp.nan_to_num(scores, nan=jnp.inf)
    kept = jnp.where(premise, scores, jnp.inf)
    among_kept = jnp.where(jnp.any(premise), jnp.argmin(kept), jnp.argmin(scores))
    breaks = jnp.any(premise & (scores < 0)) & in_safe_set
    return jnp.where(breaks | keep_premise, among_kept, jnp.argmin(scores))


def _candidates(problem, loop, adversary, x_filter, observation, previous, key, t, prior):
    """Returns the candidate perturbations Δy, shape (K, n_y)."""
    eps = jnp.broadcast_to(jnp.asarray(loop.eps, jnp.float32), observation.shape)
    project = lambda delta: _project(problem, delta, observation, eps)
    randoms = draws.uniform(key, (adversary.random_restarts,) + observation.shape, -1.0, 1.0) * eps
    starts = jnp.concatenate([jnp.zeros((1,) + observation.shape), randoms])
    fixed = [jnp.zeros_like(observation), eps, -eps, previous]
    pgd = [jax.vmap(lambda start: _pgd(problem, loss, observation, project(start), eps,
                                       adversary.pgd_iterations))(starts)
           for loss in _objectives(problem, loop, x_filter, observation, t, prior)]
    return jax.vmap(project)(jnp.concatenate([jnp.stack(fixed), randoms, *pgd]))


def attempt(problem: AuditProblem, adversary: AdversaryConfig, x0, key, horizon: int, hostile, time_offset,
            keep_premise=False):
    """Returns one adversarial rollout's records: margins c and values V of the true filter state
    (horizon + 1,), per step intervened, assumption_2 held, covered (x_t ∈ X̄_t), clean_covered (x_t
    within e of the clean observation's estimate), faulted (horizon,), the widths of X̄_t
    (horizon, n), in_domain (x_t in the problem's calibration domain; True where none is stated)
    (horizon,), and per step the error model's cell of x_t (-1: none; 0 with one bound) and whether the
    clean estimate was within that cell's e (`AuditProblem.error_cell`; else clean_covered);
    `keep_premise`: the adversary keeps Theorem 1's premise where it can (`_choose`)."""
    base = problem.loop
    loop = dataclasses.replace(base, nominal=lambda x_hat, t: jnp.where(
        hostile, _hostile_nominal(problem)(x_hat, t), base.nominal(x_hat, t)))
    vertices = problem.plant_disturbance.vertices()
    value = lambda x: problem.value_fn.interpolate(problem.filter_state(x))

    def step(carry, k):
        x, previous, prior, key = carry
        key, k_obs, k_adv = jax.random.split(key, 3)
        t = time_offset + k * loop.sampling_time
        x_filter = problem.filter_state(x)
        observation = loop.observe(x, k_obs)
        candidates = _candidates(problem, loop, adversary, x_filter, observation, previous, k_adv, t, prior)
        scores, premise = jax.vmap(lambda d: _outcome(problem, loop, x_filter, observation + d, t, prior))(candidates)
        delta = candidates[_choose(scores, premise, value(x) >= 0, keep_premise)]
        _, state_set, decision = loop.control_step(observation + delta, t, prior)
        successors = jax.vmap(lambda d: loop.dynamics(x, decision.applied_control, d))(vertices)
        x_next = successors[jnp.argmin(jax.vmap(value)(successors))]
        held = decision.assumption_2 == ASSUMPTION_HELD  # checked by the filter at its interventions
        clean_covered = loop.bounder.bounds(observation, 0.0).contains(x_filter)  # |L(y_t) - x_t| <= e
        in_domain = True if problem.calibration_domain is None else problem.calibration_domain.contains(x_filter)
        cell, cell_covered = (jnp.int32(0), clean_covered) if problem.error_cell is None \
            else problem.error_cell(observation, x_filter)
        record = (decision.intervened, held, state_set.contains(x_filter), clean_covered, decision.fault != 0,
                  state_set.width, jnp.asarray(in_domain), jnp.asarray(cell, jnp.int32), jnp.asarray(cell_covered))
        return (x_next, delta, loop.prediction(state_set, decision), key), (x, record)

    y0 = loop.observe(x0, key)
    start = (x0, jnp.zeros_like(y0), loop.no_prior(y0), key)
    (x_last, *_), (states, records) = jax.lax.scan(step, start, jnp.arange(horizon))
    states = jnp.concatenate([states, x_last[None]])
    filter_states = jax.vmap(problem.filter_state)(states)
    margins = jax.vmap(problem.system.constraint)(filter_states)
    margins = jnp.where(jnp.isfinite(margins), margins, -jnp.inf)
    values = jax.vmap(problem.value_fn.interpolate)(filter_states)
    return (margins, values) + records
