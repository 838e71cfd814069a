"""Soundness campaigns: an adversary tries to drive the true state out of the safe set under GUARDIAN.

One attempt is one closed-loop rollout under an adversary that knows the true state and the filter
(`guardian.audit.adversary`). A quarter of the attempts (`hostile_fraction`) replace the nominal
controller by a hostile one that picks the control bound with the lower worst-case V at the estimate: Theorem 1 holds for any
nominal control. Every step records c(x_t), V(x_t), whether the filter intervened, whether the
paper's Assumption 2 held (`Decision.assumption_2`: the filter checks it at the safe hull of X̄_t
at its interventions), whether X̄_t held the true state, and whether the estimate of the clean
observation was within the calibrated error e of it. A step "under the guarantee" is one with
V(x_t) >= 0, x_t ∈ X̄_t, and either no intervention (Φ(X̄_t, u_nominal) >= 0, sound) or Assumption 2
held; Theorem 1 then claims V(x_{t+1}) >= 0, and only a step where that fails is a guarantee
failure. A step with x_t ∉ X̄_t is a calibration miss (the verified bounds are sound, so the
calibrated error failed, at this step or, through the recursive prior, at an earlier one); the
report counts those on their own.

Modules: `problem` (AuditProblem, AdversaryConfig, initial states), `adversary` (the attack and
one attempt), `summary` (the counts), `planted` (planted bugs), `families` (the scenarios,
AuditSpec), `campaign` (batches of attempts as executor units, `run_audit`, `guardian audit`).
"""

from guardian.audit.adversary import attempt
from guardian.audit.campaign import AttemptBatch, attempt_draws, campaign, main, run_audit, run_batch
from guardian.audit.families import FAMILIES, AuditSpec, build_problem, landmarks_problem, scalar_problem, taxinet_problem
from guardian.audit.planted import PLANTED_BUGS, VALUE_SHIFT, ShrunkStateSetFilter, plant_bug
from guardian.audit.problem import AdversaryConfig, AuditProblem, initial_states, worst_successor_value
from guardian.audit.summary import summarize

__all__ = ["FAMILIES", "PLANTED_BUGS", "VALUE_SHIFT", "AdversaryConfig", "AttemptBatch", "AuditProblem", "AuditSpec",
           "ShrunkStateSetFilter", "attempt", "attempt_draws", "build_problem", "campaign", "initial_states",
           "landmarks_problem", "main", "plant_bug", "run_audit", "run_batch", "scalar_problem", "summarize",
           "taxinet_problem", "worst_successor_value"]
