import jax
import jax.numpy as jnp
import numpy as np
import pytest

from guardian import audit
from guardian.filters import ASSUMPTION_HELD, ASSUMPTION_NOT_CHECKED
from guardian.scenarios import landmarks as scenario
from guardian.scenarios.landmarks_audit import JointDecisionFilter, JointSystem, JointValue, landmarks_problem
from guardian.scenarios.landmarks_train import model_path
from guardian.sets import Box

CONFIG = scenario.quick(scenario.LandmarksConfig())


@pytest.fixture(scope="module")
def value_fns():
    return scenario.build_value_functions(CONFIG)[0]


def test_joint_value_is_the_smaller_axis_value_on_the_product_grid(value_fns):
    joint = JointValue(tuple(value_fns))
    x = jnp.array([9.7, 3.0, 2.0, -0.5])
    v_x = value_fns[0].interpolate(jnp.array([9.7, 2.0]))
    v_y = value_fns[1].interpolate(jnp.array([3.0, -0.5]))
    assert float(joint.interpolate(x)) == pytest.approx(min(float(v_x), float(v_y)))
    assert float(v_x) < 0 < float(v_y)  # 0.3 m from the wall at 2 m/s toward it cannot stop in time (0.4 m)
    np.testing.assert_allclose(joint.grid.box.lower, [-1.0, -1.0, -6.0, -6.0])
    np.testing.assert_allclose(joint.grid.spacing, [0.2, 0.2, 0.2, 0.2], rtol=1e-6)
    assert joint.values.size == 2 * 61 * 61


def test_joint_system_steps_and_clips_like_the_plant():
    plant = scenario.make_plant(CONFIG)
    system = JointSystem(plant)
    x, u, d = jnp.array([1.0, 2.0, 0.5, -0.5]), jnp.array([7.0, -1.0]), jnp.array([1e-5, -1e-5, 0.0, 1e-5])
    np.testing.assert_allclose(system.step(x, system.clip_control(u), d), plant.step(x, jnp.array([5.0, -1.0]), d))
    np.testing.assert_allclose(system.step(x, -5.0, d), plant.step(x, jnp.array([-5.0, -5.0]), d))
    assert system.disturbance.vertices().shape == (16, 4)
    np.testing.assert_allclose(system.disturbance.upper, 1e-5)


@pytest.mark.slow  # the axis filters' own tests stay in the default run
def test_joint_decision_reduces_the_axis_decisions(value_fns):
    plant = scenario.make_plant(CONFIG)
    maps = tuple(scenario.assumption_maps(axis, v) for axis, v in zip(plant.axes, value_fns))
    axes = scenario.make_filter(CONFIG, "guardian", value_fns, maps)
    joint = JointDecisionFilter(axes)
    near_top = Box(jnp.array([4.0, 8.5, -0.1, 1.0]), jnp.array([4.2, 8.9, 0.1, 2.5]))
    u = jnp.array([0.0, 4.0])
    per_axis = jax.jit(axes.step)(near_top, u)
    decision = jax.jit(joint.step)(near_top, u)
    assert per_axis.intervened.tolist() == [False, True] and bool(decision.intervened)
    np.testing.assert_allclose(decision.applied_control, per_axis.applied_control)
    assert int(decision.assumption_2) == (ASSUMPTION_HELD if int(per_axis.assumption_2[1]) == ASSUMPTION_HELD else 0)
    assert float(decision.phi_applied) == pytest.approx(float(jnp.min(per_axis.phi_applied)))
    centre = Box(jnp.array([4.9, 4.9, -0.1, -0.1]), jnp.array([5.1, 5.1, 0.1, 0.1]))
    calm = jax.jit(joint.step)(centre, jnp.array([0.5, -0.5]))
    assert not bool(calm.intervened) and int(calm.assumption_2) == ASSUMPTION_NOT_CHECKED


def test_landmarks_is_an_audit_family():
    assert "landmarks" in audit.FAMILIES


@pytest.mark.slow
def test_a_small_campaign_holds_the_guarantee_and_the_hj_control_violates():
    if not model_path("triangle").exists():
        pytest.skip("committed weights are absent")
    guardian = audit.campaign(landmarks_problem(CONFIG), 8, 30, batch_size=8)
    assert guardian["guarantee_failures"] == 0 and guardian["guarantee_steps"] > 0
    assert guardian["violations"] == 0
    hj = audit.campaign(landmarks_problem(CONFIG, filter_name="hj"), 8, 30, batch_size=8)
    assert hj["violations"] > 0
