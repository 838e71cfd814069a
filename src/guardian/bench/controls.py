"""The control-input table of `guardian bench`: GUARDIAN's step latency against the number of inputs m.

One system family, the 3-D integrator x⁺ = x + Ts (B_m u + d) with B_m the first m columns of the
identity, U = [-1, 1]^m, |d| <= 0.1, safe set |x_i| <= 1, on one 41³ grid with V = c (the filter's
cost does not depend on V's values). The state set sits next to the wall x_1 = 1 and u_nominal = 1
drives into it, so each step intervenes: Φ at u_nominal, then the u* search over `search_size()` =
num_controls^m + num_refine^m + 1 candidates. Measured for the defaults (21, 11) and for (9, 5).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from guardian.filters import GuardianFilter
from guardian.reach import Grid, ValueFunction
from guardian.scenarios.common import step_latency
from guardian.sets import Box
from guardian.systems import LinearSystem

STATE_DIM = 3
SAMPLING_TIME = 0.1
LATTICES = ((21, 11), (9, 5))  # (num_controls, num_refine) per input


def integrator(num_inputs: int) -> LinearSystem:
    """Returns the family's member with m = num_inputs (1 <= m <= 3)."""
    n = STATE_DIM
    return LinearSystem(
        sampling_time=SAMPLING_TIME, control_lower=-np.ones(num_inputs), control_upper=np.ones(num_inputs),
        disturbance=Box(np.full(n, -0.1), np.full(n, 0.1)), A=np.eye(n),
        B=SAMPLING_TIME * np.eye(n)[:, :num_inputs], E=SAMPLING_TIME * np.eye(n), offset=np.zeros(n),
        safe_box=Box(-np.ones(n), np.ones(n)))


def run(repeats: int, grid_nodes: int = 41) -> dict:
    """Returns, per m and lattice setting, the candidates searched and the median / p99 latency (ms)
    of an intervening step, of Φ alone and of the u* search alone."""
    grid = Grid((-1.3,) * STATE_DIM, (1.3,) * STATE_DIM, (grid_nodes,) * STATE_DIM)
    state_set = Box(np.array([0.9, -0.05, -0.05]), np.array([0.95, 0.05, 0.05]))
    rows = []
    for m in (1, 2, 3):
        system = integrator(m)
        values = jax.vmap(system.constraint)(grid.nodes().reshape(-1, STATE_DIM)).reshape(grid.shape)
        value_fn = ValueFunction(grid, values)
        u_nominal = jnp.ones(m, jnp.float32)
        for num_controls, num_refine in LATTICES:
            safety_filter = GuardianFilter(system, value_fn, num_controls=num_controls, num_refine=num_refine)
            decision = jax.jit(safety_filter.step)(state_set, u_nominal)
            step = step_latency(jax.jit(safety_filter.step), state_set, u_nominal, repeats=repeats)
            phi = step_latency(jax.jit(safety_filter.phi), state_set, u_nominal, repeats=repeats)
            search = step_latency(jax.jit(safety_filter.safe_control), state_set, u_nominal, repeats=repeats)
            rows.append({"inputs": m, "num_controls": num_controls, "num_refine": num_refine,
                         "candidates": safety_filter.search_size(), "intervened": bool(decision.intervened),
                         "phi_applied": float(decision.phi_applied),
                         "step_median_ms": step["median_ms"], "step_p99_ms": step["p99_ms"],
                         "phi_median_ms": phi["median_ms"], "search_median_ms": search["median_ms"]})
    return {"grid": list(grid.shape), "state_dim": STATE_DIM, "rows": rows}


def markdown(results: dict) -> list[str]:
    """Returns docs/performance.md's lines for these results."""
    lines = ["", f"## Control inputs (the 3-D integrator with m = 1, 2, 3 inputs, grid "
             f"{'x'.join(map(str, results['grid']))}, an intervening step)", "",
             "| m | lattice per input (coarse, local) | candidates | step ms (p99) | Φ ms | u* search ms | Φ(X̄, u*) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for row in results["rows"]:
        lines.append(f"| {row['inputs']} | {row['num_controls']}, {row['num_refine']} | {row['candidates']:,} | "
                     f"{row['step_median_ms']:.3f} ({row['step_p99_ms']:.3f}) | {row['phi_median_ms']:.4f} | "
                     f"{row['search_median_ms']:.3f} | {row['phi_applied']:.3f} |")
    return lines
