"""What every scenario shares: output files, run metadata, and step-latency measurement."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import platform
import time
from pathlib import Path
from typing import Callable

import jax
import numpy as np

log = logging.getLogger(__name__)


def environment() -> dict:
    """Returns the machine and versions a run used."""
    import guardian

    return {
        "guardian": guardian.__version__,
        "jax": jax.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "backend": jax.default_backend(),
        "load_average_1_5_15": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


def to_jsonable(value):
    """Returns `value` with arrays, numpy scalars and dataclasses turned into JSON types."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_jsonable(dataclasses.asdict(value))
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, (np.ndarray, jax.Array)):
        return to_jsonable(np.asarray(value).tolist())
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if np.isfinite(value) else str(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def write_json(path: Path, data: dict) -> Path:
    """Writes `data` as indented JSON; returns the path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(to_jsonable(data), indent=2) + "\n")
    return path


def write_run_files(out: Path, config, metrics: dict) -> None:
    """Writes out/metrics.json and out/config.json (the config, seed and versions)."""
    write_json(out / "config.json", {"config": config, "environment": environment()})
    write_json(out / "metrics.json", {**metrics, "environment": environment()})


def value_function_record(name: str, value_fn) -> dict:
    """Returns V's solve report and invariance certificate (from its metadata) for metrics.json,
    logging a warning where the DP did not converge or {V >= 0} is not certified invariant
    (`guardian.reach.uncertified_message`)."""
    from guardian.reach.certify import uncertified_message

    solve, certificate = value_fn.metadata.get("solve_report"), value_fn.metadata.get("certificate")
    if solve is not None and not solve["converged"]:
        log.warning("%s: the DP did not converge (%d iterations, residual %.3g)", name, solve["iterations"],
                    solve["residual"])
    message = uncertified_message(value_fn)
    if message is not None:
        log.warning("%s: %s", name, message)
    return {"solve_report": solve, "certificate": certificate}


def assumption_2_counts(decisions) -> dict:
    """Returns, over a run's Decisions, at how many interventions the filter checked the paper's
    Assumption 2 at X̄ and at how many it held (Theorem 1's guarantee applies there)."""
    from guardian.filters import ASSUMPTION_HELD, ASSUMPTION_NOT_CHECKED

    status = np.asarray(decisions.assumption_2)
    return {"interventions_checked": int(np.sum(status != ASSUMPTION_NOT_CHECKED)),
            "held": int(np.sum(status == ASSUMPTION_HELD))}


def call_times(fn: Callable, *args, repeats: int = 200, warmup: int = 1) -> np.ndarray:
    """Returns the wall time (s) of each of `repeats` calls of `fn(*args)` after `warmup` calls."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = np.empty(repeats)
    for i in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times[i] = time.perf_counter() - start
    return times


def step_latency(fn: Callable, *args, repeats: int = 200) -> dict:
    """Returns median and p99 wall time (ms) of the jitted `fn(*args)`, after a warm-up call."""
    times = call_times(fn, *args, repeats=repeats)
    return {"median_ms": float(np.median(times) * 1e3), "p99_ms": float(np.percentile(times, 99) * 1e3),
            "repeats": repeats}


def refine_budget(config) -> dict:
    """Returns the budget keywords of a config's refinement method: its rounds, batch and tolerance
    for "bab" (`guardian.verify.bab.bab_bounds`), none otherwise."""
    if config.refine_method != "bab":
        return {}
    return {"rounds": config.refine_rounds, "batch": config.refine_batch, "tolerance": config.refine_tolerance}


def bound_method_counts(decisions) -> dict:
    """Returns how many of a run's Decisions were made on the X̄ of each verification method."""
    from guardian.filters.base import BOUND_METHODS

    codes = np.asarray(decisions.bound_method).reshape(-1)
    return {name: int(np.sum(codes == k)) for k, name in enumerate(BOUND_METHODS) if np.any(codes == k)}


def state_set_widths(state_sets, names: tuple[str, ...], scales=None) -> dict:
    """Returns the median and 95th-percentile width of X̄ per dimension over a run's state sets (T, n),
    each width multiplied by `scales` (n,) (e.g. radians to degrees)."""
    widths = np.asarray(state_sets.upper) - np.asarray(state_sets.lower)
    widths = widths.reshape(-1, widths.shape[-1]) * (1.0 if scales is None else np.asarray(scales))
    return {name: {"median": float(np.median(widths[:, i])), "p95": float(np.percentile(widths[:, i], 95))}
            for i, name in enumerate(names)}


def latency_by_outcome(loops: dict, observations, repeats: int = 20) -> dict:
    """Returns, per loop of `loops` (name -> ClosedLoop), median and p99 time (ms) of its jitted control
    step at t = 0 over a run's received observations (T, n_y), by outcome: "passing" and "intervening"
    on the X̄ of the loop's bounder, and "refined: ..." where that X̄ would have intervened and the
    loop's `refined_bounder` decided. The loops are timed in turn on each observation (`repeats` calls
    each), so a change of the machine's load shows in all of them alike."""
    from guardian.filters.base import bound_method_code

    steps = {name: jax.jit(loop.control_step) for name, loop in loops.items()}
    times = {name: {} for name in loops}
    for y in observations:
        for name, step in steps.items():
            decision = jax.block_until_ready(step(y, 0.0))[2]
            refined = int(np.asarray(decision.bound_method).reshape(-1)[0]) != \
                bound_method_code(loops[name].bounder.method)
            outcome = ("refined: " if refined else "") + ("intervening" if np.any(decision.intervened) else "passing")
            times[name].setdefault(outcome, []).extend(call_times(step, y, 0.0, repeats=repeats, warmup=0))
    return {name: {outcome: {"median_ms": float(np.median(t) * 1e3), "p99_ms": float(np.percentile(t, 99) * 1e3),
                             "steps": len(t) // repeats} for outcome, t in sorted(by_outcome.items())}
            for name, by_outcome in times.items()}


def add_bound_arguments(parser, config_class) -> None:
    """Adds --bound-method, --refine and --refine-rounds/--refine-batch/--refine-tolerance (the X̄
    verification options)."""
    from guardian.verify import JITTABLE_METHODS

    parser.add_argument("--bound-method", choices=JITTABLE_METHODS, default=None,
                        help=f"verification method of X̄ on every step (default: the config's, {config_class.bound_method})")
    parser.add_argument("--refine", choices=[m for m in JITTABLE_METHODS if m not in ("ibp", "crown")], default=None,
                        help="tighten X̄ with this method on the steps that would intervene (default: the config's)")
    parser.add_argument("--refine-rounds", type=int, default=None, help="bab refinement: rounds per output bound")
    parser.add_argument("--refine-batch", type=int, default=None, help="bab refinement: subdomains per round")
    parser.add_argument("--refine-tolerance", type=float, default=None,
                        help="bab refinement: stop once each bound is within this fraction of CROWN's width of exact")


def bound_options(args, base) -> dict:
    """Returns the config fields set by `add_bound_arguments`' options (the base's where not given)."""
    given = {"bound_method": args.bound_method, "refine_method": args.refine, "refine_rounds": args.refine_rounds,
             "refine_batch": args.refine_batch, "refine_tolerance": args.refine_tolerance}
    return {name: getattr(base, name) if value is None else value for name, value in given.items()}
