"""The authors' sampled Φ, for comparison only: a lattice of states × disturbances, not a bound.

Φ_sampled(X̄, u) = min over s on a `num_states`-per-dimension lattice of X̄ and d on a
`num_disturbances`-per-dimension lattice of D of V(f(s, u, d)). It can call a control safe
when some state in X̄ between the lattice points is not: `guardian.filters.GuardianFilter`
(enclosure + exact box minimum) is the sound default.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from guardian.filters.guardian import GuardianFilter
from guardian.sets import Box


@dataclass(frozen=True, eq=False)
class SampledGuardianFilter(GuardianFilter):
    """GUARDIAN with the authors' sampled Φ (unsound): same search, Φ from lattice samples."""

    num_states: int = 15
    num_disturbances: int = 15

    def phis(self, state_set: Box, controls: jax.Array) -> jax.Array:
        """Returns, per control (controls (K, m), or (K,) for m = 1), the minimum of V(f(s, u, d))
        over the state and disturbance lattices, shape (K,)."""
        states = state_set.lattice(self.num_states)
        disturbances = self.system.disturbance.lattice(self.num_disturbances)

        def phi(u):
            successors = jax.vmap(lambda s: jax.vmap(lambda d: self.system.step(s, u, d))(disturbances))(states)
            return jnp.min(jax.vmap(self.value_fn.interpolate)(successors.reshape(-1, states.shape[1])))

        return jax.vmap(phi)(self.system.as_controls(controls))

    def _search_score(self, state_set: Box, controls: jax.Array) -> tuple:
        """Returns (the u* search's score (K,), the successor boxes clipped to the grid): the sampled Φ,
        or where every one is -inf, min V over the clipped successor boxes (computed only then)."""
        phis = self.phis(state_set, controls)
        _, inside = self._clipped_successors(state_set, controls)
        fallback = lambda: self.value_fn.min_over_boxes(inside)
        return jax.lax.cond(jnp.max(phis) > -jnp.inf, lambda: phis, fallback), inside
