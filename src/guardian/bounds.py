"""State bounds from an estimator: the `StateBounder` interface and exact bounds for monotone ones.

A StateBounder turns a received observation ỹ and an attack budget ε into the box X̄ of the
paper's eq. (gdn_nnv): the estimator's output bounds over {y : ‖y - ỹ‖∞ <= ε}, inflated by the
estimator's calibrated error e_x̂. `guardian.verify.CrownBounder` is the CROWN-based one.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from guardian.filters.base import FAULT_INCONSISTENT_STATE_SET, Decision, SafetyFilter, bound_method_code
from guardian.nn.network import Network
from guardian.sets import Box
from guardian.systems.base import pad_outward
from guardian.verify.rounding import node_rounding_errors, step_outward


class StateBounder(Protocol):
    """Maps an observation (shape (n_y,)) to an estimate x̂ (n,) and a state set X̄ (a Box); `method`,
    optional, names how (one of guardian.filters.base.BOUND_METHODS, recorded in each Decision)."""

    method: str

    def estimate(self, observation: jax.Array) -> jax.Array:
        """Returns x̂ = L(observation), shape (n,)."""

    def bounds(self, observation: jax.Array, eps) -> Box:
        """Returns X̄ ⊇ {L(y) : ‖y - observation‖∞ <= eps} inflated by e_x̂."""


def check_observation(observation, eps, observation_dim: int | None = None):
    """Returns (observation, eps) as arrays after API-boundary checks; raises ValueError."""
    observation = np.atleast_1d(np.asarray(observation, dtype=float))
    eps_array = np.asarray(eps, dtype=float)
    if observation.ndim != 1:
        raise ValueError(f"observation must be 1-D, got shape {observation.shape}")
    if observation_dim is not None and observation.shape[0] != observation_dim:
        raise ValueError(f"observation must have shape ({observation_dim},), got {observation.shape}")
    with np.errstate(over="ignore"):
        if not np.isfinite(observation.astype(np.float32)).all():
            raise ValueError(f"observation must be finite in float32, got {observation}")
        if (np.isfinite(eps_array) & ~np.isfinite(eps_array.astype(np.float32))).any():
            raise ValueError(f"eps must be representable in float32 (or inf), got {eps}")
    if eps_array.ndim > 1 or (eps_array.ndim == 1 and eps_array.shape != observation.shape):
        raise ValueError(f"eps must be a scalar or shape {observation.shape}, got {eps_array.shape}")
    if np.isnan(eps_array).any() or (eps_array < 0).any():
        raise ValueError(f"eps must be >= 0, got {eps}")
    return observation, eps_array


@dataclass(frozen=True, eq=False)
class MonotoneBounder:
    """Exact bounds for a scalar, nondecreasing estimator L: X̄ = [L(ỹ - ε), L(ỹ + ε)] ± e_x̂.

    `estimator` maps shape (1,) to (1,); `estimator_error` is e_x̂ >= 0 (shape (1,) or scalar).
    In float32, ỹ ∓ ε and L itself round. For a `guardian.nn.Network` L the ends are taken one
    float32 step outside ỹ ∓ ε (so the interval holds every real and float32 point of the ball) and
    the box is padded by twice the bound F on L's float32 forward error there
    (`guardian.verify.rounding.node_rounding_errors`, the bound `output_bounds` uses: L's value at an
    end and at a point of the ball each err by at most F). For any other L, whose arithmetic is not
    known, it is padded by `pad_outward` (1e-6 relative; unpadded bounds missed the true state by up
    to 3.6e-7 under a ±ε bias).
    """

    estimator: Callable[[jax.Array], jax.Array]
    estimator_error: float = 0.0
    method = "exact"

    def estimate(self, observation):
        return self.estimator(jnp.atleast_1d(observation))

    def bounds(self, observation, eps):
        y = jnp.atleast_1d(observation)
        if not isinstance(self.estimator, Network):
            lower, upper = self.estimator(y - eps), self.estimator(y + eps)
            return pad_outward(Box.tree_unflatten(None, (lower - self.estimator_error, upper + self.estimator_error)))
        ball = Box.tree_unflatten(None, (step_outward(y - eps, -jnp.inf), step_outward(y + eps, jnp.inf)))
        forward_error = 2 * node_rounding_errors(self.estimator, ball)[-1][0].reshape(-1)
        lower = self.estimator(ball.lower) - forward_error - self.estimator_error
        upper = self.estimator(ball.upper) + forward_error + self.estimator_error
        return Box.tree_unflatten(None, (step_outward(lower, -jnp.inf), step_outward(upper, jnp.inf)))


@dataclass(frozen=True, eq=False)
class PointBounder:
    """The bounder of the standard HJ filter: X̄ = {x̂}, no account of ε or estimator error."""

    estimator: Callable[[jax.Array], jax.Array]
    method = "point"

    def estimate(self, observation):
        return self.estimator(observation)

    def bounds(self, observation, eps):
        x_hat = self.estimator(observation)
        return Box.tree_unflatten(None, (x_hat, x_hat))


def bounded_state_set(bounder: StateBounder, observation, eps, prior: Box | None = None) -> tuple[Box, jax.Array]:
    """Returns (X̄, inconsistent): bounds(observation, eps) ∩ prior, or the bounds alone (inconsistent
    True) where the intersection is empty (an assumption failed, e.g. the error bound was exceeded)."""
    state_set = bounder.bounds(observation, eps)
    if prior is None:
        return state_set, jnp.asarray(False)
    narrowed = state_set.intersect(prior)
    inconsistent = ~narrowed.is_valid()
    return Box.tree_unflatten(None, (jnp.where(inconsistent, state_set.lower, narrowed.lower),
                                     jnp.where(inconsistent, state_set.upper, narrowed.upper))), inconsistent


def bounded_decision(safety_filter: SafetyFilter, bounder: StateBounder, observation, eps, u_nominal,
                     prior: Box | None = None, refined_bounder: StateBounder | None = None) -> tuple[Box, Decision]:
    """Returns (X̄, Decision): the filter's decision on X̄ = `bounded_state_set`; where it intervenes and
    `refined_bounder` is given (a tighter method of the same soundness), the decision on the refined X̄.

    The anytime refinement policy: cheap bounds on every step, tight ones only on the steps that
    would otherwise intervene. The Decision records the method of its X̄ (`bound_method`) and
    FAULT_INCONSISTENT_STATE_SET where X̄ ∩ prior was empty. The filter's `refined_step` places the
    refinement (GuardianFilter: inside its intervention branch, so a passing step runs CROWN and one
    Φ alone). Jit-able; under vmap both branches run.
    """
    def state_set_of(bounder_) -> tuple:
        state_set, inconsistent = bounded_state_set(bounder_, observation, eps, prior)
        return state_set, (inconsistent, jnp.int32(bound_method_code(getattr(bounder_, "method", ""))))

    refine = None if refined_bounder is None else (lambda: state_set_of(refined_bounder))
    state_set, (inconsistent, method), decision = safety_filter.refined_step(*state_set_of(bounder), u_nominal, refine)
    fault = decision.fault | jnp.where(inconsistent, FAULT_INCONSISTENT_STATE_SET, 0).astype(decision.fault.dtype)
    return state_set, dataclasses.replace(decision, fault=fault, bound_method=method)
