"""The closed loop of the paper's Fig. 1, as one `lax.scan`, and batched rollouts with `vmap`.

Per step t:  y_t = observe(x_t)  →  ỹ_t = attack(y_t)  →  x̂_t = L(ỹ_t),  X̄_t = bounds(ỹ_t, ε)
             →  u_nom = nominal(x̂_t, t)  →  Decision = filter.step(X̄_t or {x̂_t}, u_nom)
             →  x_{t+1} = dynamics(x_t, u_applied, d_t),  d_t ~ disturbance(key).

With `predict` set, X̄ is recursive (set-membership filtering): X̄_t = bounds(ỹ_t, ε) ∩ P_t with
P_t = predict(X̄_{t−1}, u_{t−1}) ⊇ f(X̄_{t−1}, u_{t−1}, D). Both sets hold the true state when
the previous one did, so the intersection does too, and it is never wider than the paper's X̄_t.
An empty intersection means an assumption failed (the calibrated error bound e_x̂ was exceeded):
X̄_t falls back to bounds(ỹ_t, ε) and the Decision carries FAULT_INCONSISTENT_STATE_SET.

With `smoothing` w > 0 the nominal controller sees x̂_t = (1 − w) L(ỹ_t) + w predict_estimate(x̂_{t−1},
u_{t−1}) from the second step on (the authors' estimate filter); X̄ is not affected.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp

from guardian.bounds import StateBounder, bounded_decision
from guardian.filters.base import Decision, SafetyFilter, bound_method_code
from guardian.sets import Box


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Trajectory:
    """A rollout of T steps: states (T+1, n); the rest per step with a leading axis T."""

    states: jax.Array
    observations: jax.Array
    perturbed_observations: jax.Array
    estimates: jax.Array
    state_sets: Box
    decisions: Decision
    disturbances: jax.Array


@dataclass(frozen=True, eq=False)
class ClosedLoop:
    """The parts of one closed loop; every callable must be jit-able.

    `observe(x, key) -> y`; `attack` has init/perturb (see guardian.attacks);
    `nominal(x_hat, t) -> u`; `dynamics(x, u, d) -> x⁺`; `disturbance(key) -> d`;
    `sampling_time` (s) converts step index to time t = k·Ts; `predict(X̄, u) -> Box`, optional,
    encloses the filter state's successors (e.g. `system.enclose`) and makes X̄ recursive;
    `refined_bounder`, optional, gives the tighter X̄ of the steps that would intervene;
    `smoothing` (w in [0, 1)) and `predict_estimate(x̂, u) -> x̂⁺` smooth the nominal controller's estimate.
    """

    observe: Callable[[jax.Array, jax.Array], jax.Array]
    attack: Any
    bounder: StateBounder
    nominal: Callable[[jax.Array, jax.Array], jax.Array]
    filter: SafetyFilter
    dynamics: Callable[[jax.Array, jax.Array, jax.Array], jax.Array]
    disturbance: Callable[[jax.Array], jax.Array]
    eps: float | jax.Array
    sampling_time: float
    predict: Callable[[Box, jax.Array], Box] | None = None
    refined_bounder: StateBounder | None = None
    smoothing: float = 0.0
    predict_estimate: Callable[[jax.Array, jax.Array], jax.Array] | None = None

    @property
    def recursive(self) -> bool:
        """Returns whether X̄ is intersected with the one-step prediction of the previous X̄."""
        return self.predict is not None and self.filter.uses_state_set

    def control_step(self, perturbed_observation, t, prior: Box | None = None, estimate_prior=None):
        """Returns (x̂, X̄, Decision) for one received observation: the runtime filter's work.

        `prior` (a box holding the true filter state, e.g. the prediction of the previous X̄) is
        intersected with the bounds when the loop is `recursive`; None means no prior. With
        `refined_bounder`, a step that would intervene is decided again on its bounds (`bounded_decision`).
        `estimate_prior` (x̂ predicted from the last step, has_prior) is mixed into x̂ with `smoothing`.
        """
        x_hat = self.bounder.estimate(perturbed_observation)
        if estimate_prior is not None and self.smoothing:
            predicted, has_prior = estimate_prior
            x_hat = jnp.where(has_prior, (1.0 - self.smoothing) * x_hat + self.smoothing * predicted, x_hat)
        u_nominal = self.nominal(x_hat, t)
        if not self.filter.uses_state_set:
            state_set = Box.tree_unflatten(None, (x_hat, x_hat))
            decision = self.filter.step(state_set, u_nominal)
            return x_hat, state_set, dataclasses.replace(decision, bound_method=jnp.int32(bound_method_code("point")))
        state_set, decision = bounded_decision(self.filter, self.bounder, perturbed_observation, self.eps, u_nominal,
                                               prior if self.recursive else None, self.refined_bounder)
        return x_hat, state_set, decision

    def prediction(self, state_set: Box, decision: Decision) -> Box:
        """Returns the prior of the next step: predict(X̄, u) when recursive, else the whole space."""
        if not self.recursive:
            return _whole_space(state_set.lower.shape)
        return self.predict(state_set, decision.applied_control)

    def estimate_prediction(self, x_hat: jax.Array, decision: Decision) -> tuple:
        """Returns the next step's estimate prior (predict_estimate(x̂, u), True), or (x̂, False) without smoothing."""
        if not self.smoothing:
            return x_hat, jnp.array(False)
        return self.predict_estimate(x_hat, decision.applied_control).astype(x_hat.dtype), jnp.array(True)

    def no_prior(self, observation) -> Box:
        """Returns the prior of a first step: the whole space, in X̄'s shape."""
        return _whole_space(jax.eval_shape(lambda y: self.control_step(y, 0.0)[1].lower, observation).shape)

    def rollout(self, x0: jax.Array, key: jax.Array, num_steps: int) -> Trajectory:
        """Returns the trajectory of `num_steps` steps from the true initial state x0."""
        y0 = self.observe(x0, key)
        attack_state = self.attack.init(y0.shape[0])

        def step(carry, k):
            x, attack_state, prior, estimate_prior, key = carry
            key, k_obs, k_dist = jax.random.split(key, 3)
            t = k * self.sampling_time
            y = self.observe(x, k_obs)
            y_tilde, attack_state = self.attack.perturb(y, attack_state, t)
            x_hat, state_set, decision = self.control_step(y_tilde, t, prior, estimate_prior)
            d = self.disturbance(k_dist)
            x_next = self.dynamics(x, decision.applied_control, d)
            carry = (x_next, attack_state, self.prediction(state_set, decision),
                     self.estimate_prediction(x_hat, decision), key)
            return carry, (x, y, y_tilde, x_hat, state_set, decision, d)

        x_hat_shape = jax.eval_shape(lambda y: self.control_step(y, 0.0)[0], y0)
        no_estimate_prior = (jnp.zeros(x_hat_shape.shape, x_hat_shape.dtype), jnp.array(False))
        (x_last, *_), out = jax.lax.scan(step, (x0, attack_state, self.no_prior(y0), no_estimate_prior, key),
                                         jnp.arange(num_steps))
        states, ys, y_tildes, x_hats, sets, decisions, ds = out
        states = jnp.concatenate([states, x_last[None]], axis=0)
        return Trajectory(states, ys, y_tildes, x_hats, sets, decisions, ds)

    def batch_rollout(self, x0s: jax.Array, keys: jax.Array, num_steps: int) -> Trajectory:
        """Returns rollouts from each of x0s (B, n) with keys (B, 2): leaves gain a leading B."""
        return jax.vmap(lambda x0, key: self.rollout(x0, key, num_steps))(x0s, keys)


def _whole_space(shape) -> Box:
    return Box.tree_unflatten(None, (jnp.full(shape, -jnp.inf), jnp.full(shape, jnp.inf)))
