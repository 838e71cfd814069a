"""The audited scenarios (`FAMILIES`), and `AuditSpec`: a family's problem named by plain values,
so that a worker process (a Ray task) rebuilds the same problem that the driver would."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax.numpy as jnp

from guardian import draws
from guardian.audit.planted import plant_bug
from guardian.audit.problem import AuditProblem
from guardian.reach.assumptions import assumption_maps


def scalar_problem(config=None, cache_dir=None, filter_name: str = "guardian", planted_bug: str | None = None) -> AuditProblem:
    """Returns the scalar scenario's loop around `filter_name` (guardian, hj or none), with
    `planted_bug` (one of PLANTED_BUGS) planted in it where given."""
    from guardian.scenarios import scalar

    config = scalar.ScalarConfig() if config is None else config
    value_fn, _ = scalar.build_value_function(config, cache_dir)
    system = scalar.make_system(config)
    assumptions = assumption_maps(system, value_fn)
    safety_filter = scalar.make_filters(config, value_fn, assumptions)[filter_name]
    loop = scalar.make_loop(config, safety_filter if planted_bug is None else plant_bug(safety_filter, planted_bug))
    return AuditProblem(loop, system, value_fn, assumptions, system.disturbance,
                        filter_state=lambda x: x, lift=lambda key, states: states, time_span=config.duration)


def taxinet_problem(config=None, cache_dir=None, filter_name: str = "guardian", planted_bug: str | None = None) -> AuditProblem:
    """Returns the runway scenario's loop (3-D plant, (p_y, θ) filter, CROWN X̄ on camera pixels in
    [0, 1], with the config's refinement policy), with `planted_bug` planted in the filter where given;
    initial down-track positions are drawn from [0, 1000] m."""
    from guardian.scenarios import taxinet, taxinet_camera
    from guardian.systems.taxi import plant_disturbance_box

    config = taxinet.TaxinetConfig() if config is None else config
    value_fn, _ = taxinet.build_value_function(config, cache_dir)
    observe, estimator, calibration = taxinet.make_camera(config)
    bounder = taxinet.make_bounder(config, estimator, calibration)
    system = taxinet.make_system(config)
    assumptions = assumption_maps(system, value_fn)
    safety_filter = taxinet.make_filters(config, value_fn, assumptions)[filter_name]
    if planted_bug is not None:
        safety_filter = plant_bug(safety_filter, planted_bug)
    loop = taxinet.make_loop(config, safety_filter, observe, bounder, taxinet.make_refined_bounder(config, bounder))
    error_cell, cell_miss_probabilities = taxinet.error_cells_of(bounder)

    def lift(key, states):
        down_track = draws.uniform(key, (states.shape[0], 1), 0.0, 1000.0)
        return jnp.concatenate([down_track, states], axis=1)

    return AuditProblem(loop, system, value_fn, assumptions, plant_disturbance_box(),
                        filter_state=lambda x: x[1:], lift=lift, observation_lower=0.0, observation_upper=1.0,
                        initial_region=taxinet_camera.calibrated_region(config), error_cell=error_cell,
                        cell_miss_probabilities=cell_miss_probabilities)


def landmarks_problem(**kwargs) -> AuditProblem:
    """Returns the landmark scenario's AuditProblem (`guardian.scenarios.landmarks_audit`, which imports this module)."""
    from guardian.scenarios.landmarks_audit import landmarks_problem as build

    return build(**kwargs)


# horizon (taxinet: its num_steps), batch size
FAMILIES = {"scalar": (scalar_problem, 100, 2000), "taxinet": (taxinet_problem, 150, 500),
            "landmarks": (landmarks_problem, 100, 100)}


@dataclass(frozen=True)
class AuditSpec:
    """A family's audit problem as plain, picklable values: `family` (a key of FAMILIES), its
    scenario `config` (None: the default; a frozen dataclass), the filter, the planted bug and the
    artefact cache directory (a path string, None: the default)."""

    family: str
    config: object = None
    filter_name: str = "guardian"
    planted_bug: str | None = None
    cache_dir: str | None = None

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise ValueError(f"audit: scenario must be one of {sorted(FAMILIES)}, got {self.family!r}")


def build_problem(spec: AuditSpec) -> AuditProblem:
    """Returns the AuditProblem of `spec`, built once per process (and per family builder)."""
    return _build(FAMILIES[spec.family][0], spec)


@functools.lru_cache(maxsize=8)
def _build(builder, spec: AuditSpec) -> AuditProblem:
    return builder(config=spec.config, cache_dir=spec.cache_dir, filter_name=spec.filter_name,
                   planted_bug=spec.planted_bug)
