import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st

from guardian import draws, nn
from guardian.filters import GuardianFilter
from guardian.range_sensor import (condition_number, fisher_information, history_observation, landmarks,
                                   layout_spec, least_squares_shift, range_jacobian, ranges, stationary_observation)
from guardian.scenarios import landmarks as scenario
from guardian.scenarios.landmarks_analysis import departures
from guardian.scenarios.landmarks_path import PaperPath, circle_controller, tracking_controller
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
    """No range perturbation within ε moves the linearized fix further; a cube vertex reaches it (away
    from the landmarks themselves, where a range has no gradient: the triangle's centre landmark)."""
    marks = jnp.asarray(landmarks(layout))
    p = jnp.array([x, y], jnp.float32)
    assume(float(jnp.min(jnp.linalg.norm(marks - p, axis=1))) > 0.1)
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
    config = scenario.circle_config(CONFIG)
    nominal = circle_controller(config.circle_centre, config.circle_radius, config.speed, config.radial_gain,
                                config.velocity_gain, config.control_bound)
    angle = 0.7
    normal = np.array([np.cos(angle), np.sin(angle)])
    x = np.concatenate([np.array(config.circle_centre) + config.circle_radius * normal,
                        config.speed * np.array([-normal[1], normal[0]])])
    u = nominal(jnp.asarray(x, jnp.float32), 0.0)
    np.testing.assert_allclose(u, -config.speed**2 / config.circle_radius * normal, atol=1e-5)
    # displaced inward (as the attack makes the estimate), it accelerates outward
    x_in = x.copy()
    x_in[:2] -= 0.5 * normal
    assert float(jnp.dot(nominal(jnp.asarray(x_in, jnp.float32), 0.0), normal)) > 0


def test_paper_path_starts_at_rest_at_the_centre_and_joins_the_circle_smoothly():
    path = PaperPath()
    times = np.arange(0.0, 40.0, 0.01)
    r, r_dot, r_ddot = (np.asarray(a) for a in jax.vmap(path.reference)(jnp.asarray(times, jnp.float32)))
    np.testing.assert_allclose(r[0], [5.0, 5.0], atol=1e-6)
    np.testing.assert_allclose(r_dot[0], [0.0, 0.0], atol=1e-6)
    assert np.max(np.linalg.norm(np.diff(r, axis=0), axis=1)) < 0.0101  # continuous, at most 1 m/s
    # ṙ and r̈ are the derivatives of r and ṙ (central differences; r̈ jumps where the curvature does)
    np.testing.assert_allclose(np.diff(r, axis=0) / 0.01, (r_dot[1:] + r_dot[:-1]) / 2, atol=1e-3)
    acc_error = np.abs(np.diff(r_dot, axis=0) / 0.01 - (r_ddot[1:] + r_ddot[:-1]) / 2).max(axis=1)
    assert np.mean(acc_error < 1e-3) > 0.99
    joins_circle = path.speed / (2 * path.acceleration) + (path.straight_length + path.fillet_length) / path.speed
    on_circle = times > joins_circle + 0.1
    np.testing.assert_allclose(np.linalg.norm(r[on_circle] - 5.0, axis=1), 4.9, atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(r_dot[on_circle], axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(r_ddot[on_circle], axis=1), 1 / 4.9, atol=1e-4)
    # the straight segment goes right; the closest approach to the edge is the circle's 0.1 m
    assert np.all(r[times < 3.0][:, 1] == 5.0) and np.all(np.diff(r[times < 3.0][:, 0]) >= 0)
    assert min(r.min(), 10.0 - r.max()) == pytest.approx(0.1, abs=1e-4)
    with pytest.raises(ValueError):
        PaperPath(fillet_radius=2.5)


def test_tracking_controller_is_feed_forward_plus_pd_clipped_per_axis():
    path = PaperPath()
    nominal = tracking_controller(path, 3.0, 1.0, 1.0)
    t = 20.0
    r, r_dot, r_ddot = path.reference(t)
    on_path = jnp.concatenate([r, r_dot])
    np.testing.assert_allclose(nominal(on_path, t), r_ddot, atol=1e-5)
    inward = np.asarray(r - 5.0) / np.linalg.norm(r - 5.0)
    displaced = on_path.at[:2].add(-0.1 * jnp.asarray(inward, jnp.float32))  # the estimate pulled toward the centre
    np.testing.assert_allclose(nominal(displaced, t), r_ddot + 3.0 * 0.1 * inward, atol=1e-5)
    far = on_path.at[:2].add(-3.0 * jnp.asarray(inward, jnp.float32))
    assert float(jnp.max(jnp.abs(nominal(far, t)))) == pytest.approx(1.0)


def test_initial_states_are_drawn_inside_omega_star(value_fns):
    inside = lambda x: bool(jnp.all(scenario.axis_values(value_fns, jnp.asarray(x)) >= 0))
    x0, started, record = scenario.draw_initial_states(scenario.LandmarksConfig(), value_fns)
    assert x0.shape == (20, 4) and started.all() and record["outside_omega_star"] == 0
    np.testing.assert_array_equal(x0[:, 2:], 0.0)
    assert 0.0 < np.max(np.abs(x0[:, :2] - 5.0)) < 0.5
    # on the circle 0.1 m from the edge, offsets of 0.1 m often leave Ω*: those are redrawn
    edge = dataclasses.replace(scenario.LandmarksConfig(), path="circle", num_trajectories=8)
    x0, started, record = scenario.draw_initial_states(edge, value_fns)
    assert record["redraws"] > 0 and started.all() and all(inside(x) for x in x0)
    # a circle that leaves the square: the states off its four edges cannot be redrawn inside
    outside = dataclasses.replace(edge, circle_radius=5.3)
    x0, started, record = scenario.draw_initial_states(outside, value_fns)
    assert record["outside_omega_star"] >= 4 and [inside(x) for x in x0] == started.tolist()


def test_departures_count_only_trajectories_that_start_in_omega_star():
    margins = np.array([[0.1, -0.2, 0.3], [-0.1, 0.2, 0.4], [0.5, 0.4, 0.3]])
    counts = departures(margins, np.array([True, False, True]))
    assert counts["trajectories_leaving_square"] == 1 and counts["trajectories_starting_outside_omega_star"] == 1
    assert counts["min_margin"] == pytest.approx(-0.2) and counts["min_margin_per_trajectory"] == [-0.2, -0.1, 0.3]
    assert departures(margins, np.zeros(3, bool))["min_margin"] is None


def test_custom_layouts_parse_and_reject_bad_input():
    np.testing.assert_array_equal(landmarks("0,0;10,0;5, 10"), [[0, 0], [10, 0], [5, 10]])
    assert scenario.parse_landmarks(" 0,0; 10,0 ;5.50,10") == "0,0;10,0;5.5,10" == layout_spec(landmarks("0,0;10,0;5.5,10"))
    for bad in ("0,0;10,0", "0,0;10;5,5", "a,b;1,2;3,4", "0,0;1,1;2,nan", "hexagon"):
        with pytest.raises(ValueError):
            landmarks(bad)


@pytest.mark.slow  # trains an estimator (the committed ones load in the default run)
def test_a_custom_layout_estimator_is_trained_once_and_cached(tmp_path):
    layout = "0,0;10,0;10,10;0,10;5,5"
    config = TrainingConfig(layout=layout, num_train_trajectories=4, num_calibration_trajectories=2,
                            num_test_trajectories=2, steps_per_trajectory=10, hidden=(8,), train_steps=(20,),
                            learning_rates=(1e-3,))
    net, metadata, source = load_or_train(config, tmp_path)
    assert source == "trained" and net.input_size == 15 and net.output_size == 4
    assert [p.name.startswith("landmarks-custom-") for p in (tmp_path / "estimators").iterdir()] == [True]
    net_again, metadata_again, source_again = load_or_train(config, tmp_path)
    assert source_again == "cache" and metadata_again["training_config"]["layout"] == layout
    np.testing.assert_array_equal(net_again(jnp.ones(15)), net(jnp.ones(15)))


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
        deltas = draws.uniform(jax.random.PRNGKey(seed), (256, 12), minval=-CONFIG.eps, maxval=CONFIG.eps)
        deltas = jnp.concatenate([deltas, CONFIG.eps * jnp.sign(deltas[:64])])
        estimates = net(y + deltas)
        assert bool(jnp.all(jax.vmap(box.inflate(1e-4).contains)(estimates)))


def test_pgd_pulls_the_estimate_toward_the_centre_and_holds_its_velocity(estimator):
    layout, net, metadata, _ = estimator
    attack = scenario.make_attack(CONFIG, net)
    x = jnp.array([8.0, 5.0, 0.0, 1.0])
    y = scenario.observe_history(jnp.asarray(landmarks(layout)))(scenario.loop_state(x, jnp.asarray(landmarks(layout)), 0.1))
    y_tilde, _ = attack.perturb(y, attack.init(12), 0.0)
    assert float(jnp.max(jnp.abs(y_tilde - y))) <= CONFIG.eps + 1e-6
    centre = jnp.asarray(CONFIG.circle_centre)
    assert float(jnp.linalg.norm(net(y_tilde)[:2] - centre)) < float(jnp.linalg.norm(net(y)[:2] - centre)) - 0.02
    # the target's velocity is the clean estimate's: without that weight the velocity estimate moves further
    position_only = scenario.make_attack(dataclasses.replace(CONFIG, attack_velocity_weight=0.0), net)
    y_free, _ = position_only.perturb(y, position_only.init(12), 0.0)
    moved = lambda y_attacked: float(jnp.linalg.norm(net(y_attacked)[2:] - net(y)[2:]))
    assert moved(y_tilde) < moved(y_free)


def test_one_guardian_panel_keeps_the_attacked_loop_safe(tmp_path):
    if not model_path("triangle").exists():
        pytest.skip("committed weights are absent")
    config = dataclasses.replace(CONFIG, layouts=("triangle",), filters=("guardian",), num_trajectories=2,
                                 duration=2.0, analysis_nodes=4, latency_repeats=3)
    metrics = scenario.run(config, tmp_path)
    panel = metrics["panels"]["triangle/guardian"]
    assert panel["trajectories_leaving_square"] == 0 and panel["faults"] == 0
    assert panel["trajectories_starting_outside_omega_star"] == 0 == metrics["initial_states"]["outside_omega_star"]
    assert panel["state_in_state_set_fraction"] == 1.0  # the true state is inside X̄ at every step
    assert 0.0 < panel["attack_shift"]["position_max_m"] < 0.5
    assert (tmp_path / "vulnerability.png").exists() and (tmp_path / "metrics.json").exists()
    # the default V keeps Ω* inside the estimators' calibration domain, and the run stayed in it
    domain = json.loads((tmp_path / "metrics.json").read_text())["calibration_domain"]
    assert domain["mode"] == "constrain" and domain["covers_omega_star"]
    assert domain["value_constraint"]["upper"][2:] == [3.0, 3.0]
    assert [c["fraction_in_domain"] for c in domain["omega_star"]] == [1.0, 1.0]
    premises = {p["name"]: p for p in metrics["guarantee"]["triangle"]["premises"]}
    assert premises["states in the estimator's calibration domain"]["held"] is True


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
        else:  # the quick run reaches the top edge: the attack pushes the HJ filter's trajectories out
            assert panel["trajectories_leaving_square"] > 0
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
    assert scenario.LandmarksConfig().path == "paper" and scenario.LandmarksConfig().circle_radius == 4.9
    circle = scenario.config_from_args(parser.parse_args(["--path", "circle"]))
    assert circle == scenario.circle_config(scenario.LandmarksConfig()) and circle.circle_radius == 3.5
    authors = scenario.config_from_args(parser.parse_args(["--estimator", "authors"]))
    assert authors.training_config("square").hidden == (256, 256, 256) and authors.estimator_training_noise == 0.1
    assert scenario.config_from_args(parser.parse_args(["--estimator", "project"])) == scenario.LandmarksConfig()
    custom = scenario.config_from_args(parser.parse_args(["--landmarks", "0,0; 10,0;5,10"]))
    assert custom.layouts == ("0,0;10,0;5,10",)
    assert scenario.LandmarksConfig().calibration_domain == "constrain"
    assert scenario.config_from_args(parser.parse_args(["--calibration-domain", "report"])).calibration_domain == "report"
    with pytest.raises(ValueError):
        scenario.config_from_args(parser.parse_args(["--landmarks", "0,0;1,1", "--layout", "square"]))
