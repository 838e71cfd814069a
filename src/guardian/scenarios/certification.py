"""The invariance certificates of the scenarios' value functions (`guardian certify SCENARIO`).

Per scenario, the subsystems its filters run on — scalar (x), landmarks (one per axis: (p_x, v_x)
and (p_y, v_y)), taxinet ((p_y, θ)) — each with the V it filters with (from the artefact cache, or
built) and its DP's control lattice. `certify_scenario` certifies each at the scenario's default
config, and certifies V - c again where {V >= 0} fails but a level c > 0 certifies (the V a filter
would then run on). The landmark and runway defaults solve their DP with a successor margin
(`solver_margin`, 0.15 of a grid cell), which certifies {V >= 0} itself (level 0).
"""

from __future__ import annotations

import numpy as np

from guardian.reach.certify import certify

CERTIFIED_SCENARIOS = ("scalar", "landmarks", "taxinet")


def subsystems(scenario: str, cache_dir=None) -> dict:
    """Returns the scenario's filtered subsystems by name: (system, V, number of DP controls)."""
    if scenario == "scalar":
        from guardian.scenarios import scalar
        config = scalar.ScalarConfig()
        value_fn, _ = scalar.build_value_function(config, cache_dir)
        return {"scalar": (scalar.make_system(config), value_fn, config.num_controls)}
    if scenario == "landmarks":
        from guardian.scenarios import landmarks
        config = landmarks.LandmarksConfig()
        value_fns, _ = landmarks.build_value_functions(config, cache_dir)
        axes = landmarks.make_plant(config).axes
        return {f"landmarks axis {name}": (axis, value_fn, config.num_controls)
                for name, axis, value_fn in zip("xy", axes, value_fns)}
    if scenario == "taxinet":
        from guardian.scenarios import taxinet
        config = taxinet.TaxinetConfig()
        value_fn, _ = taxinet.build_value_function(config, cache_dir)
        return {"taxinet": (taxinet.make_system(config), value_fn, config.solver_controls)}
    raise ValueError(f"certify: scenario must be one of {', '.join(CERTIFIED_SCENARIOS)}, got {scenario!r}")


def certify_scenario(scenario: str, cache_dir=None, max_splits: int = 3) -> dict:
    """Returns, per subsystem, the Certificate's summary, V's solve report, grid, successor margin (the
    config's `solver_margin`) and nodes in Ω* = {V >= 0}, and whether V - c certifies at level 0 (None
    where c is 0 or no level certifies)."""
    results = {}
    for name, (system, value_fn, num_controls) in subsystems(scenario, cache_dir).items():
        certificate = certify(value_fn, system, num_controls, max_splits)
        shifted = None
        if certificate.level not in (None, 0.0):
            shifted = certify(value_fn.shifted(-certificate.level), system, num_controls, max_splits).certified
        values = np.asarray(value_fn.values)
        results[name] = {**certificate.summary(), "shifted_value_certified": shifted,
                         "solve_report": value_fn.metadata.get("solve_report"), "grid": list(value_fn.grid.shape),
                         "successor_margin": value_fn.config.get("solver_margin"),
                         "omega_star_nodes": int(np.sum(values >= 0)), "grid_nodes": int(values.size)}
    return results
