"""GuardianFilter with several control inputs (U ⊂ Rᵐ): a 2-input linear system and the unicycle
under an ε-bias attack, passing u_nominal far from the boundary, and m = 1 as the same code."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings, strategies as st

from guardian.attacks import ConstantBias
from guardian.filters import FAULT_INVALID_NOMINAL, GuardianFilter
from guardian.nn.network import Dense, Network
from guardian.reach import Grid, SolverConfig, ValueFunction, solve_discrete
from guardian.sets import Box
from guardian.sim import ClosedLoop
from guardian.systems import LinearSystem, scalar_system, unicycle_system
from guardian.verify import CrownBounder

TS = 0.1
EPS = 0.05  # the attack budget on each observation (the state itself, observed directly)


def coupled_integrator() -> LinearSystem:
    """x⁺ = x + B u + Ts d with inputs that mix the axes, U = [-1, 1]², |d| <= 0.1, safe |x_i| <= 1."""
    return LinearSystem(
        sampling_time=TS, control_lower=np.array([-1.0, -1.0]), control_upper=np.array([1.0, 1.0]),
        disturbance=Box(np.full(2, -0.1), np.full(2, 0.1)),
        A=np.eye(2), B=TS * np.array([[1.0, 0.5], [-0.5, 1.0]]), E=TS * np.eye(2), offset=np.zeros(2),
        safe_box=Box(np.full(2, -1.0), np.full(2, 1.0)))


def identity_bounder(dim: int) -> CrownBounder:
    """The estimator x̂ = y (a one-layer network), verified by CROWN, no estimator error."""
    network = Network((Dense(jnp.eye(dim), jnp.zeros(dim)),), (dim,))
    return CrownBounder(network, jnp.zeros(dim))


@pytest.fixture(scope="module")
def linear():
    system = coupled_integrator()
    value_fn, report = solve_discrete(system, Grid((-1.3, -1.3), (1.3, 1.3), (53, 53)), SolverConfig(num_controls=5))
    assert report.converged
    safety_filter = GuardianFilter(system, value_fn, num_controls=9, num_refine=5)
    # the nominal control drives into a corner; the bias pulls the estimate back toward the centre
    rollout = attacked_rollout(system, safety_filter, -EPS, lambda x_hat, sign: jnp.array([sign, sign]), 60)
    return system, safety_filter, rollout


@pytest.fixture(scope="module")
def unicycle():
    system = unicycle_system(heading_limit=math.pi / 2, disturbance_bound=(0.005, 0.005, 0.005))
    grid = Grid((-1.25, -1.25, -1.8), (1.25, 1.25, 1.8), (21, 21, 13))
    value_fn, report = solve_discrete(system, grid, SolverConfig(num_controls=3, tolerance=5e-4, max_iterations=400))
    assert report.converged
    safety_filter = GuardianFilter(system, value_fn, num_controls=7, num_refine=5)
    # full speed ahead, turning: the nominal control reaches a wall and the heading limit
    rollout = attacked_rollout(system, safety_filter, EPS, lambda x_hat, sign: jnp.array([1.0, 0.4 * sign]), 80)
    return system, safety_filter, rollout


def attacked_rollout(system, safety_filter, bias, nominal, num_steps):
    """Returns the jitted (x0, key, sign) ↦ trajectory of the closed loop with y = x, ỹ = y + sign·bias,
    X̄ = CROWN's bounds of the identity over the ε-box and u_nominal = nominal(x̂, sign)."""
    def rollout(x0, key, sign):
        loop = ClosedLoop(
            observe=lambda x, key: x, attack=ConstantBias(sign * jnp.asarray(bias, jnp.float32)),
            bounder=identity_bounder(system.state_dim), nominal=lambda x_hat, t: nominal(x_hat, sign),
            filter=safety_filter, dynamics=system.step, disturbance=lambda key: system.sample_disturbance(key),
            eps=EPS, sampling_time=system.sampling_time)
        return loop.rollout(x0, key, num_steps)
    return jax.jit(rollout)


_value_at = jax.jit(lambda value_fn, x: value_fn.interpolate(x))  # one program per grid, not op by op


def in_safe_set(value_fn, x) -> bool:
    return bool(_value_at(value_fn, jnp.asarray(x, jnp.float32)) >= 0)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.floats(-0.9, 0.9), st.floats(-0.9, 0.9), st.sampled_from([-1.0, 1.0]), st.integers(0, 2**31 - 1))
def test_the_two_input_system_stays_safe_under_a_bias_attack(linear, x1, x2, sign, seed):
    system, safety_filter, rollout = linear
    x0 = jnp.array([x1, x2], jnp.float32)
    assume(in_safe_set(safety_filter.value_fn, x0))  # Theorem 1's premise: x_0 ∈ Ω*
    trajectory = rollout(x0, jax.random.PRNGKey(seed), jnp.float32(sign))
    assert np.all(np.abs(np.asarray(trajectory.states)) <= 1.0)
    assert bool(np.any(trajectory.decisions.intervened))
    assert trajectory.decisions.applied_control.shape == (60, 2)
    applied = np.asarray(trajectory.decisions.applied_control)
    assert np.all((applied >= -1.0) & (applied <= 1.0))


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.floats(-0.8, 0.8), st.floats(-0.8, 0.8), st.floats(-1.2, 1.2), st.sampled_from([-1.0, 1.0]),
       st.integers(0, 2**31 - 1))
def test_the_unicycle_stays_safe_under_a_bias_attack(unicycle, px, py, theta, sign, seed):
    system, safety_filter, rollout = unicycle
    x0 = jnp.array([px, py, theta], jnp.float32)
    assume(in_safe_set(safety_filter.value_fn, x0))  # Theorem 1's premise: x_0 ∈ Ω*
    trajectory = rollout(x0, jax.random.PRNGKey(seed), jnp.float32(sign))
    c = jax.vmap(system.constraint)(trajectory.states)
    assert np.all(np.asarray(c) >= 0), f"left the safe set: min c = {float(jnp.min(c))}"
    assert bool(np.any(trajectory.decisions.intervened))


def test_the_filter_passes_u_nominal_far_from_the_boundary(linear, unicycle):
    for (system, safety_filter, _), u in [(linear, jnp.array([0.7, -0.3])), (unicycle, jnp.array([0.8, -0.5]))]:
        state_set = Box.from_center(jnp.zeros(system.state_dim), 0.05)
        decision = jax.jit(safety_filter.step)(state_set, u)
        assert not bool(decision.intervened) and int(decision.fault) == 0
        np.testing.assert_array_equal(np.asarray(decision.applied_control), np.asarray(u))
        assert float(decision.phi_nominal) >= 0


def test_an_intervention_returns_the_best_control_of_the_lattice_and_a_vector_decision(linear):
    system, safety_filter, _ = linear
    state_set = Box(jnp.array([0.9, -0.1]), jnp.array([0.98, 0.0]))  # next to the right wall
    u_nominal = jnp.array([1.0, 1.0])  # drives into it
    decision = jax.jit(safety_filter.step)(state_set, u_nominal)
    assert bool(decision.intervened) and decision.applied_control.shape == (2,)
    assert float(decision.phi_applied) >= 0 > float(decision.phi_nominal)
    # no control of a finer lattice is better by more than the search's resolution
    hull = jax.jit(safety_filter.value_fn.safe_hull)(state_set)
    best = float(jnp.max(jax.jit(safety_filter.phis)(hull, system.control_box.lattice(31))))
    assert float(jax.jit(safety_filter.phi)(hull, decision.applied_control)) >= best - 0.02
    assert safety_filter.search_size() == 9 ** 2 + 5 ** 2 + 1


def test_ties_go_to_the_control_nearest_u_nominal_in_euclidean_distance(linear):
    system, safety_filter, _ = linear
    flat = dataclasses.replace(safety_filter, value_fn=ValueFunction(
        safety_filter.value_fn.grid, jnp.ones_like(safety_filter.value_fn.values)))
    state_set = Box.from_center(jnp.zeros(2), 0.01)
    # V is flat, every control ties: u* is the candidate nearest u_nominal, the clipped nominal itself
    safe_control = jax.jit(flat.safe_control)
    np.testing.assert_allclose(np.asarray(safe_control(state_set, jnp.array([0.3, -0.2]))), [0.3, -0.2], atol=1e-6)
    np.testing.assert_allclose(np.asarray(safe_control(state_set, jnp.array([3.0, -0.2]))), [1.0, -0.2], atol=1e-6)
    # where only the lattice's corners tie, the nearest corner wins (not the first in lattice order)
    corners = system.control_box.vertices()
    u_best, _ = jax.jit(flat._best)(state_set, corners, jnp.array([0.9, -0.8]), jnp.asarray(False))
    np.testing.assert_array_equal(np.asarray(u_best), [1.0, -1.0])


def test_a_nonfinite_or_wrongly_sized_nominal_control(linear):
    system, safety_filter, _ = linear
    state_set = Box.from_center(jnp.zeros(2), 0.05)
    decision = jax.jit(safety_filter.step)(state_set, jnp.array([0.2, jnp.nan]))
    assert bool(decision.intervened) and int(decision.fault) & FAULT_INVALID_NOMINAL
    assert np.all(np.isfinite(np.asarray(decision.applied_control)))
    with pytest.raises(ValueError, match="2 element"):
        safety_filter.step(state_set, 0.5)


def _one_input_as_vector(system: LinearSystem) -> LinearSystem:
    """Returns the same system with bounds of shape (1,) and B of shape (n, 1)."""
    return LinearSystem(sampling_time=system.sampling_time, control_lower=np.array([system.control_lower]),
                        control_upper=np.array([system.control_upper]), disturbance=system.disturbance,
                        A=system.A, B=np.reshape(system.B, (-1, 1)), E=system.E, offset=system.offset,
                        safe_box=system.safe_box)


@pytest.fixture(scope="module")
def one_input_steps(scalar_value_fn):
    """Returns the jitted filter steps of the scalar system and of its (1,)-shaped form, on one V."""
    scalar = scalar_system()
    return tuple(jax.jit(GuardianFilter(system, scalar_value_fn).step)
                 for system in (scalar, _one_input_as_vector(scalar)))


@settings(max_examples=40, deadline=None)
@given(st.floats(-1.6, 1.6), st.floats(0.0, 0.4), st.floats(-2.0, 2.0))
def test_one_input_gives_the_same_decision_as_a_scalar_or_a_length_one_vector(one_input_steps, center, radius, u):
    """m = 1 is one code path: a scalar system and control, and their (1,)-shaped forms, decide alike."""
    scalar_step, vector_step = one_input_steps
    state_set = Box(jnp.array([center - radius], jnp.float32), jnp.array([center + radius], jnp.float32))
    reference = scalar_step(state_set, jnp.float32(u))
    assert reference.applied_control.shape == ()
    for step, control in ((vector_step, jnp.float32(u)), (scalar_step, jnp.array([u], jnp.float32)),
                          (vector_step, jnp.array([u], jnp.float32))):
        decision = step(state_set, control)
        assert decision.applied_control.shape == jnp.shape(control)
        for field in ("applied_control", "phi_nominal", "phi_applied", "intervened", "fault"):
            np.testing.assert_array_equal(np.ravel(getattr(decision, field)), np.ravel(getattr(reference, field)))


def test_assumption_maps_give_one_safe_direction_per_input(linear):
    """Near the wall x_1 = 1, ∇V ≈ (-1, 0) and ∇Vᵀ B = -Ts (1, 0.5): both inputs must decrease; near
    x_2 = 1, ∇Vᵀ B = Ts (0.5, -1). A box spanning both x_1 walls has no single direction for u_1."""
    from guardian.reach.assumptions import assumption_maps

    system, safety_filter, _ = linear
    maps = assumption_maps(system, safety_filter.value_fn, num_controls=3)
    grid = safety_filter.value_fn.grid
    assert maps.direction.shape == grid.shape + (2,)
    node = lambda x: tuple(int(np.argmin(np.abs(np.asarray(grid.coordinates(i)) - x[i]))) for i in range(2))
    np.testing.assert_array_equal(np.asarray(maps.direction[node((0.9, 0.0))]), [-1, -1])
    np.testing.assert_array_equal(np.asarray(maps.direction[node((0.0, 0.9))]), [1, -1])
    assert bool(maps.assumption_2(Box(jnp.array([0.85, -0.1]), jnp.array([0.95, 0.1]))))
    assert not bool(maps.assumption_2(Box(jnp.array([-0.95, -0.1]), jnp.array([0.95, 0.1]))))
    # the filter records the check at an intervention
    checked = dataclasses.replace(safety_filter, assumptions=maps)
    decision = jax.jit(checked.step)(Box(jnp.array([0.9, -0.05]), jnp.array([0.95, 0.05])), jnp.array([1.0, 1.0]))
    assert bool(decision.intervened) and int(decision.assumption_2) == 1
