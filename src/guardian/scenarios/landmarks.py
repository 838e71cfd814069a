"""The paper's state-dependent vulnerability example: range-based localization under PGD attack.

The planar double integrator (guardian.systems.double_integrator) is localized by ranges to the
landmarks of a layout (guardian.range_sensor: "square", "triangle", or custom "x1,y1;x2,y2;...");
a trained MLP maps the last three measurements (3L ranges) to the state. The default is the paper's
experiment as the authors' published code runs it (guardian.scenarios.landmarks_path): from rest at
the centre along a straight segment and a fillet onto a circle of radius 4.9 m (0.1 m from every
edge) at 1 m/s, tracked by feed-forward + PD on the estimate clipped to ±1 m/s² per axis; a
targeted PGD attack (‖Δy‖∞ <= ε on all 3L inputs, every step) pulls the estimate toward
[c_x, c_y, v̂_x, v̂_y] — the centre, the velocity kept at the clean observation's estimate — so the
true state drifts outward. `path = "circle"` is this project's earlier experiment (circle
controller; `circle_config` sets its radius 3.5 m and 25 s). The standard HJ filter acts on x̂;
GUARDIAN on X̄ = CROWN bounds over the ε-box, inflated by the calibrated estimator error. Each axis
(p_i, v_i; u_i) has its own value function and scalar filter, fed by the projection of X̄
(`value_function = "axes"`); `"joint"` uses one 4-D V and the 2-input filter on the whole X̄ instead
(guardian.scenarios.landmarks_joint, on a coarser grid).

Initial states: the path's start (at rest at the centre; on the circle, evenly spaced and moving
along it) plus a Gaussian position offset (std `initial_offset`), each trajectory's offset redrawn
until its state lies in Ω* of both axes (at most MAX_REDRAWS times; any still outside are reported
and not counted as departures). The trajectories differ only by these offsets: the sensor is
noise-free and D (±1e-5) is negligible.

Measurement history: the loop's plant state is augmented, z = [x (4), y_{t−1} (L), y_{t−2} (L)],
so `observe(z)` returns the history and `dynamics` shifts it; the measurements are noise-free
ranges (the paper's runtime sensor), so the stored history is exactly what arrived before the
attack. The attack re-perturbs the whole history each step (ε applies to every entry), a superset
of perturbing each measurement once on arrival.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from guardian import cache, draws
from guardian.bounds import PointBounder
from guardian.filters import GuardianFilter, HJFilter, SafetyFilter
from guardian.guarantee import loop_premises, statement, value_certified
from guardian.nn.calibrate import CONFIDENCE
from guardian.range_sensor import landmarks, layout_spec, ranges
from guardian.reach import Grid, SolverConfig, solve_discrete, with_certificate
from guardian.reach.assumptions import assumption_maps
from guardian.reach.certify import certificate_record
from guardian.scenarios.common import add_bound_arguments, bound_options, refine_budget, write_run_files
from guardian.scenarios.landmarks_parts import AxisFilters, make_attack
from guardian.scenarios.landmarks_config import (ESTIMATORS, FILTER_NAMES, LAYOUT_NAMES, MAX_REDRAWS, PATH_NAMES,
                                                 PLANT_DIM, LandmarksConfig, circle_config, quick)
from guardian.scenarios.landmarks_analysis import panel_metrics, plot, vulnerability_maps
from guardian.scenarios.landmarks_domain import (MODES as CALIBRATION_DOMAIN_MODES, cache_key, constrained,
                                                 constraint_box, domain_premise, domain_record, estimators_domain)
from guardian.scenarios.landmarks_joint import (VALUE_FUNCTION_KINDS, build_joint_value_function, joint_filter,
                                                parse_joint_grid, value_dims, value_function_entry)
from guardian.scenarios.landmarks_path import PaperPath, circle_controller, path_starts, tracking_controller
from guardian.scenarios.landmarks_train import calibration, load_or_train
from guardian.sim import ClosedLoop
from guardian.systems.double_integrator import AXIS_DIMS, DoubleIntegrator, double_integrator
from guardian.systems.base import LinearSystem
from guardian.verify import CrownBounder

log = logging.getLogger(__name__)

# ----- plant, sensor history and value functions ------------------------------------------------
def make_plant(config: LandmarksConfig) -> DoubleIntegrator:
    """Returns the 4-D double integrator of the config."""
    return double_integrator(config.sampling_time, config.control_bound, config.disturbance_bound,
                             config.safe_lower, config.safe_upper)


def value_systems(config: LandmarksConfig, cache_dir=None) -> tuple[LinearSystem, ...]:
    """Returns the systems the config's value functions belong to: the two axes, or the joint plant, with
    the safe set intersected with the calibration domain under "constrain" (`landmarks_domain.constraint_box`)."""
    plant = make_plant(config)
    box = constraint_box(config, cache_dir)
    if config.value_function == "joint":
        return (constrained(plant.joint_system(), box, range(PLANT_DIM)),)
    return tuple(constrained(axis, box, dims) for axis, dims in zip(plant.axes, AXIS_DIMS))


def build_value_functions(config: LandmarksConfig, cache_dir=None) -> tuple[list, list[bool]]:
    """Returns ([V_x, V_y], [was_cached, ...]): each axis's discrete-time value function, the solve
    report and the invariance certificate in its metadata; for `value_function = "joint"`,
    ([V], [was_cached]) with the joint 4-D V (`landmarks_joint.build_joint_value_function`). Under
    `calibration_domain = "constrain"` each V's safe set is the square ∩ the estimators' calibration
    domain (`value_systems`; the box is part of the cache key)."""
    plant = make_plant(config)
    box = constraint_box(config, cache_dir)
    if config.value_function == "joint":
        value_fn, was_cached = build_joint_value_function(config, plant, cache_dir, box)
        return [value_fn], [was_cached]
    if config.value_function != "axes":
        raise ValueError(f"landmarks: value_function must be one of {VALUE_FUNCTION_KINDS}, got {config.value_function!r}")
    grid = Grid((config.position_grid_lower, -config.velocity_grid_bound),
                (config.position_grid_upper, config.velocity_grid_bound), config.grid_nodes)
    solver = SolverConfig(num_controls=config.num_controls, tolerance=config.solver_tolerance,
                          successor_margin=tuple(config.solver_margin))
    value_fns, cached = [], []
    for axis in value_systems(config, cache_dir):
        build = lambda axis=axis: with_certificate(solve_discrete(axis, grid, solver)[0], axis, solver.num_controls)
        value_fn, was_cached = cache.cached_value_function(
            "double_integrator_axis", cache_key(config.value_function_config(), box), build, cache_dir)
        value_fns.append(value_fn)
        cached.append(was_cached)
    return value_fns, cached


def axis_values(value_fns, x: jax.Array) -> jax.Array:
    """Returns (V_x, V_y) (2,) of a plant state x (4,): each axis's value at its (p_i, v_i); (V,) (1,)
    for a joint V."""
    return jnp.stack([v.interpolate(x[np.asarray(dims)]) for v, dims in zip(value_fns, value_dims(value_fns))])


def loop_state(x0: jax.Array, landmark_positions, sampling_time: float) -> jax.Array:
    """Returns z₀ = [x₀, y₋₁, y₋₂] (4 + 2L,): the history of x₀'s constant-velocity past."""
    past = [ranges(x0[:2] - k * sampling_time * x0[2:], landmark_positions) for k in (1, 2)]
    return jnp.concatenate([x0, *past])


def observe_history(landmark_positions):
    """Returns z ↦ [y_t, y_{t−1}, y_{t−2}] (3L,), y_t the noise-free ranges of z's position."""
    return lambda z, key=None: jnp.concatenate([ranges(z[:2], landmark_positions), z[PLANT_DIM:]])


def history_dynamics(plant: DoubleIntegrator, landmark_positions):
    """Returns (z, u, d) ↦ z⁺: the plant steps, y_t enters the history and y_{t−2} leaves."""
    num = len(landmark_positions)

    def dynamics(z, u, d):
        y_t = ranges(z[:2], landmark_positions)
        return jnp.concatenate([plant.step(z[:PLANT_DIM], u, d), y_t, z[PLANT_DIM:PLANT_DIM + num]])
    return dynamics


# ----- controller, filter, attack --------------------------------------------------------------
def paper_path(config: LandmarksConfig) -> PaperPath:
    """Returns the paper's path of the config (straight segment, fillet, circle)."""
    return PaperPath(tuple(config.circle_centre), config.circle_radius, config.fillet_radius, config.speed,
                     config.path_acceleration)


def nominal_controller(config: LandmarksConfig):
    """Returns the nominal controller (x̂, t) ↦ u (2,) of the config's path."""
    if config.path == "paper":
        return tracking_controller(paper_path(config), config.tracking_position_gain, config.tracking_velocity_gain,
                                   config.tracking_acceleration_bound)
    if config.path == "circle":
        return circle_controller(config.circle_centre, config.circle_radius, config.speed, config.radial_gain,
                                 config.velocity_gain, config.control_bound)
    raise ValueError(f"landmarks: path must be one of {PATH_NAMES}, got {config.path!r}")


def make_filter(config: LandmarksConfig, name: str, value_fns, assumptions=None) -> SafetyFilter:
    """Returns the composite filter `name` ("hj" or "guardian") over the two axes; given each
    axis's AssumptionMaps, GUARDIAN checks Assumption 2 at its interventions. With one joint V
    (`value_function = "joint"`): the 2-input filter on the 4-D X̄ (`landmarks_joint.joint_filter`)."""
    cls = {"hj": HJFilter, "guardian": GuardianFilter}[name]
    plant = make_plant(config)
    if config.value_function == "joint":
        return joint_filter(config, plant, name, value_fns[0], None if assumptions is None else assumptions[0])
    maps = assumptions if assumptions is not None and name == "guardian" else (None,) * len(plant.axes)
    return AxisFilters(tuple(cls(axis, value_fn, num_controls=config.num_controls, assumptions=m)
                             for axis, value_fn, m in zip(plant.axes, value_fns, maps)))


def make_bounder(config: LandmarksConfig, net, metadata: dict) -> CrownBounder:
    """Returns the `bound_method` bounder of the estimator `net`, inflated by its calibrated error."""
    return CrownBounder(net, np.asarray(metadata["calibration"]["error"], dtype=np.float32), config.bound_method)


def make_refined_bounder(config: LandmarksConfig, bounder: CrownBounder) -> CrownBounder | None:
    """Returns the `refine_method` bounder of the steps that would intervene, or None without refinement."""
    if config.refine_method is None:
        return None
    return bounder.with_method(config.refine_method, **refine_budget(config))


def make_loop(config: LandmarksConfig, layout: str, safety_filter: SafetyFilter, bounder: CrownBounder) -> ClosedLoop:
    """Returns the closed loop on the history-augmented plant state for one layout and filter (GUARDIAN
    with the config's refinement policy)."""
    plant = make_plant(config)
    landmark_positions = jnp.asarray(landmarks(layout))
    estimator = bounder.estimate
    return ClosedLoop(
        observe=observe_history(landmark_positions),
        attack=make_attack(config, estimator),
        bounder=bounder if safety_filter.uses_state_set else PointBounder(estimator),
        nominal=nominal_controller(config),
        filter=safety_filter,
        dynamics=history_dynamics(plant, landmark_positions),
        disturbance=plant.sample_disturbance,
        eps=config.eps,
        sampling_time=config.sampling_time,
        refined_bounder=make_refined_bounder(config, bounder) if safety_filter.uses_state_set else None,
    )


# ----- initial states ----------------------------------------------------------------------------
def draw_initial_states(config: LandmarksConfig, value_fns) -> tuple[np.ndarray, np.ndarray, dict]:
    """Returns (x₀ (B, 4), x₀ ∈ Ω* (B,), how they were drawn): the path's starts offset by
    N(0, initial_offset²) in position, trajectory k's offset redrawn (key fold_in(seed, draw)) until
    V >= 0 at x₀ (V_x and V_y, or the joint V), at most MAX_REDRAWS times."""
    starts = path_starts(config)
    in_omega = jax.jit(jax.vmap(lambda x: jnp.all(axis_values(value_fns, x) >= 0)))
    x0 = starts.copy()
    accepted = np.zeros(len(starts), bool)
    tries = np.zeros(len(starts), int)
    for draw in range(MAX_REDRAWS + 1):
        offsets = config.initial_offset * np.asarray(
            draws.normal(jax.random.fold_in(jax.random.PRNGKey(config.seed), draw), (len(starts), 2)))
        pending = ~accepted
        x0[pending, :2] = starts[pending, :2] + offsets[pending]
        tries[pending] += 1
        accepted |= np.asarray(in_omega(jnp.asarray(x0, jnp.float32)))
        if accepted.all():
            break
    start = "at rest at the path's start (the centre)" if config.path == "paper" else "on the circle, moving along it"
    return x0.astype(np.float32), accepted, {
        "start": start, "position_offset_std_m": config.initial_offset,
        "redrawn_until": "V_x >= 0 and V_y >= 0 (Ω* of both axes)" if len(value_fns) == 2 else "V >= 0 (the joint Ω*)",
        "max_redraws_per_trajectory": MAX_REDRAWS,
        "redraws": int(np.sum(tries - 1)), "outside_omega_star": int(np.sum(~accepted)),
        "offset_norm_max_m": float(np.max(np.linalg.norm(x0[:, :2] - starts[:, :2], axis=1)))}


def initial_states(config: LandmarksConfig, layout: str, value_fns=None) -> jax.Array:
    """Returns the loop states z₀ (B, 4 + 2L) of `draw_initial_states` (V from the cache where not given)."""
    value_fns = build_value_functions(config)[0] if value_fns is None else value_fns
    x0, _, _ = draw_initial_states(config, value_fns)
    landmark_positions = jnp.asarray(landmarks(layout))
    return jax.vmap(lambda x: loop_state(x, landmark_positions, config.sampling_time))(jnp.asarray(x0))


# ----- run ---------------------------------------------------------------------------------------
def run(config: LandmarksConfig, out: Path, cache_dir=None) -> dict:
    """Runs the chosen filters on the chosen layouts; writes vulnerability.png, metrics.json, config.json
    (with the calibration domain's coverage of Ω* and, per layout, GUARDIAN's guarantee)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    value_fns, cached = build_value_functions(config, cache_dir)
    lattice = {"num_controls": config.joint_num_controls} if config.value_function == "joint" else {}
    assumptions = tuple(assumption_maps(system, v, **lattice)
                        for system, v in zip(value_systems(config, cache_dir), value_fns))
    x0, started_inside, initial_record = draw_initial_states(config, value_fns)
    if not started_inside.all():
        log.warning("%d of %d initial states are outside Ω* after %d redraws: not counted as departures",
                    int(np.sum(~started_inside)), len(x0), MAX_REDRAWS)
    panels, layout_metrics, trajectories, maps, guarantees = {}, {}, {}, {}, {}
    for layout in config.layouts:
        net, metadata, source = load_or_train(config.training_config(layout), cache_dir)
        bounder = make_bounder(config, net, metadata)
        maps[layout] = vulnerability_maps(config, layout, bounder)
        layout_metrics[layout] = {
            "landmarks": landmarks(layout).tolist(),
            "estimator": {"source": source, "hidden": list(config.estimator_hidden),
                          "training_noise_m": config.estimator_training_noise, "calibration": metadata["calibration"],
                          "test": metadata["test"], "train": metadata["train"]},
            **{k: v for k, v in maps[layout].items() if k not in ("kappa", "volume")},
        }
        landmark_positions = jnp.asarray(landmarks(layout))
        z0s = jax.vmap(lambda x: loop_state(x, landmark_positions, config.sampling_time))(jnp.asarray(x0))
        keys = jax.random.split(jax.random.PRNGKey(config.seed + 1), config.num_trajectories)
        for filter_name in config.filters:
            loop = make_loop(config, layout, make_filter(config, filter_name, value_fns, assumptions), bounder)
            rollout = jax.jit(loop.batch_rollout, static_argnums=2)
            trajectories[(layout, filter_name)] = rollout(z0s, keys, config.num_steps)
            panels[f"{layout}/{filter_name}"] = panel_metrics(config, make_plant(config), loop,
                                                              trajectories[(layout, filter_name)], started_inside)
            panels[f"{layout}/{filter_name}"]["certificate"] = [certificate_record(v) for v in value_fns]  # its V's
            if filter_name == "guardian":
                guarantees[layout] = run_guarantee(config, panels[f"{layout}/guardian"], value_fns, x0,
                                                   trajectories[(layout, "guardian")], metadata)
            log.info("%s/%s: %s", layout, filter_name, panels[f"{layout}/{filter_name}"])
    plot(config, trajectories, maps, out / "vulnerability.png")
    summary = {name: {k: p[k] for k in ("trajectories_leaving_square", "trajectories_starting_outside_omega_star",
                                        "min_margin", "position_error_max", "interventions", "step_time_ms")}
               for name, p in panels.items()}
    summary.update({f"{name}/attack_shift_toward_centre_max_m": p["attack_shift"]["toward_centre_max_m"]
                    for name, p in panels.items()})
    summary.update({f"{layout}/correlation_log_kappa_log_volume": m["correlation_log_kappa_log_volume"]
                    for layout, m in layout_metrics.items()})
    metrics = {
        "scenario": "landmarks",
        "eps": config.eps,
        "path": config.path,
        "initial_states": initial_record,
        "panels": panels,
        "layouts": layout_metrics,
        "value_function": value_function_entry(config, value_fns, cached, assumptions, build_value_functions(
            dataclasses.replace(config, value_function="axes"), cache_dir)[0] if len(value_fns) == 1 else value_fns),
        "calibration_domain": domain_record(config, value_fns, estimators_domain(config, cache_dir),
                                            constraint_box(config, cache_dir)),
        "guarantee": guarantees,
        "summary": summary,
    }
    write_run_files(out, dataclasses.asdict(config), metrics)
    return metrics


def run_guarantee(config: LandmarksConfig, panel: dict, value_fns, x0, trajectories, metadata: dict) -> dict:
    """Returns the guarantee of one layout's GUARDIAN run (per trajectory of `num_steps` steps): the
    loop's premises (`guarantee.loop_premises`, x₀ ∈ Ω* as the smallest V(x₀), V certified on every
    axis), the premise that every visited state lay in the estimator's calibration domain, and a
    probability only where none failed."""
    initial_value = float(np.min(jax.vmap(lambda x: axis_values(value_fns, x))(jnp.asarray(x0))))
    certificates = [value_certified(v) for v in value_fns]
    certified = None if None in certificates else all(certificates)
    premises = loop_premises(panel, initial_value, certified)
    error = calibration(metadata)
    premises.append(domain_premise(np.asarray(trajectories.states[:, :, :PLANT_DIM]), error.domain))
    return statement(premises, error.miss_probability, config.num_steps, error.miss_probability_at_confidence,
                     CONFIDENCE)


def parse_landmarks(text: str) -> str:
    """Returns the canonical layout string of `--landmarks "x1,y1;x2,y2;..."` (raises ValueError if invalid)."""
    return layout_spec(landmarks(text.replace(" ", "")))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds the scenario's command-line options (unset options keep the config's values)."""
    parser.add_argument("--layout", choices=[*LAYOUT_NAMES, "both"], default=None)
    parser.add_argument("--landmarks", default=None, metavar='"x1,y1;x2,y2;..."',
                        help="a custom layout of >= 3 landmarks (m), instead of --layout; its estimator is "
                             "trained on first use and cached")
    parser.add_argument("--filter", choices=[*FILTER_NAMES, "both"], default=None)
    parser.add_argument("--path", choices=PATH_NAMES, default=None,
                        help="paper: the authors' path and tracker (default); circle: the earlier circle experiment")
    parser.add_argument("--estimator", choices=sorted(ESTIMATORS), default=None,
                        help="project: 12-256-256-4 trained with 0.01 m range noise (committed); authors: "
                             "12-256-256-256-4 with 0.1 m noise (trained on first use, about 2 min per layout, cached)")
    parser.add_argument("--trajectories", type=int, default=None, help="rollouts per panel")
    parser.add_argument("--eps", type=float, default=None, help="attack budget ε (m)")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--quick", action="store_true", help="small setting for smoke tests")
    parser.add_argument("--value-function", choices=VALUE_FUNCTION_KINDS, default=None,
                        help="axes: a 2-D V and a scalar filter per axis (default); joint: one 4-D V and the "
                             "2-input filter on the whole X̄ (solved on first use, minutes, cached)")
    parser.add_argument("--calibration-domain", choices=CALIBRATION_DOMAIN_MODES, default=None,
                        help="constrain: V's safe set is the square ∩ the estimators' calibration domain "
                             "(default); report: the square alone, metrics.json records Ω*'s coverage")
    parser.add_argument("--joint-grid", default=None, metavar="P,V",
                        help="joint V's nodes per axis: P positions, V velocities (default: the config's)")
    add_bound_arguments(parser, LandmarksConfig)


def config_from_args(args: argparse.Namespace, base: LandmarksConfig = LandmarksConfig()) -> LandmarksConfig:
    """Returns the config with the command-line options applied (--path circle: `circle_config`)."""
    config = circle_config(base) if args.path == "circle" and base.path != "circle" else base
    config = quick(config) if args.quick else config
    changes = {}
    if args.layout is not None and args.landmarks is not None:
        raise ValueError("landmarks: give --layout or --landmarks, not both")
    if args.layout is not None:
        changes["layouts"] = LAYOUT_NAMES if args.layout == "both" else (args.layout,)
    if args.landmarks is not None:
        changes["layouts"] = (parse_landmarks(args.landmarks),)
    if args.filter is not None:
        changes["filters"] = FILTER_NAMES if args.filter == "both" else (args.filter,)
    if args.path is not None:
        changes["path"] = args.path
    if args.estimator is not None:
        changes.update(ESTIMATORS[args.estimator])
    if args.trajectories is not None:
        changes["num_trajectories"] = args.trajectories
    if args.eps is not None:
        changes["eps"] = args.eps
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.value_function is not None:
        changes["value_function"] = args.value_function
    if args.joint_grid is not None:
        changes["joint_grid_nodes"] = parse_joint_grid(args.joint_grid)
    if getattr(args, "calibration_domain", None) is not None:
        changes["calibration_domain"] = args.calibration_domain
    return dataclasses.replace(config, **changes, **bound_options(args, config))

