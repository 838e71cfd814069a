"""Tests of the scalar CBF comparison scenario on a short, coarse configuration."""

import argparse
import json

import numpy as np
import pytest

from guardian.scenarios import registry
from guardian.scenarios import scalar_cbf
from guardian.scenarios.scalar_cbf import ScalarCBFConfig

SMALL = ScalarCBFConfig(duration=4.0, switch_time=2.0, grid_nodes=241, rcbfqp_gamma_points=8,
                        rcbfqp_samples=9)


def test_cli_finds_the_config_and_parses_panels_and_sweep():
    assert registry.config_class(scalar_cbf) is ScalarCBFConfig
    parser = argparse.ArgumentParser()
    scalar_cbf.add_arguments(parser)
    config = scalar_cbf.config_from_args(parser.parse_args(["--eps", "0.1", "0.2"]))
    assert config.eps == 0.1 and config.panel_eps() == (0.1, 0.2)
    config = scalar_cbf.config_from_args(parser.parse_args(["--sweep-eps", "0.02:0.1:0.02"]))
    np.testing.assert_allclose(config.sweep_values(), [0.02, 0.04, 0.06, 0.08, 0.1])
    with pytest.raises(ValueError):
        ScalarCBFConfig(sweep_eps="0.2:0.1:0.02").sweep_values()


def test_threshold_is_the_end_of_the_first_safe_run():
    eps = np.array([0.1, 0.2, 0.3, 0.4])
    assert scalar_cbf.threshold(eps, [True, True, False, True]) == 0.2
    assert scalar_cbf.threshold(eps, [True] * 4) == 0.4
    assert scalar_cbf.threshold(eps, [False, True, True, True]) is None


def test_comparison_run_writes_metrics_claims_and_figure(tmp_path):
    metrics = scalar_cbf.run(SMALL, tmp_path / "out", cache_dir=tmp_path / "cache")
    written = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert (tmp_path / "out" / "comparison.png").stat().st_size > 0
    methods = written["by_eps"]["0.1"]["methods"]
    assert set(methods) == set(scalar_cbf.METHODS)
    for numbers in methods.values():
        for key in ("violations", "min_margin", "steady_state_distance", "failed_solves", "step_time_ms"):
            assert key in numbers
    assert methods["guardian"]["violations"] == 0
    assert methods["none"]["violations"] > 0  # the attack drives the unfiltered loop out of |x| <= 1
    assert methods["none"]["failed_solves"] == 0
    claims = written["by_eps"]["0.1"]["paper_claims"]
    assert claims["guardian_safe"]["reproduced"] is True
    assert all(isinstance(c["reproduced"], bool) for c in claims.values())
    assert metrics["summary"]["0.1"]["claims_reproduced"]["guardian_safe"]


@pytest.mark.slow  # the comparison run stays in the default run
def test_sweep_reports_per_method_thresholds(tmp_path):
    config = ScalarCBFConfig(duration=3.0, switch_time=1.5, grid_nodes=241, rcbfqp_gamma_points=6,
                             rcbfqp_samples=7, sweep_eps="0.1:0.3:0.1")
    metrics = scalar_cbf.run(config, tmp_path / "out", cache_dir=tmp_path / "cache")
    sweep = metrics["sweep"]
    assert sweep["eps"] == [0.1, 0.2, 0.3]
    assert set(sweep["paper_thresholds"]) == {"eps_M", "eps_R", "eps_Q", "guardian"}
    assert (tmp_path / "out" / "sweep.png").stat().st_size > 0
    none_rows = sweep["table"]["none"]
    assert all(row["violations"] > 0 for row in none_rows)
    assert sweep["thresholds"]["none"]["largest_eps_without_violation"] is None
    assert sweep["paper_thresholds"]["guardian"] == 0.2  # x₀ itself is unsafe at ε = 0.3
    assert sweep["initial_state_safe_up_to_eps"] == 0.2
    assert "guardian" in sweep["limited_by_initial_state"]
