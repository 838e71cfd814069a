"""The filter interface: `step(state_set, u_nominal) -> Decision`, and the pass-through filter."""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from guardian.sets import Box

# Fault codes (bit flags) carried by a Decision. Any nonzero code means the nominal control was
# not passed on the filter's normal path: the filter applied its documented fallback.
FAULT_NONE = 0
FAULT_INVALID_STATE_SET = 1  # NaN bounds or lower > upper: the whole grid was used as X̄
FAULT_OFF_GRID = 2  # X̄ (or its successors) leaves the value function's grid: Φ = -inf
FAULT_INVALID_NOMINAL = 4  # the nominal control was NaN or infinite
FAULT_CBF_INFEASIBLE = 8  # a CBF program had no feasible u: its max-slack control was applied
FAULT_INCONSISTENT_STATE_SET = 16  # the bounds missed the prediction of the last X̄ (guardian.sim): bounds used
FAULT_INVALID_OBSERVATION = 64  # NaN/Inf or wrong shape (guardian.runtime): X̄ = the whole grid
FAULT_BOUNDER_ERROR = 128  # the estimator or verifier raised (guardian.runtime): X̄ = the whole grid
FAULT_NAMES = {
    FAULT_INVALID_STATE_SET: "invalid_state_set",
    FAULT_OFF_GRID: "off_grid",
    FAULT_INVALID_NOMINAL: "invalid_nominal",
    FAULT_CBF_INFEASIBLE: "cbf_infeasible",
    FAULT_INCONSISTENT_STATE_SET: "inconsistent_state_set",
    FAULT_INVALID_OBSERVATION: "invalid_observation",
    FAULT_BOUNDER_ERROR: "bounder_error",
}


# Decision.assumption_2: the paper's Assumption 2 (Theorem 1's condition) checked at X̄ at an intervention
ASSUMPTION_NOT_CHECKED = -1  # no intervention, or the filter has no assumption maps
ASSUMPTION_FAILED = 0
ASSUMPTION_HELD = 1


# Decision.bound_method: index into BOUND_METHODS of the method that produced the step's X̄ (-1: not recorded)
BOUND_METHODS = ("point", "exact", "ibp", "crown", "alpha-crown", "bab", "forward", "camera-model")
BOUND_METHOD_NOT_RECORDED = -1


def bound_method_code(name: str) -> int:
    """Returns the Decision.bound_method code of a state bounder's method name (-1 for an unknown name)."""
    return BOUND_METHODS.index(name) if name in BOUND_METHODS else BOUND_METHOD_NOT_RECORDED


def fault_names(code: int) -> list[str]:
    """Returns the names of the fault bits set in `code`."""
    return [name for bit, name in FAULT_NAMES.items() if int(code) & bit]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Decision:
    """What a filter did at one step: the two controls have u_nominal's shape ((m,), or a scalar
    for m = 1); every other field is a scalar array.

    `phi_nominal` = Φ(X̄, u_nominal), `phi_applied` = Φ(X̄, applied_control); NaN where the
    filter does not evaluate Φ (the pass-through). `fault` holds FAULT_* bits. `assumption_2` is
    ASSUMPTION_HELD / ASSUMPTION_FAILED where the filter checked Assumption 2 at X̄ (at an
    intervention, given assumption maps), else ASSUMPTION_NOT_CHECKED. `bound_method` indexes
    BOUND_METHODS: the verification method whose X̄ the decision was made on (set by the loop;
    -1 where the filter was called directly).
    """

    applied_control: jax.Array
    nominal_control: jax.Array
    phi_nominal: jax.Array
    phi_applied: jax.Array
    intervened: jax.Array
    fault: jax.Array
    assumption_2: jax.Array = field(default_factory=lambda: np.int32(ASSUMPTION_NOT_CHECKED))
    bound_method: jax.Array = field(default_factory=lambda: np.int32(BOUND_METHOD_NOT_RECORDED))


class SafetyFilter:
    """A filter maps (state set X̄, nominal control) to a Decision; `step` must be jit-able.

    `uses_state_set` is False for filters that act on the point estimate alone: the loop then
    hands them the zero-width box at x̂.
    """

    uses_state_set: bool = True

    def step(self, state_set: Box, u_nominal: jax.Array) -> Decision:
        """Returns the filter's Decision for this step."""
        raise NotImplementedError

    def refined_step(self, state_set: Box, aux, u_nominal: jax.Array, refine=None) -> tuple:
        """Returns (X̄, aux, Decision): the Decision on `state_set` (with `aux`, any pytree, passed
        through), or, where that Decision intervenes and `refine` is given, the Decision on the set of
        refine() -> (a tighter X̄', its aux'), computed only on those steps (under vmap: on all).
        The anytime refinement policy of `guardian.bounds.bounded_decision`."""
        decision = self.step(state_set, u_nominal)
        if refine is None:
            return state_set, aux, decision

        def refined():
            tighter, tighter_aux = refine()
            return tighter, tighter_aux, self.step(tighter, u_nominal)

        return jax.lax.cond(jnp.any(decision.intervened), refined, lambda: (state_set, aux, decision))


@dataclass(frozen=True)
class PassThrough(SafetyFilter):
    """The unfiltered loop: applies u_nominal clipped to [u_lo, u_hi] (scalars, or shape (m,));
    never evaluates Φ."""

    control_lower: float | np.ndarray
    control_upper: float | np.ndarray
    uses_state_set = False

    def step(self, state_set, u_nominal):
        u = jnp.clip(jnp.asarray(u_nominal, dtype=jnp.float32), self.control_lower, self.control_upper)
        nan = jnp.full((), jnp.nan, dtype=u.dtype)
        return Decision(u, jnp.asarray(u_nominal, u.dtype), nan, nan,
                        jnp.zeros((), bool), jnp.zeros((), jnp.int32))
