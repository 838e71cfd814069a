import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from guardian.reach import Grid, SolverConfig, solve_continuous, solve_discrete
from guardian.sets import Box
from guardian.systems import LinearSystem, analytic_value, scalar_system

SYSTEM = scalar_system()
GRID = Grid((-1.5,), (1.5,), (301,))


def test_discrete_dp_matches_the_analytic_value_within_grid_resolution():
    vf, report = solve_discrete(SYSTEM, GRID, SolverConfig(num_controls=21))
    assert report.converged and report.iterations > 1
    x = np.linspace(-1.45, 1.45, 200)
    v = np.asarray(jax.vmap(vf.interpolate)(jnp.asarray(x[:, None], jnp.float32)))
    error = v - analytic_value(x)
    assert np.max(np.abs(error)) <= GRID.spacing[0]
    assert np.max(error) <= 1e-5  # conservative: never above the true value
    # the zero level set is the safe set |x| <= 1
    assert np.all((v >= 0) == (np.abs(x) <= 1.0))


def test_hj_reachability_matches_the_analytic_value_within_grid_resolution():
    vf = solve_continuous(SYSTEM, GRID, horizon=2.0)
    x = np.linspace(-1.45, 1.45, 200)
    v = np.asarray(jax.vmap(vf.interpolate)(jnp.asarray(x[:, None], jnp.float32)))
    assert np.max(np.abs(v - analytic_value(x))) <= GRID.spacing[0]


@settings(max_examples=50, deadline=None)
@given(st.floats(-2, 2), st.floats(0, 0.5), st.floats(-1, 1), st.integers(0, 10**6))
def test_enclosure_is_sound(center, radius, u, seed):
    box = Box(np.array([center - radius]), np.array([center + radius]))
    enclosure = SYSTEM.enclose(box, jnp.float32(u))
    key1, key2 = jax.random.split(jax.random.PRNGKey(seed))
    xs = box.sample(key1, 64)
    ds = SYSTEM.sample_disturbance(key2, (64,))
    nexts = jax.vmap(lambda x, d: SYSTEM.step(x, u, d))(xs, ds)
    assert all(bool(enclosure.contains(x)) for x in nexts)
    corners = [SYSTEM.step(box.lower, u, SYSTEM.disturbance.lower),
               SYSTEM.step(box.upper, u, SYSTEM.disturbance.upper)]
    np.testing.assert_allclose(enclosure.lower, corners[0], atol=1e-5)  # exact for affine systems
    np.testing.assert_allclose(enclosure.upper, corners[1], atol=1e-5)


def _unstable(disturbance_bound: float):
    """Returns x⁺ = 1.1 x + 0.1 (u + d), |u| <= 1, |d| <= disturbance_bound, safe |x| <= 2: the
    largest robustly invariant set is |x| <= 1 - disturbance_bound."""
    from guardian.systems.base import LinearSystem

    return LinearSystem(sampling_time=0.1, control_lower=-1.0, control_upper=1.0,
                        disturbance=Box(np.array([-disturbance_bound]), np.array([disturbance_bound])),
                        A=np.array([[1.1]]), B=np.array([0.1]), E=np.array([[0.1]]), offset=np.zeros(1),
                        safe_box=Box(np.array([-2.0]), np.array([2.0])))


def test_a_successor_margin_is_the_dp_against_a_larger_disturbance():
    """Inflating every successor box by r = 0.01 is the game against |d| <= 0.01 + r / 0.1 = 0.11,
    whose Ω* is |x| <= 0.89 instead of 0.99; the margin only lowers V."""
    grid = Grid((-3.0,), (3.0,), (601,))
    config = SolverConfig(max_iterations=300)
    plain, _ = solve_discrete(_unstable(0.01), grid, config)
    margin, report = solve_discrete(_unstable(0.01), grid, dataclasses.replace(config, successor_margin=0.01))
    larger, larger_report = solve_discrete(_unstable(0.11), grid, config)
    assert report.iterations == larger_report.iterations  # the same game, iterate by iterate
    assert margin.config["solver_config"]["successor_margin"] == 0.01
    np.testing.assert_allclose(np.asarray(margin.values), np.asarray(larger.values), atol=1e-5)
    assert np.all(np.asarray(margin.values) <= np.asarray(plain.values) + 1e-6)
    safe = np.asarray(grid.coordinates(0))[np.asarray(margin.values) >= 0]
    assert safe.max() == pytest.approx(0.89) and safe.min() == pytest.approx(-0.89)  # nodes every 0.01


def test_a_successor_margin_must_be_finite_nonnegative_and_one_per_dimension():
    for margin in (-0.1, float("nan"), (0.1, 0.1)):
        with pytest.raises(ValueError, match="successor_margin"):
            solve_discrete(SYSTEM, GRID, SolverConfig(successor_margin=margin))


def _two_input_cart(sampling_time: float = 0.05) -> LinearSystem:
    """p' = v + u_2, v' = u_1 (|u_1| <= 1, |u_2| <= 0.5, |d| <= 1e-3) as x⁺ = A x + B u + E d, safe
    |p| <= 1: braking with u_1 = -1 while u_2 = -0.5 keeps p <= 1 exactly when p + max(v - ½, 0)²/2 <= 1."""
    Ts = sampling_time
    return LinearSystem(sampling_time=Ts, control_lower=np.array([-1.0, -0.5]), control_upper=np.array([1.0, 0.5]),
                        disturbance=Box(np.full(2, -1e-3), np.full(2, 1e-3)), A=np.array([[1.0, Ts], [0.0, 1.0]]),
                        B=Ts * np.array([[0.0, 1.0], [1.0, 0.0]]), E=Ts * np.eye(2), offset=np.zeros(2),
                        safe_box=Box(np.array([-1.0, -np.inf]), np.array([1.0, np.inf])))


def test_dp_and_hj_reachability_agree_on_a_two_input_system():
    system = _two_input_cart()
    grid = Grid((-1.5, -2.0), (1.5, 2.0), (31, 41))
    dp, report = solve_discrete(system, grid, SolverConfig(num_controls=3, tolerance=1e-4))
    hj = solve_continuous(system, grid, horizon=3.0)
    assert report.converged
    p, v = (np.asarray(a) for a in np.moveaxis(np.asarray(grid.nodes()), -1, 0))
    analytic = np.minimum(1 - p - np.maximum(v - 0.5, 0) ** 2 / 2, 1 + p - np.maximum(-v - 0.5, 0) ** 2 / 2)
    dp_values, hj_values = np.asarray(dp.values), np.asarray(hj.values)
    # both find the analytic safe set away from its boundary (0.1 m: two cells of Euler and grid error)
    clear = (np.abs(v) <= 1.8) & (np.abs(analytic) > 0.1)
    assert clear.sum() > 500
    for values in (dp_values, hj_values):
        np.testing.assert_array_equal(values[clear] >= 0, analytic[clear] >= 0)
    # and inside it the two values agree within a cell (0.1 m); the second input matters: without it
    # (u_2 = 0) braking from v = 1.5 needs 1.125 m, with it 0.5 m, so (p, v) = (0.3, 1.5) is safe
    safe = (np.abs(v) <= 1.8) & (analytic > 0)
    assert np.max(np.abs(dp_values - hj_values)[safe]) <= 0.1
    node = (np.abs(p - 0.3) < 1e-6) & (np.abs(v - 1.5) < 1e-6)
    assert dp_values[node][0] > 0 and hj_values[node][0] > 0
