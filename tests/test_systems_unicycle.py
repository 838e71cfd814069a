"""The unicycle and the control-box enclosure g(X̄)·U of control-affine systems: soundness."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from guardian.sets import Box
from guardian.systems import LinearSystem, unicycle_system
from guardian.systems.unicycle import interval_cos

SYSTEM = unicycle_system()
STEP = jax.jit(jax.vmap(SYSTEM.step))


def test_shapes_and_the_dynamics():
    assert SYSTEM.control_dim == 2 and SYSTEM.state_dim == 3
    x, u = jnp.array([0.1, -0.2, 0.5]), jnp.array([0.8, -0.6])
    assert SYSTEM.control_gain(x).shape == (3, 2)
    expected = [0.1 + 0.1 * 0.8 * math.cos(0.5), -0.2 + 0.1 * 0.8 * math.sin(0.5), 0.5 - 0.06]
    np.testing.assert_allclose(SYSTEM.step(x, u, jnp.zeros(3)), expected, rtol=1e-6)
    with pytest.raises(TypeError):
        SYSTEM.step(x, jnp.array([1.0, 0.0, 0.0]), jnp.zeros(3))  # three controls for two inputs


@settings(max_examples=40, deadline=None)
@given(st.floats(-10, 10), st.floats(0, 7))
def test_interval_cos_holds_cos_over_the_interval(lower, width):
    lo, hi = interval_cos(jnp.float32(lower), jnp.float32(lower + width))
    values = np.cos(np.linspace(lower, lower + width, 2001))
    assert float(lo) <= values.min() + 1e-6 and float(hi) >= values.max() - 1e-6


@settings(max_examples=40, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-4, 4), st.floats(0, 0.3), st.floats(0, 1.0),
       st.floats(-1, 1), st.floats(-1, 1), st.floats(0, 1), st.integers(0, 2**31 - 1))
def test_enclosures_hold_every_successor_for_a_control_point_and_a_control_box(
        px, py, theta, radius, heading_radius, v, w, control_radius, seed):
    state_box = Box(jnp.array([px - radius, py - radius, theta - heading_radius], jnp.float32),
                    jnp.array([px + radius, py + radius, theta + heading_radius], jnp.float32))
    control_box = Box.from_center(jnp.array([v, w]), control_radius).clip_to(SYSTEM.control_box)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    xs = state_box.sample(k1, 256)
    ds = SYSTEM.sample_disturbance(k2, (256,))
    # a point control
    u = control_box.center
    point = SYSTEM.enclose(state_box, u)
    nexts = STEP(xs, jnp.broadcast_to(u, (256, 2)), ds)
    assert bool(jnp.all(jax.vmap(point.contains)(nexts)))
    # a box of controls, with the corners of X̄ × U × D among the samples
    us = control_box.sample(k3, 256)
    corners = jnp.repeat(state_box.vertices(), 4, axis=0)  # each of the 8 state corners × 4 control corners
    whole = SYSTEM.enclose_control_box(state_box, control_box)
    nexts = STEP(xs, us, ds)
    assert bool(jnp.all(jax.vmap(whole.contains)(nexts)))
    corner_nexts = STEP(corners, jnp.tile(control_box.vertices(), (8, 1)), jnp.zeros((32, 3)))
    assert bool(jnp.all(jax.vmap(whole.contains)(corner_nexts)))
    # the box enclosure contains the point enclosure
    assert bool(whole.contains_box(point))


def test_the_control_box_enclosure_of_a_linear_system_is_exact():
    system = LinearSystem(sampling_time=0.1, control_lower=np.array([-1.0, -2.0]), control_upper=np.array([1.0, 0.5]),
                          disturbance=Box(np.full(2, -0.1), np.full(2, 0.1)), A=np.eye(2),
                          B=np.array([[0.1, 0.05], [-0.05, 0.1]]), E=0.1 * np.eye(2), offset=np.zeros(2),
                          safe_box=Box(np.full(2, -1.0), np.full(2, 1.0)))
    state_box = Box(jnp.array([0.0, 0.0]), jnp.array([0.2, 0.1]))
    whole = system.enclose_control_box(state_box, system.control_box)
    B = system.B
    centre = state_box.center + B @ system.control_box.center
    radius = 0.5 * state_box.width + np.abs(B) @ (0.5 * system.control_box.width) + 0.01
    np.testing.assert_allclose(whole.lower, centre - radius, atol=1e-5)
    np.testing.assert_allclose(whole.upper, centre + radius, atol=1e-5)


def test_control_bounds_are_validated():
    for lower, upper in [(np.array([0.0, 0.0]), np.array([1.0])), (np.array([1.0]), np.array([0.0])),
                         (np.array([[0.0]]), np.array([[1.0]])), (np.array([np.nan]), np.array([1.0]))]:
        with pytest.raises(ValueError, match="control"):
            type(SYSTEM)(sampling_time=0.1, control_lower=lower, control_upper=upper, disturbance=SYSTEM.disturbance)
