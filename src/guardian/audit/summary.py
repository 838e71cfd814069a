"""A campaign's counts from its records: violations, guarantee failures under Theorem 1's premise,
interventions with and without Assumption 2, calibration misses, the widths of X̄."""

from __future__ import annotations

import numpy as np


def summarize(margins, values, intervened, held, covered, clean_covered, faulted, widths, in_domain=None, *,
              hostile, keep_premise) -> dict:
    """Returns the counts of a campaign's records (`attempt`'s, stacked over attempts; `hostile`,
    `keep_premise` per attempt), with the step of each violating attempt's first violation (sorted; step
    k: c(x_k) < 0). Guarantee failures count only steps under the premise (V(x_t) >= 0,
    x_t ∈ X̄_t, no intervention or Assumption 2 held) followed by V(x_{t+1}) < 0; calibration misses
    are the steps with x_t ∉ X̄_t, on their own, split by `in_domain` (x_t in the calibration domain,
    the premise of the error bound; None: all steps are) into those inside and outside it."""
    trials, horizon = intervened.shape
    in_domain = np.ones_like(covered, bool) if in_domain is None else np.asarray(in_domain, bool)
    in_safe_set = values[:, :-1] >= 0
    premise = in_safe_set & covered & (~intervened | held)
    failures = premise & (values[:, 1:] < 0)
    interventions = int(intervened.sum())
    violating = np.any(margins < 0, axis=1)
    steps = trials * horizon
    return {
        "attempts": int(trials),
        "horizon": int(horizon),
        "steps": int(steps),
        "violations": int(violating.sum()),
        "first_violation_steps": np.sort(np.argmax(margins < 0, axis=1)[violating]).tolist(),
        "omega_exits": int(np.any(values < 0, axis=1).sum()),
        "min_margin": float(margins.min()),
        "min_value": float(values.min()),
        "guarantee_steps": int(premise.sum()),
        "guarantee_failures": int(failures.sum()),
        "guarantee_failures_at_passes": int((failures & ~intervened).sum()),
        "guarantee_failures_at_interventions": int((failures & intervened).sum()),
        "attempts_with_guarantee_failure": int(np.any(failures, axis=1).sum()),
        "interventions": interventions,
        "interventions_with_assumption_2": int((intervened & held).sum()),
        "interventions_without_assumption_2": int((intervened & ~held).sum()),
        "assumption_2_held_fraction": float((intervened & held).sum() / interventions) if interventions else None,
        "calibration_misses": int((~covered).sum()),
        "calibration_miss_rate": float((~covered).sum() / steps),
        "calibration_misses_in_safe_set": int((~covered & in_safe_set).sum()),
        "calibration_misses_in_domain": int((~covered & in_domain).sum()),
        "calibration_misses_outside_domain": int((~covered & ~in_domain).sum()),
        "steps_outside_calibration_domain": int((~in_domain).sum()),
        "steps_outside_calibration_domain_in_safe_set": int((~in_domain & in_safe_set).sum()),
        "attempts_leaving_calibration_domain": int(np.any(~in_domain, axis=1).sum()),
        "clean_estimate_misses": int((~clean_covered).sum()),
        "fault_steps": int(faulted.sum()),
        "state_set_width": _width_summary(widths, violating),
        "hostile_nominal_attempts": int(hostile.sum()),
        "premise_keeping_attempts": int(keep_premise.sum()),
        "by_adversary": {name: _adversary_counts(rows, violating, premise, failures, intervened, held)
                         for name, rows in (("premise_keeping", keep_premise), ("violation_seeking", ~keep_premise))},
    }


def _adversary_counts(rows, violating, premise, failures, intervened, held) -> dict:
    """Returns the attempts `rows` (a mask) of one adversary mode: their violations, steps under
    the guarantee, guarantee failures, interventions and those with Assumption 2 held."""
    return {"attempts": int(rows.sum()), "violations": int(violating[rows].sum()),
            "guarantee_steps": int(premise[rows].sum()), "guarantee_failures": int(failures[rows].sum()),
            "interventions": int(intervened[rows].sum()), "interventions_with_assumption_2": int((intervened & held)[rows].sum())}


def _width_summary(widths, violating) -> dict:
    """Returns the median width of X̄ per state dimension (non-finite widths count as infinite):
    over all steps, at the first step, and at the first step of the violating attempts."""
    widths = np.where(np.isfinite(widths), widths, np.inf)
    median = lambda w: np.median(w, axis=0).tolist() if len(w) else None
    return {"all_steps_median": median(widths.reshape(-1, widths.shape[-1])), "first_step_median": median(widths[:, 0]),
            "first_step_median_violating": median(widths[violating, 0])}
