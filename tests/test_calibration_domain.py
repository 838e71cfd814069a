import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from guardian import audit
from guardian.filters import GuardianFilter
from guardian.nn.calibrate import ErrorCalibration, calibrate_error, omega_star_coverage
from guardian.reach import Grid, SolverConfig, ValueFunction, solve_discrete
from guardian.scenarios import landmarks as scenario
from guardian.scenarios import landmarks_domain
from guardian.scenarios.landmarks_train import model_path
from guardian.sets import Box
from guardian.systems.double_integrator import axis_system


def test_the_domain_round_trips_and_defaults_to_the_samples_bounding_box():
    rng = np.random.default_rng(0)
    true = rng.uniform([-1.0, 2.0], [1.0, 3.0], (200, 2))
    calibration = calibrate_error(true, true + 0.1 * rng.standard_normal((200, 2)))
    np.testing.assert_array_equal(calibration.domain.lower, true.min(axis=0))
    np.testing.assert_array_equal(calibration.domain.upper, true.max(axis=0))
    restored = ErrorCalibration.from_dict(json.loads(json.dumps(calibration.as_dict())))
    np.testing.assert_array_equal(restored.domain.lower, calibration.domain.lower)
    np.testing.assert_array_equal(restored.domain.upper, calibration.domain.upper)
    assert restored.contains(true).all() and not restored.contains(np.array([0.0, 3.5]))
    declared = calibrate_error(true, true, domain=Box(np.array([-2.0, 0.0]), np.array([2.0, 5.0])))
    assert ErrorCalibration.from_dict(declared.as_dict()).domain.upper.tolist() == [2.0, 5.0]
    # a record written before the domain was kept (the committed estimators' format) loads as unknown
    old = {k: v for k, v in calibration.as_dict().items() if k != "domain"}
    unknown = ErrorCalibration.from_dict(old)
    assert unknown.domain is None and not unknown.contains(true).any()
    assert unknown.miss_probability == calibration.miss_probability


def _toy_value(values) -> ValueFunction:
    """V on [0, 1]² with 3 × 3 nodes (spacing 0.5)."""
    return ValueFunction(Grid((0.0, 0.0), (1.0, 1.0), (3, 3)), jnp.asarray(values, jnp.float32))


def test_the_coverage_check_finds_omega_star_beyond_the_domain_between_nodes():
    # Ω*: around the centre node only (V = 1 there, -0.5 elsewhere): V >= 0 up to 2/3 of a cell out (1/3)
    value_fn = _toy_value(np.where(np.arange(9).reshape(3, 3) == 4, 1.0, -0.5))
    around = lambda r: Box(np.full(2, 0.5 - r), np.full(2, 0.5 + r))
    covering = omega_star_coverage(around(0.35), value_fn)
    assert covering == {"omega_star_nodes": 1, "fraction_in_domain": 1.0, "covers": True}
    # every node of Ω* is in this domain, yet V >= 0 beyond its faces (0.7 < 0.5 + 1/3)
    narrow = omega_star_coverage(around(0.2), value_fn)
    assert narrow["fraction_in_domain"] == 1.0 and narrow["covers"] is False
    # a domain that misses a node of Ω*
    value_fn = _toy_value(np.where(np.arange(9).reshape(3, 3) >= 4, 1.0, -0.5))
    missing = omega_star_coverage(Box(np.zeros(2), np.array([0.7, 1.0])), value_fn)
    assert missing["omega_star_nodes"] == 5 and missing["fraction_in_domain"] == pytest.approx(0.4)
    assert missing["covers"] is False
    assert omega_star_coverage(value_fn.grid.box, value_fn)["covers"] is True  # nothing of the grid is outside
    assert omega_star_coverage(None, value_fn) == {"omega_star_nodes": 5, "fraction_in_domain": 0.0, "covers": False}


def test_the_constrained_filter_never_passes_a_control_whose_successors_leave_the_domain():
    """The double integrator's axis with a calibration domain |v| <= 2 m/s: solved for the safe set ∩
    the domain, GUARDIAN applies a control with Φ >= 0 only where the whole successor box of X̄ lies in
    the domain; solved for the safe set alone, it passes controls that leave it."""
    system = axis_system()
    domain = Box(np.array([-0.5, -2.0]), np.array([10.5, 2.0]))
    grid = Grid((-1.0, -4.0), (11.0, 4.0), (21, 21))
    solver = SolverConfig(num_controls=11, tolerance=1e-3)
    constrained = landmarks_domain.constrained(system, Box(np.array([-0.5, -0.5, -2.0, -2.0]),
                                                           np.array([10.5, 10.5, 2.0, 2.0])), (0, 2))
    np.testing.assert_allclose(constrained.safe_box.lower, [0.0, -2.0])
    np.testing.assert_allclose(constrained.safe_box.upper, [10.0, 2.0])
    value_fn = solve_discrete(constrained, grid, solver)[0]
    assert omega_star_coverage(domain, value_fn)["covers"]
    plain = solve_discrete(system, grid, solver)[0]
    assert not omega_star_coverage(domain, plain)["covers"]

    rng = np.random.default_rng(1)
    centres = np.stack([rng.uniform(0.0, 10.0, 300), rng.uniform(-3.0, 3.0, 300)], axis=1)
    radii = rng.uniform(0.0, 0.4, (300, 2)) * np.array([1.0, 2.0])
    nominal = rng.choice([-5.0, -2.0, 0.0, 2.0, 5.0], 300)
    sets = Box.tree_unflatten(None, (jnp.asarray(centres - radii, jnp.float32), jnp.asarray(centres + radii, jnp.float32)))

    @jax.jit
    def steps(v, sets, nominal):  # V is an argument: one compilation serves both V's
        decisions = jax.vmap(GuardianFilter(system, v, num_controls=11).step)(sets, nominal)
        return decisions, jax.vmap(system.enclose)(sets, decisions.applied_control)

    def successors_outside(v):
        decisions, boxes = steps(v, sets, jnp.asarray(nominal, jnp.float32))
        inside = np.asarray(jax.vmap(domain.contains_box)(boxes))
        relied = np.asarray(decisions.phi_applied) >= 0  # the controls the filter vouches for
        return int(np.sum(relied & ~inside)), int(relied.sum())

    outside, relied = successors_outside(value_fn)
    assert outside == 0 and relied > 50
    assert successors_outside(plain)[0] > 0


def test_the_audit_counts_misses_inside_and_outside_the_calibration_domain_apart():
    values = np.array([[0.5, 0.4, 0.3, 0.2], [0.4, 0.3, 0.2, 0.1]])
    no = np.zeros((2, 3), bool)
    covered = np.array([[True, False, True], [False, True, False]])
    in_domain = np.array([[True, False, False], [True, True, True]])
    summary = audit.summarize(values, values, no, no, covered, covered, no, np.ones((2, 3, 1)), in_domain,
                              hostile=np.zeros(2, bool), keep_premise=np.zeros(2, bool))
    assert summary["calibration_misses"] == 3
    assert summary["calibration_misses_in_domain"] == 2 and summary["calibration_misses_outside_domain"] == 1
    assert summary["steps_outside_calibration_domain"] == 2 == summary["steps_outside_calibration_domain_in_safe_set"]
    assert summary["attempts_leaving_calibration_domain"] == 1
    # under the run's premises: attempt 1's miss at step 0; attempt 0's miss at step 1 is outside the domain,
    # and every later step of either follows a miss
    assert summary["calibration_misses_under_run_premises"] == 1
    assert summary["steps_under_run_premises"] == 2
    # no domain stated: every step counts as inside it
    plain = audit.summarize(values, values, no, no, covered, covered, no, np.ones((2, 3, 1)),
                            hostile=np.zeros(2, bool), keep_premise=np.zeros(2, bool))
    assert plain["calibration_misses_in_domain"] == 3 and plain["steps_outside_calibration_domain"] == 0


@pytest.fixture(scope="module")
def committed():
    if not (model_path("square").exists() and model_path("triangle").exists()):
        pytest.skip("committed weights are absent")
    return scenario.quick(scenario.LandmarksConfig())


def test_the_landmark_constraint_box_comes_from_the_estimators_recorded_domain(committed):
    domain = landmarks_domain.estimators_domain(committed)
    assert np.all(np.asarray(domain.upper)[2:] < 3.5) and np.all(np.asarray(domain.lower)[:2] < 0.0)
    box = landmarks_domain.constraint_box(committed)
    np.testing.assert_allclose(box.lower, [-0.4, -0.4, -3.0, -3.0])
    np.testing.assert_allclose(box.upper, [10.4, 10.4, 3.0, 3.0])
    assert np.all(np.asarray(box.lower) >= np.asarray(domain.lower))
    assert np.all(np.asarray(box.upper) <= np.asarray(domain.upper))
    assert landmarks_domain.constraint_box(dataclasses.replace(committed, calibration_domain="report")) is None
    with pytest.raises(ValueError):
        landmarks_domain.constraint_box(dataclasses.replace(committed, calibration_domain="widen"))


def test_the_domain_premise_holds_only_where_every_visited_state_is_in_the_domain():
    domain = Box(np.array([0.0, 0.0, -3.0, -3.0]), np.array([10.0, 10.0, 3.0, 3.0]))
    states = np.array([[[5.0, 5.0, 0.0, 1.0], [5.1, 5.0, 2.9, 1.0]], [[5.0, 5.0, 0.0, 0.0], [5.0, 5.0, 0.0, 3.5]]])
    premise = landmarks_domain.domain_premise(states, domain)
    assert premise.held is False and premise.detail.startswith("75.0000%")
    assert landmarks_domain.domain_premise(states[:1], domain).held is True
    assert landmarks_domain.domain_premise(states, None).held is False
