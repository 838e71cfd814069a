"""The runway scenario end to end on a quick config (small grid, few steps and rollouts)."""

import dataclasses
import json

import numpy as np
import pytest

from guardian.scenarios import taxinet, taxinet_camera, taxinet_control

QUICK = taxinet.TaxinetConfig(
    num_steps=15, num_rollouts=2000, attack_iterations=5, grid_cross_track_nodes=41, grid_heading_nodes=21,
    solver_max_iterations=150, solver_margin=(0.0, 0.0),  # the plain DP: a coarse V, not certified either way
    gan_calibration_samples=2000)


def check_outputs(out, metrics):
    assert (out / "trajectories.png").stat().st_size > 10_000
    written = json.loads((out / "metrics.json").read_text())
    for name in ("none", "guardian"):
        filt = written["filters"][name]
        for key in ("runway_departures", "min_margin_m", "interventions", "state_set_outside_safe_steps",
                    "monte_carlo", "step_time_ms"):
            assert key in filt
        assert filt["monte_carlo"]["num_rollouts"] + filt["monte_carlo"]["rejected_starts"] == QUICK.num_rollouts
    parts = written["filters"]["guardian"]["step_time_ms"]
    assert {"control_step", "crown", "phi", "safe_control_search"} <= set(parts)
    guardian = metrics["filters"]["guardian"]
    assert guardian["true_state_outside_state_set_steps"] == 0  # the calibrated X̄ holds the state
    return guardian


@pytest.mark.slow
def test_render_camera_quick_run(tmp_path):
    metrics = taxinet.run(QUICK, tmp_path)
    check_outputs(tmp_path, metrics)
    assert metrics["estimator_error"]["estimator_calibration"]["num_samples"] >= 1000
    # the held-out maximum of N samples: δ = 2 / (N + 1) per observation, T·δ over the run
    n = metrics["estimator_error"]["estimator_calibration"]["num_samples"]
    assert np.isclose(metrics["guarantee"]["miss_probability_per_step"], 2 / (n + 1))
    guarantee = metrics["guarantee"]
    expected = None if guarantee["failed"] else QUICK.num_steps * 2 / (n + 1)  # no claim where a premise failed
    assert guarantee["failure_probability_bound"] == pytest.approx(expected)
    assert {p["name"] for p in guarantee["premises"]} >= {"x₀ ∈ Ω*", "Assumption 2 at every intervention",
                                                           "no faults", "x_t ∈ X̄_t at every step"}


@pytest.mark.slow
def test_gan_camera_quick_run(tmp_path, shared_dir):
    models = shared_dir / "models"
    if not (models / taxinet_camera.GENERATOR_FILE).is_file():
        pytest.skip("published TaxiNet models absent")
    # the authors' error buffer (1.5 m, 12°): X̄ small enough for Theorem 1's assumptions here
    config = dataclasses.replace(QUICK, camera="gan", models_dir=str(models), estimator_error=(1.5, 12.0))
    metrics = taxinet.run(config, tmp_path)
    guardian = check_outputs(tmp_path, metrics)
    assert guardian["runway_departures"] == 0 and guardian["monte_carlo"]["departures"] == 0
    assert metrics["estimator_error"]["source"] == "set by hand" and not metrics["estimator_error"]["sound"]
    # a hand-set error promises nothing: δ = 1, and no bound at all where a premise failed
    assert metrics["guarantee"]["failure_probability_bound"] == (None if metrics["guarantee"]["failed"] else 1.0)


def test_missing_models_dir_is_a_clear_error(tmp_path):
    config = dataclasses.replace(QUICK, camera="gan", models_dir=str(tmp_path))
    with pytest.raises(ValueError, match="models-dir"):
        taxinet.make_camera(config)


def test_nominal_controller_is_the_papers():
    x_hat = np.array([2.0, np.deg2rad(3.0)])
    assert np.isclose(float(taxinet_control.nominal_rudder(x_hat)), -0.74 * 2.0 - 0.44 * 3.0, atol=1e-5)
    assert float(taxinet_control.nominal_rudder(np.array([-30.0, 0.0]))) == 12.0
    assert float(taxinet_control.nominal_rudder(np.array([-30.0, 0.0]), limit_deg=7.0)) == 7.0
    nominal = taxinet_control.make_nominal(QUICK)
    assert np.isclose(float(nominal(x_hat)), np.tan(np.deg2rad(-0.74 * 2 - 0.44 * 3)), atol=1e-6)
    authors = taxinet_control.make_nominal(dataclasses.replace(QUICK, nominal_rudder_limit=7.0))
    assert np.isclose(float(authors(np.array([-30.0, 0.0]))), np.tan(np.deg2rad(7.0)), atol=1e-6)


@pytest.mark.parametrize("attack", taxinet_control.ATTACKS)
def test_attacks_move_the_nominal_rudder_their_way_within_eps(attack):
    """State-target PGD lowers the nominal rudder (toward the near edge), rudder-target PGD pulls it up
    toward +7° (the far edge); both stay within ε, and only the authors' variant may leave [0, 1]."""
    import jax

    config = dataclasses.replace(QUICK, attack=attack, attack_iterations=40,
                                 attack_clip_observation=attack == "state-target")
    observe, estimator, _ = taxinet.make_camera(config)
    pgd = taxinet_control.make_attack(config, estimator)
    y = observe(taxinet.initial_state(config), jax.random.PRNGKey(3))
    y_tilde, _ = pgd.perturb(y, pgd.init(y.shape[0]), 0.0)
    assert float(np.max(np.abs(np.asarray(y_tilde - y)))) <= config.eps + 1e-6
    rudder = lambda obs: float(taxinet_control.raw_rudder(estimator(obs)))
    if attack == "state-target":
        assert rudder(y_tilde) < rudder(y) and 0.0 <= float(y_tilde.min()) and float(y_tilde.max()) <= 1.0
    else:
        assert abs(rudder(y_tilde) - 7.0) < abs(rudder(y) - 7.0)


def test_command_line_profile_and_options():
    import argparse

    parser = argparse.ArgumentParser()
    taxinet.add_arguments(parser)
    config = taxinet.config_from_args(parser.parse_args(["--profile", "authors", "--initial-heading", "4",
                                                         "--eps", "0.03"]))
    assert config.attack == "rudder-target" and config.estimator_error == (1.5, 12.0) and config.smoothing == 0.5
    assert config.nominal_rudder_limit == 7.0 and not config.attack_clip_observation
    assert config.initial_state == (200.0, -5.0, 4.0) and config.eps == 0.03
    default = taxinet.config_from_args(parser.parse_args([]))
    assert default == taxinet.TaxinetConfig()


def test_attack_reach_never_exceeds_the_crown_bound():
    """What PGD finds is an attack within ε, so CROWN's bound on the operating-point shift covers it."""
    observe, estimator, _ = taxinet.make_camera(QUICK)
    reach = taxinet_control.attack_reach(QUICK, observe, estimator, cross_tracks=(-10.0, -5.0), samples=2,
                                 iterations=20, restarts=2)
    assert len(reach["rows"]) == 4
    for row in reach["rows"]:
        assert 0.0 <= row["pgd_shift_m"] <= row["crown_shift_bound_m"] + 1e-3
    assert reach["edge_any_attack_can_hold"] or not reach["edge_pgd_can_hold"]



def test_a_few_steps_of_the_closed_loop_with_crown_and_guardian():
    """The real loop (render camera, CROWN X̄ on the pixels, recursive X̄, PGD at ε) with a nominal
    controller that holds full left rudder, from 0.7 m inside the left edge heading 8° toward it:
    without a filter the aircraft leaves the runway within 12 steps; with GUARDIAN the true state
    stays in X̄, in Ω* and on the runway, every pass has Φ(X̄, u_nominal) >= 0, every intervention
    carries an Assumption-2 code."""
    import jax

    from guardian.filters import ASSUMPTION_FAILED, ASSUMPTION_HELD, ASSUMPTION_NOT_CHECKED
    from guardian.reach.assumptions import assumption_maps
    from guardian.systems.taxi import MAX_RUDDER_DEG, rudder_to_control

    config = dataclasses.replace(QUICK, num_steps=12, initial_state=(200.0, -9.3, -8.0))
    value_fn, _ = taxinet.build_value_function(config)
    observe, estimator, calibration = taxinet.make_camera(config)
    bounder = taxinet.make_bounder(config, estimator, calibration)
    system = taxinet.make_system(config)
    filters = taxinet.make_filters(config, value_fn, assumption_maps(system, value_fn))
    hard_left = lambda x_hat, t: rudder_to_control(-MAX_RUDDER_DEG) + 0.0 * x_hat[0]

    def run(name):
        loop = dataclasses.replace(taxinet.make_loop(config, filters[name], observe, bounder), nominal=hard_left)
        return jax.jit(loop.rollout, static_argnums=2)(taxinet.initial_state(config), jax.random.PRNGKey(0),
                                                        config.num_steps)

    x0 = taxinet.initial_state(config)[1:]
    assert float(value_fn.interpolate(x0)) >= 0  # Theorem 1's hypothesis x_0 ∈ Ω*
    assert np.min(np.asarray(run("none").states)[:, 1]) < -system.half_width  # unfiltered, it leaves
    trajectory = run("guardian")
    states = np.asarray(trajectory.states)
    lower, upper = np.asarray(trajectory.state_sets.lower), np.asarray(trajectory.state_sets.upper)
    assert np.all((states[:-1, 1:] >= lower) & (states[:-1, 1:] <= upper))  # x_t ∈ X̄_t (CROWN + calibrated e)
    assert np.all(np.abs(states[:, 1]) <= system.half_width)
    assert np.all(np.asarray(jax.vmap(value_fn.interpolate)(states[:, 1:])) >= 0)
    decisions = trajectory.decisions
    intervened = np.asarray(decisions.intervened)
    codes = np.asarray(decisions.assumption_2)
    assert intervened.any()
    assert np.all(np.isin(codes[intervened], [ASSUMPTION_HELD, ASSUMPTION_FAILED]))
    assert np.all(codes[~intervened] == ASSUMPTION_NOT_CHECKED)
    assert np.all(np.asarray(decisions.phi_nominal)[~intervened] >= 0)


def test_shipped_error_models_meet_their_miss_probability_and_are_found():
    """The shipped drawn models (guardian/data/taxinet/error_models.json) each keep δ <= the δ they
    were drawn for, and the runway's default settings find them without a draw."""
    from guardian import cache
    from guardian.error_model import ErrorBands
    from guardian.scenarios import taxinet_errors

    shipped = json.loads(taxinet_errors.SHIPPED.read_text())
    assert shipped
    for key, entry in shipped.items():
        assert cache.config_key(entry["settings"]) == key
        bands = ErrorBands.from_dict(entry["model"])
        assert bands.miss_probability <= entry["settings"]["miss_probability"]
        assert sum(c.num_samples for c in bands.calibrations) <= entry["settings"]["error_samples"]
    _, estimator, calibration = taxinet.make_camera(taxinet.TaxinetConfig())
    config = dataclasses.replace(taxinet.TaxinetConfig(), error_model="bands")
    never = lambda num, seed: pytest.fail("the default bands model must not need a draw")
    bands, source = taxinet_errors.error_bands(config, calibration, never, None)
    assert source == "shipped" and len(bands.calibrations) == len(config.heading_bands) - 1


def test_the_config_files_are_the_profiles_they_name():
    from pathlib import Path

    from guardian.scenarios.registry import load_config

    folder = Path(__file__).resolve().parents[1] / "configs"
    authors = load_config(taxinet, str(folder / "taxinet_authors.toml"))
    assert authors == dataclasses.replace(taxinet.TaxinetConfig(), **taxinet.AUTHORS_PROFILE)
    hash(authors)  # an AuditSpec holds it: it must hash (lists become tuples)
    drawn = load_config(taxinet, str(folder / "taxinet_global_error.toml"))
    assert drawn.error_model == "global" and drawn.miss_probability == 1e-4
    camera_model = load_config(taxinet, str(folder / "taxinet_camera_model.toml"))
    assert camera_model == dataclasses.replace(taxinet.TaxinetConfig(), camera="gan", error_model="camera-model")


# the random ±ε attack runs with -m slow; test_sensors_camera_model's hypothesis test covers it on every default run
@pytest.mark.parametrize("attack", ["pgd", pytest.param("random", marks=pytest.mark.slow)])
def test_the_camera_model_state_set_holds_the_true_state_at_every_step_of_attacked_runs(shared_dir, attack):
    """The runway with the generator as the camera and X̄ from its cell table (a coarse one here): under PGD at
    ε (or a random ±ε attack), x ∈ X̄ at every step, with no calibrated error and no δ."""
    import jax
    import jax.numpy as jnp

    from guardian.attacks import ConstantBias

    models = shared_dir / "models"
    config = dataclasses.replace(QUICK, camera="gan", models_dir=str(models), error_model="camera-model",
                                 camera_model_cells=(22, 30), camera_model_noise_splits=4,
                                 camera_model_rounds=2, camera_model_batch=2, num_steps=20)
    value_fn, _ = taxinet.build_value_function(config)
    observe, estimator, calibration = taxinet.make_camera(config)
    bounder, record, miss_probability = taxinet.state_bounder(config, estimator, calibration)
    assert miss_probability == 0.0 and record["sound"] and record["table"]["cells"] == [22, 30]
    filters = taxinet.make_filters(config, value_fn)
    loop = taxinet.make_loop(config, filters["guardian"], observe, bounder)
    if attack == "random":
        signs = jnp.sign(jax.random.normal(jax.random.PRNGKey(3), (estimator.input_size,)))
        loop = dataclasses.replace(loop, attack=ConstantBias(config.eps * signs))
    trajectory = jax.jit(loop.rollout, static_argnums=2)(taxinet.initial_state(config), jax.random.PRNGKey(1),
                                                          config.num_steps)
    states = np.asarray(trajectory.states)[:-1, 1:] * np.array([1.0, 1.0])
    lower, upper = np.asarray(trajectory.state_sets.lower), np.asarray(trajectory.state_sets.upper)
    gap = np.abs(np.asarray(trajectory.perturbed_observations) - np.asarray(trajectory.observations)).max()
    assert gap <= config.eps + 1e-6
    assert not np.isnan(lower).any()
    assert np.all((states >= lower) & (states <= upper)), np.nonzero(~((states >= lower) & (states <= upper)).all(1))
    with pytest.raises(ValueError, match="camera 'gan'"):
        taxinet.state_bounder(dataclasses.replace(config, camera="render"), estimator, calibration)


class _FlatValue:
    """A stand-in for V: the same value everywhere, with or without a certificate."""

    def __init__(self, value, certified):
        self.value, self.metadata = value, {"certificate": {"certified": certified}}

    def interpolate(self, x):
        return np.float32(self.value)


def test_the_runs_guarantee_lists_the_error_models_premises_and_claims_only_when_none_failed():
    metrics = {"assumption_2": {"held": 4, "interventions_checked": 4}, "faults": 0,
               "true_state_outside_state_set_steps": 0}
    camera = dataclasses.replace(QUICK, camera="gan", error_model="camera-model")
    record = {"premises": ["the camera is the generator", "the latent z within ±0.8"]}
    held = taxinet.run_guarantee(camera, metrics, _FlatValue(1.0, True), record, 0.0)
    assert held["failure_probability_bound"] == 0.0 and held["assumed"] == record["premises"]
    uncertified = taxinet.run_guarantee(camera, metrics, _FlatValue(1.0, False), record, 0.0)
    assert uncertified["failure_probability_bound"] is None and "V certified" in uncertified["failed"][0]
    outside = taxinet.run_guarantee(QUICK, metrics, _FlatValue(-1.0, True), {}, 1e-4)
    assert outside["failure_probability_bound"] is None and outside["failed"][0].startswith("x₀ ∈ Ω*")
    calibrated = taxinet.run_guarantee(QUICK, metrics, _FlatValue(1.0, True), {}, 1e-4)
    assert calibrated["failure_probability_bound"] == pytest.approx(QUICK.num_steps * 1e-4)
    assert calibrated["assumed"] == ["states drawn as in the error model's calibration"]
