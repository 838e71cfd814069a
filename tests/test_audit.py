"""A small soundness campaign: the adversary breaks the point-estimate HJ filter but not GUARDIAN."""

import json

import pytest

from guardian import audit
from guardian.scenarios.scalar import ScalarConfig

CONFIG = ScalarConfig(grid_nodes=301)  # a coarser V than the scenario's, same system
ADVERSARY = audit.AdversaryConfig(pgd_iterations=5)
CAMPAIGN = dict(trials=200, horizon=60, seed=3, batch_size=200, adversary=ADVERSARY)  # the sound and planted runs


@pytest.fixture(scope="module")
def problems():
    return {name: audit.scalar_problem(CONFIG, filter_name=name) for name in ("guardian", "hj")}


def test_guardian_survives_a_small_campaign(problems):
    result = audit.campaign(problems["guardian"], **CAMPAIGN)
    assert result["attempts"] == 200 and result["steps"] == 200 * 60
    assert result["violations"] == 0 and result["omega_exits"] == 0 and result["guarantee_failures"] == 0
    assert result["interventions"] > 0  # the adversary made the filter act
    assert result["true_state_outside_state_set_steps"] == 0  # X̄ holds the true state (padded bounds)
    assert result["hostile_nominal_attempts"] > 0
    widths = result["state_set_width"]
    assert widths["first_step_median_violating"] is None  # no violating attempt to describe
    assert 0 < widths["all_steps_median"][0] < float("inf") and 0 < widths["first_step_median"][0] < float("inf")


@pytest.mark.parametrize("bug", audit.PLANTED_BUGS)
def test_a_planted_bug_makes_the_same_campaign_report_guarantee_failures(bug):
    """The audit can fire: each deliberately unsound GUARDIAN (X̄ halved, D dropped from the
    enclosure, V shifted up) fails the guarantee on the campaign the sound filter passes with 0."""
    result = audit.campaign(audit.scalar_problem(CONFIG, planted_bug=bug), **CAMPAIGN)
    assert result["guarantee_failures"] > 0 and result["violations"] > 0


def test_plant_bug_refuses_unknown_bugs(problems):
    with pytest.raises(ValueError, match="bug must be one of"):
        audit.plant_bug(problems["guardian"].loop.filter, "typo")


def test_the_adversary_breaks_the_point_estimate_filter(problems):
    result = audit.campaign(problems["hj"], trials=100, horizon=60, seed=3, batch_size=100, adversary=ADVERSARY)
    assert result["violations"] > 0  # the campaign has teeth: the standard HJ filter is unsafe here
    assert result["state_set_width"]["first_step_median_violating"] == [0.0]  # it acts on the point estimate


def test_width_summary_counts_non_finite_widths_as_infinite():
    import numpy as np

    widths = np.array([[[1.0], [5.0]], [[np.nan], [2.0]], [[3.0], [np.inf]]])  # (attempts, steps, n)
    summary = audit._width_summary(widths, np.array([True, True, False]))
    assert summary["first_step_median"] == [3.0]  # median of 1, inf, 3
    assert summary["first_step_median_violating"] == [float("inf")]  # median of 1 and inf
    assert summary["all_steps_median"] == [4.0]  # median of 1, 5, inf, 2, 3, inf


def test_initial_states_lie_in_the_safe_set_and_some_near_its_boundary(problems):
    import jax
    import numpy as np

    problem = problems["guardian"]
    states = audit.initial_states(problem, jax.random.PRNGKey(0), 400, audit.AdversaryConfig())
    values = np.asarray(jax.vmap(problem.value_fn.interpolate)(states))
    assert np.all(values >= 0)
    uniform, near = values[:200], values[200:]  # half uniform in Ω*, half from its lowest decile of V
    assert near.max() <= np.quantile(uniform, 0.25)


def small_scalar_family(cache_dir=None, planted_bug=None):
    return audit.scalar_problem(CONFIG, cache_dir, planted_bug=planted_bug)


def test_run_audit_writes_the_report_and_refuses_unknown_scenarios(tmp_path, monkeypatch):
    monkeypatch.setitem(audit.FAMILIES, "scalar", (small_scalar_family, 20, 50))
    assert audit.main(["scalar", "--trials", "50", "--out", str(tmp_path)]) == 0
    written = json.loads((tmp_path / "audit.json").read_text())
    assert written["attempts"] == 50 and written["violations"] == 0 and written["scenario"] == "scalar"
    assert written["assumption_1"]["assumption_1_holds_at_boundary"] and written["planted_bug"] is None
    with pytest.raises(ValueError, match="scenario"):
        audit.run_audit("nope", 10, tmp_path)


def test_guardian_audit_plants_a_bug_on_request_and_fails(tmp_path, monkeypatch):
    monkeypatch.setitem(audit.FAMILIES, "scalar", (small_scalar_family, 20, 50))
    assert audit.main(["scalar", "--trials", "50", "--out", str(tmp_path), "--planted-bug", "value_shifted_up"]) == 1
    written = json.loads((tmp_path / "audit.json").read_text())
    assert written["planted_bug"] == "value_shifted_up" and written["guarantee_failures"] > 0
