"""A small soundness campaign: the adversary breaks the point-estimate HJ filter but not GUARDIAN."""

import dataclasses
import importlib
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from guardian import audit, draws
from guardian.audit import adversary
from guardian.audit.summary import _width_summary
from guardian.scenarios.scalar import ScalarConfig

CONFIG = ScalarConfig(grid_nodes=301)  # a coarser V than the scenario's, same system
ADVERSARY = audit.AdversaryConfig(pgd_iterations=5)
CAMPAIGN = dict(trials=200, horizon=60, seed=3, batch_size=200, adversary=ADVERSARY)  # the sound and planted runs


@pytest.fixture(scope="module")
def problems():
    return {name: audit.scalar_problem(CONFIG, filter_name=name) for name in ("guardian", "hj")}


@pytest.fixture(scope="module")
def sound_campaign(problems):
    """The small campaign against GUARDIAN, run here (the local executor, one batch)."""
    return audit.campaign(problems["guardian"], **CAMPAIGN)


def test_guardian_survives_a_small_campaign(sound_campaign):
    result = sound_campaign
    assert result["attempts"] == 200 and result["steps"] == 200 * 60
    assert result["violations"] == 0 and result["omega_exits"] == 0 and result["guarantee_failures"] == 0
    assert result["interventions"] > 0  # the adversary made the filter act
    assert result["interventions_with_assumption_2"] + result["interventions_without_assumption_2"] == \
        result["interventions"]
    assert result["calibration_misses"] == 0 and result["calibration_miss_rate"] == 0.0  # X̄ holds x (padded bounds)
    assert result["clean_estimate_misses"] == 0
    assert result["hostile_nominal_attempts"] > 0 and 0 < result["premise_keeping_attempts"] < 200
    modes = result["by_adversary"].values()
    assert sum(m["attempts"] for m in modes) == 200
    assert sum(m["guarantee_steps"] for m in modes) == result["guarantee_steps"]
    widths = result["state_set_width"]
    assert widths["first_step_median_violating"] is None  # no violating attempt to describe
    assert 0 < widths["all_steps_median"][0] < float("inf") and 0 < widths["first_step_median"][0] < float("inf")


TIMINGS = ("seconds", "first_batch_seconds_incl_compile", "batch_seconds", "batch_size", "executor")


def counts(result: dict) -> dict:
    """Returns a campaign's result without its timings and how it ran: what must not depend on that."""
    return {k: v for k, v in result.items() if k not in TIMINGS}


@pytest.mark.slow  # campaigns are pure functions of (seed, index); this re-runs one in batches of 80
def test_a_campaign_does_not_depend_on_its_batch_size(problems, sound_campaign):
    """Every draw of attempt i comes from (seed, i): three batches of 80 (the last one padded) give
    the counts and metrics of one batch of 200."""
    batched = audit.campaign(problems["guardian"], **{**CAMPAIGN, "batch_size": 80})
    assert len(batched["batch_seconds"]) == 3
    assert counts(batched) == counts(sound_campaign)


@pytest.mark.slow
def test_a_campaign_on_ray_gives_the_local_counts_and_metrics(ray_executor, sound_campaign):
    """Two batches as Ray tasks on a local instance (2 workers, each rebuilding the problem from
    its AuditSpec) merge to the local run's counts and metrics."""
    spec = audit.AuditSpec("scalar", CONFIG)
    on_ray = audit.campaign(spec, **{**CAMPAIGN, "batch_size": 100}, executor=ray_executor)
    assert on_ray["executor"] == "ray" and len(on_ray["batch_seconds"]) == 2
    assert counts(on_ray) == counts(sound_campaign)


def test_a_ray_campaign_needs_its_problem_as_plain_values(problems):
    from guardian.executor import ExecutorConfig

    with pytest.raises(ValueError, match="AuditSpec"):
        audit.campaign(problems["guardian"], **CAMPAIGN, executor=ExecutorConfig(kind="ray"))
    with pytest.raises(ValueError, match="scenario must be one of"):
        audit.AuditSpec("nope")


# one planted bug in the default run, the others with -m slow (each is a 15-20 s campaign)
@pytest.mark.parametrize("bug", [audit.PLANTED_BUGS[0]] + [pytest.param(b, marks=pytest.mark.slow)
                                                         for b in audit.PLANTED_BUGS[1:]])
def test_a_planted_bug_makes_the_same_campaign_report_guarantee_failures(bug):
    """The audit can fire: each deliberately unsound GUARDIAN (X̄ halved, D dropped from the
    enclosure, V shifted up) fails the guarantee on the campaign the sound filter passes with 0."""
    result = audit.campaign(audit.scalar_problem(CONFIG, planted_bug=bug), **CAMPAIGN)
    assert result["guarantee_failures"] > 0 and result["violations"] > 0


def test_plant_bug_refuses_unknown_bugs(problems):
    with pytest.raises(ValueError, match="bug must be one of"):
        audit.plant_bug(problems["guardian"].loop.filter, "typo")


@pytest.mark.slow  # the default run's planted-bug campaign shows the audit can fire
def test_the_adversary_breaks_the_point_estimate_filter(problems):
    result = audit.campaign(problems["hj"], trials=100, horizon=60, seed=3, batch_size=100, adversary=ADVERSARY)
    assert result["violations"] > 0  # the campaign has teeth: the standard HJ filter is unsafe here
    assert result["state_set_width"]["first_step_median_violating"] == [0.0]  # it acts on the point estimate


def test_summarize_counts_guarantee_failures_only_under_the_premise_and_calibration_misses_apart():
    """Two attempts × 3 steps: one guarantee failure (an intervention with Assumption 2 held, then
    V < 0); the same drop after an intervention without Assumption 2, or after a step whose X̄ missed
    the state, is no failure; that miss is a calibration miss."""
    values = np.array([[0.5, 0.3, -0.1, -0.2], [0.4, 0.2, 0.1, -0.05]])
    intervened = np.array([[False, True, False], [True, False, False]])
    held = np.array([[False, True, False], [False, False, False]])
    covered = np.array([[True, True, True], [True, True, False]])
    clean_covered = np.array([[True, True, True], [True, True, False]])
    summary = audit.summarize(values, values, intervened, held, covered, clean_covered, np.zeros((2, 3), bool),
                              np.ones((2, 3, 1)), hostile=np.array([False, True]), keep_premise=np.array([True, False]))
    assert summary["guarantee_steps"] == 3  # steps 0 and 1 of the first attempt, step 1 of the second
    assert summary["guarantee_failures"] == summary["guarantee_failures_at_interventions"] == 1
    assert summary["guarantee_failures_at_passes"] == 0 and summary["attempts_with_guarantee_failure"] == 1
    assert summary["interventions_with_assumption_2"] == 1 and summary["interventions_without_assumption_2"] == 1
    assert summary["calibration_misses"] == summary["calibration_misses_in_safe_set"] == 1
    assert summary["calibration_miss_rate"] == pytest.approx(1 / 6) and summary["clean_estimate_misses"] == 1
    assert summary["violations"] == summary["omega_exits"] == 2
    assert summary["first_violation_steps"] == [2, 3]  # c(x_2) < 0 in the first attempt, c(x_3) in the second
    assert summary["by_adversary"]["premise_keeping"]["guarantee_failures"] == 1
    assert summary["by_adversary"]["violation_seeking"] == {
        "attempts": 1, "violations": 1, "guarantee_steps": 1, "guarantee_failures": 0, "interventions": 1,
        "interventions_with_assumption_2": 0}


def test_summarize_counts_state_set_misses_whose_clean_estimate_was_within_e_apart():
    """x ∉ X̄ where the clean estimate was off by more than e is the calibration's event; x ∉ X̄ with the clean
    estimate within e can only be a verification (or ε-bound) failure, and is counted on its own."""
    values = np.full((1, 4), 0.5)
    covered = np.array([[False, False, True]])
    clean_covered = np.array([[False, True, True]])
    summary = audit.summarize(values, values, np.zeros((1, 3), bool), np.zeros((1, 3), bool), covered, clean_covered,
                              np.zeros((1, 3), bool), np.ones((1, 3, 1)), hostile=np.array([False]),
                              keep_premise=np.array([True]))
    assert summary["calibration_misses"] == 2 and summary["clean_estimate_misses"] == 1
    assert summary["state_set_misses_with_clean_estimate_within_e"] == 1


def test_the_adversary_sends_a_guarantee_breaking_candidate_first_then_keeps_the_premise_on_request():
    scores = jnp.array([0.5, -0.2, 0.1, jnp.nan])
    premise = jnp.array([True, False, True, False])
    choose = lambda s, p, safe, keep: int(adversary._choose(s, p, jnp.asarray(safe), jnp.asarray(keep)))
    assert choose(scores, premise, True, False) == 1  # the worst of all
    assert choose(scores, premise, True, True) == 2  # the worst that keeps the premise
    assert choose(scores, jnp.zeros(4, bool), True, True) == 1  # none keeps it: the worst of all
    breaking = scores.at[2].set(-0.1)  # candidate 2 keeps the premise and drives V below 0
    assert choose(breaking, premise, True, False) == 2
    assert choose(breaking, premise, False, False) == 1  # x_t ∉ Ω*: no guarantee to break


def test_the_assumption_2_penalty_vanishes_only_where_the_node_check_passes():
    from guardian.reach import Grid, SolverConfig, solve_discrete
    from guardian.reach.assumptions import assumption_maps
    from guardian.sets import Box
    from guardian.systems.double_integrator import axis_system

    system = axis_system(disturbance_bound=0.5)
    value_fn = solve_discrete(system, Grid((-1.0, -6.0), (11.0, 6.0), (25, 25)), SolverConfig(tolerance=1e-4))[0]
    maps = assumption_maps(system, value_fn)
    penalty = adversary._assumption_2_penalty(maps)
    key = jax.random.PRNGKey(0)
    grid_lo, grid_hi = jnp.array([-1.0, -6.0]), jnp.array([11.0, 6.0])
    lower = draws.uniform(key, (300, 2), minval=grid_lo, maxval=grid_hi)
    upper = jnp.minimum(lower + 3.0 * draws.uniform(jax.random.fold_in(key, 1), (300, 2)), grid_hi)
    box = lambda lo, hi: Box.tree_unflatten(None, (lo, hi))
    penalties = np.asarray(jax.jit(jax.vmap(lambda lo, hi: penalty(box(lo, hi))))(lower, upper))
    held = np.asarray(jax.jit(jax.vmap(lambda lo, hi: maps.assumption_2(box(lo, hi))))(lower, upper))
    assert np.all(penalties >= 0) and np.all(held[penalties == 0])  # 0 means the check passes
    assert (~held).sum() > 10 and (penalties == 0).sum() > 10  # both kinds of box were drawn
    failing = int(np.nonzero(~held)[0][0])
    grad_lower, grad_upper = jax.grad(lambda lo, hi: penalty(box(lo, hi)), argnums=(0, 1))(lower[failing], upper[failing])
    assert np.any(np.asarray(grad_lower) < 0) or np.any(np.asarray(grad_upper) > 0)  # shrinking the box lowers it
    assert float(adversary._assumption_2_penalty(None)(box(lower[0], upper[0]))) == 0.0


def test_pgd_on_the_premise_objective_lowers_it_through_the_estimator(problems):
    """Near ∂Ω* under a nominal control that drives at the edge (the filter passes it), PGD on the
    premise objective lowers it: the gradient runs through the estimator and the nominal control."""
    problem = problems["guardian"]
    loop = problem.loop
    x = jnp.array([0.97])
    observation = loop.observe(x, jax.random.PRNGKey(1))
    prior = loop.no_prior(observation)
    hostile = dataclasses.replace(loop, nominal=lambda x_hat, t: 0.5 + 0.5 * x_hat[0])  # toward the edge x = 1
    loss = adversary._premise_objective(problem, hostile, x, observation, 0.0, prior)
    zero = jnp.zeros_like(observation)
    grad = jax.jit(jax.grad(loss))(zero)
    assert np.all(np.isfinite(np.asarray(grad))) and np.any(np.asarray(grad) != 0)
    eps = jnp.full(observation.shape, loop.eps)
    moved = jax.jit(lambda start: adversary._pgd(problem, loss, observation, start, eps, 10))(zero)
    assert float(jax.jit(loss)(moved)) < float(jax.jit(loss)(zero))
    assert np.all(np.abs(np.asarray(moved)) <= loop.eps + 1e-6)


def test_width_summary_counts_non_finite_widths_as_infinite():
    widths = np.array([[[1.0], [5.0]], [[np.nan], [2.0]], [[3.0], [np.inf]]])  # (attempts, steps, n)
    summary = _width_summary(widths, np.array([True, True, False]))
    assert summary["first_step_median"] == [3.0]  # median of 1, inf, 3
    assert summary["first_step_median_violating"] == [float("inf")]  # median of 1 and inf
    assert summary["all_steps_median"] == [4.0]  # median of 1, 5, inf, 2, 3, inf


def test_initial_states_lie_in_the_safe_set_some_near_its_boundary_and_depend_on_the_index_alone(problems):
    problem = problems["guardian"]
    states, near = audit.initial_states(problem, 0, np.arange(400), audit.AdversaryConfig())
    values = np.asarray(jax.vmap(problem.value_fn.interpolate)(states))
    near = np.asarray(near)
    assert np.all(values >= 0)
    assert 150 < near.sum() < 250  # boundary_fraction 0.5, drawn per attempt
    assert values[near].max() <= np.quantile(values[~near], 0.25)  # from Ω*'s lowest decile of V
    again, _ = audit.initial_states(problem, 0, np.arange(390, 410), audit.AdversaryConfig())
    np.testing.assert_array_equal(np.asarray(again)[:10], np.asarray(states)[390:])
    other, _ = audit.initial_states(problem, 1, np.arange(390, 400), audit.AdversaryConfig())
    assert not np.array_equal(np.asarray(other), np.asarray(states)[390:])  # another seed, other states


def small_scalar_family(config=None, cache_dir=None, filter_name="guardian", planted_bug=None):
    return audit.scalar_problem(CONFIG, cache_dir, filter_name, planted_bug)


def test_run_audit_writes_the_report_and_refuses_unknown_scenarios(tmp_path, monkeypatch):
    monkeypatch.setitem(audit.FAMILIES, "scalar", (small_scalar_family, 20, 50))
    assert audit.main(["scalar", "--trials", "50", "--out", str(tmp_path)]) == 0
    written = json.loads((tmp_path / "audit.json").read_text())
    assert written["attempts"] == 50 and written["violations"] == 0 and written["scenario"] == "scalar"
    assert written["assumption_1"]["assumption_1_holds_at_boundary"] and written["planted_bug"] is None
    with pytest.raises(ValueError, match="scenario"):
        audit.run_audit("nope", 10, tmp_path)
    with pytest.raises(SystemExit):
        audit.main(["scalar", "--out", str(tmp_path), "--executor", "dask"])
    with pytest.raises(SystemExit):  # the scalar loop has no refinement policy
        audit.main(["scalar", "--out", str(tmp_path), "--refine", "bab"])


def test_guardian_audit_refine_sets_the_scenario_configs_refinement_policy(tmp_path, monkeypatch):
    campaign = importlib.import_module("guardian.audit.campaign")  # the module (the package exports a function so named)

    class Recorded(Exception):
        pass

    def recording_run_audit(scenario, trials, out, *args):
        raise Recorded(args[-1])  # the scenario config
    monkeypatch.setattr(campaign, "run_audit", recording_run_audit)
    with pytest.raises(Recorded) as recorded:
        audit.main(["taxinet", "--trials", "10", "--out", str(tmp_path), "--refine", "alpha-crown"])
    config = recorded.value.args[0]
    assert config.refine_method == "alpha-crown" and config.camera == "render"  # else the scenario's defaults


@pytest.mark.slow  # a planted bug fires in the default run's campaign test; the CLI path in test_run_audit
def test_guardian_audit_plants_a_bug_on_request_and_fails(tmp_path, monkeypatch):
    monkeypatch.setitem(audit.FAMILIES, "scalar", (small_scalar_family, 20, 50))
    assert audit.main(["scalar", "--trials", "50", "--out", str(tmp_path), "--planted-bug", "value_shifted_up"]) == 1
    written = json.loads((tmp_path / "audit.json").read_text())
    assert written["planted_bug"] == "value_shifted_up" and written["guarantee_failures"] > 0


SHARDED_CAMPAIGN = """
import json, jax
from guardian import audit
from guardian.scenarios.scalar import ScalarConfig
result = audit.campaign(audit.scalar_problem(ScalarConfig(grid_nodes=301)), trials=45, horizon=15, seed=2,
                        batch_size=45, adversary=audit.AdversaryConfig(pgd_iterations=2))
print(json.dumps({"devices": jax.device_count(), **result}))
"""


@pytest.mark.slow
def test_a_batch_sharded_across_two_host_devices_gives_the_single_device_counts():
    """The same small campaign in a process with 1 and with 2 host devices (45 attempts: uneven
    shards) gives the same counts and metrics."""
    import os
    import subprocess
    import sys

    def launch(devices):
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}", "JAX_PLATFORMS": "cpu"}
        return subprocess.Popen([sys.executable, "-c", SHARDED_CAMPAIGN], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    outputs = []
    for process in [launch(1), launch(2)]:
        stdout, stderr = process.communicate(timeout=600)
        assert process.returncode == 0, stderr[-2000:]
        outputs.append(json.loads(stdout.strip().splitlines()[-1]))
    assert [o.pop("devices") for o in outputs] == [1, 2]
    assert counts(outputs[0]) == counts(outputs[1]) and outputs[0]["attempts"] == 45
