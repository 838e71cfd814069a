"""The landmark table of `guardian bench`: one joint 4-D value function vs the per-axis decomposition.

Runs the landmark scenario (`guardian.scenarios.landmarks.run`, both layouts, HJ and GUARDIAN) once
with `value_function = "axes"` (a 2-D V per axis on grid_nodes, scalar filters on X̄'s projections)
and once with `"joint"` (one V on the coarser joint grid, the 2-input filter on the 4-D X̄), on the
same initial states where both Ω* hold them, and tabulates per panel: departures from the square,
closest approach to its edge (m), interventions (per axis for "axes", per step for "joint") and
steps with one, Assumption 2 held / checked, X̄'s median position and velocity widths, and the
control step's latency (median, p99 ms; bounds + filter, without the attack).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from guardian.scenarios import landmarks

KINDS = ("axes", "joint")


def run(out: Path, quick: bool, cache_dir=None) -> dict:
    """Returns the value functions and per-panel rows of both runs (each run's files in out/landmarks-<kind>)."""
    rows, value_functions = [], {}
    for kind in KINDS:
        config = dataclasses.replace(landmarks.LandmarksConfig(), value_function=kind)
        config = landmarks.quick(config) if quick else config
        metrics = landmarks.run(config, Path(out) / f"landmarks-{kind}", cache_dir)
        entry = metrics["value_function"]
        value_functions[kind] = {"grid": entry["grid"]["shape"], "cached": entry["cached"],
                                 "build_seconds": entry["build_seconds"],
                                 "num_controls": config.joint_num_controls if kind == "joint" else config.num_controls,
                                 "relation_to_axes": entry.get("relation_to_axes")}
        for name, panel in metrics["panels"].items():
            layout, filter_name = name.split("/")
            widths = panel["state_set_width"]
            rows.append({"value_function": kind, "layout": layout, "filter": filter_name,
                         "trajectories": panel["trajectories"], "leaving_square": panel["trajectories_leaving_square"],
                         "min_margin_m": panel["min_margin"], "interventions": panel["interventions"],
                         "steps_with_intervention": panel["steps_with_intervention"],
                         "assumption_2_held": panel["assumption_2"]["held"],
                         "assumption_2_checked": panel["assumption_2"]["interventions_checked"],
                         "width_p_m": widths["p_x_m"]["median"], "width_v_m_per_s": widths["v_x_m_per_s"]["median"],
                         "step_median_ms": panel["step_time_ms"], "step_p99_ms": panel["step_time_p99_ms"]})
    return {"quick": quick, "value_functions": value_functions, "rows": rows}


def markdown(results: dict) -> list[str]:
    """Returns docs/performance.md's lines for these results."""
    vfs = results["value_functions"]
    grid = lambda kind: "x".join(map(str, vfs[kind]["grid"]))
    seconds = lambda kind: " + ".join(f"{s:.0f}" for s in vfs[kind]["build_seconds"] if s is not None) or "?"
    lines = ["", f"## Landmarks: one joint V vs the per-axis decomposition{' (quick run)' if results['quick'] else ''}",
             "", f"axes: two {grid('axes')} V's, {vfs['axes']['num_controls']} controls per axis, solved in "
             f"{seconds('axes')} s; joint: one {grid('joint')} V, {vfs['joint']['num_controls']}² controls, solved in "
             f"{seconds('joint')} s. Interventions count axes for \"axes\", steps for \"joint\".", "",
             "| layout | filter | V | leaving / trajectories | closest approach m | interventions (steps) | "
             "Assumption 2 held / checked | X̄ width p, v (median) | step ms (p99) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for row in sorted(results["rows"], key=lambda r: (r["layout"], r["filter"], r["value_function"])):
        margin = "—" if row["min_margin_m"] is None else f"{row['min_margin_m']:.3f}"
        lines.append(f"| {row['layout']} | {row['filter']} | {row['value_function']} | {row['leaving_square']} / "
                     f"{row['trajectories']} | {margin} | {row['interventions']} ({row['steps_with_intervention']}) | "
                     f"{row['assumption_2_held']} / {row['assumption_2_checked']} | {row['width_p_m']:.3f}, "
                     f"{row['width_v_m_per_s']:.3f} | {row['step_median_ms']:.2f} ({row['step_p99_ms']:.2f}) |")
    relation = vfs["joint"]["relation_to_axes"]
    if relation is not None:
        lines += ["", f"Joint V − min(V_x, V_y) at the joint grid's nodes (the axis V's interpolated): at most "
                  f"{relation['max_joint_minus_axes_min']:.3g}, mean deficit {relation['mean_axes_min_minus_joint']:.3g}; "
                  f"nodes in Ω*: {relation['omega_star_node_fraction']['joint']:.3f} (joint) vs "
                  f"{relation['omega_star_node_fraction']['axes_min']:.3f} (axes)."]
    return lines
