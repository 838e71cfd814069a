"""`guardian reproduce` writes a report with every figure and a claim table."""

import json
import re
import shutil
import subprocess

import pytest

from guardian.cli import main


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    assert main(["--quiet", "reproduce", "--quick", "--only", "scalar-0.1", "--out", str(out)]) == 0
    return out


def test_report_has_claims_and_figures(report):
    summary = json.loads((report / "report.json").read_text())
    (experiment,) = summary["experiments"]
    assert experiment["error"] is None and experiment["figures"] == ["scalar-0.1/trajectories.png"]
    claims = {c["claim"]: c for c in experiment["claims"]}
    safe = next(c for text, c in claims.items() if "GUARDIAN keeps" in text)
    assert safe["holds"] and safe["this_run"].startswith("0 violating steps")
    markdown = (report / "report.md").read_text()
    assert "| the paper's claim | this run | holds |" in markdown
    html = (report / "report.html").read_text()
    assert html.count("<img ") == 1 and (report / "scalar-0.1" / "trajectories.png").exists()


def test_a_headless_browser_loads_every_image(report):
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.skip("Chromium is not installed")
    result = subprocess.run(
        [browser, "--headless", "--no-sandbox", "--disable-gpu", "--allow-file-access-from-files",
         "--virtual-time-budget=5000", "--dump-dom", (report / "report.html").as_uri()],
        capture_output=True, text=True, timeout=120)
    loaded = re.search(r'data-images-loaded="(\d+)/(\d+)"', result.stdout)
    assert loaded, result.stderr[-1000:]
    assert loaded.group(1) == loaded.group(2) and int(loaded.group(2)) >= 1


def test_an_experiment_lost_after_its_retries_is_reported_and_the_others_still_run(tmp_path, monkeypatch):
    """A unit that raises (as a lost worker would) is retried, then reported in the report as failed,
    with its claims not run; the other experiments' results are kept."""
    from guardian import reproduce
    from guardian.executor import ExecutorConfig

    calls = []

    def run_experiment(unit):
        calls.append(unit.name)
        if unit.name == "scalar-0.1":
            raise RuntimeError("worker lost")
        return {"name": unit.name, "title": "t", "seconds": 1.0, "error": None, "figures": [],
                "claims": [{"claim": "c", "this_run": "1", "holds": True}]}

    monkeypatch.setattr(reproduce, "run_experiment", run_experiment)
    summary = reproduce.run(tmp_path, only=["scalar-0.1", "scalar-0.2"], executor=ExecutorConfig(retries=1))
    assert calls == ["scalar-0.1", "scalar-0.1", "scalar-0.2"]
    lost, kept = summary["experiments"]
    assert lost["name"] == "scalar-0.1" and lost["error"] == "unit failed: RuntimeError: worker lost"
    assert lost["claims"] and not any(c["holds"] for c in lost["claims"])
    assert kept["claims"][0]["holds"] and "1 of" in (tmp_path / "report.md").read_text()


@pytest.mark.slow
def test_reproduce_on_ray_gives_the_local_claims(report, ray_executor, tmp_path):
    from guardian import reproduce

    on_ray = reproduce.run(tmp_path, quick=True, only=["scalar-0.1"], executor=ray_executor)
    local = json.loads((report / "report.json").read_text())
    # every claim and number but the latency ones (wall-clock timings differ between runs)
    strip = lambda summary: [(e["name"], e["error"], e["figures"], [(c["claim"], c["this_run"], c["holds"])
                                                                    for c in e["claims"] if " ms" not in c["claim"]])
                             for e in summary["experiments"]]
    assert strip(on_ray) == strip(local)
