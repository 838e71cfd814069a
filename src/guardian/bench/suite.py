"""The whole `guardian bench` suite: runs every table and writes bench.json, scaling.png and performance.md.

`--quick` takes fewer repeats and smaller grids and leaves out the landmark table's joint 4-D solve
(`--only landmarks-joint` runs it).
"""

from __future__ import annotations

from pathlib import Path

from guardian.bench import camera, controls, eager, landmarks, verification
from guardian.bench.latency import landmarks_latency, scalar_latency, taxinet_latency
from guardian.bench.phi import taxi_comparison
from guardian.bench.scaling import crown_scaling, fitted_growth, grid_scaling, plot_scaling, solver_comparison
from guardian.scenarios.common import environment, write_json


def markdown_table(results: dict) -> str:
    """Returns docs/performance.md's text for these results."""
    env = results["environment"]
    lines = [
        "# Performance", "",
        f"Measured by `guardian bench` on {env['processor']} ({env['cpu_count']} cores), JAX "
        f"{env['jax']} ({env['backend']}). Medians of jitted calls after warm-up.", "",
        "## Filter step", "",
        "An intervening step (the nominal control pushes toward the boundary, so Φ and the u* search "
        "both run); Φ alone is the cost of a passing step's check. Landmarks: both axis filters.", "",
        "| scenario | variant | step ms (p99) | bounds ms | Φ ms | u* ms | steps/s at batch 10,000 |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    cell = lambda row, part: f"{row[part]['median_ms']:.4f}" if part in row else "—"
    for scenario, rows in results["latency"].items():
        for name, row in rows.items():
            lines.append(f"| {scenario} | {name} | {row['step']['median_ms']:.4f} ({row['step']['p99_ms']:.4f}) | "
                         f"{cell(row, 'bounds')} | {cell(row, 'phi')} | {cell(row, 'safe_control')} | "
                         f"{row['batched']['10000']['steps_per_s']:.0f} |")
    cmp = results["sampled_phi"]
    lines += ["", "## Sound Φ vs the authors' sampled Φ (taxi, 15 states², 15 disturbances², 30 controls)", "",
              "| call | sound median ms | sampled median ms | sound p99 ms | sampled p99 ms | speed-up |",
              "| --- | --- | --- | --- | --- | --- |"]
    for part in cmp["sound_speedup"]:
        lines.append(f"| {part} | {cmp['latency_ms']['sound'][part]:.3f} | {cmp['latency_ms']['sampled'][part]:.3f} | "
                     f"{cmp['p99_ms']['sound'][part]:.3f} | {cmp['p99_ms']['sampled'][part]:.3f} | "
                     f"{cmp['sound_speedup'][part]:.0f}x |")
    lines += ["", f"- the sampled Φ makes {cmp['value_lookups_per_step_sampled']:,} value lookups per intervening step "
              "(every control of its lattice); the sound filter evaluates Φ once on a passing step",
              *[f"- {kind.replace('_', ' ')} (X̄, u) pairs ({row['trials']}): the sampled Φ accepted "
                f"{row['sampled_accepted']}, of which {row['sampled_unsafe_but_accepted']} were unsafe (a state in X̄ "
                f"and a disturbance reach V < 0); the sound Φ accepted {row['sound_accepted']}, unsafe: "
                f"{row['sound_unsafe_but_accepted']}" for kind, row in cmp["soundness"].items()],
              "- (at the edge: each random box moved toward the grid's nearer end as far as the sampled Φ "
              "still accepts u, by bisection)", "",
              "## Value function solves: discrete DP vs hj_reachability", "",
              "| system | grid | DP s | DP iterations | hj s | max abs(V_dp - V_hj) on the safe set |",
              "| --- | --- | --- | --- | --- | --- |"]
    for row in results["solvers"]:
        diff = row["max_abs_difference_on_safe_set"]
        lines.append(f"| {row['system']} | {'x'.join(map(str, row['grid']))} | {row['dp_seconds']:.2f} | "
                     f"{row['dp_iterations']} | {row['hj_seconds']:.2f} | {diff if diff is None else f'{diff:.4f}'} |")
    lines += ["", "## CROWN", "", "| depth x width | parameters | single call ms | boxes/s (batch) | IBP/CROWN width |",
              "| --- | --- | --- | --- | --- |"]
    for row in results["verification"]["networks"]:
        lines.append(f"| {row['depth']}x{row['width']} | {row['parameters']:,} | {row['single_median_ms']:.4f} | "
                     f"{row['boxes_per_s']:.0f} ({row['batch']}) | {row['ibp_over_crown_width']:.2f} |")
    lines += ["", "## Scaling", "", "| grid | step ms | V MB | range-minimum table MB |", "| --- | --- | --- | --- |"]
    for row in results["grid_scaling"]:
        lines.append(f"| {row['grid'][0]}x{row['grid'][1]} | {row['step_median_ms']:.4f} | "
                     f"{row['value_bytes'] / 1e6:.2f} | {row['range_table_bytes'] / 1e6:.2f} |")
    growth = results["growth"]
    lines += ["", f"Fitted growth: step latency ∝ nodes^{growth['step_vs_nodes']:.2f} (the exact box minimum "
              f"reads the box's faces and 2^n entries of a range-minimum table, so its cost grows with "
              f"the grid's side, not its number of nodes); "
              f"CROWN latency ∝ parameters^{growth['crown_vs_parameters']:.2f}.", "", "![scaling](scaling.png)"]
    return "\n".join(lines + verification.markdown(results["verification_methods"])
                     + controls.markdown(results["control_inputs"]) + eager.markdown(results["eager_calls"])
                     + (landmarks.markdown(results["landmarks_joint"]) if "landmarks_joint" in results else [])
                     + [""])


def run(out: Path, quick: bool = False, only: str | None = None) -> dict:
    """Runs the whole suite (or only its "verification-methods", "control-inputs", "eager-calls", "landmarks-joint" or
    "camera-model"
    table);
    writes bench.json, scaling.png and performance.md into `out` (<table>.json and .md for a table alone)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    repeats = 50 if quick else 300
    results = {"environment": environment(), "quick": quick}
    tables = {"landmarks-joint": (lambda: landmarks.run(out, quick), landmarks.markdown),
              "control-inputs": (lambda: controls.run(repeats), controls.markdown),
              "verification-methods": (lambda: verification.run(num=20 if quick else 100), verification.markdown),
              "eager-calls": (lambda: eager.run(repeats=10 if quick else 50), eager.markdown)}
    if only == "camera-model":  # named only: it needs the published pair and builds its cell table if not cached
        tables = {only: (camera.run, camera.markdown)}
    if quick and only is None:  # the joint V is a 4-D solve of minutes and gigabytes
        del tables["landmarks-joint"]
    for name, (measure, markdown) in tables.items():
        if only in (None, name):
            key = name.replace("-", "_")
            results[key] = measure()
            if only == name:
                write_json(out / f"{key}.json", results)
                (out / f"{key}.md").write_text("\n".join(markdown(results[key])))
                return results
    results["latency"] = {"scalar": scalar_latency(repeats), "landmarks": landmarks_latency(repeats),
                          "taxinet": taxinet_latency(repeats)}
    results["sampled_phi"] = taxi_comparison(quick, repeats=max(5, repeats // 10))
    results["solvers"] = solver_comparison(quick)
    results["verification"] = crown_scaling(quick, repeats)
    results["grid_scaling"] = grid_scaling(repeats)
    results["growth"] = {
        "step_vs_nodes": fitted_growth([r["nodes"] for r in results["grid_scaling"]],
                                       [r["step_median_ms"] for r in results["grid_scaling"]]),
        "crown_vs_parameters": fitted_growth([r["parameters"] for r in results["verification"]["networks"]],
                                             [r["single_median_ms"] for r in results["verification"]["networks"]]),
    }
    write_json(out / "bench.json", results)
    plot_scaling(results, out / "scaling.png")
    (out / "performance.md").write_text(markdown_table(results))
    return results
