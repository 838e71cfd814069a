"""`guardian sweep`: one point per (variant, ε), merged in order, with its table and figure."""

import dataclasses
import json
import sys
import types

import pytest

from guardian import cli, sweep
from guardian.scenarios import registry
from guardian.scenarios import scalar

TINY = dataclasses.replace(scalar.ScalarConfig(), duration=1.0, grid_nodes=101)


@dataclasses.dataclass(frozen=True)
class ToyConfig:
    eps: float = 0.1
    gain: float = 1.0
    label: str = "a"


def toy_run(config, out):
    """A scenario whose interventions grow with ε·gain (and which records its ε like a real run)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps({"eps": config.eps}))
    return {"summary": {"guardian": {"interventions": int(100 * config.eps * config.gain), "left": False,
                                     "trace": [1, 2]}}}


@pytest.fixture
def toy_scenario(monkeypatch):
    module = types.ModuleType("toy_scenario")
    module.run = toy_run
    monkeypatch.setitem(sys.modules, "toy_scenario", module)
    monkeypatch.setitem(registry.SCENARIOS, "toy", "toy_scenario")


def test_sweep_runs_every_point_of_every_variant_in_order(tmp_path, toy_scenario):
    record = sweep.run_sweep("toy", ToyConfig(), [0.05, 0.2], tmp_path, vary=["gain=1,3", "label=a,b"])
    rows = record["rows"]
    assert [(r["variant"], r["eps"]) for r in rows] == [
        (f"gain={g}, label={lab}", e) for g in (1.0, 3.0) for lab in "ab" for e in (0.05, 0.2)]
    assert [r["guardian.interventions"] for r in rows] == [5, 20, 5, 20, 15, 60, 15, 60]
    assert "guardian.trace" not in rows[0]  # only scalar leaves become columns
    assert json.loads((tmp_path / "v3_eps_0.2" / "metrics.json").read_text())["eps"] == 0.2
    assert json.loads((tmp_path / "v3_eps_0.2" / "row.json").read_text()) == json.loads(json.dumps(rows[-1]))
    assert json.loads((tmp_path / "sweep.json").read_text())["rows"] == json.loads(json.dumps(rows))
    assert (tmp_path / "sweep.png").stat().st_size > 5_000
    table = (tmp_path / "sweep.md").read_text()
    assert table.count("\n") == 2 + len(rows) and "| gain=3.0, label=b | 0.2 | 60 | no |" in table


def test_vary_parses_values_by_field_type_and_refuses_unknown_fields():
    labelled = sweep.variants(TINY, ["num_controls=11,21", "bounds=exact,crown"])
    assert [c.num_controls for _, c in labelled] == [11, 11, 21, 21]
    assert [c.bounds for _, c in labelled] == ["exact", "crown", "exact", "crown"]
    assert labelled[1][0] == "num_controls=11, bounds=crown"
    assert sweep.parse_value("none", 1.0) is None and sweep.parse_value("0.5", None) == 0.5
    assert sweep.parse_value("true", False) is True
    with pytest.raises(SystemExit, match="FIELD"):
        sweep.variants(TINY, ["no_such_field=1"])


@pytest.mark.slow
def test_sweep_of_a_real_scenario_from_the_command_line(tmp_path):
    assert cli.main(["sweep", "scalar", "--eps", "0.05,0.2", "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "sweep.json").read_text())["rows"]
    assert [r["eps"] for r in rows] == [0.05, 0.2]
    assert rows[1]["guardian.interventions"] >= rows[0]["guardian.interventions"]
