"""The error model: δ of a calibrated bound, bounds at a target δ, per-band bounds and the X̄ they give."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from guardian.error_model import BandedBounder, ErrorBands, calibrate_bands
from guardian.nn.calibrate import (ErrorCalibration, calibrate_error, quantile_for_miss_probability, rank_of_quantile,
                                   samples_for_miss_probability)


def test_miss_probability_is_the_conformal_rate():
    """For continuous exchangeable errors a new one exceeds the k-th smallest of N with probability
    exactly (N - k + 1)/(N + 1): here N = 9, k = 8 (quantile 7/8), so 0.2 per dimension."""
    rng = np.random.default_rng(0)
    trials, n = 40_000, 9
    errors = rng.standard_normal((trials, n + 1, 1))
    calibration = calibrate_error(np.zeros((n, 1)), errors[0, :n], quantile=7 / 8)
    assert calibration.rank == 8 and np.isclose(calibration.miss_probability, 0.2)
    kth = np.sort(np.abs(errors[:, :n, 0]), axis=1)[:, 7]
    rate = np.mean(np.abs(errors[:, n, 0]) > kth)
    assert abs(rate - 0.2) < 0.01
    # the maximum of 2-D errors: δ = 2 / (N + 1) by the union bound
    assert np.isclose(calibrate_error(np.zeros((99, 2)), rng.standard_normal((99, 2))).miss_probability, 0.02)


def test_the_bound_at_a_target_miss_probability_is_the_lowest_rank_that_meets_it():
    rng = np.random.default_rng(1)
    errors = rng.standard_normal((1000, 2))
    for target in (2 / 1001, 0.01, 0.05, 0.2):
        calibration = calibrate_error(np.zeros((1000, 2)), errors, miss_probability=target)
        assert calibration.miss_probability <= target
        looser = ErrorCalibration(calibration.error, 1000, (calibration.rank - 2) / 999, 0.0)
        assert looser.rank == calibration.rank - 1 and looser.miss_probability > target
        assert np.allclose(calibration.error, np.sort(np.abs(errors), axis=0)[calibration.rank - 1])
    with pytest.raises(ValueError, match="need"):
        calibrate_error(np.zeros((100, 2)), errors[:100], miss_probability=1e-3)
    assert samples_for_miss_probability(1e-3, 2) == 1999
    assert calibrate_error(np.zeros((1999, 2)), rng.standard_normal((1999, 2)), miss_probability=1e-3).quantile == 1.0
    assert rank_of_quantile(1000, quantile_for_miss_probability(1000, 0.05, 2)) == 1000 + 1 - 25


def test_confidence_bound_is_above_the_average_miss_probability():
    calibration = calibrate_error(np.zeros((10_000, 2)), np.random.default_rng(2).standard_normal((10_000, 2)))
    assert calibration.miss_probability < calibration.miss_probability_at_confidence < 10 * calibration.miss_probability
    record = calibration.as_dict()
    assert ErrorCalibration.from_dict(record).miss_probability == record["miss_probability"]


def _bands(errors, edges=(-30.0, -10.0, 0.0, 10.0, 30.0)):
    return ErrorBands(1, edges, tuple(ErrorCalibration(np.asarray(e, float), 999, 1.0, 0.0) for e in errors))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 5.0), st.floats(0.0, 20.0)), min_size=4, max_size=4),
       st.floats(-10, 10), st.floats(-29.9, 29.9), st.floats(-1, 1), st.floats(-1, 1), st.floats(0, 3), st.floats(0, 3))
def test_banded_state_set_holds_every_state_its_band_explains(errors, p_y, heading, fy, fh, wy, wh):
    """A true state x of band b with |x̂ - x| <= e_b and x̂ in the verified box [l, u] lies in X̄;
    X̄ is never wider than the one-bound box with the largest e."""
    bands = _bands(errors)
    b = int(np.searchsorted(np.asarray(bands.edges[0]), heading, side="right") - 1)
    x = np.array([p_y, heading], np.float32)
    x_hat = x + np.array([fy, fh], np.float32) * np.asarray(errors[b], np.float32)
    lower, upper = x_hat - np.array([wy, wh], np.float32), x_hat + np.array([wy, wh], np.float32)
    box = bands.state_set(lower, upper)
    tol = 1e-4 * (1 + np.abs(x))
    assert np.all(np.asarray(box.lower) <= x + tol) and np.all(x - tol <= np.asarray(box.upper))
    widest = np.max(np.asarray(errors), axis=0)
    assert np.all(np.asarray(box.lower) >= lower - widest - 1e-4) and np.all(np.asarray(box.upper) <= upper + widest + 1e-4)


def test_bands_drop_out_where_their_error_cannot_explain_the_estimate():
    """Large errors only at large headings: a small-heading estimate gets the small bands' X̄."""
    bands = _bands([(4.0, 8.0), (1.0, 3.0), (1.0, 3.0), (4.0, 8.0)])
    box = bands.state_set(np.array([0.0, -1.0], np.float32), np.array([0.5, 1.0], np.float32))
    assert np.allclose(box.lower, [-1.0, -4.0]) and np.allclose(box.upper, [1.5, 4.0])
    # beyond the calibrated headings no band explains it: the widest error, unclipped
    box = bands.state_set(np.array([0.0, 60.0], np.float32), np.array([0.0, 60.0], np.float32))
    assert np.allclose(box.lower, [-4.0, 52.0]) and np.allclose(box.upper, [4.0, 68.0])
    nan = bands.state_set(np.array([np.nan, 0.0], np.float32), np.array([0.0, 0.0], np.float32))
    assert np.isnan(np.asarray(nan.lower)).any()  # a faulty box stays a fault
    single = ErrorBands.single(ErrorCalibration(np.array([2.0, 5.0]), 10, 1.0, 0.0))
    box = single.state_set(np.array([1.0, 2.0], np.float32), np.array([3.0, 4.0], np.float32))
    assert np.allclose(box.lower, [-1.0, -3.0]) and np.allclose(box.upper, [5.0, 9.0])
    restored = ErrorBands.from_dict(bands.as_dict())
    assert restored.edges == bands.edges and np.array_equal(restored.errors, bands.errors)


def test_calibrate_bands_uses_the_true_state_band_and_each_band_delta():
    rng = np.random.default_rng(3)
    true = np.stack([rng.uniform(-10, 10, 4000), rng.uniform(-30, 30, 4000)], 1)
    scale = np.where(np.abs(true[:, 1]) > 20, 5.0, 1.0)[:, None]
    estimates = true + scale * rng.uniform(-1, 1, true.shape)
    bands = calibrate_bands(true, estimates, 1, (-30.0, -20.0, 0.0, 20.0, 30.0), miss_probability=0.01)
    assert bands.errors[0, 0] > 3 and bands.errors[1, 0] < 1.01 and bands.errors[3, 0] > 3
    assert bands.miss_probability <= 0.01
    assert all(c.num_samples > 500 for c in bands.calibrations)
    assert sum(c.num_samples for c in bands.calibrations) == 4000


def test_banded_bounder_wraps_the_verified_box():
    import jax.numpy as jnp

    from guardian.nn import init_mlp
    from guardian.verify import CrownBounder

    import jax
    net = init_mlp(jax.random.PRNGKey(0), [3, 8, 2])
    bands = _bands([(1.0, 1.0)] * 4)
    bounder = BandedBounder(CrownBounder(net, jnp.zeros(2), "crown"), bands)
    y = jnp.array([0.1, -0.2, 0.3])
    box = bounder.bounds(y, 0.01)
    inner = CrownBounder(net, jnp.zeros(2)).bounds(y, 0.01)
    assert np.allclose(box.lower[0], inner.lower[0] - 1.0) and np.allclose(box.upper[0], inner.upper[0] + 1.0)
    assert bounder.with_method("ibp").method == "ibp" and bounder.network is net


def _cells(errors, y_edges=(-10.0, 0.0, 10.0), h_edges=(-30.0, -10.0, 10.0, 30.0)):
    """A grid over (p_y, θ) with one calibration per cell (C order: θ fastest), each at δ_c = 2/1000."""
    return ErrorBands((0, 1), (y_edges, h_edges), tuple(ErrorCalibration(np.asarray(e, float), 999, 1.0, 0.0)
                                                       for e in errors))


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 8.0), st.floats(0.0, 20.0)), min_size=6, max_size=6),
       st.floats(-10, 10), st.floats(-30, 30), st.floats(-1, 1), st.floats(-1, 1), st.floats(0, 3), st.floats(0, 3))
def test_cells_state_set_holds_every_state_its_cell_explains(errors, p_y, heading, fy, fh, wy, wh):
    """A true state x of cell c (a grid over two dimensions) with |x̂ - x| <= e_c and x̂ in the
    verified box [l, u] lies in X̄, which is never wider than the one-bound box with the largest e."""
    cells = _cells(errors)
    x = np.array([p_y, heading], np.float32)
    c = int(cells.cell_index(x))
    assert c >= 0
    x_hat = x + 0.999 * np.array([fy, fh], np.float32) * np.asarray(errors[c], np.float32)  # within e_c in float32
    cell, explained = cells.explains(x, x_hat)
    assert int(cell) == c and bool(explained)
    lower, upper = x_hat - np.array([wy, wh], np.float32), x_hat + np.array([wy, wh], np.float32)
    box = cells.state_set(lower, upper)
    tol = 1e-4 * (1 + np.abs(x))
    assert np.all(np.asarray(box.lower) <= x + tol) and np.all(x - tol <= np.asarray(box.upper))
    widest = np.max(np.asarray(errors), axis=0)
    assert np.all(np.asarray(box.lower) >= lower - widest - 1e-4) and np.all(np.asarray(box.upper) <= upper + widest + 1e-4)


def test_cells_over_one_dimension_are_the_bands():
    """A grid whose p_y axis is one cell over (-∞, ∞) gives the heading bands' X̄, jitted or not."""
    import jax

    errors = [(4.0, 8.0), (1.0, 3.0), (1.0, 3.0), (4.0, 8.0)]
    bands = _bands(errors)
    cells = _cells(errors, y_edges=(-np.inf, np.inf), h_edges=bands.edges[0])
    assert bands.dimensions == (1,) and bands.shape == (4,) and cells.shape == (1, 4)
    rng = np.random.default_rng(4)
    jitted = jax.jit(cells.state_set)
    for _ in range(50):
        lower = rng.uniform([-12, -40], [12, 40]).astype(np.float32)
        upper = lower + rng.uniform(0, [3, 10]).astype(np.float32)
        a, b = bands.state_set(lower, upper), jitted(lower, upper)
        assert np.allclose(a.lower, b.lower) and np.allclose(a.upper, b.upper)
    restored = ErrorBands.from_dict(cells.as_dict())
    assert restored.edges == cells.edges and restored.dimensions == (0, 1)
    old = {"dimension": 1, "edges": list(bands.edges[0]), "bands": [c.as_dict() for c in bands.calibrations]}
    assert ErrorBands.from_dict(old).edges == bands.edges  # the 1-D record of the shipped file


def test_cells_that_cannot_explain_the_estimate_drop_out():
    """Large errors only near the edge p_y < 0 at large headings: a centred estimate's X̄ is the small cells'."""
    errors = [(6.0, 12.0), (1.0, 3.0), (6.0, 12.0), (1.0, 3.0), (1.0, 3.0), (1.0, 3.0)]
    cells = _cells(errors)
    box = cells.state_set(np.array([1.5, -1.0], np.float32), np.array([2.0, 1.0], np.float32))
    # cells (p_y < 0, |θ| > 10) would explain p_y >= -4.5 only with θ beyond ±10 - their e_θ = 12 reaches:
    # X̄'s θ spans them (to ±13), its p_y their piece [-4.5, 0) and the small cells' [0.5, 3]
    assert np.allclose(box.lower, [-4.5, -13.0]) and np.allclose(box.upper, [3.0, 13.0])
    # far from the edge cells (p_y > 6.1) only the p_y >= 0 cells explain it: the small errors alone
    box = cells.state_set(np.array([7.0, -1.0], np.float32), np.array([7.5, 1.0], np.float32))
    assert np.allclose(box.lower, [6.0, -4.0]) and np.allclose(box.upper, [8.5, 4.0])


def test_states_outside_every_cell_are_uncalibrated_and_reported_not_dropped_silently():
    """Beyond the grid (|θ| > 30°) a state has no cell (-1), its estimate is never 'explained', and
    X̄ holds only states of the grid; where no cell explains the box, X̄ is the widest bound, unclipped."""
    import jax

    cells = _cells([(1.0, 3.0)] * 6)
    outside = np.array([0.0, 40.0], np.float32)
    assert int(jax.jit(cells.cell_index)(outside)) == -1
    cell, explained = jax.jit(cells.explains)(outside, outside)
    assert int(cell) == -1 and not bool(explained)
    box = cells.state_set(np.array([0.0, 28.0], np.float32), np.array([0.0, 28.0], np.float32))
    assert np.allclose(box.upper, [1.0, 30.0])  # clipped to the grid: x = 40° is a failed premise there
    box = cells.state_set(np.array([0.0, 45.0], np.float32), np.array([0.0, 45.0], np.float32))
    assert np.allclose(box.lower, [-1.0, 42.0]) and np.allclose(box.upper, [1.0, 48.0])
    assert [int(cells.cell_index(np.array(s, np.float32))) for s in ([-10, -30], [10, 30], [0, 10], [-0.1, 9.9])] \
        == [0, 5, 5, 1]  # the last cell of each axis is closed, the others half-open [low, high)


def test_calibrate_cells_uses_each_stratum_and_its_delta():
    rng = np.random.default_rng(5)
    edges = ((-10.0, 0.0, 10.0), (-30.0, 0.0, 30.0))
    strata = [((-10, 0), (-30, 0)), ((-10, 0), (0, 30)), ((0, 10), (-30, 0)), ((0, 10), (0, 30))]
    true = np.concatenate([np.stack([rng.uniform(*y, 1000), rng.uniform(*h, 1000)], 1) for y, h in strata])
    scale = np.repeat([1.0, 4.0, 1.0, 1.0], 1000)[:, None]
    estimates = true + scale * rng.uniform(-1, 1, true.shape)
    cells = calibrate_bands(true, estimates, (0, 1), edges, miss_probability=0.01,
                            members=np.repeat(np.arange(4), 1000))
    assert cells.shape == (2, 2) and cells.errors[1, 0] > 3 and cells.errors[0, 0] < 1.01
    assert all(c.num_samples == 1000 for c in cells.calibrations) and cells.miss_probability <= 0.01
    assert np.allclose(cells.miss_probabilities, [c.miss_probability for c in cells.calibrations])
    with pytest.raises(ValueError, match="outside the cell"):
        calibrate_bands(true, estimates, (0, 1), edges, miss_probability=0.01, members=np.repeat([3, 2, 1, 0], 1000))
