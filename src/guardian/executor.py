"""Where independent work units run: a local loop (the default) or Ray tasks, with retries.

A unit is a picklable plain value and `fn` a module-level function of it; `map_units(fn, units)`
returns `[fn(u) for u in units]` in the units' order wherever they ran, so a merge of the results
does not depend on the executor. A unit that raises is run again up to `retries` times; one that
still fails is reported in `UnitFailures` after every other unit has run, never dropped.

Ray (`pip install 'guardian-filter[ray]'`): with `address=None` a Ray instance already running in
this process is used, else a local one is started (`num_cpus` workers) and stays up for the
process's later calls; `address="auto"` joins the cluster of `ray start --head` on this machine,
`"ray://HOST:10001"` a remote one. Every node must have guardian installed (the same version).
"""

from __future__ import annotations

import argparse
import logging
import traceback
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from guardian.progress import progress

log = logging.getLogger(__name__)

EXECUTORS = ("local", "ray")


@dataclass(frozen=True)
class ExecutorConfig:
    """Which executor runs the units, and how often a failing unit is retried."""

    kind: str = "local"  # "local" | "ray"
    address: str | None = None  # Ray cluster address ("auto", "ray://..."); None starts/uses a local instance
    retries: int = 2  # retries per unit after its first failure
    num_cpus: int | None = None  # for a local Ray instance started by us

    def __post_init__(self):
        if self.kind not in EXECUTORS:
            raise ValueError(f"executor kind must be one of {EXECUTORS}, got {self.kind!r}")
        if self.retries < 0:
            raise ValueError(f"retries must be >= 0, got {self.retries}")


class UnitFailures(RuntimeError):
    """Raised after all units ran when some failed after their retries; carries .failures (list of
    (index, unit, traceback string)) and .results (list with None at failed indices)."""

    def __init__(self, failures: list[tuple[int, Any, str]], results: list):
        self.failures = failures
        self.results = results
        first = failures[0][2].strip().splitlines()[-1] if failures else ""
        super().__init__(f"{len(failures)} of {len(results)} units failed after their retries "
                         f"(indices {[index for index, _, _ in failures]}); first: {first}")


def map_units(fn: Callable, units: Sequence, executor: ExecutorConfig | None = None, description: str = "") -> list:
    """Returns [fn(u) for u in units] in the units' order, run locally or as Ray tasks with retries;
    a tqdm progress bar counts finished units (guardian.progress has the project's helper)."""
    executor = ExecutorConfig() if executor is None else executor
    units = list(units)
    run = _run_ray if executor.kind == "ray" else _run_local
    results, failures = run(fn, units, executor, description or "units")
    if failures:
        raise UnitFailures(sorted(failures, key=lambda failure: failure[0]), results)
    return results


def _run_local(fn, units, executor, description):
    """Returns (results, failures): each unit called here, up to 1 + retries times."""
    results, failures = [None] * len(units), []
    for index in progress(range(len(units)), description, total=len(units)):
        for attempt in range(executor.retries + 1):
            try:
                results[index] = fn(units[index])
                break
            except Exception:  # noqa: BLE001 - a unit's failure is reported, whatever it is
                error = traceback.format_exc()
                log.warning("%s: unit %d failed (attempt %d of %d)", description, index, attempt + 1,
                            executor.retries + 1)
        else:
            failures.append((index, units[index], error))
    return results, failures


def _run_ray(fn, units, executor, description):
    """Returns (results, failures): one Ray task per unit, retried by Ray on exceptions and crashes."""
    ray = _ray(executor)
    task = ray.remote(max_retries=executor.retries, retry_exceptions=True)(_call)
    function = ray.put(fn)
    pending = {task.remote(function, unit): index for index, unit in enumerate(units)}
    results, failures = [None] * len(units), []
    for _ in progress(range(len(units)), description, total=len(units)):
        (ready,), _ = ray.wait(list(pending), num_returns=1)
        index = pending.pop(ready)
        try:
            results[index] = ray.get(ready)
        except Exception as error:  # noqa: BLE001 - RayTaskError, a lost worker: reported
            failures.append((index, units[index], getattr(error, "traceback_str", None) or
                             "".join(traceback.format_exception(error))))
    return results, failures


def _call(fn, unit):
    """Returns fn(unit) (the Ray task's body)."""
    return fn(unit)


def _ray(executor: ExecutorConfig):
    """Returns the ray module, connected to `executor.address` (or a running / new local instance)."""
    try:
        import ray
    except ImportError as error:
        raise ValueError("--executor ray needs Ray: pip install 'guardian-filter[ray]'") from error
    if not ray.is_initialized():
        local = executor.address is None
        ray.init(address=executor.address, num_cpus=executor.num_cpus if local else None,
                 include_dashboard=False, log_to_driver=True, logging_level=logging.WARNING)
    return ray


def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds --executor {local,ray}, --address ADDR and --retries N to `parser`."""
    parser.add_argument("--executor", choices=EXECUTORS, default="local",
                        help="run the independent units here (local) or as Ray tasks (ray)")
    parser.add_argument("--address", default=None,
                        help="Ray cluster address ('auto': the cluster of `ray start --head`; default: a local instance)")
    parser.add_argument("--retries", type=int, default=ExecutorConfig.retries,
                        help="retries of a failing unit before it is reported")


def executor_from_args(args: argparse.Namespace) -> ExecutorConfig:
    """Returns the ExecutorConfig of parsed --executor, --address and --retries."""
    return ExecutorConfig(kind=args.executor, address=args.address, retries=args.retries)
