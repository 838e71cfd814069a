"""`Guardian`: the runtime filter for one's own system — observation in, safe control out.

    guardian = Guardian(filter, bounder, eps, observation_dim)
    decision = guardian.step(observation, u_nominal)

One jitted function does the per-step work (verified bounds X̄, then the filter). Faults never
crash the loop and never pass u_nominal unchecked: an observation that is not finite or has the
wrong shape, or a bounder that raises, gives the filter's fallback over the widest plausible
set (the whole grid), with the fault recorded in the Decision.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from guardian.bounds import StateBounder, bounded_decision
from guardian.filters.base import (FAULT_BOUNDER_ERROR, FAULT_INVALID_OBSERVATION, Decision,
                                   SafetyFilter)
from guardian.filters.guardian import GuardianFilter
from guardian.sets import Box

log = logging.getLogger(__name__)


def use_synchronous_dispatch() -> None:
    """Makes JAX run CPU computations on the calling thread (`jax_cpu_enable_async_dispatch`
    off). A control loop waits for every step's result anyway; with asynchronous dispatch XLA hands
    programs to a worker thread, which adds some tens of µs per call on a busy 2-core CPU (the
    scalar step: 0.06 -> 0.03 ms; CROWN on the 12-input 2x256 MLP: 138 -> 60 µs). The `guardian`
    command calls this; call it at start-up in your own loop. Idempotent."""
    jax.config.update("jax_cpu_enable_async_dispatch", False)


@dataclass(eq=False)
class Guardian:
    """GUARDIAN around a state bounder: `step(observation, u_nominal) -> Decision`.

    `safety_filter` is usually a GuardianFilter; `eps` the attack budget (scalar or per input);
    `observation_dim` the estimator's input size n_y (checked at every step); `refined_bounder`,
    optional, a tighter bounder (e.g. `bounder.with_method("bab")`) used only on the steps that
    would intervene (`guardian.bounds.bounded_decision`), inside the same jitted step.
    """

    safety_filter: SafetyFilter
    bounder: StateBounder
    eps: float | np.ndarray
    observation_dim: int
    refined_bounder: StateBounder | None = None
    _step: object = field(init=False, repr=False)
    _fallback: object = field(init=False, repr=False)

    def __post_init__(self):
        eps = np.asarray(self.eps, dtype=float)
        if np.isnan(eps).any() or (eps < 0).any():
            raise ValueError(f"eps must be >= 0, got {self.eps}")
        if eps.ndim not in (0, 1) or (eps.ndim == 1 and eps.shape != (self.observation_dim,)):
            raise ValueError(f"eps must be a scalar or shape ({self.observation_dim},), got {eps.shape}")

        def step(observation, u_nominal):
            return bounded_decision(self.safety_filter, self.bounder, observation, self.eps, u_nominal,
                                    refined_bounder=self.refined_bounder)[1]

        self._step = jax.jit(step)
        self._fallback = jax.jit(self._widest_set_step)

    def _widest_set_step(self, u_nominal):
        """Returns the Decision for X̄ = the whole grid (or an invalid set the filter replaces)."""
        if isinstance(self.safety_filter, GuardianFilter):
            widest = self.safety_filter.value_fn.grid.box
        else:
            dim = getattr(getattr(self.safety_filter, "system", None), "state_dim", 1)
            widest = Box.tree_unflatten(None, (jnp.full(dim, jnp.nan), jnp.full(dim, jnp.nan)))
        return self.safety_filter.step(widest, u_nominal)

    def _faulted(self, u_nominal, code: int) -> Decision:
        decision = self._fallback(jnp.asarray(u_nominal, jnp.float32))
        return dataclasses.replace(decision, intervened=jnp.asarray(True), fault=decision.fault | code)

    def step(self, observation, u_nominal) -> Decision:
        """Returns the Decision for one received observation (shape (n_y,)) and nominal control
        (shape (m,), or a scalar for m = 1; the Decision's controls have its shape)."""
        observation = np.asarray(observation, dtype=np.float32)
        if observation.shape != (self.observation_dim,) or not np.isfinite(observation).all():
            log.warning("invalid observation (shape %s): fallback control", observation.shape)
            return self._faulted(u_nominal, FAULT_INVALID_OBSERVATION)
        try:
            return self._step(observation, jnp.asarray(u_nominal, jnp.float32))
        except Exception as error:  # a bounder fault must not crash the control loop
            log.error("state bounder failed (%s): fallback control", error)
            return self._faulted(u_nominal, FAULT_BOUNDER_ERROR)
