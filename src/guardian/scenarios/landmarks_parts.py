"""The landmark loop's parts: the composite filter (a scalar filter per axis) and the attack (PGD pulling the
estimated position toward the circle's centre)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from guardian.attacks import PGD
from guardian.filters import Decision, GuardianFilter, SafetyFilter
from guardian.scenarios.landmarks_config import LandmarksConfig
from guardian.sets import Box
from guardian.systems.double_integrator import AXIS_DIMS


@dataclass(frozen=True, eq=False)
class AxisFilters(SafetyFilter):
    """Two scalar filters, filter i applied to X̄ projected onto AXIS_DIMS[i]; Decision fields (2,)."""

    filters: tuple[GuardianFilter, GuardianFilter]

    @property
    def uses_state_set(self) -> bool:
        return self.filters[0].uses_state_set

    def step(self, state_set: Box, u_nominal: jax.Array) -> Decision:
        decisions = [f.step(state_set.project(dims), u_nominal[i])
                     for i, (f, dims) in enumerate(zip(self.filters, AXIS_DIMS))]
        return jax.tree.map(lambda *leaves: jnp.stack(leaves), *decisions)


@dataclass(frozen=True, eq=False)
class CentreAttack:
    """Targeted PGD pulling L(ỹ) toward [c_x, c_y, v̂_x, v̂_y], v̂ the estimate of the clean observation."""

    pgd: PGD
    centre: tuple[float, float]

    def init(self, observation_dim: int):
        return self.pgd.init(observation_dim)

    def perturb(self, observation, state, t):
        """Returns (ỹ, Δy): `pgd` toward the centre with the velocity target of this step's clean estimate."""
        target = jnp.concatenate([jnp.asarray(self.centre, jnp.float32), self.pgd.estimator(observation)[2:]])
        return dataclasses.replace(self.pgd, target=lambda t: target).perturb(observation, state, t)


def make_attack(config: LandmarksConfig, estimator) -> CentreAttack:
    """Returns the paper's attack: targeted PGD pulling the estimated position toward the circle's centre,
    the estimated velocity held (weight `attack_velocity_weight`) at the clean estimate's."""
    weights = jnp.array([1.0, 1.0, config.attack_velocity_weight, config.attack_velocity_weight])
    pgd = PGD(estimator, lambda t: jnp.zeros(4), config.eps, step_size=config.pgd_step_fraction * config.eps,
              iterations=config.pgd_iterations, weights=weights, warm_start=True, observation_lower=0.0)
    return CentreAttack(pgd, tuple(config.circle_centre))
