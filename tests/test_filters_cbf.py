"""Tests of the CBF baselines: the closed form against cvxpy, soundness of MR-CBF, fallbacks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from guardian.filters.base import FAULT_INVALID_STATE_SET
from guardian.filters.cbf import (
    FAULT_CBF_INFEASIBLE, CBFConstraint, MRCBFFilter, RCBFFilter, RCBFQPFilter, lie_derivatives,
    solve_closed_form, solve_cvxpy, unit_ball_barrier,
)
from guardian.sets import Box
from guardian.systems.scalar import scalar_system

SYSTEM = scalar_system()
LATTICE = np.linspace(-1.0, 1.0, 20001)
finite = dict(allow_nan=False, allow_infinity=False)


def box(lo, hi):
    return Box(jnp.array([lo], jnp.float32), jnp.array([hi], jnp.float32))


def test_lie_derivatives_of_the_scalar_system():
    h, lf_h, lg_h = lie_derivatives(SYSTEM, unit_ball_barrier, jnp.array([0.5]))
    np.testing.assert_allclose([h, lf_h, lg_h[0]], [0.75, 0.0, -1.0], atol=1e-6)
    assert lg_h.shape == (1,)  # one entry per input


def test_closed_form_agrees_with_cvxpy_on_random_programs():
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(120):
        a, b, u_nom = rng.normal(0, 1.5), rng.normal(0, 2), rng.uniform(-1.5, 1.5)
        c = 0.0 if rng.random() < 0.4 else rng.uniform(0, 2)
        slack = a + b * LATTICE - c * np.abs(LATTICE)
        if abs(slack.max()) < 1e-3:  # the feasible set is (nearly) a point: solver tolerance
            continue
        u_ref, ok_ref = solve_cvxpy(a, b, c, u_nom, -1.0, 1.0)
        u, ok = solve_closed_form(CBFConstraint(jnp.float32(a), jnp.float32(b), jnp.float32(c)),
                                  jnp.float32(u_nom), -1.0, 1.0)
        assert bool(ok) == ok_ref, (a, b, c, u_nom)
        if ok_ref:
            np.testing.assert_allclose(float(u), float(u_ref), atol=2e-4)
        checked += 1
    assert checked > 80


def test_cvxpy_solver_handles_vector_inputs():
    u, ok = solve_cvxpy(1.0, np.array([1.0, 0.0]), 0.5, np.array([-3.0, 0.0]), -1.0, 1.0)
    assert ok and u.shape == (2,)
    assert 1.0 + u[0] - 0.5 * np.linalg.norm(u) >= -1e-6


@settings(max_examples=200, deadline=None)
@given(st.floats(-3, 3, **finite), st.floats(-3, 3, **finite), st.floats(0, 3, **finite),
       st.floats(-2, 2, **finite))
def test_closed_form_is_feasible_and_optimal_on_a_lattice(a, b, c, u_nom):
    u, ok = solve_closed_form(CBFConstraint(jnp.float32(a), jnp.float32(b), jnp.float32(c)),
                              jnp.float32(u_nom), -1.0, 1.0)
    u = float(u)
    slack = a + b * LATTICE - c * np.abs(LATTICE)
    assert -1.0 <= u <= 1.0
    if bool(ok):
        assert a + b * u - c * abs(u) >= -1e-4
        feasible = LATTICE[slack >= 0]
        if feasible.size:
            assert abs(u - u_nom) <= np.min(np.abs(feasible - u_nom)) + 1e-4
    else:
        assert slack.max() < 1e-4
        assert a + b * u - c * abs(u) >= slack.max() - 1e-4  # the max-slack fallback


@settings(max_examples=150, deadline=None)
@given(st.floats(-1.2, 1.2, **finite), st.floats(0, 0.6, **finite), st.floats(-1, 1, **finite),
       st.sampled_from([0.5, 1.0, 5.0]))
def test_mrcbf_applied_control_satisfies_the_cbf_condition_at_every_state_of_the_set(
        lower, width, u_nom, alpha):
    """Dean et al.'s guarantee: a feasible MR-CBF u gives L_g h(x)u + α h(x) >= 0 for all x ∈ X̄."""
    decision = MRCBFFilter(SYSTEM, alpha).step(box(lower, lower + width), u_nom)
    if int(decision.fault) & FAULT_CBF_INFEASIBLE:
        return
    u = float(decision.applied_control)
    states = np.linspace(lower, lower + width, 401)
    condition = -2.0 * states * u + alpha * (1.0 - states ** 2)
    assert condition.min() >= -1e-4 * (1 + alpha)


def test_mrcbf_fails_and_falls_back_to_max_slack_when_the_error_is_too_large():
    decision = MRCBFFilter(SYSTEM, 1.0).step(box(-1.0, 1.0), jnp.float32(0.7))
    assert int(decision.fault) & FAULT_CBF_INFEASIBLE
    assert float(decision.applied_control) == 0.0  # |b| <= c: the slack peaks at u = 0
    assert bool(decision.intervened)


def test_invalid_state_set_holds_still_and_is_flagged():
    nan_box = Box.tree_unflatten(None, (jnp.array([jnp.nan]), jnp.array([0.0])))
    decision = jax.jit(MRCBFFilter(SYSTEM, 1.0).step)(nan_box, jnp.float32(0.5))
    assert int(decision.fault) == FAULT_INVALID_STATE_SET | FAULT_CBF_INFEASIBLE
    assert float(decision.applied_control) == 0.0


def test_rcbf_passes_a_safe_nominal_and_projects_an_unsafe_one():
    rcbf = RCBFFilter(SYSTEM, 1.0, k1=1.4, k2=0.09)
    assert not rcbf.uses_state_set
    inside = rcbf.step(box(0.0, 0.0), jnp.float32(0.5))
    assert not bool(inside.intervened) and float(inside.applied_control) == 0.5
    edge = rcbf.step(box(0.5, 0.5), jnp.float32(1.0))
    # a = α(1 - x²) - k₁|L_g h| - k₂ L_g h² = 0.75 - 1.4 - 0.09 = -0.74, b = -1: u <= -0.74
    assert bool(edge.intervened)
    np.testing.assert_allclose(float(edge.applied_control), -0.74, atol=1e-5)
    np.testing.assert_allclose(float(edge.phi_applied), 0.0, atol=1e-5)


def test_rcbfqp_picks_the_smallest_gains_without_error_and_larger_ones_with_it():
    rcbfqp = RCBFQPFilter(SYSTEM, 1.0, gamma_values=tuple(np.linspace(1e-3, 1.0, 12)), num_samples=11)
    adapted_gains = jax.jit(rcbfqp.adapted_gains)  # one program, where eagerly it compiles each operation
    g1, g2, cost = adapted_gains(jnp.array([-0.8]), jnp.array([0.0]), jnp.float32(-1.0))
    np.testing.assert_allclose([g1, g2, cost], [1e-3, 1e-3, 0.0], atol=1e-6)
    g1, g2, cost = adapted_gains(jnp.array([-0.8]), jnp.array([0.3]), jnp.float32(-1.0))
    assert float(g1) > 1e-3 and float(g1) in np.float32(rcbfqp.gamma_values)


@pytest.mark.parametrize("make", [lambda: MRCBFFilter(SYSTEM, 1.0), lambda: RCBFFilter(SYSTEM, 1.0),
                                  lambda: RCBFQPFilter(SYSTEM, 1.0, gamma_values=(0.1, 0.5),
                                                       num_samples=5)])
def test_filters_jit_vmap_and_match_the_cvxpy_solver(make):
    closed = make()
    lowers = jnp.linspace(-1.1, 0.9, 7)[:, None]
    sets = Box.tree_unflatten(None, (lowers, lowers + 0.15))
    u_nom = jnp.linspace(-1.0, 1.0, 7)
    batched = jax.jit(jax.vmap(closed.step))(sets, u_nom)
    via_cvxpy = type(closed)(**{**closed.__dict__, "solver": "cvxpy"})
    reference = jax.jit(jax.vmap(via_cvxpy.step))(sets, u_nom)
    np.testing.assert_array_equal(np.asarray(batched.fault), np.asarray(reference.fault))
    np.testing.assert_allclose(np.asarray(batched.applied_control),
                               np.asarray(reference.applied_control), atol=2e-4)


def test_rejects_unknown_solver_and_nonpositive_alpha():
    with pytest.raises(ValueError):
        MRCBFFilter(SYSTEM, 1.0, solver="osqp")
    with pytest.raises(ValueError):
        RCBFFilter(SYSTEM, 0.0)
