"""Value-function solves (discrete DP vs hj_reachability) and how CROWN and the filter step scale with network and grid size."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from guardian.filters import GuardianFilter
from guardian.reach import Grid, SolverConfig, ValueFunction, solve_continuous, solve_discrete
from guardian.scenarios.common import step_latency
from guardian.sets import Box

log = logging.getLogger(__name__)

def _timed(fn):
    start = time.perf_counter()
    result = fn()
    return result, time.perf_counter() - start


def solver_comparison(quick: bool) -> list[dict]:
    """Returns wall time, iterations and max |V_dp - V_hj| on the safe set, per system and grid."""
    from guardian.systems.double_integrator import axis_system
    from guardian.systems.scalar import scalar_system
    from guardian.systems.taxi import taxi_system

    cases = [("scalar", scalar_system(), Grid((-1.5,), (1.5,), (n,)), 2.0) for n in (301, 601)]
    cases += [("landmark axis", axis_system(), Grid((-1.0, -6.0), (11.0, 6.0), (n, n)), 3.0)
              for n in ((51, 101) if quick else (51, 101, 201))]
    cases += [("taxi", taxi_system(), Grid((-14.0, -np.pi / 2), (14.0, np.pi / 2), (n, n)), 8.0)
              for n in ((51,) if quick else (51, 101, 201))]
    rows = []
    for name, system, grid, horizon in cases:
        log.info("solving %s on %s", name, grid.shape)
        (dp, report), dp_time = _timed(lambda: solve_discrete(system, grid, SolverConfig(num_controls=11)))
        jax.block_until_ready(dp.values)
        hj_vf, hj_time = _timed(lambda: jax.block_until_ready(solve_continuous(system, grid, horizon)))
        dp_values, hj_values = np.asarray(dp.values), np.asarray(hj_vf.values)
        safe = (dp_values >= 0) | (hj_values >= 0)
        rows.append({
            "system": name, "grid": list(grid.shape), "dp_seconds": dp_time,
            "dp_iterations": report.iterations, "dp_converged": report.converged,
            "hj_seconds": hj_time, "hj_horizon_s": horizon,
            "max_abs_difference_on_safe_set": float(np.max(np.abs(dp_values - hj_values)[safe])) if safe.any() else None,
            "safe_fraction_dp": float((dp_values >= 0).mean()), "safe_fraction_hj": float((hj_values >= 0).mean()),
        })
    return rows


def crown_scaling(quick: bool, repeats: int) -> dict:
    """Returns CROWN latency vs network size and batch size, and IBP/CROWN width ratios."""
    from guardian.nn import init_mlp
    from guardian.verify import crown_bounds, ibp_bounds

    shapes = [(2, 64), (2, 256), (4, 256)] + ([] if quick else [(2, 1024), (4, 1024)])
    rows = []
    for depth, width in shapes:
        net = init_mlp(jax.random.PRNGKey(depth * width), [12] + [width] * depth + [4])
        y = jnp.linspace(-1, 1, 12)
        box = Box.tree_unflatten(None, (y - 0.05, y + 0.05))
        single = step_latency(jax.jit(lambda b: crown_bounds(net, b)), box, repeats=repeats)
        batch = min(1000, max(10, int(2e8 // (depth * width**2))))  # CROWN holds width x width per layer and box
        boxes = Box.tree_unflatten(None, (jnp.broadcast_to(box.lower, (batch, 12)), jnp.broadcast_to(box.upper, (batch, 12))))
        batched = step_latency(jax.jit(jax.vmap(lambda b: crown_bounds(net, b))), boxes, repeats=max(3, repeats // 20))
        crown = crown_bounds(net, box)
        ibp = ibp_bounds(net, box)
        rows.append({
            "depth": depth, "width": width, "parameters": int(sum(np.size(p) for p in jax.tree_util.tree_leaves(net))),
            "single_median_ms": single["median_ms"], "batch": batch,
            "boxes_per_s": batch / (batched["median_ms"] * 1e-3),
            "ibp_over_crown_width": float(jnp.mean(ibp.width / jnp.maximum(crown.width, 1e-12))),
        })
    return {"networks": rows}


def grid_scaling(repeats: int) -> list[dict]:
    """Returns GUARDIAN's filter-step latency (fixed state set) against the taxi grid size."""
    from guardian.systems.taxi import taxi_system

    system = taxi_system()
    box = Box(np.array([-6.0, -0.1]), np.array([-2.0, 0.1]))
    rows = []
    for n in (51, 101, 201, 401):
        grid = Grid((-14.0, -np.pi / 2), (14.0, np.pi / 2), (n, n))
        values = jax.vmap(system.constraint)(grid.nodes().reshape(-1, 2)).reshape(grid.shape)
        value_fn = ValueFunction(grid, values)
        flt = GuardianFilter(system, value_fn)
        timing = step_latency(jax.jit(flt.step), box, jnp.float32(0.0), repeats=repeats)
        rows.append({"grid": [n, n], "nodes": n * n, "step_median_ms": timing["median_ms"],
                     "value_bytes": int(values.size * 4),
                     "range_table_bytes": int(np.asarray(value_fn.range_minima).nbytes)})
    return rows


def fitted_growth(xs, ys) -> float:
    """Returns the slope of log y against log x (the exponent of the growth)."""
    return float(np.polyfit(np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float)), 1)[0])


def plot_scaling(results: dict, path: Path) -> None:
    """Writes the scaling figure: step latency vs grid nodes, CROWN latency vs parameters."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    grid_rows = results["grid_scaling"]
    axes[0].loglog([r["nodes"] for r in grid_rows], [r["step_median_ms"] for r in grid_rows], "o-")
    axes[0].set_xlabel("grid nodes (taxi V)")
    axes[0].set_ylabel("filter step median (ms)")
    axes[0].set_title(f"slope {results['growth']['step_vs_nodes']:.2f}")
    nets = results["verification"]["networks"]
    axes[1].loglog([r["parameters"] for r in nets], [r["single_median_ms"] for r in nets], "s-")
    axes[1].set_xlabel("network parameters")
    axes[1].set_ylabel("CROWN single call (ms)")
    axes[1].set_title(f"slope {results['growth']['crown_vs_parameters']:.2f}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
