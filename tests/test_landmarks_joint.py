"""The landmark scenario with one joint 4-D value function and the 2-input filter."""

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from guardian.filters import GuardianFilter
from guardian.range_sensor import landmarks
from guardian.scenarios import landmarks as scenario
from guardian.scenarios.landmarks_joint import joint_grid, relation_to_axes
from guardian.scenarios.landmarks_train import load_or_train, model_path
from guardian.sets import Box

# A tiny joint grid (9 positions × 9 velocities per axis: 1.5 m × 1.5 m/s, 9⁴ nodes), and the axis
# V's on its factor grid, so that the proven relation V_joint <= min(V_x, V_y) applies node by node.
NODES = (9, 9)
CONFIG = dataclasses.replace(scenario.quick(scenario.LandmarksConfig()), value_function="joint",
                             joint_grid_nodes=NODES, grid_nodes=NODES, layouts=("triangle",), num_trajectories=2,
                             analysis_nodes=4, latency_repeats=3,
                             solver_margin=(0.0, 0.0))  # the axis V's solve the joint DP's game: no successor margin
AXES = dataclasses.replace(CONFIG, value_function="axes")


@pytest.fixture(scope="module")
def joint_fn():
    (value_fn,), (cached,) = scenario.build_value_functions(CONFIG)
    return value_fn


def test_joint_value_function_is_cached_under_its_own_key(joint_fn):
    assert joint_fn.grid == joint_grid(CONFIG) and joint_fn.grid.shape == (9, 9, 9, 9)
    assert joint_fn.config["system"] == "double_integrator_joint"
    assert joint_fn.metadata["solve_report"]["converged"] and joint_fn.metadata["build_seconds"] > 0
    (again,), (cached,) = scenario.build_value_functions(CONFIG)
    assert cached and again.hash == joint_fn.hash
    axes, _ = scenario.build_value_functions(AXES)
    assert len(axes) == 2 and axes[0].grid.ndim == 2 and axes[0].hash != joint_fn.hash
    with pytest.raises(ValueError, match="value_function"):
        scenario.build_value_functions(dataclasses.replace(CONFIG, value_function="both"))


def test_joint_value_is_below_the_min_of_the_axis_values_on_the_product_grid(joint_fn):
    """Proven (landmarks_joint's docstring) for iterates on the product grid, up to the DP's stopping
    tolerance at the fixed point; strictly below where the two axis values cross inside a cell."""
    axes, _ = scenario.build_value_functions(AXES)
    relation = relation_to_axes(joint_fn, axes)
    assert relation["max_joint_minus_axes_min"] <= 2 * CONFIG.solver_tolerance
    assert relation["max_axes_min_minus_joint"] > 0.1  # the interpolation of a minimum loses value
    fractions = relation["omega_star_node_fraction"]
    assert 0 < fractions["joint"] <= fractions["axes_min"] < 1
    # and node by node, against min(V_x, V_y) evaluated directly
    nodes = np.asarray(joint_fn.grid.nodes()).reshape(-1, 4)
    direct = np.array([min(float(axes[0].interpolate(x[[0, 2]])), float(axes[1].interpolate(x[[1, 3]])))
                       for x in nodes[::97]])
    assert np.all(np.asarray(joint_fn.values).reshape(-1)[::97] <= direct + 2 * CONFIG.solver_tolerance)


@pytest.mark.slow  # two-input filters are tested on the unicycle in the default run
def test_joint_filter_takes_two_inputs_and_steers_away_from_the_nearer_wall(joint_fn):
    safety_filter = scenario.make_filter(CONFIG, "guardian", [joint_fn])
    assert isinstance(safety_filter, GuardianFilter) and safety_filter.system.control_dim == 2
    near_top = Box(np.array([5.0, 9.4, 0.0, 1.5]), np.array([5.1, 9.5, 0.1, 1.6]))  # moving up toward p_y = 10
    step = jax.jit(safety_filter.step)
    decision = step(near_top, jnp.array([0.0, 1.0]))
    assert bool(decision.intervened) and decision.applied_control.shape == (2,)
    assert float(decision.applied_control[1]) < 0 and float(decision.phi_applied) >= 0
    centre = Box(np.array([4.9, 4.9, -0.1, -0.1]), np.array([5.1, 5.1, 0.1, 0.1]))
    passed = step(centre, jnp.array([0.3, -0.2]))
    assert not bool(passed.intervened)
    np.testing.assert_allclose(passed.applied_control, [0.3, -0.2], rtol=1e-6)


@pytest.mark.slow  # 147 s on the loaded 2-core machine, mostly compiling the attacked rollout
def test_joint_guardian_loop_keeps_the_attacked_state_safe_near_the_wall(joint_fn):
    """A short attacked loop with the joint V: 1.6 m below the top edge at 1.5 m/s, the nominal control
    accelerating on toward it; the 2-input filter intervenes and the true state stays in the square and in X̄."""
    if not model_path("triangle").exists():
        pytest.skip("committed weights are absent")
    config = dataclasses.replace(CONFIG, pgd_iterations=5)
    net, metadata, _ = load_or_train(config.training_config("triangle"))
    bounder = scenario.make_bounder(config, net, metadata)
    loop = scenario.make_loop(config, "triangle", scenario.make_filter(config, "guardian", [joint_fn]), bounder)
    loop = dataclasses.replace(loop, nominal=lambda x_hat, t: jnp.array([0.0, 1.0]))
    x0 = jnp.array([5.0, 8.4, 0.0, 1.5])
    assert float(scenario.axis_values([joint_fn], x0)[0]) >= 0  # starts in the joint Ω*
    z0 = scenario.loop_state(x0, jnp.asarray(landmarks("triangle")), config.sampling_time)
    trajectory = jax.jit(loop.rollout, static_argnums=2)(z0, jax.random.PRNGKey(0), 30)
    states = np.asarray(trajectory.states[:, :4])
    margins = np.asarray(jax.vmap(scenario.make_plant(config).constraint)(jnp.asarray(states)))
    decisions = trajectory.decisions
    assert np.all(margins >= 0) and np.any(np.asarray(decisions.intervened))
    assert np.asarray(decisions.applied_control).shape == (30, 2) and np.all(np.asarray(decisions.fault) == 0)
    sets = trajectory.state_sets
    assert np.all((states[:-1] >= np.asarray(sets.lower) - 1e-6) & (states[:-1] <= np.asarray(sets.upper) + 1e-6))


@pytest.mark.slow
def test_joint_run_keeps_the_attacked_loop_safe_and_records_the_comparison(tmp_path):
    """The quick run (15 s, past the top edge the path comes within 0.1 m of) with the joint V."""
    if not model_path("triangle").exists():
        pytest.skip("committed weights are absent")
    metrics = scenario.run(CONFIG, tmp_path)
    for name in ("triangle/hj", "triangle/guardian"):
        panel = metrics["panels"][name]
        assert panel["trajectories"] == 2 and panel["trajectories_starting_outside_omega_star"] == 0
        assert panel["steps_with_intervention"] == panel["interventions"]  # one decision per step
        assert {"step_time_ms", "step_time_p99_ms", "state_set_width", "assumption_2"} <= set(panel)
    guardian = metrics["panels"]["triangle/guardian"]
    assert guardian["interventions"] > 0
    assert guardian["trajectories_leaving_square"] == 0 and guardian["min_margin"] > 0
    assert guardian["state_in_state_set_fraction"] == 1.0 and guardian["faults"] == 0
    assert guardian["assumption_2"]["interventions_checked"] == guardian["interventions"]
    entry = metrics["value_function"]
    assert entry["kind"] == "joint" and entry["grid"]["shape"] == [9, 9, 9, 9]
    assert entry["build_seconds"][0] > 0 and len(entry["assumption_1"]) == 1
    assert entry["relation_to_axes"]["max_joint_minus_axes_min"] <= 2 * CONFIG.solver_tolerance
    assert metrics["initial_states"]["redrawn_until"] == "V >= 0 (the joint Ω*)"


def test_cli_options_choose_the_value_function_and_its_grid():
    parser = argparse.ArgumentParser()
    scenario.add_arguments(parser)
    assert scenario.config_from_args(parser.parse_args([])).value_function == "axes"
    config = scenario.config_from_args(parser.parse_args(["--value-function", "joint", "--joint-grid", "13,11"]))
    assert config.value_function == "joint" and config.joint_grid_nodes == (13, 11)
    assert joint_grid(config).shape == (13, 13, 11, 11)
    for bad in ("13", "13,1", "a,b"):
        with pytest.raises(ValueError):
            scenario.config_from_args(parser.parse_args(["--joint-grid", bad]))
    with pytest.raises(SystemExit):
        parser.parse_args(["--value-function", "both"])
