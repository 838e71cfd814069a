"""The state-conditional error model in the runway scenario and the audit: the config choice, the
per-cell clean-miss counts and their Clopper-Pearson intervals against δ_c."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from guardian.audit.summary import cell_counts, clopper_pearson, error_model_report, summarize
from guardian.error_model import BandedBounder, ErrorBands
from guardian.scenarios import taxinet, taxinet_errors
from guardian.scenarios.registry import load_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_the_cells_config_finds_its_shipped_model_without_a_draw():
    config = load_config(taxinet, str(CONFIGS / "taxinet_cells.toml"))
    assert config == dataclasses.replace(taxinet.TaxinetConfig(), error_model="cells", miss_probability=2e-4)
    assert taxinet_errors.samples_per_cell(config) == 10_000

    def never(num, seed):
        raise AssertionError("the shipped cells model must not be drawn")

    observe, estimator, calibration = taxinet.make_camera(config)
    bands, source = taxinet_errors.error_bands(config, calibration, never, None)
    assert source == "shipped" and bands.dimensions == (0, 1) and bands.edges == config.error_cells
    assert bands.shape == (4, 4) and bands.miss_probability <= 2e-4
    assert all(c.num_samples == 10_000 for c in bands.calibrations)
    bounder = taxinet.make_bounder(config, estimator, calibration)
    assert isinstance(bounder.bounder, BandedBounder) and bounder.miss_probability == bands.miss_probability
    error_cell, deltas = taxinet.error_cells_of(bounder)
    assert len(deltas) == 16 and max(deltas) == bands.miss_probability
    with pytest.raises(ValueError, match="cells"):
        taxinet_errors.error_bands(dataclasses.replace(config, error_region="safe-set"), calibration, never, None)


def test_the_cells_error_cell_is_the_true_states_cell_in_degrees():
    """The audit's error_cell takes the filter state [p_y m, θ rad] and finds the cell of θ in degrees."""
    import jax.numpy as jnp

    from guardian.nn import init_mlp
    from guardian.nn.calibrate import ErrorCalibration
    from guardian.scenarios.taxinet_camera import HeadingInRadians
    from guardian.verify import CrownBounder

    import jax
    net = init_mlp(jax.random.PRNGKey(0), [3, 8, 2])
    cells = ErrorBands((0, 1), ((-10.0, 0.0, 10.0), (-30.0, 0.0, 30.0)),
                       tuple(ErrorCalibration(np.array([100.0, 100.0]), 99, 1.0, 0.0) for _ in range(4)))
    bounder = HeadingInRadians(BandedBounder(CrownBounder(net, jnp.zeros(2), "crown"), cells))
    error_cell, deltas = taxinet.error_cells_of(bounder)
    y = jnp.array([0.1, -0.2, 0.3])
    assert [int(error_cell(y, jnp.array([p_y, np.radians(h)]))[0]) for p_y, h in ((-5, -20), (-5, 20), (5, -1), (5, 29))] \
        == [0, 1, 2, 3]
    cell, covered = error_cell(y, jnp.array([5.0, np.radians(40.0)]))
    assert int(cell) == -1 and not bool(covered)
    assert deltas == (0.02,) * 4


def test_the_audit_counts_clean_misses_per_cell_against_their_delta():
    cells = np.array([[0, 0, 1, -1], [1, 1, 1, 0]])
    covered = np.array([[False, False, True, False], [True, True, False, True]])
    counts = cell_counts(cells, covered)
    assert counts == {"steps_outside_cells": 1, "cells": {"0": {"steps": 3, "misses": 2}, "1": {"steps": 4, "misses": 1}}}
    report = error_model_report(counts, (0.01, 0.5), steps=8, clean_misses=3)
    assert report["miss_probability"] == 0.5 and report["in_cells"]["steps"] == 7 and report["in_cells"]["misses"] == 3
    assert not report["cells"]["0"]["consistent_with_miss_probability"]  # 2 of 3 is far above δ_0 = 0.01
    assert report["cells"]["1"]["consistent_with_miss_probability"] and report["clean_estimate_miss_rate"] == 3 / 8
    margins = np.ones((2, 5))
    flags = np.zeros((2, 4), bool)
    summary = summarize(margins, margins, flags, flags, ~flags, ~flags, flags, np.ones((2, 4, 1)), None, cells, covered,
                        hostile=np.array([False, True]), keep_premise=np.array([True, False]))
    assert summary["error_cells"] == counts


def test_clopper_pearson_is_the_exact_binomial_interval():
    from scipy import stats

    low, high = clopper_pearson(3, 1000)
    assert stats.binom.sf(2, 1000, low) == pytest.approx(0.025, rel=1e-6)  # P(X >= 3 | low) = α/2
    assert stats.binom.cdf(3, 1000, high) == pytest.approx(0.025, rel=1e-6)  # P(X <= 3 | high) = α/2
    assert clopper_pearson(0, 100)[0] == 0.0 and clopper_pearson(100, 100)[1] == 1.0
