"""The paper's runway experiment ("Taxinet Safety"): a camera, a TinyTaxiNet estimator, PGD at
ε = 0.021, no filter vs. GUARDIAN, and the Monte Carlo check of Theorem 1.

Two cameras: "render" (the project's procedural runway camera with its own trained estimator,
shipped in guardian/data/taxinet/) and "gan" (the published generator of Katz et al. as the
camera, its latent z the sensor noise, with the published TinyTaxiNet; loaded from --models-dir,
never copied). The estimator outputs [p_y (m), θ (deg)]; the loop converts θ to radians at its
boundary (`HeadingInRadians`). The aircraft starts at p_y = -5 m, θ = 0, p_x = 200 m and runs
150 steps (to p_x ≈ 275 m). PGD pulls the estimate toward a target on the far side of the
runway (+p_y, +θ), so the nominal controller φ = -0.74 p̂_y - 0.44 θ̂ (degrees) steers off the
near (-p_y) edge. Theorem 1 is checked by replaying each run's controls on `num_rollouts` states
(`guardian.montecarlo`).

Value function: the discrete DP on p_y ∈ [-14, 14] m × θ ∈ [-90°, 90°]. The p_y range covers the
safe set plus more than one step (|Δp_y| <= Ts (v + d̄_y) = 0.502 m) and leaves room for state
sets that extend past the runway; the θ range is where truncation costs nothing: from |θ| >= 90°
the aircraft moves at least ℓ / tan 12° = 23.5 m sideways before its heading can point away,
more than the 20 m runway, so every state there is unsafe anyway (successors off the grid count
as unsafe).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from guardian import cache, nn
from guardian.filters import GuardianFilter, PassThrough
from guardian.reach import Grid, SolverConfig, solve_discrete, with_certificate
from guardian.reach.assumptions import assumption_maps
from guardian.reach.certify import certificate_record
from guardian.scenarios.common import (add_bound_arguments, bound_options, refine_budget, value_function_record,
                                      write_run_files)
from guardian.scenarios.taxinet_config import TaxinetConfig
from guardian.scenarios.taxinet_report import plot, state_sets_along, trajectory_metrics
from guardian.error_model import BandedBounder, ErrorBands
from guardian.guarantee import Premise, loop_premises, statement, value_certified
from guardian.scenarios import taxinet_errors
from guardian.scenarios.taxinet_camera import (DEGREES_TO_RADIANS, HeadingInRadians, camera_model_bounder,
                                               error_draw_function, make_camera)
from guardian.scenarios.taxinet_control import ATTACKS, attack_reach, make_attack, make_nominal
from guardian.sim import ClosedLoop
from guardian.systems.taxi import plant_disturbance_box, plant_step, taxi_system
from guardian.verify import CrownBounder

def make_system(config: TaxinetConfig):
    """Returns the filter's (p_y, θ) system with the config's safe set."""
    return taxi_system(heading_limit_deg=config.heading_limit)


def build_value_function(config: TaxinetConfig, cache_dir=None):
    """Returns (V, was_cached) on the (p_y, θ) grid of the config (discrete-time DP), the solve
    report and the invariance certificate in V.metadata."""
    grid = Grid((-config.grid_cross_track, -math.pi / 2), (config.grid_cross_track, math.pi / 2),
                (config.grid_cross_track_nodes, config.grid_heading_nodes))
    solver = SolverConfig(num_controls=config.solver_controls, tolerance=config.solver_tolerance,
                          max_iterations=config.solver_max_iterations,
                          successor_margin=(config.solver_margin[0], math.radians(config.solver_margin[1])))
    system = make_system(config)
    build = lambda: with_certificate(solve_discrete(system, grid, solver)[0], system, solver.num_controls)
    return cache.cached_value_function("taxi", config.value_function_config(), build, cache_dir)


def make_loop(config: TaxinetConfig, safety_filter, observe, bounder, refined_bounder=None) -> ClosedLoop:
    """Returns the closed loop of the runway scenario around `safety_filter` (with the refinement policy
    given `refined_bounder`)."""
    system = make_system(config)
    plant_disturbance = plant_disturbance_box()
    disturbance = lambda key: plant_disturbance.sample(key, 1)[0]
    return ClosedLoop(
        observe=observe,
        attack=make_attack(config, bounder.bounder.network),
        bounder=bounder,
        nominal=make_nominal(config),
        filter=safety_filter,
        dynamics=lambda x, u, d: plant_step(system, x, u, d),
        disturbance=disturbance,
        eps=config.eps,
        sampling_time=system.sampling_time,
        predict=system.enclose if config.recursive_state_set else None,
        refined_bounder=refined_bounder,
        smoothing=config.smoothing,
        predict_estimate=lambda x_hat, u: system.step(x_hat, u, 0.5 * (system.disturbance.lower + system.disturbance.upper)),
    )


def initial_state(config: TaxinetConfig) -> jax.Array:
    """Returns x₀ = [p_x (m), p_y (m), θ (rad)]."""
    p_x, p_y, heading = config.initial_state
    return jnp.array([p_x, p_y, math.radians(heading)], dtype=jnp.float32)


def error_model(config: TaxinetConfig, estimator: nn.Network, calibration: dict, value_fn=None) -> tuple:
    """Returns (ErrorBands, source) of the config's error model (guardian.scenarios.taxinet_errors);
    V is built when the model is calibrated on Ω* and `value_fn` is not given."""
    drawn = config.error_model != "held-out" and config.estimator_error is None
    if value_fn is None and drawn and config.error_region == "safe-set":
        value_fn = build_value_function(config)[0]
    return taxinet_errors.error_bands(config, calibration, error_draw_function(config, estimator), value_fn)


def bounder_of(config: TaxinetConfig, estimator: nn.Network, bands: ErrorBands) -> HeadingInRadians:
    """Returns the `bound_method` bounder of X̄: the verified box of the estimate and the error model `bands`."""
    zero_error = jnp.zeros(estimator.output_size, jnp.float32)
    return HeadingInRadians(BandedBounder(CrownBounder(estimator, zero_error, config.bound_method), bands))


def error_cells_of(bounder) -> tuple:
    """Returns ((observation, filter state [p_y m, θ rad]) ↦ (the error model's cell of the state, whether the
    clean estimate is within its e), δ_c per cell) of a bounder with an error model; (None, ()) otherwise."""
    banded = getattr(bounder, "bounder", None)
    if not isinstance(banded, BandedBounder):
        return None, ()
    to_degrees = jnp.asarray(1.0 / DEGREES_TO_RADIANS, jnp.float32)
    return (lambda observation, state: banded.error_cell(observation, state * to_degrees),
            tuple(float(d) for d in banded.bands.miss_probabilities))


def make_bounder(config: TaxinetConfig, estimator: nn.Network, calibration: dict, value_fn=None) -> HeadingInRadians:
    """Returns the state bounder of the config's error model (`state_bounder` without its record)."""
    return state_bounder(config, estimator, calibration, value_fn)[0]


def state_bounder(config: TaxinetConfig, estimator: nn.Network, calibration: dict, value_fn=None,
                  cache_dir=None) -> tuple:
    """Returns (bounder, estimator_error record, δ per step): the camera model's (its table in the artefact cache
    `cache_dir`), or `bounder_of` the error model."""
    if config.error_model == "camera-model":
        bounder, record = camera_model_bounder(config, estimator, cache_dir)
        return bounder, record, 0.0
    bands, source = error_model(config, estimator, calibration, value_fn)
    record = {"source": source, "sound": source != "set by hand", "model": config.error_model,
              "region": config.error_region, "error_m_deg": bands.errors.max(0).tolist(), "bands": bands.as_dict(),
              "estimator_calibration": calibration}
    return bounder_of(config, estimator, bands), record, bands.miss_probability


def make_refined_bounder(config: TaxinetConfig, bounder: "HeadingInRadians") -> "HeadingInRadians | None":
    """Returns the `refine_method` bounder of the steps that would intervene, or None without refinement."""
    if config.refine_method is None:
        return None
    return HeadingInRadians(bounder.bounder.with_method(config.refine_method, **refine_budget(config)))


def make_filters(config: TaxinetConfig, value_fn, assumptions=None) -> dict:
    """Returns the filters of the scenario by name: none, guardian (checking Assumption 2 at its
    interventions given the AssumptionMaps of V)."""
    system = make_system(config)
    return {
        "none": PassThrough(system.control_lower, system.control_upper),
        "guardian": GuardianFilter(system, value_fn, config.filter_controls, config.filter_refine, assumptions),
    }


def run(config: TaxinetConfig, out: Path, cache_dir=None) -> dict:
    """Runs no filter and GUARDIAN under PGD, replays both on the Monte Carlo rollouts, and
    writes metrics.json, config.json and trajectories.png."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    value_fn, cached = build_value_function(config, cache_dir)
    value_time = time.perf_counter() - start
    observe, estimator, calibration = make_camera(config)
    bounder, error_record, miss_probability = state_bounder(config, estimator, calibration, value_fn, cache_dir)
    refined_bounder = make_refined_bounder(config, bounder)
    assumptions = assumption_maps(make_system(config), value_fn)
    filters = make_filters(config, value_fn, assumptions)
    runs, per_filter = {}, {}
    keys = jax.random.split(jax.random.PRNGKey(config.seed), 2 * len(filters))
    for k, (name, safety_filter) in enumerate(filters.items()):
        loop = make_loop(config, safety_filter, observe, bounder, refined_bounder)
        rollout = jax.jit(loop.rollout, static_argnums=2)
        trajectory = jax.block_until_ready(rollout(initial_state(config), keys[2 * k], config.num_steps))
        state_sets = trajectory.state_sets if safety_filter.uses_state_set else \
            state_sets_along(bounder, trajectory, config.eps)
        per_filter[name], monte_carlo = trajectory_metrics(config, loop, trajectory, state_sets, keys[2 * k + 1],
                                                           value_fn)
        runs[name] = {"trajectory": trajectory, "state_sets": state_sets, "monte_carlo": monte_carlo}
    per_filter["guardian"]["certificate"] = certificate_record(value_fn)  # of the V GUARDIAN runs on
    metrics = {
        "scenario": "taxinet",
        "camera": config.camera,
        "eps": config.eps,
        "estimator_error": error_record,
        "guarantee": run_guarantee(config, per_filter["guardian"], value_fn, error_record, miss_probability),
        "filters": per_filter,
        "attack_reach": attack_reach(config, observe, estimator) if config.report_attack_reach else None,
        "value_function": {"cached": cached, "hash": value_fn.hash, "seconds": value_time,
                           "grid": value_fn.grid.as_dict(), "assumption_1": assumptions.summary(),
                           **value_function_record("taxinet", value_fn)},
        "summary": {name: {k: m[k] for k in ("left_runway", "min_margin_m", "interventions")}
                    | {"monte_carlo_departures": m["monte_carlo"]["departures"],
                       "step_time_median_ms": m["step_time_ms"]["control_step"]["median_ms"]}
                    for name, m in per_filter.items()},
    }
    plot(config, runs, out / "trajectories.png")
    write_run_files(out, dataclasses.asdict(config), metrics)
    return metrics


def run_guarantee(config: TaxinetConfig, guardian_metrics: dict, value_fn, error_record: dict,
                  miss_probability: float) -> dict:
    """Returns the guarantee of GUARDIAN's run: the loop's premises and the error model's (the camera model's
    are assumed; a calibrated model's δ is for states drawn as in its calibration), and a probability only
    where none failed."""
    initial_value = float(value_fn.interpolate(initial_state(config)[1:]))
    premises = loop_premises(guardian_metrics, initial_value, value_certified(value_fn))
    if config.error_model == "camera-model":
        premises += [Premise(text, None) for text in error_record["premises"]]
    elif config.error_model == "cells":
        (y_low, *_, y_high), (h_low, *_, h_high) = config.error_cells
        premises.append(Premise("x_t within the error model's cells", None,
                                f"p_y in [{y_low:g}, {y_high:g}] m, θ in [{h_low:g}, {h_high:g}]°: X̄ holds no other state"))
        premises.append(Premise("states drawn as in each cell's calibration", None,
                                "uniform within the cell; any distribution over the cells"))
    else:
        premises.append(Premise("states drawn as in the error model's calibration", None,
                                f"region {config.error_region}"))
    return statement(premises, miss_probability, config.num_steps)


SWEEP_STARTS = ((-8.0, 0.0), (0.0, 0.0), (5.0, 0.0), (8.0, 0.0), (-5.0, -10.0), (-5.0, 10.0))  # (p_y m, θ deg)


def unfiltered_departures(config: TaxinetConfig, starts=SWEEP_STARTS) -> list[bool]:
    """Returns, per start (p_y m, θ deg) at the config's p_x, whether the unfiltered aircraft leaves the runway."""
    observe, estimator, calibration = make_camera(config)
    system = make_system(config)
    unfiltered = PassThrough(system.control_lower, system.control_upper)
    loop = make_loop(config, unfiltered, observe, make_bounder(config, estimator, calibration))
    x0s = jnp.asarray([[config.initial_state[0], p_y, math.radians(h)] for p_y, h in starts], jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(config.seed + 1), len(starts))
    states = jax.jit(loop.batch_rollout, static_argnums=2)(x0s, keys, config.num_steps).states
    return [bool(left) for left in np.any(np.abs(np.asarray(states[..., 1])) > system.half_width, axis=1)]


def sweep_point(config: TaxinetConfig, out: Path) -> dict:
    """Returns one row of `guardian sweep taxinet`: the run from the paper's start, and the unfiltered
    aircraft from the `SWEEP_STARTS` too."""
    metrics = run(dataclasses.replace(config, report_attack_reach=False), out)
    none, guardian = metrics["filters"]["none"], metrics["filters"]["guardian"]
    others = unfiltered_departures(config)
    return {"unfiltered_leaves": none["left_runway"],
            "unfiltered_leaves_other_starts": sum(others), "other_starts": len(others),
            "unfiltered_mc_departures": none["monte_carlo"]["departures"],
            "guardian_leaves": guardian["left_runway"], "guardian_min_margin_m": guardian["min_margin_m"],
            "interventions": guardian["interventions"], "assumption_2_held": guardian["assumption_2"]["held"],
            "mc_departures": guardian["monte_carlo"]["departures"],
            "mc_rollouts": guardian["monte_carlo"]["num_rollouts"],
            "state_set_width_m": guardian["state_set_width"]["cross_track_m"]["median"],
            "state_set_width_deg": guardian["state_set_width"]["heading_deg"]["median"],
            "x_outside_state_set_steps": guardian["true_state_outside_state_set_steps"]}


# The authors' published loop (as their code runs it): their attack, nominal clip and estimate
# smoothing, and a hand-set error of 1.5 m / 12° added to the CROWN box. Not sound: the error is not
# calibrated (δ = 1).
AUTHORS_PROFILE = {"attack": "rudder-target", "attack_clip_observation": False, "nominal_rudder_limit": 7.0,
                   "smoothing": 0.5, "estimator_error": (1.5, 12.0)}
PROFILES = {"default": {}, "authors": AUTHORS_PROFILE}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds the scenario's command-line options (each defaults to the config's value)."""
    parser.add_argument("--profile", choices=sorted(PROFILES), default=None,
                        help="settings preset: 'authors' is the published loop with its hand-set error (not sound)")
    parser.add_argument("--camera", choices=["render", "gan"], default=None)
    parser.add_argument("--models-dir", default=None, help="folder of the published NNet files (gan)")
    parser.add_argument("--estimator", default=None, help="render camera: estimator file in guardian/data/taxinet/")
    parser.add_argument("--eps", type=float, default=None, help="attack budget ε")
    parser.add_argument("--attack", choices=list(ATTACKS), default=None, help="PGD's goal (taxinet_control)")
    parser.add_argument("--initial-cross-track", type=float, default=None, help="p_y(0) in m")
    parser.add_argument("--initial-heading", type=float, default=None, help="θ(0) in degrees")
    parser.add_argument("--error-model", choices=list(taxinet_errors.ERROR_MODELS), default=None,
                        help="X̄'s error bound: the estimator's held-out maximum, or a drawn one at --miss-probability, or (gan) the camera model's cell table")
    parser.add_argument("--error-region", choices=list(taxinet_errors.ERROR_REGIONS), default=None)
    parser.add_argument("--miss-probability", type=float, default=None, help="δ per observation of a drawn model")
    parser.add_argument("--rollouts", type=int, default=None, help="Monte Carlo rollouts")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--recursive-state-set", action=argparse.BooleanOptionalAction, default=None,
                        help="intersect X̄ with the prediction of the last one (default: the config's)")
    add_bound_arguments(parser, TaxinetConfig)


def config_from_args(args: argparse.Namespace, base: TaxinetConfig = TaxinetConfig()) -> TaxinetConfig:
    """Returns the config with the command-line options applied (the profile first, then each option given)."""
    base = dataclasses.replace(base, **PROFILES[args.profile or "default"])
    p_x, p_y, heading = base.initial_state
    given = {"camera": args.camera, "models_dir": args.models_dir, "estimator": args.estimator, "eps": args.eps,
             "attack": args.attack, "error_model": args.error_model, "error_region": args.error_region,
             "miss_probability": args.miss_probability, "num_rollouts": args.rollouts, "seed": args.seed,
             "recursive_state_set": args.recursive_state_set}
    initial = (p_x, p_y if args.initial_cross_track is None else args.initial_cross_track,
               heading if args.initial_heading is None else args.initial_heading)
    return dataclasses.replace(base, initial_state=initial, **{k: v for k, v in given.items() if v is not None},
                               **bound_options(args, base))
