"""The run's guarantee: a probability only when no checked premise failed; the union bound over T steps."""

import numpy as np

from guardian.guarantee import Premise, loop_premises, statement


def _metrics(held=3, checked=3, faults=0, misses=0):
    return {"assumption_2": {"held": held, "interventions_checked": checked}, "faults": faults,
            "true_state_outside_state_set_steps": misses}


def test_the_bound_is_the_union_bound_over_the_steps_and_saturates_at_one():
    premises = loop_premises(_metrics(), initial_value=0.5, certified=True)
    assert np.isclose(statement(premises, 1e-5, 150)["failure_probability_bound"], 1.5e-3)
    assert statement(premises, 0.1, 150)["failure_probability_bound"] == 1.0
    assert statement(premises, 0.0, 150)["failure_probability_bound"] == 0.0


def test_every_failed_premise_removes_the_claim_and_is_named():
    cases = {"x₀ ∈ Ω*": dict(initial_value=-0.1, certified=True),
             "Ω* invariant (V certified)": dict(initial_value=0.5, certified=False)}
    for name, kwargs in cases.items():
        record = statement(loop_premises(_metrics(), **kwargs), 1e-5, 30)
        assert record["failure_probability_bound"] is None and record["failed"][0].startswith(name)
    for name, metrics in {"Assumption 2 at every intervention": _metrics(held=2),
                          "no faults": _metrics(faults=1),
                          "x_t ∈ X̄_t at every step": _metrics(misses=4)}.items():
        record = statement(loop_premises(metrics, 0.5, True), 0.0, 30)
        assert record["failure_probability_bound"] is None
        assert [f.split(":")[0] for f in record["failed"]] == [name]
        assert record["statement"].startswith("no guarantee")


def test_assumed_premises_are_listed_but_do_not_remove_the_claim():
    premises = loop_premises(_metrics(), 0.5, certified=None) + [Premise("states drawn as calibrated", None)]
    record = statement(premises, 1e-4, 10)
    assert record["assumed"] == ["Ω* invariant (V certified)", "states drawn as calibrated"]
    assert np.isclose(record["failure_probability_bound"], 1e-3) and "assumed" in record["statement"]
