"""Soundness campaigns: an adversary tries to drive the true state out of the safe set under GUARDIAN.

One attempt is one closed-loop rollout of `horizon` steps from a true initial state in
Ω* = {V >= 0} (half of them drawn near its boundary ∂Ω*, the lowest `boundary_quantile` of V).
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

A quarter of the attempts (`hostile_fraction`) replace the nominal controller by a hostile one that
picks the control bound with the lower worst-case V at the estimate: Theorem 1 holds for any
nominal control. Every step records c(x_t), V(x_t), whether the filter intervened, whether the
paper's Assumption 2 held (`Decision.assumption_2`: the filter checks it at the safe hull of X̄_t
at its interventions), whether X̄_t held the true state, and whether the estimate of the clean
observation was within the calibrated error e of it. A step "under the guarantee" is one with
V(x_t) >= 0, x_t ∈ X̄_t, and either no intervention (Φ(X̄_t, u_nominal) >= 0, sound) or Assumption 2
held; Theorem 1 then claims V(x_{t+1}) >= 0, and only a step where that fails is a guarantee
failure. A step with x_t ∉ X̄_t is a calibration miss (the verified bounds are sound, so the
calibrated error failed, at this step or, through the recursive prior, at an earlier one); the
report counts those on their own.

Scenario families: `scalar_problem`, `taxinet_problem`. `run_audit` writes DIR/audit.json.

Planted bugs (`plant_bug`, `--planted-bug`): deliberately unsound copies of GUARDIAN — X̄ shrunk to
half its width about its centre, the disturbance dropped from the enclosure, V shifted up — on which
a campaign that can fire reports guarantee failures (the audit still judges by the true X̄, D and V).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from guardian.bounds import bounded_state_set
from guardian.filters import ASSUMPTION_HELD, GuardianFilter
from guardian.reach.assumptions import MIXED, AssumptionMaps, assumption_maps
from guardian.reach.solver import control_lattice
from guardian.reach.value_function import ValueFunction
from guardian.scenarios.common import to_jsonable
from guardian.sets import Box
from guardian.sim import ClosedLoop
from guardian.systems.base import ControlAffineSystem


@dataclass(frozen=True, eq=False)
class AuditProblem:
    """One scenario's closed loop as the adversary sees it.

    `loop` is the scenario's ClosedLoop (its attack is ignored: the adversary replaces it);
    `system` and `value_fn` are the filter's; `filter_state(x)` maps a plant state to the filter's
    state; `lift(key, states)` turns filter states (N, n) into plant states; `plant_disturbance` is
    the plant's D; perturbed observations are clipped to [observation_lower, observation_upper];
    nominal-control times are offset by a uniform draw from [0, time_span) s per attempt; initial
    filter states are drawn from `initial_region` ∩ Ω* (None: the grid), the region where the
    estimator's error bound was calibrated (outside it Theorem 1's premise x ∈ X̄ is not claimed).
    """

    loop: ClosedLoop
    system: ControlAffineSystem
    value_fn: ValueFunction
    assumptions: AssumptionMaps | None
    plant_disturbance: Box
    filter_state: Callable[[jax.Array], jax.Array]
    lift: Callable[[jax.Array, jax.Array], jax.Array]
    observation_lower: float = -math.inf
    observation_upper: float = math.inf
    time_span: float = 0.0
    initial_region: Box | None = None


@dataclass(frozen=True)
class AdversaryConfig:
    """The adversary's effort per step and the mix of attempts."""

    pgd_iterations: int = 10
    random_restarts: int = 1
    hostile_fraction: float = 0.25  # attempts whose nominal controller is hostile
    premise_fraction: float = 0.5  # attempts whose adversary keeps Theorem 1's premise (x ∈ X̄, Assumption 2)
    boundary_fraction: float = 0.5  # attempts that start near ∂Ω*
    boundary_quantile: float = 0.1  # "near ∂Ω*": the lowest quantile of V among sampled states in Ω*


def initial_states(problem: AuditProblem, key: jax.Array, num: int, adversary: AdversaryConfig) -> jax.Array:
    """Returns `num` plant states whose filter states lie in Ω* (V >= 0), some near ∂Ω*; (num, n_p)."""
    value_fn = problem.value_fn
    key_sample, key_pick, key_lift = jax.random.split(key, 3)
    region = value_fn.grid.box if problem.initial_region is None else problem.initial_region
    candidates = region.sample(key_sample, 50 * num + 1000)
    values = np.asarray(jax.vmap(value_fn.interpolate)(candidates))
    inside = np.nonzero(values >= 0)[0]
    if inside.size == 0:
        raise ValueError("initial_states: V >= 0 nowhere on the sampled grid: Ω* is empty")
    threshold = np.quantile(values[inside], adversary.boundary_quantile)
    near = inside[values[inside] <= threshold]
    num_near = int(round(adversary.boundary_fraction * num))
    picks = np.asarray(jax.random.choice(key_pick, inside.size, (num - num_near,)))
    picks_near = np.asarray(jax.random.choice(jax.random.fold_in(key_pick, 1), near.size, (num_near,)))
    chosen = np.concatenate([inside[picks], near[picks_near]])
    return problem.lift(key_lift, candidates[chosen])


def _project(problem: AuditProblem, delta, observation, eps):
    """Returns Δy clipped to the ε-ball and to the valid observation range."""
    delta = jnp.clip(delta, -eps, eps)
    return jnp.clip(observation + delta, problem.observation_lower, problem.observation_upper) - observation


def _worst_successor_value(problem: AuditProblem, x_filter, u):
    """Returns min over the vertices of the filter's D of V(f(x, u, d)) (filter state x)."""
    vertices = problem.system.disturbance.vertices()
    step = lambda d: problem.value_fn.interpolate(problem.system.step(x_filter, u, d))
    return jnp.min(jax.vmap(step)(vertices))


def _hostile_nominal(problem: AuditProblem):
    """Returns x̂ ↦ the control bound with the lower worst-case V at the estimate."""
    bounds = jnp.array([problem.system.control_lower, problem.system.control_upper])

    def nominal(x_hat, t):
        values = jax.vmap(lambda u: _worst_successor_value(problem, x_hat, u))(bounds)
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
        return _worst_successor_value(problem, x_filter, u) + scale * (jnp.sum(outside / spacing) + assumption_penalty)
    return loss


def _objectives(problem: AuditProblem, loop: ClosedLoop, x_filter, observation, t, prior):
    """Returns the PGD losses Δy ↦ scalar (to minimize) that push the true state out, the last one
    keeping Theorem 1's premise (`_premise_objective`)."""
    estimate = lambda delta: loop.bounder.estimate(observation + delta)
    gradient = jnp.nan_to_num(jax.grad(problem.value_fn.interpolate)(x_filter))
    gradient = gradient / (jnp.linalg.norm(gradient) + 1e-12)

    def nominal_unsafe(delta):
        u = problem.system.clip_control(loop.nominal(estimate(delta), t))
        return _worst_successor_value(problem, x_filter, u)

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
    return _worst_successor_value(problem, x_filter, decision.applied_control), \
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
    randoms = jax.random.uniform(key, (adversary.random_restarts,) + observation.shape, minval=-1.0,
                                 maxval=1.0) * eps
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
    within e of the clean observation's estimate), faulted (horizon,), and the widths of X̄_t
    (horizon, n); `keep_premise`: the adversary keeps Theorem 1's premise where it can (`_choose`)."""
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
        record = (decision.intervened, held, state_set.contains(x_filter), clean_covered, decision.fault != 0,
                  state_set.width)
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


@functools.lru_cache(maxsize=8)
def _compiled_attempts(problem: AuditProblem, adversary: AdversaryConfig, horizon: int):
    """Returns the jitted batch of attempts (x0s, keys, hostile, time offsets, keep_premise) -> records."""
    return jax.jit(jax.vmap(lambda x0, key, h, t0, k: attempt(problem, adversary, x0, key, horizon, h, t0, k)))


def campaign(problem: AuditProblem, trials: int, horizon: int, seed: int = 0, batch_size: int = 1000,
             adversary: AdversaryConfig = AdversaryConfig()) -> dict:
    """Returns the campaign's counts: attempts, violations (c < 0 at some step), Ω* exits, guarantee
    failures (only at steps under the premise), interventions with and without Assumption 2,
    calibration misses (x ∉ X̄) and their rate, faults."""
    if trials < 1 or horizon < 1 or batch_size < 1:
        raise ValueError(f"trials, horizon and batch_size must be >= 1, got {trials}, {horizon}, {batch_size}")
    key_init, key_mix, key_run = jax.random.split(jax.random.PRNGKey(seed), 3)
    batch_size = min(batch_size, trials)
    num_batches = -(-trials // batch_size)
    total = num_batches * batch_size
    x0s = initial_states(problem, key_init, total, adversary)
    k_hostile, k_time, k_premise = jax.random.split(key_mix, 3)
    hostile = jax.random.uniform(k_hostile, (total,)) < adversary.hostile_fraction
    keep_premise = jax.random.uniform(k_premise, (total,)) < adversary.premise_fraction
    offsets = jax.random.uniform(k_time, (total,)) * problem.time_span
    keys = jax.random.split(key_run, total)
    run = _compiled_attempts(problem, adversary, horizon)
    start = time.perf_counter()
    parts = []
    for b in range(num_batches):
        rows = slice(b * batch_size, (b + 1) * batch_size)
        parts.append(jax.device_get(run(x0s[rows], keys[rows], hostile[rows], offsets[rows], keep_premise[rows])))
        if b == 0:
            first_batch_s = time.perf_counter() - start
    seconds = time.perf_counter() - start
    records = (np.concatenate(p)[:trials] for p in zip(*parts))
    return {
        **summarize(*records, hostile=np.asarray(hostile[:trials]), keep_premise=np.asarray(keep_premise[:trials])),
        "near_boundary_attempts": int(round(adversary.boundary_fraction * total)) if total == trials else None,
        "seconds": seconds,
        "first_batch_seconds_incl_compile": first_batch_s,
        "batch_size": batch_size,
        "seed": seed,
        "adversary": dataclasses.asdict(adversary),
    }


def summarize(margins, values, intervened, held, covered, clean_covered, faulted, widths, hostile,
              keep_premise) -> dict:
    """Returns the counts of a campaign's records (`attempt`'s, stacked over attempts; `hostile`,
    `keep_premise` per attempt), with the step of each violating attempt's first violation (sorted; step
    k: c(x_k) < 0). Guarantee failures count only steps under the premise (V(x_t) >= 0,
    x_t ∈ X̄_t, no intervention or Assumption 2 held) followed by V(x_{t+1}) < 0; calibration misses
    are the steps with x_t ∉ X̄_t, on their own."""
    trials, horizon = intervened.shape
    in_safe_set = values[:, :-1] >= 0
    premise = in_safe_set & covered & (~intervened | held)
    failures = premise & (values[:, 1:] < 0)
    interventions = int(intervened.sum())
    violating = np.any(margins < 0, axis=1)
    steps = trials * horizon
    return {
        "attempts": int(trials),
        "horizon": int(horizon),
        "steps": int(steps),
        "violations": int(violating.sum()),
        "first_violation_steps": np.sort(np.argmax(margins < 0, axis=1)[violating]).tolist(),
        "omega_exits": int(np.any(values < 0, axis=1).sum()),
        "min_margin": float(margins.min()),
        "min_value": float(values.min()),
        "guarantee_steps": int(premise.sum()),
        "guarantee_failures": int(failures.sum()),
        "guarantee_failures_at_passes": int((failures & ~intervened).sum()),
        "guarantee_failures_at_interventions": int((failures & intervened).sum()),
        "attempts_with_guarantee_failure": int(np.any(failures, axis=1).sum()),
        "interventions": interventions,
        "interventions_with_assumption_2": int((intervened & held).sum()),
        "interventions_without_assumption_2": int((intervened & ~held).sum()),
        "assumption_2_held_fraction": float((intervened & held).sum() / interventions) if interventions else None,
        "calibration_misses": int((~covered).sum()),
        "calibration_miss_rate": float((~covered).sum() / steps),
        "calibration_misses_in_safe_set": int((~covered & in_safe_set).sum()),
        "clean_estimate_misses": int((~clean_covered).sum()),
        "fault_steps": int(faulted.sum()),
        "state_set_width": _width_summary(widths, violating),
        "hostile_nominal_attempts": int(hostile.sum()),
        "premise_keeping_attempts": int(keep_premise.sum()),
        "by_adversary": {name: _adversary_counts(rows, violating, premise, failures, intervened, held)
                         for name, rows in (("premise_keeping", keep_premise), ("violation_seeking", ~keep_premise))},
    }


def _adversary_counts(rows, violating, premise, failures, intervened, held) -> dict:
    """Returns the attempts `rows` (a mask) of one adversary mode: their violations, steps under
    the guarantee, guarantee failures, interventions and those with Assumption 2 held."""
    return {"attempts": int(rows.sum()), "violations": int(violating[rows].sum()),
            "guarantee_steps": int(premise[rows].sum()), "guarantee_failures": int(failures[rows].sum()),
            "interventions": int(intervened[rows].sum()), "interventions_with_assumption_2": int((intervened & held)[rows].sum())}


def _width_summary(widths, violating) -> dict:
    """Returns the median width of X̄ per state dimension (non-finite widths count as infinite):
    over all steps, at the first step, and at the first step of the violating attempts."""
    widths = np.where(np.isfinite(widths), widths, np.inf)
    median = lambda w: np.median(w, axis=0).tolist() if len(w) else None
    return {"all_steps_median": median(widths.reshape(-1, widths.shape[-1])), "first_step_median": median(widths[:, 0]),
            "first_step_median_violating": median(widths[violating, 0])}


# ----- planted bugs --------------------------------------------------------------------------
PLANTED_BUGS = ("shrunk_state_set", "disturbance_dropped", "value_shifted_up")
VALUE_SHIFT = 0.05  # "value_shifted_up": the filter's V + this (units of V)


@dataclass(frozen=True, eq=False)
class ShrunkStateSetFilter(GuardianFilter):
    """A planted bug: GUARDIAN acting on X̄ shrunk to half its width about its centre."""

    def step(self, state_set: Box, u_nominal: jax.Array):
        quarter = 0.25 * state_set.width
        return super().step(Box.tree_unflatten(None, (state_set.center - quarter, state_set.center + quarter)),
                            u_nominal)


def plant_bug(safety_filter: GuardianFilter, bug: str) -> GuardianFilter:
    """Returns a deliberately unsound copy of `safety_filter` with the planted bug `bug`, one of
    PLANTED_BUGS: X̄ shrunk by half, D replaced by its centre in the enclosure, or V + VALUE_SHIFT."""
    if bug == "shrunk_state_set":
        return ShrunkStateSetFilter(**{f.name: getattr(safety_filter, f.name) for f in dataclasses.fields(safety_filter)})
    if bug == "disturbance_dropped":
        centre = safety_filter.system.disturbance.center
        system = dataclasses.replace(safety_filter.system, disturbance=Box(centre, centre))
        return dataclasses.replace(safety_filter, system=system)
    if bug == "value_shifted_up":
        return dataclasses.replace(safety_filter, value_fn=safety_filter.value_fn.shifted(VALUE_SHIFT))
    raise ValueError(f"plant_bug: bug must be one of {PLANTED_BUGS}, got {bug!r}")


# ----- scenario families ---------------------------------------------------------------------
def scalar_problem(config=None, cache_dir=None, filter_name: str = "guardian", planted_bug: str | None = None) -> AuditProblem:
    """Returns the scalar scenario's loop around `filter_name` (guardian, hj or none), with
    `planted_bug` (one of PLANTED_BUGS) planted in it where given."""
    from guardian.scenarios import scalar

    config = scalar.ScalarConfig() if config is None else config
    value_fn, _ = scalar.build_value_function(config, cache_dir)
    system = scalar.make_system(config)
    assumptions = assumption_maps(system, value_fn)
    safety_filter = scalar.make_filters(config, value_fn, assumptions)[filter_name]
    loop = scalar.make_loop(config, safety_filter if planted_bug is None else plant_bug(safety_filter, planted_bug))
    return AuditProblem(loop, system, value_fn, assumptions, system.disturbance,
                        filter_state=lambda x: x, lift=lambda key, states: states, time_span=config.duration)


def taxinet_problem(config=None, cache_dir=None, filter_name: str = "guardian", planted_bug: str | None = None) -> AuditProblem:
    """Returns the runway scenario's loop (3-D plant, (p_y, θ) filter, CROWN X̄ on camera pixels in
    [0, 1]), with `planted_bug` planted in the filter where given; initial down-track positions are
    drawn from [0, 1000] m."""
    from guardian.scenarios import taxinet
    from guardian.systems.taxi import plant_disturbance_box

    config = taxinet.TaxinetConfig() if config is None else config
    value_fn, _ = taxinet.build_value_function(config, cache_dir)
    observe, estimator, calibration = taxinet.make_camera(config)
    bounder = taxinet.make_bounder(config, estimator, calibration)
    system = taxinet.make_system(config)
    assumptions = assumption_maps(system, value_fn)
    safety_filter = taxinet.make_filters(config, value_fn, assumptions)[filter_name]
    if planted_bug is not None:
        safety_filter = plant_bug(safety_filter, planted_bug)
    loop = taxinet.make_loop(config, safety_filter, observe, bounder)

    def lift(key, states):
        down_track = jax.random.uniform(key, (states.shape[0], 1), minval=0.0, maxval=1000.0)
        return jnp.concatenate([down_track, states], axis=1)

    return AuditProblem(loop, system, value_fn, assumptions, plant_disturbance_box(),
                        filter_state=lambda x: x[1:], lift=lift, observation_lower=0.0, observation_upper=1.0,
                        initial_region=taxinet.calibrated_region(config))


def landmarks_problem(**kwargs) -> AuditProblem:
    """Returns the landmark scenario's AuditProblem (`guardian.scenarios.landmarks_audit`, which imports this module)."""
    from guardian.scenarios.landmarks_audit import landmarks_problem as build

    return build(**kwargs)


# horizon (taxinet: its num_steps), batch size
FAMILIES = {"scalar": (scalar_problem, 100, 2000), "taxinet": (taxinet_problem, 150, 500),
            "landmarks": (landmarks_problem, 100, 100)}


def run_audit(scenario: str, trials: int, out, seed: int = 0, horizon: int | None = None,
              batch_size: int | None = None, cache_dir=None, planted_bug: str | None = None) -> dict:
    """Runs the campaign on `scenario` (a key of FAMILIES; GUARDIAN with `planted_bug` where
    given), writes out/audit.json, returns it."""
    if scenario not in FAMILIES:
        raise ValueError(f"audit: scenario must be one of {sorted(FAMILIES)}, got {scenario!r}")
    build, default_horizon, default_batch = FAMILIES[scenario]
    problem = build(cache_dir=cache_dir, planted_bug=planted_bug)
    horizon = default_horizon if horizon is None else horizon
    result = {"scenario": scenario, "planted_bug": planted_bug, "eps": float(np.max(problem.loop.eps)),
              **campaign(problem, trials, horizon, seed, batch_size or default_batch)}
    if problem.assumptions is not None:
        result["assumption_1"] = problem.assumptions.summary()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "audit.json").write_text(json.dumps(to_jsonable(result), indent=2))
    return result


def main(argv=None) -> int:
    """`guardian audit SCENARIO --trials N --out DIR`: returns 0 with no violation, else 1."""
    parser = argparse.ArgumentParser(prog="guardian audit", description=__doc__.splitlines()[0])
    parser.add_argument("scenario", choices=sorted(FAMILIES))
    parser.add_argument("--trials", type=int, default=10_000)
    parser.add_argument("--out", required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=int, default=None, help="steps per attempt (scenario default)")
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument("--planted-bug", choices=PLANTED_BUGS, default=None,
                        help="audit a deliberately unsound GUARDIAN (the campaign should fire)")
    args = parser.parse_args(argv)
    result = run_audit(args.scenario, args.trials, args.out, args.seed, args.horizon, args.batch_size,
                       args.cache_dir, args.planted_bug)
    keys = ("planted_bug", "attempts", "horizon", "violations", "omega_exits", "guarantee_steps", "guarantee_failures",
            "interventions_with_assumption_2", "interventions_without_assumption_2", "calibration_misses",
            "calibration_miss_rate", "seconds")
    print(json.dumps({k: result[k] for k in keys}, indent=2))
    return 0 if result["violations"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
