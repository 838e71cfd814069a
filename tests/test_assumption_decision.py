"""Assumption 2 is recorded in the Decision at every intervention of a filter given assumption maps."""
import jax
import jax.numpy as jnp
import numpy as np

from guardian.filters import ASSUMPTION_FAILED, ASSUMPTION_HELD, ASSUMPTION_NOT_CHECKED, GuardianFilter
from guardian.reach import Grid, SolverConfig, solve_discrete
from guardian.reach.assumptions import assumption_maps
from guardian.sets import Box
from guardian.systems.scalar import scalar_system


def test_decision_carries_assumption_2_at_interventions_only():
    system = scalar_system()
    value_fn, _ = solve_discrete(system, Grid((-1.2,), (1.2,), (241,)), SolverConfig(num_controls=11))
    maps = assumption_maps(system, value_fn)
    checked = jax.jit(GuardianFilter(system, value_fn, assumptions=maps).step)
    unchecked = jax.jit(GuardianFilter(system, value_fn).step)
    cases = {  # X̄, u_nominal -> expected status
        (-0.2, 0.2, 0.0): ASSUMPTION_NOT_CHECKED,  # Φ >= 0: no intervention
        (-0.99, -0.5, -1.0): ASSUMPTION_HELD,  # near one edge: one safe direction
        (-0.995, 0.995, 1.0): ASSUMPTION_FAILED,  # spans both edges: no single safe direction
    }
    for (lo, hi, u), expected in cases.items():
        box = Box(np.array([lo]), np.array([hi]))
        decision = checked(box, jnp.float32(u))
        assert bool(decision.intervened) == (expected != ASSUMPTION_NOT_CHECKED)
        assert int(decision.assumption_2) == expected
        if bool(decision.intervened):  # the same check as the offline maps
            assert int(decision.assumption_2) == (ASSUMPTION_HELD if maps.assumption_2(box) else ASSUMPTION_FAILED)
        assert int(unchecked(box, jnp.float32(u)).assumption_2) == ASSUMPTION_NOT_CHECKED
