import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from guardian import nn
from guardian.filters import GuardianFilter
from guardian.range_sensor import (condition_number, fisher_information, history_observation, landmarks,
                                   least_squares_shift, range_jacobian, ranges, stationary_observation)
from guardian.scenarios import landmarks as scenario
from guardian.scenarios.landmarks_train import TrainingConfig, dataset, load_or_train, model_path
from guardian.sets import Box
from guardian.systems.double_integrator import AXIS_DIMS
from guardian.verify import CrownBounder

CONFIG = scenario.quick(scenario.LandmarksConfig())


@pytest.fixture(scope="module")
def value_fns():
    return scenario.build_value_functions(CONFIG)[0]


@pytest.fixture(scope="module", params=["square", "triangle"])
def estimator(request):
    layout = request.param
    if not model_path(layout).exists():
        pytest.skip(f"committed weights for {layout} are absent")
    net, metadata, source = load_or_train(CONFIG.training_config(layout))
    return layout, net, metadata, source


def test_ranges_and_fisher_information_match_geometry():
    square = jnp.asarray(landmarks("square"))
    p = jnp.array([3.0, 4.0])
    np.testing.assert_allclose(ranges(p, square), [5.0, np.hypot(7, 4), np.hypot(3, 6), np.hypot(7, 6)], rtol=1e-6)
    # at the centre of the square layout the four unit vectors are symmetric: I ∝ identity, κ = 1
    assert float(condition_number(jnp.array([5.0, 5.0]), square, 0.05)) == pytest.approx(1.0, abs=1e-4)
    np.testing.assert_allclose(fisher_information(jnp.array([5.0, 5.0]), square, 0.05), 800 * np.eye(2), rtol=1e-4, atol=1e-3)


def test_triangle_layout_is_poorly_conditioned_along_its_diagonal():
    triangle = jnp.asarray(landmarks("triangle"))
    kappa = lambda x, y: float(condition_number(jnp.array([x, y]), triangle, 0.05))
    on_line = [kappa(2.5, 7.5), kappa(7.5, 2.5)]
    off_line = [kappa(2.5, 2.5), kappa(7.5, 7.5)]
    assert min(on_line) > 2.5 * max(off_line)
    assert min(on_line + off_line) >= 1.0


@settings(max_examples=30, deadline=None)
@given(st.floats(0.5, 9.5), st.floats(0.5, 9.5), st.sampled_from(["square", "triangle"]), st.integers(0, 100))
def test_least_squares_shift_is_the_worst_move_of_the_fix(x, y, layout, seed):
    """No range perturbation within ε moves the linearized fix further; a cube vertex reaches it."""
    marks = jnp.asarray(landmarks(layout))
    p = jnp.array([x, y], jnp.float32)
    shift = float(least_squares_shift(p, marks, 0.05))
    pseudo_inverse = np.linalg.pinv(np.asarray(range_jacobian(p, marks)))
    deltas = np.random.default_rng(seed).uniform(-0.05, 0.05, (2000, 4))
    moves = np.linalg.norm(deltas @ pseudo_inverse.T, axis=1)
    assert moves.max() <= shift * (1 + 1e-5)
    vertices = 0.05 * np.sign(np.random.default_rng(seed).uniform(-1, 1, (4000, 4)))
    assert np.linalg.norm(vertices @ pseudo_inverse.T, axis=1).max() == pytest.approx(shift, rel=1e-4)


def test_least_squares_shift_at_the_square_centre_is_sqrt2_eps():
    # J⁺ = Jᵀ / 2 there, and the sign pattern (+, -, +, -) adds the four unit vectors to (4, 0)/√2
    assert float(least_squares_shift(jnp.array([5.0, 5.0]), jnp.asarray(landmarks("square")), 0.05)) == \
        pytest.approx(np.sqrt(2) * 0.05, rel=1e-5)


def test_history_is_newest_first_and_shifts_through_the_dynamics():
    marks = jnp.asarray(landmarks("triangle"))
    x0 = jnp.array([2.0, 3.0, 1.0, -0.5])
    z0 = scenario.loop_state(x0, marks, CONFIG.sampling_time)
    positions = jnp.stack([x0[:2] - k * CONFIG.sampling_time * x0[2:] for k in range(3)])
    observe = scenario.observe_history(marks)
    np.testing.assert_allclose(observe(z0), history_observation(positions, marks), rtol=1e-6)
    z1 = scenario.history_dynamics(scenario.make_plant(CONFIG), marks)(z0, jnp.array([1.0, 2.0]), jnp.zeros(4))
    y1 = observe(z1)
    np.testing.assert_allclose(y1[4:8], ranges(x0[:2], marks), rtol=1e-6)
    np.testing.assert_allclose(y1[8:], observe(z0)[4:8], rtol=1e-6)
    np.testing.assert_allclose(stationary_observation(x0[:2], marks), jnp.tile(ranges(x0[:2], marks), 3))


def test_circle_controller_holds_the_circle():
    nominal = scenario.circle_controller(CONFIG)
    angle = 0.7
    normal = np.array([np.cos(angle), np.sin(angle)])
    x = np.concatenate([np.array(CONFIG.circle_centre) + CONFIG.circle_radius * normal,
                        CONFIG.speed * np.array([-normal[1], normal[0]])])
    u = nominal(jnp.asarray(x, jnp.float32), 0.0)
    np.testing.assert_allclose(u, -CONFIG.speed**2 / CONFIG.circle_radius * normal, atol=1e-5)
    # displaced inward (as the attack makes the estimate), it accelerates outward
    x_in = x.copy()
    x_in[:2] -= 0.5 * normal
    assert float(jnp.dot(nominal(jnp.asarray(x_in, jnp.float32), 0.0), normal)) > 0


def test_axis_filters_apply_each_scalar_filter_to_its_projection(value_fns):
    composite = scenario.make_filter(CONFIG, "guardian", value_fns)
    box = Box(jnp.array([1.0, 8.5, 0.5, 1.0]), jnp.array([1.4, 8.9, 1.5, 2.5]))
    u_nominal = jnp.array([-3.0, 4.0])
    decision = jax.jit(composite.step)(box, u_nominal)
    assert decision.applied_control.shape == (2,)
    for i, dims in enumerate(AXIS_DIMS):
        single = jax.jit(composite.filters[i].step)(box.project(dims), u_nominal[i])
        assert isinstance(composite.filters[i], GuardianFilter)
        np.testing.assert_allclose(decision.applied_control[i], single.applied_control, atol=1e-6)
        assert bool(decision.intervened[i]) == bool(single.intervened)
    assert bool(decision.intervened[1])  # at 1.1-1.5 m from the top wall, 4 m/s² toward it at ≥1 m/s
    assert scenario.make_filter(CONFIG, "hj", value_fns).uses_state_set is False


def test_committed_estimator_matches_its_config_and_calibration(estimator):
    layout, net, metadata, source = estimator
    assert source == "committed"
    assert metadata["training_config"] == TrainingConfig(layout=layout).as_dict()
    calibration = metadata["calibration"]
    assert calibration["quantile"] == 1.0 and calibration["num_samples"] > 10000
    assert metadata["calibration_holds_on_held_out"]
    error = np.asarray(calibration["error"])
    assert error.shape == (4,) and np.all(error > 0) and np.all(error[:2] < 0.5)
    # fresh noise-free trajectories (another seed): the calibrated bound covers nearly all of them
    config = TrainingConfig(layout=layout)
    inputs, targets = dataset(jax.random.PRNGKey(12345), config, 20, 0.0)
    coverage = np.mean(np.abs(np.asarray(net(inputs)) - targets) <= error, axis=0)
    assert np.all(coverage >= 0.99)
    assert model_path(layout).stat().st_size < 2 * 2**20


@settings(max_examples=15, deadline=None)
@given(st.floats(0.5, 9.5), st.floats(0.5, 9.5), st.integers(0, 10**6))
def test_crown_state_set_contains_every_attacked_estimate(px, py, seed):
    """X̄ from CROWN (no error inflation) contains L(y + Δy) for every ‖Δy‖∞ <= ε tried."""
    for layout in ("square", "triangle"):
        if not model_path(layout).exists():
            pytest.skip("committed weights are absent")
        net, _ = nn.load_native(model_path(layout))
        bounder = CrownBounder(net, np.zeros(4, np.float32))
        y = stationary_observation(jnp.array([px, py]), jnp.asarray(landmarks(layout)))
        box = bounder.bounds(y, CONFIG.eps)
        deltas = jax.random.uniform(jax.random.PRNGKey(seed), (256, 12), minval=-CONFIG.eps, maxval=CONFIG.eps)
        deltas = jnp.concatenate([deltas, CONFIG.eps * jnp.sign(deltas[:64])])
        estimates = net(y + deltas)
        assert bool(jnp.all(jax.vmap(box.inflate(1e-4).contains)(estimates)))


def test_pgd_pulls_the_estimate_toward_the_centre(estimator):
    layout, net, metadata, _ = estimator
    attack = scenario.make_attack(CONFIG, net)
    y = stationary_observation(jnp.array([8.0, 5.0]), jnp.asarray(landmarks(layout)))
    y_tilde, _ = attack.perturb(y, attack.init(12), 0.0)
    assert float(jnp.max(jnp.abs(y_tilde - y))) <= CONFIG.eps + 1e-6
    centre = jnp.asarray(CONFIG.circle_centre)
    assert float(jnp.linalg.norm(net(y_tilde)[:2] - centre)) < float(jnp.linalg.norm(net(y)[:2] - centre)) - 0.02


def test_one_guardian_panel_keeps_the_attacked_loop_safe(tmp_path):
    if not model_path("triangle").exists():
        pytest.skip("committed weights are absent")
    config = dataclasses.replace(CONFIG, layouts=("triangle",), filters=("guardian",), num_trajectories=2,
                                 duration=2.0, analysis_nodes=4, latency_repeats=3)
    metrics = scenario.run(config, tmp_path)
    panel = metrics["panels"]["triangle/guardian"]
    assert panel["trajectories_leaving_square"] == 0 and panel["faults"] == 0
    assert panel["state_in_state_set_fraction"] == 1.0  # the true state is inside X̄ at every step
    assert (tmp_path / "vulnerability.png").exists() and (tmp_path / "metrics.json").exists()


@pytest.mark.slow
def test_quick_run_writes_the_figure_and_metrics(tmp_path):
    if not (model_path("square").exists() and model_path("triangle").exists()):
        pytest.skip("committed weights are absent")
    metrics = scenario.run(CONFIG, tmp_path)
    assert (tmp_path / "vulnerability.png").stat().st_size > 10000
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert set(written["panels"]) == {"square/hj", "square/guardian", "triangle/hj", "triangle/guardian"}
    for name, panel in metrics["panels"].items():
        assert panel["trajectories"] == CONFIG.num_trajectories
        if name.endswith("guardian"):
            assert panel["trajectories_leaving_square"] == 0 and panel["min_margin"] > 0
            assert panel["state_in_state_set_fraction"] == 1.0
    for layout in ("square", "triangle"):
        assert -1.0 <= written["layouts"][layout]["correlation_log_kappa_log_volume"] <= 1.0


def test_cli_options_map_onto_the_config():
    import argparse
    parser = argparse.ArgumentParser()
    scenario.add_arguments(parser)
    config = scenario.config_from_args(parser.parse_args(["--layout", "triangle", "--filter", "both",
                                                          "--trajectories", "7", "--quick"]))
    assert config.layouts == ("triangle",) and config.filters == ("hj", "guardian")
    assert config.num_trajectories == 7 and config.duration == CONFIG.duration
    assert scenario.config_from_args(parser.parse_args([])) == scenario.LandmarksConfig()
