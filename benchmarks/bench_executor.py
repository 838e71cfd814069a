"""What running past one process costs and gives:
`python benchmarks/bench_executor.py [--attempts 2000] [--batch-size 250] [--workers 2] [--rollouts 1000000] [--out DIR]`.

1. The scalar audit (`guardian audit scalar`: the scenario's V, horizon 100, the default adversary)
   of `--attempts` attempts in batches of `--batch-size`, run here (the local executor) and as Ray
   tasks on a local instance with `--workers` workers: wall times (compilation included: every
   worker process compiles the batch once), the units' own seconds, a trivial task's cost on the same
   instance (per-task overhead, 200 tasks), and whether the counts agree (they must).
2. The Monte Carlo replay (`guardian.montecarlo`, the taxi system, 150 steps) of `--rollouts`
   rollouts in a process with 1 and with 2 forced host devices (XLA_FLAGS), best of 3.

Writes DIR/bench_executor.json and DIR/bench_executor.md (default benchmarks/out/).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

TIMINGS = ("seconds", "first_batch_seconds_incl_compile", "batch_seconds", "executor")

REPLAY = """
import json, jax, jax.numpy as jnp, numpy as np
from guardian.montecarlo import replay_rollouts
from guardian.sets import Box
from guardian.systems.taxi import taxi_system
system, steps, rollouts = taxi_system(), 150, {rollouts}
lower = np.tile([-3.0, -0.1], (steps, 1)) + np.linspace(0, 1, steps)[:, None] * [0.5, 0.0]
box = Box.tree_unflatten(None, (jnp.asarray(lower, jnp.float32), jnp.asarray(lower + [2.0, 0.2], jnp.float32)))
runs = [replay_rollouts(system, np.zeros(steps), box, jax.random.PRNGKey(0), rollouts) for _ in range(3)]
print(json.dumps({{"devices": runs[0].num_devices, "rollouts": rollouts, "departures": runs[0].departures,
                  "wall_s": min(r.wall_time_s for r in runs), "compile_s": runs[0].compile_time_s}}))
"""


def _noop(unit):
    """Returns the unit (a trivial task)."""
    return unit


def audit_local_vs_ray(attempts: int, batch_size: int, workers: int) -> dict:
    """Returns the scalar audit's wall times and counts run here and on Ray with `workers` workers."""
    import ray

    from guardian import audit
    from guardian.executor import ExecutorConfig, map_units

    spec = audit.AuditSpec("scalar")
    _, horizon, _ = audit.FAMILIES["scalar"]
    start = time.perf_counter()
    audit.build_problem(spec)  # the value function: built or loaded once, outside the timings
    build_s = time.perf_counter() - start
    local = audit.campaign(spec, attempts, horizon, batch_size=batch_size)
    ray.init(num_cpus=workers, include_dashboard=False, logging_level="WARNING")
    executor = ExecutorConfig(kind="ray")
    start = time.perf_counter()
    map_units(_noop, list(range(workers)), executor)  # the workers started
    workers_s = time.perf_counter() - start
    start = time.perf_counter()
    map_units(_noop, list(range(200)), executor)
    per_task_s = (time.perf_counter() - start) / 200
    on_ray = audit.campaign(spec, attempts, horizon, batch_size=batch_size, executor=executor)
    ray.shutdown()
    counts = lambda result: {k: v for k, v in result.items() if k not in TIMINGS}
    row = lambda result: {"wall_s": result["seconds"], "first_batch_s_incl_compile": result["first_batch_seconds_incl_compile"],
                          "unit_seconds_sum": sum(result["batch_seconds"]), "units": len(result["batch_seconds"])}
    return {"attempts": attempts, "horizon": horizon, "batch_size": batch_size, "workers": workers,
            "problem_build_s": build_s, "local": row(local), "ray": row(on_ray), "ray_worker_start_s": workers_s,
            "ray_per_task_overhead_ms": 1e3 * per_task_s, "counts_identical": counts(local) == counts(on_ray),
            "violations": local["violations"], "guarantee_failures": local["guarantee_failures"]}


def replay_on_devices(rollouts: int, devices: int) -> dict:
    """Returns the replay's timing in a fresh process with `devices` forced host devices."""
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}", "JAX_PLATFORMS": "cpu"}
    run = subprocess.run([sys.executable, "-c", REPLAY.format(rollouts=rollouts)], env=env, capture_output=True,
                         text=True, check=True)
    return json.loads(run.stdout.strip().splitlines()[-1])


def markdown(results: dict) -> str:
    """Returns the two tables."""
    a = results["audit"]
    lines = [f"Scalar audit, {a['attempts']:,} attempts × {a['horizon']} steps, batches of {a['batch_size']} "
             f"({a['local']['units']} units); counts identical local vs Ray: {a['counts_identical']}.", "",
             "| executor | wall s | first unit s (incl. compile) | sum of unit s |", "| --- | --- | --- | --- |"]
    for name in ("local", "ray"):
        r = a[name]
        label = name if name == "local" else f"Ray, {a['workers']} workers"
        lines.append(f"| {label} | {r['wall_s']:.1f} | {r['first_batch_s_incl_compile']:.1f} | {r['unit_seconds_sum']:.1f} |")
    lines += ["", f"Ray: workers up in {a['ray_worker_start_s']:.1f} s; a trivial task costs "
                  f"{a['ray_per_task_overhead_ms']:.2f} ms (200 tasks).", "",
              "| host devices | rollouts | wall s (best of 3) | compile s | departures |", "| --- | --- | --- | --- | --- |"]
    lines += [f"| {r['devices']} | {r['rollouts']:,} | {r['wall_s']:.3f} | {r['compile_s']:.2f} | {r['departures']} |"
              for r in results["monte_carlo"]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    """Runs both measurements and writes bench_executor.json and bench_executor.md."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--attempts", type=int, default=2000)
    parser.add_argument("--batch-size", type=int, default=250)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rollouts", type=int, default=1_000_000)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "out"))
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {"monte_carlo": [replay_on_devices(args.rollouts, devices) for devices in (1, 2)]}
    results["audit"] = audit_local_vs_ray(args.attempts, args.batch_size, args.workers)
    (out / "bench_executor.json").write_text(json.dumps(results, indent=2))
    (out / "bench_executor.md").write_text(markdown(results))
    print(markdown(results))
    print(f"wrote {out / 'bench_executor.json'} and {out / 'bench_executor.md'}")


if __name__ == "__main__":
    main()
