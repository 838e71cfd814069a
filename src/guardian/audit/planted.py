"""Planted bugs (`plant_bug`, `--planted-bug`): deliberately unsound copies of GUARDIAN — X̄ shrunk to
half its width about its centre, the disturbance dropped from the enclosure, V shifted up — on which
a campaign that can fire reports guarantee failures (the audit still judges by the true X̄, D and V).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax

from guardian.filters import GuardianFilter
from guardian.sets import Box

PLANTED_BUGS = ("shrunk_state_set", "disturbance_dropped", "value_shifted_up")
VALUE_SHIFT = 0.05  # "value_shifted_up": the filter's V + this (units of V)


@dataclass(frozen=True, eq=False)
class ShrunkStateSetFilter(GuardianFilter):
    """A planted bug: GUARDIAN acting on X̄ shrunk to half its width about its centre."""

    def refined_step(self, state_set: Box, aux, u_nominal: jax.Array, refine=None) -> tuple:
        """Returns GuardianFilter.refined_step on the shrunk sets, with the sets as given (not shrunk)."""
        def shrunk(given: Box, given_aux) -> tuple:
            quarter = 0.25 * given.width
            return Box.tree_unflatten(None, (given.center - quarter, given.center + quarter)), (given, given_aux)

        shrunk_refine = None if refine is None else (lambda: shrunk(*refine()))
        _, (given, aux), decision = super().refined_step(*shrunk(state_set, aux), u_nominal, shrunk_refine)
        return given, aux, decision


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
