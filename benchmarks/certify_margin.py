"""Does a successor margin make the value functions certifiable? `python benchmarks/certify_margin.py [out.json]`.

For each subsystem of the landmark and taxinet scenarios (their grids, D and control lattices), the
discrete DP is solved with `SolverConfig.successor_margin` = r = fraction × one grid cell per dimension
(tolerance 1e-4, at most 6,000 iterations; fraction 0 is the plain DP run to convergence), and
`guardian.reach.certify` checks {V >= 0} against the unchanged system. Prints one row per (subsystem,
fraction): DP iterations and convergence, nodes in Ω* (and the fraction of the plain DP's), certified
cells, level c, times; writes them as JSON (default benchmarks/out/certify_margin.json).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from guardian.reach import SolverConfig, certify, solve_discrete
from guardian.scenarios.certification import subsystems

FRACTIONS = (0.0, 0.1, 0.125, 0.15, 0.25)
TOLERANCE, MAX_ITERATIONS, MAX_SPLITS = 1e-4, 6000, 3


def rows_for(name: str, system, grid, num_controls: int) -> list[dict]:
    """Returns one row per margin fraction for a subsystem on `grid`."""
    rows, plain_nodes = [], None
    for fraction in FRACTIONS:
        margin = tuple(float(fraction * h) for h in grid.spacing)
        start = time.perf_counter()
        value_fn, report = solve_discrete(system, grid, SolverConfig(num_controls=num_controls, tolerance=TOLERANCE,
                                                                    max_iterations=MAX_ITERATIONS, successor_margin=margin))
        solve_s = time.perf_counter() - start
        certificate = certify(value_fn, system, num_controls, MAX_SPLITS)
        nodes = int((np.asarray(value_fn.values) >= 0).sum())
        plain_nodes = nodes if plain_nodes is None else plain_nodes
        rows.append({"subsystem": name, "fraction_of_cell": fraction, "margin": margin,
                     "iterations": report.iterations, "converged": report.converged, "residual": report.residual,
                     "omega_nodes": nodes, "omega_nodes_of_plain": nodes / plain_nodes,
                     "cells_checked": certificate.cells_checked, "cells_certified": certificate.cells_certified,
                     "certified_fraction": certificate.certified_fraction, "level": certificate.level,
                     "solve_seconds": solve_s, "certify_seconds": certificate.seconds})
        row = rows[-1]
        print(f"{name:18s} r = {fraction:5.3f} cell {margin}: {row['iterations']:5d} it "
              f"{'converged' if row['converged'] else 'NOT converged'}, Ω* {nodes} nodes "
              f"({row['omega_nodes_of_plain']:.1%}), certified {row['cells_certified']}/{row['cells_checked']} "
              f"({row['certified_fraction']:.1%}), level {row['level']}", flush=True)
    return rows


def main(argv=None) -> int:
    """Runs the sweep and writes the JSON; returns 0."""
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else Path(__file__).parent / "out" / "certify_margin.json"
    rows = []
    for scenario in ("landmarks", "taxinet"):
        for name, (system, value_fn, num_controls) in subsystems(scenario).items():
            rows += rows_for(name, system, value_fn.grid, num_controls)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"tolerance": TOLERANCE, "max_iterations": MAX_ITERATIONS, "max_splits": MAX_SPLITS,
                               "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
