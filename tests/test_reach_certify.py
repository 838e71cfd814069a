"""The invariance certificate: sound (what it certifies is invariant), and able to refuse."""

import json
import logging
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from guardian import cache
from guardian.reach import (Grid, SolverConfig, ValueFunction, certificate_record, certify, solve_discrete,
                            uncertified_message, with_certificate)
from guardian.scenarios.common import value_function_record
from guardian.sets import Box
from guardian.systems import scalar_system
from guardian.systems.base import LinearSystem
from guardian.systems.double_integrator import axis_system
from guardian.systems.taxi import taxi_system

SCALAR = scalar_system()
# x⁺ = 1.1 x + 0.1 (u + d), |u| <= 1, |d| <= 0.01: from |x| > 0.99 no control stops |x| growing,
# so the largest robustly invariant set is |x| <= 0.99 and the constraint 2 - |x| is not invariant
UNSTABLE = LinearSystem(sampling_time=0.1, control_lower=-1.0, control_upper=1.0,
                        disturbance=Box(np.array([-0.01]), np.array([0.01])), A=np.array([[1.1]]),
                        B=np.array([0.1]), E=np.array([[0.1]]), offset=np.zeros(1),
                        safe_box=Box(np.array([-2.0]), np.array([2.0])))
UNSTABLE_GRID = Grid((-3.0,), (3.0,), (61,))
INVARIANT_BOUND = 0.99  # (B ū - E d̄) / (A - 1)
AXIS = axis_system(disturbance_bound=0.5)  # the landmark scenario's (p, v; u) subsystem, coarse grid, larger D


@pytest.fixture(scope="module")
def scalar_value():
    return solve_discrete(SCALAR, Grid((-1.5,), (1.5,), (151,)))[0]


@pytest.fixture(scope="module")
def constraint_only():
    nodes = UNSTABLE_GRID.nodes().reshape(-1, 1)
    return ValueFunction(UNSTABLE_GRID, jax.vmap(UNSTABLE.constraint)(nodes))


@pytest.fixture(scope="module")
def axis_certificate():
    value_fn = solve_discrete(AXIS, Grid((-1.0, -6.0), (11.0, 6.0), (25, 25)), SolverConfig(tolerance=1e-4))[0]
    return value_fn, certify(value_fn, AXIS, max_splits=2)


def test_the_dp_fixed_point_of_the_scalar_system_certifies(scalar_value):
    certificate = certify(scalar_value, SCALAR)
    assert certificate.certified and certificate.level == 0.0 and certificate.certified_fraction == 1.0
    assert certificate.cells_checked == 102  # the 100 cells of [-1, 1], and the two outside that touch V = 0 at ±1
    assert certificate.cells_checked == certificate.cells_certified and not certificate.uncertified_cells
    points = np.linspace(-1.0, 1.0, 2001, dtype=np.float32)[:, None]  # Ω*
    inside = (points >= certificate.witness_lower[:, 0]) & (points <= certificate.witness_upper[:, 0])
    assert np.all(inside.any(axis=1))  # the witness boxes cover Ω*


def test_a_constraint_that_is_not_invariant_is_refused_and_a_higher_level_certifies(constraint_only):
    certificate = certify(constraint_only, UNSTABLE)
    assert not certificate.certified and certificate.cells_uncertified > 0
    uncertified_edges = np.abs(np.array([c[0] for c in certificate.uncertified_cells]))
    assert np.all(uncertified_edges >= 1.8)  # the cells at the edges |x| ≈ 2 of {c >= 0}
    # {2 - |x| >= c} is invariant only if 2 - c <= 0.99: no smaller level may be certified
    assert 2.0 - INVARIANT_BOUND <= certificate.level <= 2.0 - INVARIANT_BOUND + 0.1
    assert certify(constraint_only.shifted(-certificate.level), UNSTABLE).certified  # a filter can run on V - c
    for below in (0.0, 0.5, 1.0):
        assert not certify(constraint_only.shifted(-below), UNSTABLE).certified


def test_a_value_function_shifted_up_is_refused_where_it_claims_too_much():
    value_fn = solve_discrete(UNSTABLE, UNSTABLE_GRID)[0]  # V ≈ -1 outside |x| <= 0.9, >= 1.1 inside
    certificate = certify(value_fn.shifted(1.5), UNSTABLE)
    assert not certificate.certified  # {V + 1.5 >= 0} is the whole grid: its edges leave it
    assert certificate.level is not None and certificate.level > 0.5  # = above the value -1 + 1.5


def test_a_disturbance_stronger_than_the_control_leaves_no_level_invariant():
    gusty = scalar_system(disturbance_bound=1.5)  # |d| <= 1.5 > |u| <= 1: every bounded set can be left
    grid = Grid((-1.5,), (1.5,), (31,))
    constraint = ValueFunction(grid, jax.vmap(gusty.constraint)(grid.nodes().reshape(-1, 1)))
    certificate = certify(constraint, gusty)
    assert not certificate.certified and certificate.level is None  # the cells at each level's edge fail


def test_the_levels_search_agrees_with_direct_checks_on_two_dimensions(axis_certificate):
    value_fn, certificate = axis_certificate
    assert 0 < certificate.certified_fraction < 1  # a tight V: the cells along its zero level fail
    # no level certifies this V (every level set of a braking value function is tight), and the
    # direct check agrees at a few levels
    assert certificate.level is None
    for level in (0.5, 2.0, 4.0):
        assert not certify(value_fn.shifted(-level), AXIS, max_splits=2).certified


def test_refuses_a_grid_of_another_dimension(scalar_value):
    with pytest.raises(ValueError, match="dimensions"):
        certify(scalar_value, AXIS)


_interpolate_all = jax.jit(lambda value_fn, points: jax.vmap(value_fn.interpolate)(points))
_interpolate_grid = jax.jit(lambda value_fn, points: jax.vmap(jax.vmap(value_fn.interpolate))(points))


@jax.jit
def _values_now_and_next(value_fn, states, control, disturbances):
    """Returns V(x) and V(f(x, u, d)) for the axis system, states and disturbances (N, 2)."""
    step = lambda x, d: AXIS.step(x, control, d)
    return jax.vmap(value_fn.interpolate)(states), jax.vmap(value_fn.interpolate)(jax.vmap(step)(states, disturbances))


@settings(max_examples=40, deadline=None)
@given(st.data(), st.integers(0, 2**31 - 1))
def test_certified_boxes_keep_their_states_in_the_safe_set(axis_certificate, data, seed):
    """Soundness: the states of a witness box with V >= 0, under its control and any d in D, have
    V >= 0 next. Boxes are drawn from those at ∂Ω* (a corner with V < 0.3), where a wrong
    certificate shows: certifying by the boxes' centres instead of the boxes fails here."""
    value_fn, certificate = axis_certificate
    corners = jax.vmap(lambda lo, hi: Box(lo, hi).vertices())(certificate.witness_lower, certificate.witness_upper)
    near_edge = np.nonzero(np.min(np.asarray(_interpolate_grid(value_fn, corners)), axis=1) < 0.3)[0]
    i = data.draw(st.sampled_from(near_edge.tolist()))
    key_states, key_disturbances = jax.random.split(jax.random.PRNGKey(seed % 2**16))
    box = Box(jnp.asarray(certificate.witness_lower[i]), jnp.asarray(certificate.witness_upper[i]))
    states = jnp.concatenate([box.vertices(), box.sample(key_states, 508)])
    disturbances = AXIS.sample_disturbance(key_disturbances, (512,)).at[:4].set(AXIS.disturbance.vertices())
    now, after = _values_now_and_next(value_fn, states, certificate.witness_controls[i], disturbances)
    now, after = np.asarray(now), np.asarray(after)
    assert np.all(after[now >= 0] >= 0)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_the_interpolant_peaks_at_a_corner_of_any_box_inside_one_cell(seed):
    """The premise that lets a part of a cell be skipped: on a box inside one grid cell the
    multilinear interpolant is multilinear, so its maximum is at one of the box's corners."""
    rng = np.random.default_rng(seed)
    grid = Grid((0.0, 0.0), (3.0, 2.0), (4, 3))
    value_fn = ValueFunction(grid, jnp.asarray(rng.normal(size=grid.shape), jnp.float32))
    cell = rng.integers(0, [3, 2])
    ends = np.sort(rng.uniform(0, 1, (2, 2)), axis=0) + cell
    box = Box(jnp.asarray(ends[0], jnp.float32), jnp.asarray(ends[1], jnp.float32))
    corners = np.max(np.asarray(_interpolate_all(value_fn, box.vertices())))
    inside = np.asarray(_interpolate_all(value_fn, box.sample(jax.random.PRNGKey(seed % 1000), 256)))
    assert np.all(inside <= corners + 1e-5)


def test_the_certificate_travels_with_the_cached_artefact_and_a_failure_is_flagged(tmp_path, caplog,
                                                                                   constraint_only):
    build = lambda: with_certificate(constraint_only, UNSTABLE)
    first, cached = cache.cached_value_function("unstable", {"system": "unstable"}, build, tmp_path)
    second, cached_again = cache.cached_value_function("unstable", {"system": "unstable"}, build, tmp_path)
    assert not cached and cached_again
    assert second.metadata["certificate"] == json.loads(json.dumps(first.metadata["certificate"]))
    assert second.metadata["build_seconds"] > 0
    with caplog.at_level(logging.WARNING):
        record = value_function_record("unstable", second)
    assert record["certificate"]["certified"] is False
    assert "NOT certified" in caplog.text


def test_a_cache_entry_without_metadata_is_rebuilt(tmp_path, scalar_value):
    config = {"system": "scalar-test"}
    path = tmp_path / "value_functions" / f"old-{cache.config_key(config)}.npz"
    ValueFunction(scalar_value.grid, scalar_value.values, config).save(path)  # as written before metadata
    value_fn, cached = cache.cached_value_function("old", config, lambda: with_certificate(scalar_value, SCALAR),
                                                   tmp_path)
    assert not cached and value_fn.metadata["certificate"]["certified"]


def test_the_scalar_scenario_records_the_solve_and_the_certificate():
    from guardian.scenarios import scalar

    value_fn, _ = scalar.build_value_function(scalar.ScalarConfig(grid_nodes=301))
    solve = value_fn.metadata["solve_report"]
    assert solve["converged"] and solve["iterations"] > 1
    assert value_fn.metadata["certificate"]["certified"] and value_fn.metadata["certificate"]["level"] == 0.0


def test_guardian_certify_writes_the_certificate(tmp_path, capsys):
    from guardian.cli import main

    assert main(["--quiet", "certify", "scalar", "--out", str(tmp_path)]) == 0
    written = json.loads((tmp_path / "certificate.json").read_text())["subsystems"]["scalar"]
    assert written["certified"] and written["certified_fraction"] == 1.0 and written["solve_report"]["converged"]
    assert '"level": 0.0' in capsys.readouterr().out


def test_a_successor_margin_makes_a_tight_axis_value_certifiable():
    """The landmark axis (p, v; u) on a 31 × 31 grid: the plain DP's V is tight along ∂Ω* and fails
    there; with successor boxes inflated by 0.15 of a cell {V >= 0} certifies at level 0, a little smaller."""
    axis = axis_system()
    grid = Grid((-1.0, -6.0), (11.0, 6.0), (31, 31))
    plain = solve_discrete(axis, grid, SolverConfig(tolerance=1e-4))[0]
    margin = tuple(0.15 * h for h in grid.spacing)
    robust = solve_discrete(axis, grid, SolverConfig(tolerance=1e-4, successor_margin=margin))[0]
    assert not certify(plain, axis).certified
    certificate = certify(robust, axis)
    assert certificate.certified and certificate.level == 0.0
    inside, inside_plain = (int((np.asarray(v.values) >= 0).sum()) for v in (robust, plain))
    assert 0.85 * inside_plain < inside < inside_plain


def test_the_windowed_successor_minima_certify_as_the_exact_ones(axis_certificate, monkeypatch):
    """`certify` reads each successor box's minimum from a block of nodes it fits in
    (`min_over_small_box`); the certificate is the one `min_over_box` over the whole grid gives."""
    value_fn, windowed = axis_certificate
    monkeypatch.setattr(sys.modules["guardian.reach.certify"], "_window", lambda *args: None)
    exact = certify(value_fn, AXIS, max_splits=2)
    assert (windowed.cells_checked, windowed.cells_certified, windowed.level) == \
        (exact.cells_checked, exact.cells_certified, exact.level)
    for ours, theirs in ((windowed.witness_lower, exact.witness_lower), (windowed.witness_upper, exact.witness_upper),
                         (windowed.witness_controls, exact.witness_controls)):
        np.testing.assert_array_equal(ours, theirs)


@pytest.mark.slow  # test_a_successor_margin_makes_a_tight_axis_value_certifiable runs by default
def test_a_successor_margin_makes_a_runway_value_certifiable_on_a_small_grid():
    """The runway's (p_y, θ) system on 57 × 121 nodes (0.5 m × 1.5°): the plain DP's {V >= 0} fails
    along its edge and no level certifies; inflating the successor boxes by 0.15 of a cell (the
    scenario's default margin, in cells) certifies {V >= 0} itself, at the cost of part of Ω*."""
    system = taxi_system()
    grid = Grid((-14.0, -np.pi / 2), (14.0, np.pi / 2), (57, 121))
    plain = solve_discrete(system, grid, SolverConfig(num_controls=11, tolerance=1e-4))[0]
    margin = tuple(0.15 * h for h in grid.spacing)
    robust, report = solve_discrete(system, grid, SolverConfig(num_controls=11, tolerance=1e-4, max_iterations=6000,
                                                               successor_margin=margin))
    assert report.converged
    uncertified = certify(plain, system, 11)
    assert not uncertified.certified and uncertified.level is None
    certificate = certify(robust, system, 11)
    assert certificate.certified and certificate.level == 0.0
    inside, inside_plain = (int((np.asarray(v.values) >= 0).sum()) for v in (robust, plain))
    assert 0.5 * inside_plain < inside < inside_plain


def test_the_certificate_record_and_message_say_what_v_carries(constraint_only, scalar_value):
    """metrics.json's `certificate` of a filter's V, and the warning text: none, not certified, certified."""
    assert certificate_record(constraint_only) == {"certified": None, "certified_fraction": None,
                                                   "cells_checked": None, "cells_certified": None, "level": None}
    assert "no invariance certificate" in uncertified_message(constraint_only)
    failing = with_certificate(constraint_only, UNSTABLE)
    record = certificate_record(failing)
    assert record["certified"] is False and 0 < record["certified_fraction"] < 1 and record["level"] > 0
    message = uncertified_message(failing)
    assert "NOT certified" in message and f"fraction {record['certified_fraction']:.4f}" in message
    certified = with_certificate(scalar_value, SCALAR)
    assert certificate_record(certified)["certified"] is True and certificate_record(certified)["level"] == 0.0
    assert uncertified_message(certified) is None


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["landmarks", "taxinet"])
def test_guardian_certify_certifies_the_default_value_functions(scenario, tmp_path):
    """`guardian certify landmarks|taxinet` at the defaults (their successor margin): every subsystem's
    {V >= 0} certified, level 0, exit status 0."""
    from guardian.cli import main

    assert main(["--quiet", "certify", scenario, "--out", str(tmp_path)]) == 0
    for name, result in json.loads((tmp_path / "certificate.json").read_text())["subsystems"].items():
        assert result["certified"] and result["level"] == 0.0 and result["certified_fraction"] == 1.0, name
        assert result["solve_report"]["converged"] and result["omega_star_nodes"] > 0
