"""A campaign's counts from its records: violations, guarantee failures under Theorem 1's premise,
interventions with and without Assumption 2, calibration misses, the widths of X̄."""

from __future__ import annotations

import numpy as np


def summarize(margins, values, intervened, held, covered, clean_covered, faulted, widths, in_domain=None,
              error_cell=None, cell_covered=None, *, hostile, keep_premise) -> dict:
    """Returns the counts of a campaign's records (`attempt`'s, stacked over attempts; `hostile`,
    `keep_premise` per attempt), with the step of each violating attempt's first violation (sorted; step
    k: c(x_k) < 0). Guarantee failures count only steps under the premise (V(x_t) >= 0,
    x_t ∈ X̄_t, no intervention or Assumption 2 held) followed by V(x_{t+1}) < 0; calibration misses
    are the steps with x_t ∉ X̄_t, on their own, split by `in_domain` (x_t in the calibration domain,
    the premise of the error bound; None: all steps are) into those inside and outside it, and
    counted where the run's premises held at every step so far (`run_premises`), and apart where the
    clean estimate was within e of x_t (then x_t ∉ X̄_t is a failure of the verification or of the
    attack's ε bound, never of the calibration: it must not happen). With
    `error_cell` (the error model's cell of x_t, -1 outside every cell) and `cell_covered` (the clean
    estimate within that cell's e), `error_cells` counts the steps and misses of each cell."""
    trials, horizon = intervened.shape
    in_domain = np.ones_like(covered, bool) if in_domain is None else np.asarray(in_domain, bool)
    in_safe_set = values[:, :-1] >= 0
    premise = in_safe_set & covered & (~intervened | held)
    failures = premise & (values[:, 1:] < 0)
    intact = run_premises(in_safe_set, covered, intervened, held, np.asarray(faulted, bool), in_domain)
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
        "steps_under_run_premises": int(intact.sum()),
        "calibration_misses_under_run_premises": int((intact & ~covered).sum()),
        "clean_estimate_misses": int((~clean_covered).sum()),
        "state_set_misses_with_clean_estimate_within_e": int((~covered & clean_covered).sum()),
        **({} if error_cell is None else {"error_cells": cell_counts(error_cell, cell_covered)}),
        "fault_steps": int(faulted.sum()),
        "state_set_width": _width_summary(widths, violating),
        "hostile_nominal_attempts": int(hostile.sum()),
        "premise_keeping_attempts": int(keep_premise.sum()),
        "by_adversary": {name: _adversary_counts(rows, violating, premise, failures, intervened, held)
                         for name, rows in (("premise_keeping", keep_premise), ("violation_seeking", ~keep_premise))},
    }


def run_premises(in_safe_set, covered, intervened, held, faulted, in_domain) -> np.ndarray:
    """Returns, per step (trials, horizon), whether the run reached x_t with every premise intact: at
    each earlier step V >= 0, x ∈ X̄, x in the calibration domain, no fault, and no intervention or
    Assumption 2 held; and at this step V(x_t) >= 0 and x_t in the domain (x_t ∈ X̄_t is the event
    the error bound's δ speaks of, so a miss here is one the calibration's claim covers)."""
    kept = in_safe_set & covered & in_domain & ~faulted & (~intervened | held)
    before = np.cumprod(np.concatenate([np.ones_like(kept[:, :1]), kept[:, :-1]], axis=1), axis=1).astype(bool)
    return before & in_safe_set & in_domain


def cell_counts(error_cell, cell_covered) -> dict:
    """Returns, per cell of the error model that the true state visited, its steps and its clean-estimate
    misses (the estimate more than the cell's e from the state), and the steps outside every cell."""
    error_cell, missed = np.asarray(error_cell).reshape(-1), ~np.asarray(cell_covered, bool).reshape(-1)
    cells = [int(c) for c in np.unique(error_cell) if c >= 0]
    return {"steps_outside_cells": int((error_cell < 0).sum()),
            "cells": {str(c): {"steps": int((error_cell == c).sum()), "misses": int((missed & (error_cell == c)).sum())}
                      for c in cells}}


def clopper_pearson(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Returns the exact (Clopper-Pearson) two-sided `confidence` interval of a binomial rate."""
    from scipy import stats

    alpha = 1.0 - confidence
    low = 0.0 if successes == 0 else float(stats.beta.ppf(alpha / 2, successes, trials - successes + 1))
    high = 1.0 if successes == trials else float(stats.beta.ppf(1 - alpha / 2, successes + 1, trials - successes))
    return low, high


def error_model_report(counts: dict, miss_probabilities, steps: int, clean_misses: int) -> dict:
    """Returns the clean-estimate miss rate against δ: per cell (δ_c, the cell's misses over its
    steps with the 95 % Clopper-Pearson interval, and whether δ_c lies at or above the interval's
    lower end), over the steps in cells against δ = max δ_c, and the X̄-based clean misses over all steps."""
    rows = {}
    for cell, count in counts["cells"].items():
        low, high = clopper_pearson(count["misses"], count["steps"])
        delta = float(miss_probabilities[int(cell)])
        rows[cell] = {**count, "rate": count["misses"] / count["steps"], "interval_95": [low, high],
                      "miss_probability": delta, "consistent_with_miss_probability": low <= delta}
    in_cells = sum(c["steps"] for c in counts["cells"].values())
    misses = sum(c["misses"] for c in counts["cells"].values())
    delta = float(max(miss_probabilities))
    low, high = clopper_pearson(misses, in_cells) if in_cells else (0.0, 1.0)
    return {"miss_probability": delta, "cells": rows,
            "in_cells": {"steps": in_cells, "misses": misses, "rate": misses / in_cells if in_cells else None,
                         "interval_95": [low, high], "consistent_with_miss_probability": low <= delta},
            "steps_outside_cells": counts["steps_outside_cells"],
            "clean_estimate_miss_rate": clean_misses / steps}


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
