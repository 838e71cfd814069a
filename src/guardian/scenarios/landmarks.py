"""The paper's state-dependent vulnerability example: range-based localization under PGD attack.

The planar double integrator (guardian.systems.double_integrator) is localized by ranges to four
landmarks (guardian.range_sensor); a trained MLP maps the last three measurements (12 ranges)
to the state. A targeted PGD attack (‖Δy‖∞ <= ε on all 12 inputs, every step) pulls the
estimated position toward the centre of the nominal circular path, so the true state drifts
outward. The standard HJ filter acts on x̂; GUARDIAN on X̄ = CROWN bounds over the ε-box,
inflated by the calibrated estimator error. Each axis (p_i, v_i; u_i) has its own value
function and scalar filter, fed by the projection of X̄ onto its coordinates.

Measurement history: the loop's plant state is augmented, z = [x (4), y_{t−1} (4), y_{t−2} (4)],
so `observe(z)` returns the 12-entry history and `dynamics` shifts it; the measurements are
noise-free ranges (the paper's runtime sensor), so the stored history is exactly what arrived
before the attack. The attack re-perturbs the whole history each step (ε applies to every
entry), a superset of perturbing each measurement once on arrival.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from guardian import cache
from guardian.attacks import PGD
from guardian.bounds import PointBounder
from guardian.filters import Decision, GuardianFilter, HJFilter, SafetyFilter
from guardian.range_sensor import condition_number, landmarks, least_squares_shift, ranges, stationary_observation
from guardian.reach import Grid, SolverConfig, solve_discrete, with_certificate
from guardian.reach.assumptions import assumption_maps
from guardian.reach.invariance import safe_set_mask
from guardian.scenarios.common import (add_bound_arguments, assumption_2_counts, bound_method_counts, bound_options,
                                      refine_budget, state_set_widths, step_latency, value_function_record,
                                      write_run_files)
from guardian.scenarios.landmarks_train import TrainingConfig, load_or_train
from guardian.sets import Box
from guardian.sim import ClosedLoop, Trajectory
from guardian.systems.double_integrator import AXIS_DIMS, DoubleIntegrator, braking_distance, double_integrator
from guardian.verify import CrownBounder

log = logging.getLogger(__name__)

LAYOUT_NAMES = ("square", "triangle")
FILTER_NAMES = ("hj", "guardian")
PLANT_DIM = 4  # [p_x, p_y, v_x, v_y]; the loop state appends two past measurements


@dataclass(frozen=True)
class LandmarksConfig:
    """Every setting of the landmark scenario (m, s, m/s)."""

    layouts: tuple[str, ...] = LAYOUT_NAMES
    filters: tuple[str, ...] = FILTER_NAMES
    num_trajectories: int = 20
    duration: float = 25.0
    sampling_time: float = 0.1
    control_bound: float = 5.0
    disturbance_bound: float = 1e-5
    safe_lower: float = 0.0
    safe_upper: float = 10.0
    eps: float = 0.05
    circle_centre: tuple[float, float] = (5.0, 5.0)
    circle_radius: float = 3.5
    speed: float = 1.0  # along the circle
    radial_gain: float = 1.0  # 1/s: desired radial speed per metre of radial error
    velocity_gain: float = 4.0  # 1/s: acceleration per m/s of velocity error
    initial_offset: float = 0.1  # std of the initial position offset from the circle (m)
    pgd_iterations: int = 30
    pgd_step_fraction: float = 0.25  # PGD step = fraction · ε
    position_grid_lower: float = -1.0
    position_grid_upper: float = 11.0
    velocity_grid_bound: float = 6.0
    grid_nodes: tuple[int, int] = (61, 61)  # 0.2 m × 0.2 m/s
    num_controls: int = 21
    solver_tolerance: float = 1e-4
    analysis_nodes: int = 40  # positions per axis of the κ / vol(X̄) grid (cell centres)
    estimator_seed: int = 0
    bound_method: str = "crown"  # verification method of X̄ on every step (guardian.verify.JITTABLE_METHODS)
    refine_method: str | None = None  # tighter method for the steps that would intervene ("alpha-crown", "bab")
    refine_rounds: int = 4  # "bab" budget per output bound: rounds × batch subdomains
    refine_batch: int = 8
    latency_repeats: int = 300
    seed: int = 0

    @property
    def num_steps(self) -> int:
        """Returns the number of control steps."""
        return int(round(self.duration / self.sampling_time))

    def value_function_config(self) -> dict:
        """Returns the part of the config that determines one axis's V (the cache key)."""
        keys = ["sampling_time", "control_bound", "disturbance_bound", "safe_lower", "safe_upper",
                "position_grid_lower", "position_grid_upper", "velocity_grid_bound", "grid_nodes",
                "num_controls", "solver_tolerance"]
        return {"system": "double_integrator_axis", **{k: getattr(self, k) for k in keys}}

    def training_config(self, layout: str) -> TrainingConfig:
        """Returns the estimator training config of `layout` (the committed weights use the defaults)."""
        return TrainingConfig(layout=layout, seed=self.estimator_seed, sampling_time=self.sampling_time,
                              control_bound=self.control_bound)


def quick(config: LandmarksConfig) -> LandmarksConfig:
    """Returns a small version of `config` for tests and smoke runs (seconds, not minutes)."""
    return dataclasses.replace(config, num_trajectories=4, duration=5.0, analysis_nodes=8, latency_repeats=20)


# ----- plant, sensor history and value functions ------------------------------------------------
def make_plant(config: LandmarksConfig) -> DoubleIntegrator:
    """Returns the 4-D double integrator of the config."""
    return double_integrator(config.sampling_time, config.control_bound, config.disturbance_bound,
                             config.safe_lower, config.safe_upper)


def build_value_functions(config: LandmarksConfig, cache_dir=None) -> tuple[list, list[bool]]:
    """Returns ([V_x, V_y], [was_cached, ...]): each axis's discrete-time value function, the solve
    report and the invariance certificate in its metadata."""
    plant = make_plant(config)
    grid = Grid((config.position_grid_lower, -config.velocity_grid_bound),
                (config.position_grid_upper, config.velocity_grid_bound), config.grid_nodes)
    solver = SolverConfig(num_controls=config.num_controls, tolerance=config.solver_tolerance)
    value_fns, cached = [], []
    for axis in plant.axes:
        build = lambda axis=axis: with_certificate(solve_discrete(axis, grid, solver)[0], axis, solver.num_controls)
        value_fn, was_cached = cache.cached_value_function(
            "double_integrator_axis", config.value_function_config(), build, cache_dir)
        value_fns.append(value_fn)
        cached.append(was_cached)
    return value_fns, cached


def loop_state(x0: jax.Array, landmark_positions, sampling_time: float) -> jax.Array:
    """Returns z₀ = [x₀, y₋₁, y₋₂] (12 + 4,): the history of x₀'s constant-velocity past."""
    past = [ranges(x0[:2] - k * sampling_time * x0[2:], landmark_positions) for k in (1, 2)]
    return jnp.concatenate([x0, *past])


def observe_history(landmark_positions):
    """Returns z ↦ [y_t, y_{t−1}, y_{t−2}] (12,), y_t the noise-free ranges of z's position."""
    return lambda z, key=None: jnp.concatenate([ranges(z[:2], landmark_positions), z[PLANT_DIM:]])


def history_dynamics(plant: DoubleIntegrator, landmark_positions):
    """Returns (z, u, d) ↦ z⁺: the plant steps, y_t enters the history and y_{t−2} leaves."""
    def dynamics(z, u, d):
        y_t = ranges(z[:2], landmark_positions)
        return jnp.concatenate([plant.step(z[:PLANT_DIM], u, d), y_t, z[PLANT_DIM:PLANT_DIM + 4]])
    return dynamics


# ----- controller, filter, attack --------------------------------------------------------------
def circle_controller(config: LandmarksConfig):
    """Returns (x̂, t) ↦ u (2,): follow the circle counter-clockwise at `speed` from the estimate.

    Desired velocity = speed along the tangent + radial_gain · (R − r̂) along the outward normal;
    u = velocity_gain · (v_des − v̂) − (speed²/R) · normal (centripetal feed-forward), clipped.
    """
    centre = jnp.asarray(config.circle_centre, dtype=jnp.float32)

    def nominal(x_hat, t):
        offset = x_hat[:2] - centre
        radius = jnp.maximum(jnp.linalg.norm(offset), 1e-3)
        normal = offset / radius
        tangent = jnp.array([-normal[1], normal[0]])
        v_des = config.speed * tangent + config.radial_gain * (config.circle_radius - radius) * normal
        u = config.velocity_gain * (v_des - x_hat[2:]) - config.speed**2 / config.circle_radius * normal
        return jnp.clip(u, -config.control_bound, config.control_bound)

    return nominal


@dataclass(frozen=True, eq=False)
class AxisFilters(SafetyFilter):
    """Two scalar filters, filter i applied to X̄ projected onto AXIS_DIMS[i]; Decision fields (2,)."""

    filters: tuple[GuardianFilter, GuardianFilter]

    @property
    def uses_state_set(self) -> bool:
        return self.filters[0].uses_state_set

    def step(self, state_set: Box, u_nominal: jax.Array) -> Decision:
        decisions = [f.step(state_set.project(dims), u_nominal[i])
                     for i, (f, dims) in enumerate(zip(self.filters, AXIS_DIMS))]
        return jax.tree.map(lambda *leaves: jnp.stack(leaves), *decisions)


def make_filter(config: LandmarksConfig, name: str, value_fns, assumptions=None) -> AxisFilters:
    """Returns the composite filter `name` ("hj" or "guardian") over the two axes; given each
    axis's AssumptionMaps, GUARDIAN checks Assumption 2 at its interventions."""
    cls = {"hj": HJFilter, "guardian": GuardianFilter}[name]
    plant = make_plant(config)
    maps = assumptions if assumptions is not None and name == "guardian" else (None,) * len(plant.axes)
    return AxisFilters(tuple(cls(axis, value_fn, num_controls=config.num_controls, assumptions=m)
                             for axis, value_fn, m in zip(plant.axes, value_fns, maps)))


def make_attack(config: LandmarksConfig, estimator) -> PGD:
    """Returns targeted PGD pulling the estimated position toward the circle's centre."""
    target = jnp.array([*config.circle_centre, 0.0, 0.0], dtype=jnp.float32)
    return PGD(estimator, lambda t: target, config.eps, step_size=config.pgd_step_fraction * config.eps,
               iterations=config.pgd_iterations, weights=jnp.array([1.0, 1.0, 0.0, 0.0]),
               warm_start=True, observation_lower=0.0)


def make_bounder(config: LandmarksConfig, net, metadata: dict) -> CrownBounder:
    """Returns the `bound_method` bounder of the estimator `net`, inflated by its calibrated error."""
    return CrownBounder(net, np.asarray(metadata["calibration"]["error"], dtype=np.float32), config.bound_method)


def make_refined_bounder(config: LandmarksConfig, bounder: CrownBounder) -> CrownBounder | None:
    """Returns the `refine_method` bounder of the steps that would intervene, or None without refinement."""
    if config.refine_method is None:
        return None
    return bounder.with_method(config.refine_method,
                               **refine_budget(config.refine_method, config.refine_rounds, config.refine_batch))


def make_loop(config: LandmarksConfig, layout: str, safety_filter: AxisFilters, bounder: CrownBounder) -> ClosedLoop:
    """Returns the closed loop on the history-augmented plant state for one layout and filter (GUARDIAN
    with the config's refinement policy)."""
    plant = make_plant(config)
    landmark_positions = jnp.asarray(landmarks(layout))
    estimator = bounder.estimate
    return ClosedLoop(
        observe=observe_history(landmark_positions),
        attack=make_attack(config, estimator),
        bounder=bounder if safety_filter.uses_state_set else PointBounder(estimator),
        nominal=circle_controller(config),
        filter=safety_filter,
        dynamics=history_dynamics(plant, landmark_positions),
        disturbance=plant.sample_disturbance,
        eps=config.eps,
        sampling_time=config.sampling_time,
        refined_bounder=make_refined_bounder(config, bounder) if safety_filter.uses_state_set else None,
    )


def circle_points(config: LandmarksConfig, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Returns (positions, outward unit normals) on the nominal circle at `angles` (rad), each (N, 2)."""
    normal = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return np.asarray(config.circle_centre) + config.circle_radius * normal, normal


def initial_states(config: LandmarksConfig, layout: str) -> jax.Array:
    """Returns the loop states z₀ (B, 16): evenly spaced on the circle, moving along it, offset."""
    on_circle, normal = circle_points(config, 2 * np.pi * np.arange(config.num_trajectories) / config.num_trajectories)
    offset = config.initial_offset * np.asarray(
        jax.random.normal(jax.random.PRNGKey(config.seed), (config.num_trajectories, 2)))
    positions = on_circle + offset
    velocities = config.speed * np.stack([-normal[:, 1], normal[:, 0]], axis=1)
    x0 = jnp.asarray(np.concatenate([positions, velocities], axis=1), dtype=jnp.float32)
    landmark_positions = jnp.asarray(landmarks(layout))
    return jax.vmap(lambda x: loop_state(x, landmark_positions, config.sampling_time))(x0)


# ----- analysis ----------------------------------------------------------------------------------
def analysis_positions(config: LandmarksConfig) -> np.ndarray:
    """Returns the cell-centre positions of the κ / vol(X̄) grid, shape (N, N, 2)."""
    n = config.analysis_nodes
    axis = config.safe_lower + (np.arange(n) + 0.5) * (config.safe_upper - config.safe_lower) / n
    return np.stack(np.meshgrid(axis, axis, indexing="xy"), axis=-1)


def vulnerability_maps(config: LandmarksConfig, layout: str, bounder: CrownBounder) -> dict:
    """Returns κ(p) and vol(X̄) at rest on the analysis grid ((N, N) each) and their log correlation."""
    positions = jnp.asarray(analysis_positions(config).reshape(-1, 2), dtype=jnp.float32)
    landmark_positions = jnp.asarray(landmarks(layout))
    kappa = jax.vmap(lambda p: condition_number(p, landmark_positions, config.eps))(positions)
    observations = jax.vmap(lambda p: stationary_observation(p, landmark_positions))(positions)
    boxes = jax.jit(jax.vmap(lambda y: bounder.bounds(y, config.eps)))(observations)
    volume = jax.vmap(Box.volume)(boxes)
    area = jax.vmap(lambda b: b.project((0, 1)).volume())(boxes)
    nnv_volume = jnp.prod(boxes.width - 2 * bounder.estimator_error, axis=1)  # CROWN's box alone, before e_x̂
    log_kappa, log_volume, log_area, log_nnv = (np.log(np.asarray(v, dtype=float))
                                                for v in (kappa, volume, area, nnv_volume))
    shape = (config.analysis_nodes, config.analysis_nodes)
    return {
        "kappa": np.asarray(kappa).reshape(shape),
        "volume": np.asarray(volume).reshape(shape),
        "correlation_log_kappa_log_volume": float(np.corrcoef(log_kappa, log_volume)[0, 1]),
        "correlation_log_kappa_log_position_area": float(np.corrcoef(log_kappa, log_area)[0, 1]),
        "correlation_log_kappa_log_nnv_volume": float(np.corrcoef(log_kappa, log_nnv)[0, 1]),
        "kappa_range": [float(np.min(kappa)), float(np.max(kappa))],
        "volume_range": [float(np.min(volume)), float(np.max(volume))],
        "attack_scale": attack_scale(config, landmark_positions, positions),
    }


def attack_scale(config: LandmarksConfig, landmark_positions, positions) -> dict:
    """Returns how far an ε-attack can move the least-squares position fix (m): the maximum over
    the analysis grid, and on the nominal circle (max, mean within 1 m of the diagonal x + y = 10
    and elsewhere), beside the circle's distance to the square's edge."""
    shift = lambda p: least_squares_shift(p, landmark_positions, config.eps)
    circle, _ = circle_points(config, np.linspace(0.0, 2 * np.pi, 360, endpoint=False))
    on_grid, on_circle = (np.asarray(jax.vmap(shift)(jnp.asarray(p, jnp.float32))) for p in (positions, circle))
    near = diagonal_distance(np.asarray(circle)) < 1.0
    centre = np.asarray(config.circle_centre)
    return {
        "least_squares_shift_max_m": float(on_grid.max()),
        "least_squares_shift_on_circle_max_m": float(on_circle.max()),
        "least_squares_shift_on_circle_near_diagonal_m": float(on_circle[near].mean()),
        "least_squares_shift_on_circle_off_diagonal_m": float(on_circle[~near].mean()),
        "circle_distance_to_edge_m": float(min(np.min(centre - config.safe_lower), np.min(config.safe_upper - centre))
                                           - config.circle_radius),
    }


def diagonal_distance(positions: np.ndarray) -> np.ndarray:
    """Returns the distance (m) of positions (..., 2) to the line x + y = 10."""
    return np.abs(positions[..., 0] + positions[..., 1] - 10.0) / np.sqrt(2.0)


def panel_metrics(config: LandmarksConfig, loop: ClosedLoop, trajectories: Trajectory) -> dict:
    """Returns the metrics of one panel: violations, margins, estimation error, interventions, timing."""
    plant = make_plant(config)
    states = np.asarray(trajectories.states[:, :, :PLANT_DIM])
    margins = np.asarray(jax.vmap(jax.vmap(plant.constraint))(jnp.asarray(states)))
    estimates = np.asarray(trajectories.estimates)
    true = states[:, :-1]
    position_error = np.linalg.norm(estimates[..., :2] - true[..., :2], axis=-1)
    velocity_error = np.linalg.norm(estimates[..., 2:] - true[..., 2:], axis=-1)
    near = diagonal_distance(true[..., :2]) < 1.0
    sets = trajectories.state_sets
    contained = np.all((true >= np.asarray(sets.lower) - 1e-6) & (true <= np.asarray(sets.upper) + 1e-6), axis=-1)
    intervened = np.asarray(trajectories.decisions.intervened)
    control_step = jax.jit(loop.control_step)
    latency = step_latency(control_step, trajectories.perturbed_observations[0, 0], jnp.float32(0.0),
                           repeats=config.latency_repeats)
    return {
        "trajectories": int(states.shape[0]),
        "trajectories_leaving_square": int(np.sum(np.any(margins < 0, axis=1))),
        "min_margin": float(np.min(margins)),
        "position_error_mean": float(position_error.mean()),
        "position_error_max": float(position_error.max()),
        "velocity_error_mean": float(velocity_error.mean()),
        "velocity_error_max": float(velocity_error.max()),
        "position_error_mean_near_diagonal": float(position_error[near].mean()) if near.any() else None,
        "position_error_mean_off_diagonal": float(position_error[~near].mean()) if (~near).any() else None,
        "interventions": int(intervened.sum()),
        "assumption_2": assumption_2_counts(trajectories.decisions),
        "steps_with_intervention": int(np.any(intervened, axis=-1).sum()),
        "faults": int(np.sum(np.asarray(trajectories.decisions.fault) != 0)),
        "state_in_state_set_fraction": float(contained.mean()),
        "state_set_width": state_set_widths(sets, ("p_x_m", "p_y_m", "v_x_m_per_s", "v_y_m_per_s")),
        "bound_methods": bound_method_counts(trajectories.decisions),
        "step_time_ms": latency["median_ms"],
        "step_time_p99_ms": latency["p99_ms"],
    }


def value_function_metrics(config: LandmarksConfig, value_fn) -> dict:
    """Returns Ω*'s upper position edge at a few speeds beside 10 − v²/(2ū) (m)."""
    rows = []
    for speed in (0.0, 1.0, 2.0, 3.0, 4.0):
        p = np.linspace(config.safe_lower, config.safe_upper, 2001)
        points = np.stack([p, np.full_like(p, speed)], axis=1)
        mask = np.asarray(safe_set_mask(value_fn, points))
        rows.append({"speed": speed, "safe_upper_edge": float(p[mask].max()) if mask.any() else None,
                     "braking_bound": float(config.safe_upper - braking_distance(speed, config.control_bound))})
    return {"omega_star_edges": rows, "grid": value_fn.grid.as_dict()}


# ----- figure and run ----------------------------------------------------------------------------
def plot(config: LandmarksConfig, trajectories: dict, maps: dict, path: Path) -> None:
    """Writes the 2×2 figure: rows HJ / GUARDIAN, columns layouts; κ (top) and vol(X̄) (bottom) heatmaps,
    trajectories coloured by position-estimation error."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.colors import LogNorm, Normalize

    layouts = [l for l in config.layouts if l in maps]
    errors = [np.linalg.norm(np.asarray(t.estimates[..., :2]) - np.asarray(t.states[:, :-1, :2]), axis=-1)
              for t in trajectories.values()]
    error_norm = Normalize(0.0, max(float(np.max(e)) for e in errors) if errors else 1.0)
    fig, axes = plt.subplots(2, len(layouts), figsize=(6.0 * len(layouts), 10.5), squeeze=False,
                             layout="constrained")
    extent = (config.safe_lower, config.safe_upper, config.safe_lower, config.safe_upper)
    for col, layout in enumerate(layouts):
        for row, (filter_name, field, label) in enumerate(
                (("hj", "kappa", "FIM condition number κ(x)"), ("guardian", "volume", "vol(X̄) (NNV, at rest)"))):
            ax = axes[row, col]
            image = ax.imshow(maps[layout][field], origin="lower", extent=extent, cmap="Greys", norm=LogNorm(),
                              alpha=0.8)
            fig.colorbar(image, ax=ax, fraction=0.046, pad=0.02, label=label)
            traj = trajectories.get((layout, filter_name))
            if traj is not None:
                states = np.asarray(traj.states[..., :2])
                error = np.linalg.norm(np.asarray(traj.estimates[..., :2]) - states[:, :-1], axis=-1)
                for k in range(states.shape[0]):
                    segments = np.stack([states[k, :-1], states[k, 1:]], axis=1)
                    lines = LineCollection(segments, cmap="plasma", norm=error_norm, linewidths=1.2)
                    lines.set_array(error[k])
                    ax.add_collection(lines)
            marks = landmarks(layout)
            ax.plot(marks[:, 0], marks[:, 1], "^", color="tab:green", ms=9, mec="k", label="landmarks")
            lo, hi = config.safe_lower, config.safe_upper
            ax.plot([lo, hi, hi, lo, lo], [lo, lo, hi, hi, lo], color="red", lw=1.2)
            ax.set_xlim(-1.5, 11.5)
            ax.set_ylim(-1.5, 11.5)
            ax.set_aspect("equal")
            ax.set_title(f"{'standard HJ' if filter_name == 'hj' else 'GUARDIAN'} — {layout} landmarks", fontsize=10)
    mappable = plt.cm.ScalarMappable(norm=error_norm, cmap="plasma")
    fig.colorbar(mappable, ax=axes.ravel().tolist(), orientation="horizontal", fraction=0.03, pad=0.02,
                 label="position estimation error ‖p̂ − p‖ (m)")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def run(config: LandmarksConfig, out: Path, cache_dir=None) -> dict:
    """Runs the chosen filters on the chosen layouts; writes vulnerability.png, metrics.json, config.json."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    value_fns, cached = build_value_functions(config, cache_dir)
    assumptions = tuple(assumption_maps(axis, v) for axis, v in zip(make_plant(config).axes, value_fns))
    panels, layout_metrics, trajectories, maps = {}, {}, {}, {}
    for layout in config.layouts:
        net, metadata, source = load_or_train(config.training_config(layout), cache_dir)
        bounder = make_bounder(config, net, metadata)
        maps[layout] = vulnerability_maps(config, layout, bounder)
        layout_metrics[layout] = {
            "estimator": {"source": source, "calibration": metadata["calibration"], "test": metadata["test"],
                          "train": metadata["train"]},
            **{k: v for k, v in maps[layout].items() if k not in ("kappa", "volume")},
        }
        x0s = initial_states(config, layout)
        keys = jax.random.split(jax.random.PRNGKey(config.seed + 1), config.num_trajectories)
        for filter_name in config.filters:
            loop = make_loop(config, layout, make_filter(config, filter_name, value_fns, assumptions), bounder)
            rollout = jax.jit(loop.batch_rollout, static_argnums=2)
            trajectories[(layout, filter_name)] = rollout(x0s, keys, config.num_steps)
            panels[f"{layout}/{filter_name}"] = panel_metrics(config, loop, trajectories[(layout, filter_name)])
            log.info("%s/%s: %s", layout, filter_name, panels[f"{layout}/{filter_name}"])
    plot(config, trajectories, maps, out / "vulnerability.png")
    summary = {name: {k: p[k] for k in ("trajectories_leaving_square", "min_margin", "position_error_max",
                                        "interventions", "step_time_ms")} for name, p in panels.items()}
    summary.update({f"{layout}/correlation_log_kappa_log_volume": m["correlation_log_kappa_log_volume"]
                    for layout, m in layout_metrics.items()})
    metrics = {
        "scenario": "landmarks",
        "eps": config.eps,
        "panels": panels,
        "layouts": layout_metrics,
        "value_function": {**value_function_metrics(config, value_fns[0]), "cached": cached,
                           "hash": value_fns[0].hash, "assumption_1": [m.summary() for m in assumptions],
                           "axes": [value_function_record(f"landmarks axis {i}", v) for i, v in enumerate(value_fns)]},
        "summary": summary,
    }
    write_run_files(out, dataclasses.asdict(config), metrics)
    return metrics


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds the scenario's command-line options (unset options keep the config's values)."""
    parser.add_argument("--layout", choices=[*LAYOUT_NAMES, "both"], default=None)
    parser.add_argument("--filter", choices=[*FILTER_NAMES, "both"], default=None)
    parser.add_argument("--trajectories", type=int, default=None, help="rollouts per panel")
    parser.add_argument("--eps", type=float, default=None, help="attack budget ε (m)")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--quick", action="store_true", help="small setting for smoke tests")
    add_bound_arguments(parser, LandmarksConfig)


def config_from_args(args: argparse.Namespace, base: LandmarksConfig = LandmarksConfig()) -> LandmarksConfig:
    """Returns the config with the command-line options applied."""
    config = quick(base) if args.quick else base
    changes = {}
    if args.layout is not None:
        changes["layouts"] = LAYOUT_NAMES if args.layout == "both" else (args.layout,)
    if args.filter is not None:
        changes["filters"] = FILTER_NAMES if args.filter == "both" else (args.filter,)
    if args.trajectories is not None:
        changes["num_trajectories"] = args.trajectories
    if args.eps is not None:
        changes["eps"] = args.eps
    if args.seed is not None:
        changes["seed"] = args.seed
    return dataclasses.replace(config, **changes, **bound_options(args, config))
