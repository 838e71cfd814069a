"""What every scenario shares: output files, run metadata, and step-latency measurement."""

from __future__ import annotations

import dataclasses
import json
import logging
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
        "cpu_count": __import__("os").cpu_count(),
        "backend": jax.default_backend(),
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
    logging a warning where the DP did not converge or {V >= 0} is not certified invariant."""
    solve, certificate = value_fn.metadata.get("solve_report"), value_fn.metadata.get("certificate")
    if solve is not None and not solve["converged"]:
        log.warning("%s: the DP did not converge (%d iterations, residual %.3g)", name, solve["iterations"],
                    solve["residual"])
    if certificate is None:
        log.warning("%s: V carries no invariance certificate", name)
    elif not certificate["certified"]:
        log.warning("%s: {V >= 0} is NOT certified robustly control invariant: %d of %d cells meeting it "
                    "have no certifying control (certified fraction %.4f); smallest certified level c: %s",
                    name, certificate["cells_uncertified"], certificate["cells_checked"],
                    certificate["certified_fraction"], certificate["level"])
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
