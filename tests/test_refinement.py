"""The anytime refinement policy: CROWN's X̄ on every step, the tight X̄ only where CROWN's would intervene."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_verify_soundness import _mlp

from guardian import Guardian
from guardian.bounds import bounded_decision
from guardian.filters import GuardianFilter
from guardian.filters.base import SafetyFilter, bound_method_code
from guardian.nn import Network, Normalization
from guardian.reach import Grid, SolverConfig, solve_discrete
from guardian.sim import ClosedLoop
from guardian.systems import scalar_system
from guardian.verify import CrownBounder

EPS = 0.25
SYSTEM = scalar_system()


@pytest.fixture(scope="module")
def setup():
    value_fn, _ = solve_discrete(SYSTEM, Grid((-1.5,), (1.5,), (301,)), SolverConfig())
    hidden = _mlp(jax.random.PRNGKey(11), [2, 12, 12, 1], "relu")
    net = Network(hidden.layers + (Normalization(jnp.array(0.5), jnp.array(0.0)),), (2,))
    crown = CrownBounder(net, jnp.array([0.02]))
    tight = crown.with_method("bab", rounds=4, batch=8)
    safety_filter = GuardianFilter(SYSTEM, value_fn)
    decide = jax.jit(lambda y, refined: bounded_decision(safety_filter, crown, y, EPS, jnp.float32(1.0),
                                                         refined_bounder=tight if refined else None),
                     static_argnums=1)
    return crown, jax.jit(lambda y: tight.bounds(y, EPS)), safety_filter, decide


def _observations():
    a, b = np.meshgrid(np.linspace(-2.0, 2.0, 11), np.linspace(-2.0, 2.0, 5))
    return np.stack([a.ravel(), b.ravel()], axis=1).astype(np.float32)


def test_refinement_runs_only_where_crown_would_intervene_and_nests(setup):
    _, tight_bounds, _, decide = setup
    flipped = 0
    for y in _observations():
        crown_set, crown_decision = decide(y, False)
        state_set, decision = decide(y, True)
        if not bool(crown_decision.intervened):
            assert int(decision.bound_method) == bound_method_code("crown")
            np.testing.assert_array_equal(state_set.lower, crown_set.lower)
            assert float(decision.applied_control) == float(crown_decision.applied_control)
        else:
            assert int(decision.bound_method) == bound_method_code("bab")
            assert np.all(np.asarray(state_set.lower) >= np.asarray(crown_set.lower) - 1e-6)
            assert np.all(np.asarray(state_set.upper) <= np.asarray(crown_set.upper) + 1e-6)
            np.testing.assert_allclose(state_set.lower, tight_bounds(y).lower, atol=1e-6)
            flipped += not bool(decision.intervened)
    assert flipped > 0  # somewhere the tight set lets the nominal control pass where CROWN's could not


@settings(max_examples=20, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(a=st.floats(-2.0, 2.0), b=st.floats(-2.0, 2.0))
def test_a_refined_pass_is_safe_for_every_state_of_the_tight_set(setup, a, b):
    _, _, safety_filter, decide = setup
    y = np.array([a, b], np.float32)
    state_set, decision = decide(y, True)
    if bool(decision.intervened):
        return
    assert float(_worst_successor_value(safety_filter.value_fn, state_set, decision.applied_control)) >= -1e-6


@jax.jit
def _worst_successor_value(value_fn, state_set, u):
    """Returns min V(f(x, u, d)) over a 41 x 5 lattice of states of X̄ and disturbances of D."""
    states = jnp.linspace(state_set.lower[0], state_set.upper[0], 41)
    disturbances = jnp.linspace(SYSTEM.disturbance.lower[0], SYSTEM.disturbance.upper[0], 5)
    successors = jax.vmap(lambda x: jax.vmap(lambda d: SYSTEM.step(x[None], u, d[None]))(disturbances))(states)
    return jnp.min(jax.vmap(value_fn.interpolate)(successors.reshape(-1, 1)))


def test_runtime_and_loop_use_the_same_policy(setup):
    crown, _, safety_filter, _ = setup
    tight = crown.with_method("alpha-crown")  # the same plumbing whatever the method; a cheap compile
    decide = jax.jit(lambda y: bounded_decision(safety_filter, crown, y, EPS, jnp.float32(1.0), refined_bounder=tight))
    guardian = Guardian(safety_filter, crown, EPS, observation_dim=2, refined_bounder=tight)
    loop = ClosedLoop(observe=None, attack=None, bounder=crown, nominal=lambda x_hat, t: jnp.float32(1.0),
                      filter=safety_filter, dynamics=None, disturbance=None, eps=EPS, sampling_time=0.1,
                      refined_bounder=tight)
    step = jax.jit(loop.control_step)
    methods = set()
    for y in _observations()[::2]:
        expected = decide(y)[1]
        runtime = guardian.step(y, 1.0)
        _, _, looped = step(y, 0.0)
        for decision in (runtime, looped):
            assert float(decision.applied_control) == pytest.approx(float(expected.applied_control))
            assert int(decision.bound_method) == int(expected.bound_method)
            assert bool(decision.intervened) == bool(expected.intervened)
        methods.add(int(expected.bound_method))
    assert methods == {bound_method_code("crown"), bound_method_code("alpha-crown")}  # both branches were taken


def test_the_filter_refines_inside_its_intervention_branch_as_deciding_twice_would(setup):
    """GuardianFilter.refined_step (the tight X̄ computed inside its intervention branch) returns what the
    reference policy of SafetyFilter.refined_step does: the step on CROWN's X̄, then, where it
    intervened, the step on the tight X̄."""
    crown, _, safety_filter, _ = setup
    tight = crown.with_method("alpha-crown")

    @jax.jit
    def both(y):
        args = (crown.bounds(y, EPS), jnp.int32(0), jnp.float32(1.0), lambda: (tight.bounds(y, EPS), jnp.int32(1)))
        return safety_filter.refined_step(*args), SafetyFilter.refined_step(safety_filter, *args)

    outcomes = set()
    for y in _observations():
        placed, reference = both(y)
        for a, b in zip(jax.tree_util.tree_leaves(placed), jax.tree_util.tree_leaves(reference)):
            np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=1e-6, atol=1e-6)
        outcomes.add((int(placed[1]), bool(placed[2].intervened)))
    assert outcomes == {(0, False), (1, False), (1, True)}  # CROWN passes, the tight set passes, both intervene
