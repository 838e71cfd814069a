"""Theorem 1's guarantee for one run: its premises, which of them the run shows held, and what follows.

Theorem 1 makes the true state stay in Ω* when x₀ ∈ Ω*, Ω* is invariant under the filter's
one-step test (V certified), Assumption 1 holds (offline), Assumption 2 holds at every
intervention (checked at run time), the filter never faults, the attack keeps ‖ỹ − y‖∞ ≤ ε, and
X̄_t ∋ x_t at every step. The last one is where probability enters: with a calibrated error bound
X̄_t misses x_t with probability at most δ per step for a state drawn as in the calibration (and
within its domain), so by the union bound the run is safe with probability at least 1 − T·δ. A
camera-model X̄ holds x_t by construction (δ = 0).

Each premise is *held* (checked on the run and true), *failed* (checked and false) or *assumed*
(not checkable from the run, e.g. Assumption 1 where it was not checked offline). A statement is
made only when no premise failed; otherwise the record names what failed and claims nothing.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence


@dataclass(frozen=True)
class Premise:
    """One premise of the guarantee: `held` is True (checked, holds), False (checked, fails) or None (assumed)."""

    name: str
    held: bool | None
    detail: str = ""


def loop_premises(filter_metrics: dict, initial_value: float, certified: bool | None,
                  attack_within_eps: bool | None = True) -> list[Premise]:
    """Returns the premises a closed-loop run can check, from the GUARDIAN filter's metrics (`assumption_2`
    counts, `faults`, `true_state_outside_state_set_steps` where the run knows x), V(x₀) and V's certificate."""
    assumption = filter_metrics["assumption_2"]
    checked, held = assumption["interventions_checked"], assumption["held"]
    premises = [
        Premise("x₀ ∈ Ω*", bool(initial_value >= 0.0), f"V(x₀) = {initial_value:.4g}"),
        Premise("Ω* invariant (V certified)", certified,
                "" if certified is not None else "V carries no invariance certificate"),
        Premise("Assumption 2 at every intervention", held == checked, f"held at {held} of {checked} interventions"),
        Premise("no faults", filter_metrics["faults"] == 0, f"{filter_metrics['faults']} steps with a fault"),
        Premise("‖ỹ − y‖∞ ≤ ε", attack_within_eps,
                "the attack is projected onto the ε-ball" if attack_within_eps else ""),
    ]
    if "true_state_outside_state_set_steps" in filter_metrics:
        misses = int(filter_metrics["true_state_outside_state_set_steps"])
        premises.append(Premise("x_t ∈ X̄_t at every step", misses == 0, f"{misses} steps with x ∉ X̄"))
    return premises


def statement(premises: Sequence[Premise], miss_probability: float, steps: int,
              miss_probability_at_confidence: float | None = None, confidence: float | None = None) -> dict:
    """Returns the run's guarantee record: the premises and their status, and — only when none failed —
    the failure-probability bound T·δ (δ = `miss_probability` per step, 0 for a camera-model X̄)."""
    failed = [p for p in premises if p.held is False]
    assumed = [p for p in premises if p.held is None]
    record = {"premises": [asdict(p) for p in premises], "failed": [f"{p.name}: {p.detail}" for p in failed],
              "assumed": [p.name for p in assumed], "miss_probability_per_step": miss_probability, "steps": steps}
    if miss_probability_at_confidence is not None:
        record |= {"miss_probability_at_confidence": miss_probability_at_confidence, "confidence": confidence}
    if failed:
        return record | {"failure_probability_bound": None,
                         "statement": "no guarantee for this run: " + "; ".join(record["failed"])}
    bound = min(1.0, steps * miss_probability)
    given = "" if not assumed else " (assumed, not checked: " + ", ".join(record["assumed"]) + ")"
    if miss_probability == 0.0:
        claim = "x_t ∈ X̄_t at every step by construction, and so safe (Theorem 1)"
    else:
        claim = (f"safe with probability >= 1 - T·δ = {1.0 - bound:.6g} over T = {steps} steps "
                 f"(δ = {miss_probability:.3g} per observation of a state drawn as in the calibration)")
    return record | {"failure_probability_bound": bound, "statement": claim + given}


def value_certified(value_fn) -> bool | None:
    """Returns whether V's invariance certificate (metadata["certificate"]) certifies its safe set; None without one."""
    certificate = value_fn.metadata.get("certificate")
    return None if certificate is None else bool(certificate["certified"])
