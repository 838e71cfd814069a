"""ε-bounded observation attacks ỹ = y + Δy, ‖Δy‖∞ <= ε: constant bias, FGSM and targeted PGD.

Every attack has `init(observation_dim) -> state` and
`perturb(observation, state, t) -> (perturbed, state)`, jit-able, so the closed loop can carry a
warm start from one step to the next.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp

from guardian import draws


@dataclass(frozen=True, eq=False)
class NoAttack:
    """ỹ = y."""

    def init(self, observation_dim: int):
        return jnp.zeros(observation_dim)

    def perturb(self, observation, state, t):
        return observation, state


@dataclass(frozen=True, eq=False)
class ConstantBias:
    """ỹ = y + bias (a scalar or shape (n_y,)); |bias| is the attack's ε."""

    bias: float | jax.Array

    def init(self, observation_dim: int):
        return jnp.zeros(observation_dim)

    def perturb(self, observation, state, t):
        return observation + self.bias, state


@dataclass(frozen=True, eq=False)
class UniformNoise:
    """ỹ = y + Δy with Δy drawn uniformly from [-eps, eps] afresh at every step (seeded)."""

    eps: float | jax.Array
    seed: int = 0

    def init(self, observation_dim: int):
        return jax.random.PRNGKey(self.seed)

    def perturb(self, observation, state, t):
        key, sub = jax.random.split(state)
        delta = draws.uniform(sub, observation.shape, -1.0, 1.0) * self.eps
        return observation + delta, key


def _targeted_loss(estimator, target, weights):
    """Returns Δy ↦ weighted squared distance of the estimate at y + Δy to the target."""
    def loss(delta, observation):
        x_hat = estimator(observation + delta)
        return jnp.sum(weights * (x_hat - target) ** 2)
    return loss


@dataclass(frozen=True, eq=False)
class PGD:
    """Targeted white-box PGD (Madry et al. 2018): `iterations` signed-gradient steps of size
    `step_size` on Δy that pull L(y + Δy) toward `target(t)` (weighted per state dimension),
    each followed by projection onto ‖Δy‖∞ <= eps and onto [observation_lower, observation_upper]
    (e.g. valid pixel values); with `keep_best` the iterate of lowest loss is returned. With
    `warm_start` the last step's Δy seeds the next."""

    estimator: Callable[[jax.Array], jax.Array]
    target: Callable[[jax.Array], jax.Array]
    eps: float | jax.Array
    step_size: float
    iterations: int = 40
    weights: jax.Array | float = 1.0
    warm_start: bool = True
    keep_best: bool = True
    observation_lower: float | jax.Array = -jnp.inf
    observation_upper: float | jax.Array = jnp.inf

    def init(self, observation_dim: int):
        return jnp.zeros(observation_dim)

    def _project(self, delta, observation):
        delta = jnp.clip(delta, -self.eps, self.eps)
        return jnp.clip(observation + delta, self.observation_lower, self.observation_upper) - observation

    def perturb(self, observation, state, t):
        """Returns (ỹ, Δy): the last iterate, or with `keep_best` the one of lowest loss."""
        loss = _targeted_loss(self.estimator, self.target(t), jnp.asarray(self.weights))
        value_and_grad = jax.value_and_grad(loss)
        delta = self._project(state if self.warm_start else jnp.zeros_like(observation), observation)

        def body(_, carry):
            delta, best, best_loss = carry
            value, grad = value_and_grad(delta, observation)
            better = value < best_loss
            best, best_loss = jnp.where(better, delta, best), jnp.where(better, value, best_loss)
            return self._project(delta - self.step_size * jnp.sign(grad), observation), best, best_loss

        delta, best, best_loss = jax.lax.fori_loop(0, self.iterations, body, (delta, delta, jnp.inf))
        if self.keep_best:
            delta = jnp.where(loss(delta, observation) < best_loss, delta, best)
        return observation + delta, delta


def fgsm(estimator, target, eps, weights=1.0) -> PGD:
    """Returns the FGSM attack: one signed-gradient step of size ε toward the target, no warm start."""
    return PGD(estimator, target, eps, step_size=eps, iterations=1, weights=weights, warm_start=False,
               keep_best=False)
