"""`CrownBounder`: the verified state bounds X̄ = CROWN(estimator, ε-ball around y) inflated by e."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from guardian.nn.network import Network, forward_flat
from guardian.sets import Box
from guardian.verify.methods import JITTABLE_METHODS, output_bounds


def _is_concrete(value) -> bool:
    return not isinstance(value, jax.core.Tracer)


@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True)
class CrownBounder:
    """State bounds from a network estimator x̂ = network(y) with calibrated error `estimator_error` (n,).

    Implements the StateBounder interface: `estimate(observation)` and `bounds(observation, eps)`.
    Observations are flattened network inputs (input_size,); eps >= 0 is a scalar or one radius
    per input. `method` is one of `JITTABLE_METHODS` ("crown", the default; "ibp", "alpha-crown",
    "bab"), with `budget` its keyword arguments as (name, value) pairs (e.g. (("rounds", 4),) for
    "bab"); all jit (`jax.jit(bounder.bounds)`) and vmap. Concrete arguments are validated (ValueError for a NaN observation, a negative or
    NaN eps, a wrong shape, or bounds that come out NaN: a NaN weight, float32 overflow); under jit
    nothing can raise, and a NaN observation or eps, or a negative eps, gives a Box whose bounds
    are all NaN, which the filter treats as a fault.
    """

    network: Network
    estimator_error: jax.Array
    method: str = "crown"
    budget: tuple = ()

    def __post_init__(self):
        if self.method not in JITTABLE_METHODS:
            raise ValueError(f"CrownBounder: method must be one of {list(JITTABLE_METHODS)} (milp is an offline "
                             f"reference: guardian.verify.output_bounds), got {self.method!r}")
        object.__setattr__(self, "budget", tuple((str(k), v) for k, v in dict(self.budget).items()))
        error = jnp.asarray(self.estimator_error, dtype=jnp.float32)
        if error.shape != (self.network.output_size,):
            raise ValueError(f"CrownBounder: estimator_error must have shape ({self.network.output_size},), got {error.shape}")
        if _is_concrete(error) and not (np.isfinite(np.asarray(error)).all() and (np.asarray(error) >= 0).all()):
            raise ValueError(f"CrownBounder: estimator_error must be finite and >= 0, got {np.asarray(error)}")
        object.__setattr__(self, "estimator_error", error)

    def tree_flatten(self):
        return (self.network, self.estimator_error), (self.method, self.budget)

    @classmethod
    def tree_unflatten(cls, aux, children):
        bounder = object.__new__(cls)
        object.__setattr__(bounder, "network", children[0])
        object.__setattr__(bounder, "estimator_error", children[1])
        object.__setattr__(bounder, "method", aux[0])
        object.__setattr__(bounder, "budget", aux[1])
        return bounder

    def with_method(self, method: str, **budget) -> "CrownBounder":
        """Returns the same bounder (network, estimator_error) with another method and budget."""
        return CrownBounder(self.network, self.estimator_error, method, tuple(budget.items()))

    @property
    def state_dim(self) -> int:
        """Returns n, the number of estimated state dimensions."""
        return self.network.output_size

    def estimate(self, observation: jax.Array) -> jax.Array:
        """Returns the state estimate x̂ = network(observation), shape (n,)."""
        return forward_flat(self.network, self._check_observation(observation))

    def bounds(self, observation: jax.Array, eps) -> Box:
        """Returns the box X̄ = bounds of network over Box(observation - eps, observation + eps), inflated by estimator_error."""
        observation = self._check_observation(observation)
        eps = jnp.broadcast_to(jnp.asarray(eps, dtype=jnp.float32), observation.shape)
        if _is_concrete(eps) and not (np.asarray(eps) >= 0).all():
            raise ValueError(f"CrownBounder.bounds: eps must be >= 0 and not NaN, got {np.asarray(eps)}")
        box = output_bounds(self.network, Box.tree_unflatten(None, (observation - eps, observation + eps)), self.method,
                            **dict(self.budget))
        if _is_concrete(box.lower) and (np.isnan(np.asarray(box.lower)).any() or np.isnan(np.asarray(box.upper)).any()):
            raise ValueError(f"CrownBounder.bounds: the {self.method} bounds are NaN: a NaN weight in the network, or "
                             f"float32 overflow for an observation of magnitude up to "
                             f"{float(np.abs(np.asarray(observation)).max()):.3g} and eps up to {float(np.asarray(eps).max()):.3g}")
        fault = jnp.isnan(observation).any() | ~(eps >= 0).all()  # only reachable under jit
        masked = Box.tree_unflatten(None, (jnp.where(fault, jnp.nan, box.lower), jnp.where(fault, jnp.nan, box.upper)))
        return masked.inflate(self.estimator_error)

    def _check_observation(self, observation) -> jax.Array:
        observation = jnp.asarray(observation, dtype=jnp.float32)
        if observation.shape != (self.network.input_size,):
            raise ValueError(f"CrownBounder: observation must have shape ({self.network.input_size},), got {observation.shape}")
        if _is_concrete(observation) and np.isnan(np.asarray(observation)).any():
            raise ValueError("CrownBounder: observation contains NaN")
        return observation
