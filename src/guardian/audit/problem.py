"""What an audit attacks: the closed loop as the adversary sees it, the adversary's effort, the initial states."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from guardian.reach.assumptions import AssumptionMaps
from guardian.reach.value_function import ValueFunction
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
    estimator's error bound was calibrated (outside it Theorem 1's premise x ∈ X̄ is not claimed);
    `calibration_domain` (filter-state coordinates; None: not stated) is the box of states the error
    bound was calibrated on: the audit counts the steps with x ∉ X̄ inside it and outside it apart.
    `error_cell(observation, x_filter)` (None: one bound everywhere) returns the cell of the error
    model that holds the true state (-1: none) and whether the clean estimate is within that cell's e,
    the event whose probability is the cell's δ_c (`cell_miss_probabilities`, one per cell).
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
    calibration_domain: Box | None = None
    error_cell: Callable[[jax.Array, jax.Array], tuple] | None = None
    cell_miss_probabilities: tuple[float, ...] = ()


@dataclass(frozen=True)
class AdversaryConfig:
    """The adversary's effort per step and the mix of attempts."""

    pgd_iterations: int = 10
    random_restarts: int = 1
    hostile_fraction: float = 0.25  # attempts whose nominal controller is hostile
    premise_fraction: float = 0.5  # attempts whose adversary keeps Theorem 1's premise (x ∈ X̄, Assumption 2)
    boundary_fraction: float = 0.5  # attempts that start near ∂Ω*
    boundary_quantile: float = 0.1  # "near ∂Ω*": the lowest quantile of V among sampled states in Ω*
    initial_pool: int = 100_000  # candidate initial states drawn per seed, of which each attempt picks one


def worst_successor_value(problem: AuditProblem, x_filter, u):
    """Returns min over the vertices of the filter's D of V(f(x, u, d)) (filter state x)."""
    vertices = problem.system.disturbance.vertices()
    step = lambda d: problem.value_fn.interpolate(problem.system.step(x_filter, u, d))
    return jnp.min(jax.vmap(step)(vertices))


def campaign_keys(seed: int) -> jax.Array:
    """Returns a campaign's 4 root keys: the initial-state pool, the initial-state picks, the
    attempts' mix (hostile, premise-keeping, time offset), the attempts' rollouts; (4, 2)."""
    return jax.random.split(jax.random.PRNGKey(seed), 4)


def initial_states(problem: AuditProblem, seed: int, indices, adversary: AdversaryConfig):
    """Returns (plant states (B, n_p), near ∂Ω* (B,)) of the attempts `indices` (B,) of campaign
    `seed`: each attempt picks, by its own key, a state of a pool drawn once per seed whose filter
    state lies in Ω* (V >= 0) — with probability `boundary_fraction` one of the pool's lowest
    `boundary_quantile` of V — and lifts it to a plant state. Depends on (seed, index) alone."""
    key_pick = campaign_keys(seed)[1]
    candidates, inside, near = _initial_pool(problem, seed, adversary.initial_pool, adversary.boundary_quantile)

    def pick(index):
        k_near, k_inside, k_boundary, k_lift = jax.random.split(jax.random.fold_in(key_pick, index), 4)
        is_near = jax.random.uniform(k_near) < adversary.boundary_fraction
        chosen = jnp.where(is_near, near[jax.random.randint(k_boundary, (), 0, near.size)],
                           inside[jax.random.randint(k_inside, (), 0, inside.size)])
        return problem.lift(k_lift, candidates[chosen][None])[0], is_near
    return jax.vmap(pick)(jnp.asarray(indices))


@functools.lru_cache(maxsize=8)
def _initial_pool(problem: AuditProblem, seed: int, size: int, boundary_quantile: float):
    """Returns (candidate filter states (size, n), indices of those in Ω*, of those near ∂Ω*)."""
    value_fn = problem.value_fn
    key_pool = campaign_keys(seed)[0]
    region = value_fn.grid.box if problem.initial_region is None else problem.initial_region
    candidates = region.sample(key_pool, size)
    values = np.asarray(jax.vmap(value_fn.interpolate)(candidates))
    inside = np.nonzero(values >= 0)[0]
    if inside.size == 0:
        raise ValueError("initial_states: V >= 0 nowhere on the sampled region: Ω* is empty")
    near = inside[values[inside] <= np.quantile(values[inside], boundary_quantile)]
    return candidates, jnp.asarray(inside), jnp.asarray(near)
