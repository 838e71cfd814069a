import jax
import jax.numpy as jnp
import numpy as np
import pytest

from guardian.bounds import MonotoneBounder
from guardian.filters import GuardianFilter, fault_names
from guardian.reach import Grid, ValueFunction
from guardian.reach.assumptions import MIXED, assumption_maps
from guardian.runtime import Guardian
from guardian.scenarios.scalar import observe, perfect_estimator
from guardian.sets import Box
from guardian.systems import scalar_system

SYSTEM = scalar_system()


def make_guardian(value_fn, bounder=MonotoneBounder(perfect_estimator)):
    return Guardian(GuardianFilter(SYSTEM, value_fn), bounder, eps=0.1, observation_dim=1)


def test_step_filters_like_the_filter_on_the_bounder_set(scalar_value_fn):
    guardian = make_guardian(scalar_value_fn)
    y = np.asarray(observe(jnp.array([-0.97])))
    decision = guardian.step(y, -1.0)
    assert bool(decision.intervened) and float(decision.applied_control) > 0
    assert int(decision.fault) == 0
    safe = guardian.step(np.asarray(observe(jnp.array([0.0]))), 0.5)
    assert not bool(safe.intervened) and float(safe.applied_control) == pytest.approx(0.5)


@pytest.mark.parametrize("observation", [[np.nan], [np.inf], [0.1, 0.2], [[0.1]]])
def test_bad_observations_give_the_fallback_not_a_crash(scalar_value_fn, observation):
    decision = make_guardian(scalar_value_fn).step(np.array(observation), 0.5)
    assert "invalid_observation" in fault_names(int(decision.fault))
    assert bool(decision.intervened) and np.isfinite(float(decision.applied_control))


def test_a_failing_bounder_gives_the_fallback(scalar_value_fn):
    class Broken:
        def estimate(self, y):
            raise RuntimeError("estimator crashed")

        def bounds(self, y, eps):
            raise RuntimeError("verifier crashed")

    decision = make_guardian(scalar_value_fn, Broken()).step(np.array([0.1]), 0.5)
    assert "bounder_error" in fault_names(int(decision.fault)) and bool(decision.intervened)


def test_bad_configuration_is_refused_with_a_clear_error(scalar_value_fn):
    with pytest.raises(ValueError, match="eps"):
        Guardian(GuardianFilter(SYSTEM, scalar_value_fn), MonotoneBounder(perfect_estimator), -0.1, 1)
    with pytest.raises(ValueError, match="eps"):
        Guardian(GuardianFilter(SYSTEM, scalar_value_fn), MonotoneBounder(perfect_estimator), [0.1, 0.1], 1)


def test_assumptions_match_the_papers_analysis_of_the_scalar_system(scalar_value_fn):
    maps = assumption_maps(SYSTEM, scalar_value_fn)
    summary = maps.summary()
    assert summary["assumption_1_holds_at_boundary"]
    x = scalar_value_fn.grid.coordinates(0)
    mixed = x[np.asarray(maps.direction)[:, 0] == MIXED]  # one input: direction (nodes, 1)
    # the paper: N(∂Ω*) = (-inf, -0.02] ∪ [0.02, inf); only the kink of V at 0 is excluded
    assert mixed.size > 0 and np.all(np.abs(mixed) <= 0.02)
    assert bool(maps.assumption_2(Box(np.array([-1.0]), np.array([-0.3]))))
    assert bool(maps.assumption_2(Box(np.array([0.2]), np.array([0.995]))))
    # a set reaching past Ω̄* on both sides has no single safe direction
    assert not bool(maps.assumption_2(Box(np.array([-0.995]), np.array([0.995]))))


def test_step_takes_a_vector_control_and_its_faults_keep_the_shape():
    from guardian.nn.network import Dense, Network
    from guardian.systems import unicycle_system
    from guardian.verify import CrownBounder

    system = unicycle_system()
    grid = Grid((-1.25, -1.25, -3.5), (1.25, 1.25, 3.5), (11, 11, 15))
    value_fn = ValueFunction(grid, jnp.reshape(jax.vmap(system.constraint)(grid.nodes().reshape(-1, 3)), grid.shape))
    bounder = CrownBounder(Network((Dense(jnp.eye(3), jnp.zeros(3)),), (3,)), jnp.full(3, 0.01))
    guardian = Guardian(GuardianFilter(system, value_fn, num_controls=5, num_refine=3), bounder, 0.02, 3)
    passing = guardian.step(np.zeros(3), np.array([0.5, 0.2]))
    assert passing.applied_control.shape == (2,) and not bool(passing.intervened)
    np.testing.assert_allclose(np.asarray(passing.applied_control), [0.5, 0.2], rtol=1e-6)
    at_the_wall = guardian.step(np.array([0.97, 0.0, 0.0]), np.array([1.0, 0.0]))  # heading into x = 1
    assert bool(at_the_wall.intervened) and float(at_the_wall.applied_control[0]) < 1.0
    faulted = guardian.step(np.array([np.nan, 0.0, 0.0]), np.array([1.0, 0.0]))
    assert "invalid_observation" in fault_names(int(faulted.fault))
    assert faulted.applied_control.shape == (2,) and np.all(np.isfinite(np.asarray(faulted.applied_control)))
