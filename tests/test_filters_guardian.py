import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from guardian.filters import (FAULT_INVALID_NOMINAL, FAULT_INVALID_STATE_SET, FAULT_OFF_GRID,
                              GuardianFilter, HJFilter, PassThrough)
from guardian.filters.guardian import UncertifiedValueWarning
from guardian.reach import Grid, SolverConfig, ValueFunction, solve_discrete, with_certificate
from guardian.sets import Box
from guardian.systems import scalar_system
from guardian.systems.base import LinearSystem

SYSTEM = scalar_system()


@pytest.fixture(scope="module")
def guardian():
    vf, _ = solve_discrete(SYSTEM, Grid((-1.5,), (1.5,), (301,)), SolverConfig())
    return GuardianFilter(SYSTEM, vf)


def box(lo, hi):
    return Box(np.array([lo]), np.array([hi]))


def test_passes_the_nominal_control_when_phi_is_nonnegative(guardian):
    decision = jax.jit(guardian.step)(box(-0.2, 0.2), jnp.float32(0.7))
    assert not bool(decision.intervened)
    assert float(decision.applied_control) == pytest.approx(0.7)
    assert float(decision.phi_nominal) >= 0 and int(decision.fault) == 0


def test_intervenes_near_the_boundary_and_pushes_inward(guardian):
    decision = jax.jit(guardian.step)(box(-0.999, -0.6), jnp.float32(-1.0))
    assert bool(decision.intervened)
    assert float(decision.phi_nominal) < 0
    assert float(decision.applied_control) > 0.9  # maximal push away from the lower bound
    assert float(decision.phi_applied) >= float(decision.phi_nominal)


def test_phi_is_sound_against_sampled_successors(guardian):
    key, phi_of = jax.random.PRNGKey(0), jax.jit(guardian.phi)
    for lo, hi, u in [(-0.99, -0.5, -0.3), (0.1, 0.95, 1.0), (-0.2, 0.3, 0.0)]:
        state_set = box(lo, hi)
        phi = float(phi_of(state_set, jnp.float32(u)))
        xs = state_set.sample(key, 200)
        ds = SYSTEM.sample_disturbance(key, (200,))
        successors = jax.vmap(lambda x, d: SYSTEM.step(x, u, d))(xs, ds)
        values = jax.vmap(guardian.value_fn.interpolate)(successors)
        assert phi <= float(jnp.min(values)) + 1e-6


def test_ties_break_toward_the_nominal_control(guardian):
    # deep inside the safe set every control is equally safe at the value's plateau? No:
    # V = 1 - |x| favors moving to 0; with X̄ symmetric about 0 and u_nominal invalid (forced
    # intervention) the best control is 0 within the tie tolerance.
    u_star = float(jax.jit(guardian.safe_control)(box(-0.3, 0.3), jnp.float32(0.05)))
    assert abs(u_star) <= 0.1


def test_a_state_set_whose_successors_leave_the_grid_intervenes_and_is_flagged(guardian):
    decision = jax.jit(guardian.step)(box(-1.7, -0.8), jnp.float32(-1.0))
    assert int(decision.fault) & FAULT_OFF_GRID
    assert bool(decision.intervened) and np.isneginf(float(decision.phi_nominal))
    assert float(decision.applied_control) > 0.9  # the part of X̄ on the grid asks for a push up


def test_a_state_set_partly_off_the_grid_passes_the_nominal_when_every_successor_is_safe():
    """The off-grid contract: Φ is -inf where the successors' enclosure leaves the grid, not where
    X̄ does. x⁺ = 0.5 x + 0.1 (u + d) pulls [0.8, 1.3] (the grid ends at 1) inside the grid, where
    V >= 0: Φ(X̄, u_nominal) >= 0 bounds V of the successor of every state of X̄, so u_nominal is
    passed with no fault; X̄ = [0.8, 3] has successors past the grid: Φ = -inf, FAULT_OFF_GRID."""
    from guardian.systems.base import LinearSystem

    system = LinearSystem(sampling_time=0.1, control_lower=-1.0, control_upper=1.0,
                          disturbance=Box(np.array([-0.01]), np.array([0.01])), A=np.array([[0.5]]),
                          B=np.array([0.1]), E=np.array([[0.1]]), offset=np.zeros(1),
                          safe_box=Box(np.array([-2.0]), np.array([2.0])))
    value_fn, _ = solve_discrete(system, Grid((-1.0,), (1.0,), (41,)))
    filter_ = GuardianFilter(system, value_fn)
    partly_off = box(0.8, 1.3)
    decision = jax.jit(filter_.step)(partly_off, jnp.float32(0.2))
    assert not bool(decision.intervened) and int(decision.fault) == 0
    assert float(decision.applied_control) == pytest.approx(0.2) and float(decision.phi_nominal) >= 0
    states = jnp.linspace(0.8, 1.3, 51)[:, None]  # 30 of them off the grid
    for d in (-0.01, 0.01):
        successors = jax.vmap(lambda x: system.step(x, 0.2, jnp.array([d])))(states)
        assert np.all(np.asarray(jax.vmap(value_fn.interpolate)(successors)) >= float(decision.phi_nominal))
    decision = jax.jit(filter_.step)(box(0.8, 3.0), jnp.float32(0.2))
    assert bool(decision.intervened) and int(decision.fault) == FAULT_OFF_GRID
    assert np.isneginf(float(decision.phi_nominal))


def test_nan_state_set_and_nan_nominal_fall_back(guardian):
    nan_box = Box.tree_unflatten(None, (jnp.array([jnp.nan]), jnp.array([0.2])))
    decision = jax.jit(guardian.step)(nan_box, jnp.float32(0.3))
    assert int(decision.fault) & FAULT_INVALID_STATE_SET
    assert np.isfinite(float(decision.applied_control))
    assert bool(decision.intervened)  # the whole grid is not safe for u = 0.3
    decision = jax.jit(guardian.step)(box(-0.1, 0.1), jnp.float32(jnp.nan))
    assert int(decision.fault) & FAULT_INVALID_NOMINAL and bool(decision.intervened)
    assert np.isfinite(float(decision.applied_control))


def test_hj_filter_and_pass_through(guardian):
    hj = HJFilter(SYSTEM, guardian.value_fn)
    assert not hj.uses_state_set
    point = Box.point(np.array([-0.995]))
    decision = jax.jit(hj.step)(point, jnp.float32(-1.0))
    assert bool(decision.intervened) and float(decision.applied_control) > 0
    passthrough = PassThrough(SYSTEM.control_lower, SYSTEM.control_upper)
    decision = jax.jit(passthrough.step)(point, jnp.float32(-3.0))
    assert float(decision.applied_control) == -1.0 and not bool(decision.intervened)


def test_uninformative_state_set_gets_the_most_conservative_control_not_the_nominal(guardian):
    # X̄ covers the whole grid: every successor leaves it and Φ cannot rank controls; the
    # filter must not fall back to u_nominal = -1 but hold the centre of the set (u = 0)
    decision = jax.jit(guardian.step)(box(-5.0, 5.0), jnp.float32(-1.0))
    assert int(decision.fault) & FAULT_OFF_GRID and bool(decision.intervened)
    assert abs(float(decision.applied_control)) < 0.15


def test_a_box_of_the_wrong_dimension_is_refused(guardian):
    with pytest.raises(ValueError, match="dimensions"):
        guardian.step(Box(np.zeros(2), np.ones(2)), jnp.float32(0.0))


@pytest.mark.parametrize("grid", [
    "coarse",
    pytest.param("default", marks=pytest.mark.slow)])
def test_u_star_ignores_the_part_of_the_state_set_no_control_can_save(grid):
    """Audit regression (taxinet, hostile nominal): X̄ reaches past the runway edge, where V of the
    next state no longer depends on u (the rudder turns θ, not p_y), so Φ over all of X̄ is flat and
    the tie went to the nominal control, steering off the runway. The u* search runs over the safe
    hull of X̄ instead (Theorem 1 assumes x_t ∈ Ω*): it steers away from the edge. "coarse": the V
    the audit found it on (113 × 61 nodes, no successor margin)."""
    import dataclasses

    from guardian.scenarios import taxinet

    config = taxinet.TaxinetConfig()
    if grid == "coarse":
        config = dataclasses.replace(config, grid_cross_track_nodes=113, grid_heading_nodes=61, solver_margin=(0.0, 0.0))
    value_fn, _ = taxinet.build_value_function(config)
    system = taxinet.make_system(config)
    state_set = Box(np.array([-12.5, np.radians(-39.0)]), np.array([3.9, np.radians(-6.5)]))
    hull = jax.jit(value_fn.safe_hull)(state_set)
    assert float(hull.lower[0]) >= -10.5  # the cells past the left edge are all V < 0
    filter_ = GuardianFilter(system, value_fn)
    phis = jax.jit(filter_.phis)(state_set, jnp.array([system.control_lower, system.control_upper]))
    assert abs(float(phis[1] - phis[0])) < 1e-6  # over all of X̄, Φ cannot tell left from right
    decision = jax.jit(filter_.step)(state_set, jnp.float32(system.control_lower))  # nominal: full left
    assert bool(decision.intervened)
    assert float(decision.applied_control) == pytest.approx(system.control_upper)  # full right


def test_a_filter_on_a_value_function_that_is_not_certified_warns_at_construction():
    """Theorem 1's premise that Ω* is invariant: a V whose certificate fails, or that carries none, is
    named at construction (with the certified fraction); a certified V builds silently."""
    unstable = LinearSystem(sampling_time=0.1, control_lower=-1.0, control_upper=1.0,
                            disturbance=Box(np.array([-0.01]), np.array([0.01])), A=np.array([[1.1]]),
                            B=np.array([0.1]), E=np.array([[0.1]]), offset=np.zeros(1),
                            safe_box=Box(np.array([-2.0]), np.array([2.0])))
    grid = Grid((-3.0,), (3.0,), (61,))
    constraint = ValueFunction(grid, jax.vmap(unstable.constraint)(grid.nodes().reshape(-1, 1)))
    failing = with_certificate(constraint, unstable)
    fraction = failing.metadata["certificate"]["certified_fraction"]
    with pytest.warns(UncertifiedValueWarning, match=f"NOT certified.*fraction {fraction:.4f}"):
        GuardianFilter(unstable, failing)
    with pytest.warns(UncertifiedValueWarning, match="HJFilter: V carries no invariance certificate"):
        HJFilter(unstable, constraint)
    certified = with_certificate(solve_discrete(SYSTEM, Grid((-1.5,), (1.5,), (151,)))[0], SYSTEM)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UncertifiedValueWarning)
        GuardianFilter(SYSTEM, certified)
