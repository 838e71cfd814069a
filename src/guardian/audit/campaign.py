"""A campaign: attempts in batches, each batch a pure function of (problem, seed, index range), run
by an executor (a local loop or Ray tasks) and merged in index order; `run_audit` writes DIR/audit.json.

Every random draw of attempt i (its initial state, hostile nominal controller, premise-keeping mode,
time offset, rollout key) comes from (seed, i) alone, so the counts do not depend on the batch size
or on where a batch ran; within a process a batch is sharded across the local JAX devices.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from guardian.audit.adversary import attempt
from guardian.audit.families import FAMILIES, AuditSpec, build_problem
from guardian.audit.planted import PLANTED_BUGS
from guardian.audit.problem import AdversaryConfig, AuditProblem, campaign_keys, initial_states
from guardian.audit.summary import error_model_report, summarize
from guardian.executor import ExecutorConfig, add_executor_arguments, executor_from_args, map_units
from guardian.scenarios.common import to_jsonable
from guardian.sharding import constrain, rollout_sharding


@dataclass(frozen=True)
class AttemptBatch:
    """Attempts [start, stop) of campaign `seed`: one unit of work. `problem` is an AuditSpec (any
    executor) or a built AuditProblem (the local executor only); `size` >= stop - start is the
    compiled batch (the attempts past `stop` are run and dropped, so every batch compiles alike)."""

    problem: AuditSpec | AuditProblem
    seed: int
    start: int
    stop: int
    size: int
    horizon: int
    adversary: AdversaryConfig


def attempt_draws(problem: AuditProblem, adversary: AdversaryConfig, seed: int, indices) -> tuple:
    """Returns the draws of attempts `indices` (B,): initial plant states (B, n_p), near ∂Ω* (B,),
    rollout keys (B, 2), hostile (B,), time offsets (B,) s, premise-keeping (B,)."""
    _, _, key_mix, key_run = campaign_keys(seed)
    indices = jnp.asarray(indices)
    x0s, near = initial_states(problem, seed, indices, adversary)

    def mix(index):
        k_hostile, k_time, k_premise = jax.random.split(jax.random.fold_in(key_mix, index), 3)
        return (jax.random.uniform(k_hostile) < adversary.hostile_fraction,
                jax.random.uniform(k_time) * problem.time_span,
                jax.random.uniform(k_premise) < adversary.premise_fraction)
    hostile, offsets, keep_premise = jax.vmap(mix)(indices)
    keys = jax.vmap(lambda index: jax.random.fold_in(key_run, index))(indices)
    return x0s, near, keys, hostile, offsets, keep_premise


@functools.lru_cache(maxsize=8)
def _compiled_attempts(problem: AuditProblem, adversary: AdversaryConfig, horizon: int):
    """Returns the jitted batch of attempts (x0s, keys, hostile, time offsets, keep_premise) -> records,
    sharded across the local devices where there are several (`guardian.sharding`)."""
    shard = constrain(rollout_sharding())
    batch = jax.vmap(lambda x0, key, h, t0, k: attempt(problem, adversary, x0, key, horizon, h, t0, k))
    return jax.jit(lambda *inputs: batch(*(shard(a) for a in inputs)))


def run_batch(batch: AttemptBatch) -> dict:
    """Returns a batch's records as numpy arrays: `records` (`attempt`'s, stacked over the batch's
    attempts), `hostile`, `keep_premise`, `near` (per attempt), and `seconds` (its wall time,
    compilation included where this process had not compiled it yet)."""
    start = time.perf_counter()
    problem = build_problem(batch.problem) if isinstance(batch.problem, AuditSpec) else batch.problem
    x0s, near, keys, hostile, offsets, keep_premise = attempt_draws(
        problem, batch.adversary, batch.seed, np.arange(batch.start, batch.start + batch.size))
    run = _compiled_attempts(problem, batch.adversary, batch.horizon)
    records = jax.device_get(run(x0s, keys, hostile, offsets, keep_premise))
    count = batch.stop - batch.start
    return {"records": tuple(np.asarray(r)[:count] for r in records), "hostile": np.asarray(hostile)[:count],
            "keep_premise": np.asarray(keep_premise)[:count], "near": np.asarray(near)[:count],
            "seconds": time.perf_counter() - start}


def campaign(problem: AuditSpec | AuditProblem, trials: int, horizon: int, seed: int = 0, batch_size: int = 1000,
             adversary: AdversaryConfig = AdversaryConfig(), executor: ExecutorConfig | None = None) -> dict:
    """Returns the campaign's counts: attempts, violations (c < 0 at some step), Ω* exits, guarantee
    failures (only at steps under the premise), interventions with and without Assumption 2,
    calibration misses (x ∉ X̄), their rate and how many lay inside the calibration domain, faults;
    batches of `batch_size` attempts run by `executor` (default local; Ray needs `problem` as an AuditSpec)."""
    if trials < 1 or horizon < 1 or batch_size < 1:
        raise ValueError(f"trials, horizon and batch_size must be >= 1, got {trials}, {horizon}, {batch_size}")
    executor = ExecutorConfig() if executor is None else executor
    if executor.kind != "local" and not isinstance(problem, AuditSpec):
        raise ValueError("campaign: a non-local executor needs the problem as an AuditSpec (plain values)")
    batch_size = min(batch_size, trials)
    batches = [AttemptBatch(problem, seed, start, min(start + batch_size, trials), batch_size, horizon, adversary)
               for start in range(0, trials, batch_size)]
    start = time.perf_counter()
    parts = map_units(run_batch, batches, executor, "attempt batches")
    seconds = time.perf_counter() - start
    merged = lambda name: np.concatenate([part[name] for part in parts])
    records = (np.concatenate(column) for column in zip(*(part["records"] for part in parts)))
    return {
        **summarize(*records, hostile=merged("hostile"), keep_premise=merged("keep_premise")),
        "near_boundary_attempts": int(merged("near").sum()),
        "seconds": seconds,
        "first_batch_seconds_incl_compile": parts[0]["seconds"],
        "batch_seconds": [part["seconds"] for part in parts],
        "batch_size": batch_size,
        "seed": seed,
        "executor": executor.kind,
        "adversary": dataclasses.asdict(adversary),
    }


def run_audit(scenario: str, trials: int, out, seed: int = 0, horizon: int | None = None,
              batch_size: int | None = None, cache_dir=None, planted_bug: str | None = None,
              executor: ExecutorConfig | None = None, config=None) -> dict:
    """Runs the campaign on `scenario` (a key of FAMILIES, with its scenario `config`, None: the
    default; GUARDIAN with `planted_bug` where given) with `executor`, writes out/audit.json, returns it.

    Where the loop's bounder states its error model's miss probability δ, the result records it
    beside the audit's clean-estimate miss rate (the steps where the unattacked estimate is more
    than e from the true state: δ's own event, but at the closed loop's states, not the calibration's);
    where the problem names the error model's cells, per cell against its δ_c and over the steps in
    cells against δ, with Clopper-Pearson intervals (`summary.error_model_report`)."""
    spec = AuditSpec(scenario, config=config, planted_bug=planted_bug,
                     cache_dir=None if cache_dir is None else str(cache_dir))
    _, default_horizon, default_batch = FAMILIES[scenario]
    problem = build_problem(spec)
    horizon = default_horizon if horizon is None else horizon
    refined = problem.loop.refined_bounder
    result = {"scenario": scenario, "planted_bug": planted_bug, "eps": float(np.max(problem.loop.eps)),
              "refine_method": None if refined is None else refined.method,
              **campaign(spec, trials, horizon, seed, batch_size or default_batch, executor=executor)}
    if problem.assumptions is not None:
        result["assumption_1"] = problem.assumptions.summary()
    domain = problem.calibration_domain
    result["calibration_domain"] = None if domain is None else {
        "lower": np.asarray(domain.lower, float).tolist(), "upper": np.asarray(domain.upper, float).tolist()}
    miss_probability = getattr(problem.loop.bounder, "miss_probability", None)
    if miss_probability is not None:
        steps = result["attempts"] * result["horizon"]
        result["error_model"] = {"miss_probability": miss_probability,
                                 "clean_estimate_miss_rate": result["clean_estimate_misses"] / steps}
        if problem.cell_miss_probabilities and "error_cells" in result:
            result["error_model"] = error_model_report(result["error_cells"], problem.cell_miss_probabilities, steps,
                                                       result["clean_estimate_misses"])
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "audit.json").write_text(json.dumps(to_jsonable(result), indent=2))
    return result


def main(argv=None) -> int:
    """`guardian audit SCENARIO --trials N --out DIR [--refine METHOD] [--executor ray --address ADDR]`:
    returns 0 with no violation, else 1."""
    parser = argparse.ArgumentParser(prog="guardian audit", description=__doc__.splitlines()[0])
    parser.add_argument("scenario", choices=sorted(FAMILIES))
    parser.add_argument("--trials", type=int, default=10_000)
    parser.add_argument("--out", required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=int, default=None, help="steps per attempt (scenario default)")
    parser.add_argument("--batch-size", type=int, default=None, help="attempts per unit (scenario default)")
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument("--planted-bug", choices=PLANTED_BUGS, default=None,
                        help="audit a deliberately unsound GUARDIAN (the campaign should fire)")
    parser.add_argument("--config", default=None, help="the scenario's config: a TOML/JSON/YAML file (default: its defaults)")
    parser.add_argument("--refine", choices=("alpha-crown", "bab"), default=None,
                        help="taxinet, landmarks: tighten X̄ with this method on the steps that would intervene")
    add_executor_arguments(parser)
    args = parser.parse_args(argv)
    config = None
    if args.config is not None or args.refine is not None:
        from guardian.scenarios.registry import load_config, scenario_module

        config = load_config(scenario_module(args.scenario), args.config)
        if args.refine is not None:
            if not hasattr(config, "refine_method"):
                parser.error(f"--refine: the {args.scenario} scenario has no refinement policy")
            config = dataclasses.replace(config, refine_method=args.refine)
    result = run_audit(args.scenario, args.trials, args.out, args.seed, args.horizon, args.batch_size,
                       args.cache_dir, args.planted_bug, executor_from_args(args), config)
    keys = ("planted_bug", "attempts", "horizon", "violations", "omega_exits", "guarantee_steps", "guarantee_failures",
            "interventions_with_assumption_2", "interventions_without_assumption_2", "calibration_misses",
            "calibration_miss_rate", "calibration_misses_in_domain", "calibration_misses_outside_domain",
            "steps_outside_calibration_domain", "calibration_misses_under_run_premises", "clean_estimate_misses",
            "state_set_misses_with_clean_estimate_within_e",
            "seconds")
    print(json.dumps({k: result[k] for k in keys}, indent=2))
    return 0 if result["violations"] == 0 else 1
