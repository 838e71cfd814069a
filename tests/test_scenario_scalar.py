import json

import pytest

from guardian.cli import main


@pytest.mark.parametrize("eps,bounds", [pytest.param(0.1, "exact", marks=pytest.mark.slow), (0.2, "crown")])
def test_guardian_run_scalar(tmp_path, eps, bounds):
    assert main(["--quiet", "run", "scalar", "--eps", str(eps), "--bounds", bounds, "--out", str(tmp_path)]) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    filters = metrics["filters"]
    assert filters["guardian"]["violations"] == 0 and filters["guardian"]["min_margin"] >= 0
    assert filters["guardian"]["interventions"] > 0
    assert filters["none"]["violations"] > 0
    lo, hi = metrics["value_function"]["one_step_invariant_set"]
    assert lo == pytest.approx(-0.9899, abs=2e-4) and hi == pytest.approx(0.9899, abs=2e-4)
    assert filters["guardian"]["step_time_ms"] > 0
    assert filters["guardian"]["true_state_outside_state_set_steps"] == 0  # the sensor model's X̄ is exact
    guarantee = metrics["guarantee"]  # a certified V, x₀ ∈ Ω*, no faults: the claim rests on Assumption 2
    assert guarantee["failure_probability_bound"] == (None if guarantee["failed"] else 0.0)
    assert [f.split(":")[0] for f in guarantee["failed"]] in ([], ["Assumption 2 at every intervention"])
    widths = metrics["state_set_width"]
    assert widths["crown"]["mean"] >= widths["exact"]["mean"] * (1 - 1e-4)  # exact is the tightest
    assert (tmp_path / "trajectories.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "config.json").read_text())["config"]["eps"] == eps


def test_config_file_round_trip(tmp_path, capsys):
    assert main(["config", "show", "scalar"]) == 0
    toml_text = capsys.readouterr().out
    (tmp_path / "c.toml").write_text(toml_text.replace("eps = 0.1", "eps = 0.15"))
    import tomllib
    assert tomllib.loads((tmp_path / "c.toml").read_text())["eps"] == 0.15
    with pytest.raises(SystemExit, match="unknown settings"):
        (tmp_path / "bad.toml").write_text("epsilon = 0.1\n")
        main(["run", "scalar", "--config", str(tmp_path / "bad.toml"), "--out", str(tmp_path / "o")])
