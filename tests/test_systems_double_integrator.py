import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from guardian.reach import Grid, SolverConfig, solve_discrete
from guardian.sets import Box
from guardian.systems.double_integrator import AXIS_DIMS, axis_system, braking_distance, double_integrator

PLANT = double_integrator()
AXIS = axis_system()
TS = 0.1

finite = st.floats(-20, 20, allow_nan=False)


@settings(max_examples=40, deadline=None)
@given(st.lists(finite, min_size=4, max_size=4), st.lists(st.floats(-5, 5), min_size=2, max_size=2),
       st.lists(st.floats(-1e-5, 1e-5), min_size=4, max_size=4))
def test_step_is_the_papers_double_integrator(x, u, d):
    x, u, d = (np.asarray(v, dtype=np.float32) for v in (x, u, d))
    p, v, dp, dv = x[:2], x[2:], d[:2], d[2:]
    expected = np.concatenate([p + TS * (v + 0.5 * TS * u + dp), v + TS * (u + dv)])
    np.testing.assert_allclose(PLANT.step(jnp.asarray(x), jnp.asarray(u), jnp.asarray(d)), expected,
                               rtol=1e-6, atol=1e-5)


def test_constraint_is_the_distance_to_the_nearest_wall_and_ignores_velocity():
    for x, c in [((5, 5, 9, -9), 5.0), ((1, 7, 0, 0), 1.0), ((5, 9.5, 0, 0), 0.5), ((-0.5, 5, 0, 0), -0.5),
                 ((5, 10.25, 3, 0), -0.25)]:
        assert float(PLANT.constraint(jnp.asarray(x, jnp.float32))) == pytest.approx(c, abs=1e-6)
    assert float(AXIS.constraint(jnp.array([2.0, 1e6]))) == pytest.approx(2.0)


@settings(max_examples=40, deadline=None)
@given(st.floats(-1, 11), st.floats(-6, 6), st.floats(0, 0.5), st.floats(0, 2), st.floats(-5, 5),
       st.integers(0, 10**6))
def test_axis_enclosure_contains_every_successor(p, v, rp, rv, u, seed):
    box = Box(np.array([p - rp, v - rv]), np.array([p + rp, v + rv]))
    enclosure = AXIS.enclose(box, jnp.float32(u))
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    xs = jnp.concatenate([box.sample(k1, 64), box.vertices()])
    ds = AXIS.sample_disturbance(k2, (xs.shape[0],))
    successors = jax.vmap(lambda x, d: AXIS.step(x, u, d))(xs, ds)
    assert bool(jnp.all(jax.vmap(enclosure.contains)(successors)))


def test_plant_axes_act_on_their_own_coordinates():
    x = jnp.array([1.0, 2.0, 3.0, 4.0])
    u = jnp.array([0.5, -2.0])
    d = jnp.zeros(4)
    x_next = PLANT.step(x, u, d)
    for i, dims in enumerate(AXIS_DIMS):
        np.testing.assert_allclose(x_next[np.asarray(dims)], AXIS.step(x[np.asarray(dims)], u[i], d[:2]), rtol=1e-6)


@pytest.fixture(scope="module")
def value_fn():
    grid = Grid((-1.0, -6.0), (11.0, 6.0), (61, 61))
    vf, report = solve_discrete(AXIS, grid, SolverConfig(num_controls=21, tolerance=1e-4))
    assert report.converged
    return vf


def test_safe_set_is_the_braking_distance_set(value_fn):
    """Ω* = {p + v²/(2ū) <= 10, p - v²/(2ū) >= 0} up to the grid's resolution (0.2 m, 0.2 m/s)."""
    p, v = np.meshgrid(np.linspace(-0.5, 10.5, 111), np.linspace(-4.5, 4.5, 91), indexing="ij")
    points = np.stack([p.ravel(), v.ravel()], axis=1).astype(np.float32)
    values = np.asarray(jax.vmap(value_fn.interpolate)(jnp.asarray(points)))
    stop_high = points[:, 0] + np.where(points[:, 1] > 0, braking_distance(points[:, 1]), 0.0)
    stop_low = points[:, 0] - np.where(points[:, 1] < 0, braking_distance(points[:, 1]), 0.0)
    slack = np.minimum(10.0 - stop_high, stop_low - 0.0)
    assert np.all(values[slack < -0.2] < 0)  # no state that must leave the square is called safe
    assert np.all(values[slack > 0.6] >= 0)  # and the conservatism is within a few grid cells
    assert (values >= 0).any() and (values < 0).any()


def test_value_never_exceeds_the_constraint(value_fn):
    nodes = np.asarray(value_fn.grid.nodes()).reshape(-1, 2)
    constraint = np.asarray(jax.vmap(AXIS.constraint)(jnp.asarray(nodes)))
    assert np.all(np.asarray(value_fn.values).ravel() <= constraint + 1e-6)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-5, 5), min_size=4, max_size=4), st.lists(st.floats(-5, 5), min_size=2, max_size=2),
       st.lists(st.floats(0, 0.5), min_size=4, max_size=4), st.integers(0, 2**31 - 1))
def test_the_joint_two_input_system_is_the_plant(x, u, radius, seed):
    plant = double_integrator()
    joint = plant.joint_system()
    assert joint.control_dim == 2 and joint.state_dim == 4
    x, u = jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32)
    d = plant.sample_disturbance(jax.random.PRNGKey(seed))
    np.testing.assert_allclose(joint.step(x, u, d), plant.step(x, u, d), rtol=1e-6, atol=1e-6)
    assert float(joint.constraint(x)) == pytest.approx(float(plant.constraint(x)), abs=1e-6)
    # the joint enclosure is the per-axis enclosures side by side
    box = Box(x - jnp.asarray(radius), x + jnp.asarray(radius))
    enclosure = joint.enclose(box, u)
    for i, (axis, dims) in enumerate(zip(plant.axes, AXIS_DIMS)):
        part = axis.enclose(box.project(dims), u[i])
        np.testing.assert_allclose(enclosure.lower[np.asarray(dims)], part.lower, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(enclosure.upper[np.asarray(dims)], part.upper, rtol=1e-6, atol=1e-6)
