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
from guardian.attacks import PGD
from guardian.filters import GuardianFilter, PassThrough
from guardian.reach import Grid, SolverConfig, solve_discrete, with_certificate
from guardian.reach.assumptions import assumption_maps
from guardian.scenarios.common import (add_bound_arguments, bound_options, refine_budget, value_function_record,
                                      write_run_files)
from guardian.scenarios.taxinet_report import plot, state_sets_along, trajectory_metrics
from guardian.scenarios.taxinet_train import DATA_DIR, TrainingConfig
from guardian.sensors.runway_camera import CameraConfig, GanCamera, observe as render_observe
from guardian.sets import Box
from guardian.sim import ClosedLoop
from guardian.systems.taxi import (
    MAX_RUDDER_DEG, plant_disturbance_box, plant_step, rudder_to_control, taxi_system,
)
from guardian.verify import CrownBounder, crown_bounds

DEFAULT_MODELS_DIR = Path(__file__).resolve().parents[3] / ".." / "shared" / "models"
GENERATOR_FILE = "taxinet_gan_generator.nnet"
TINY_TAXINET_FILE = "TinyTaxiNet.nnet"
DEGREES_TO_RADIANS = np.array([1.0, math.pi / 180.0], dtype=np.float32)


@dataclass(frozen=True)
class TaxinetConfig:
    """Every setting of the runway scenario (lengths m, angles degrees unless named *_rad)."""

    camera: str = "render"  # "render" (procedural camera, project estimator) or "gan" (published pair)
    models_dir: str | None = None  # for "gan"; default ../shared/models
    estimator: str = "estimator_certified.npz"  # for "render": a file in guardian/data/taxinet/
    eps: float = 0.021
    attack_step: float = 0.005
    attack_iterations: int = 40
    # PGD's target [p_y m, θ deg] lies far along (0.74, 0.44), the nominal controller's gains, so
    # the loss gradient is that of -φ: the attack turns the aircraft toward -p_y (left edge here)
    attack_target: tuple[float, float] = (740.0, 440.0)
    attack_weights: tuple[float, float] = (1.0, 1.0)
    initial_state: tuple[float, float, float] = (200.0, -5.0, 0.0)  # [p_x m, p_y m, θ deg]
    num_steps: int = 150
    grid_cross_track: float = 14.0
    grid_cross_track_nodes: int = 113
    grid_heading_nodes: int = 61
    solver_controls: int = 11
    solver_tolerance: float = 1e-4
    solver_max_iterations: int = 1000
    filter_controls: int = 21
    filter_refine: int = 11
    num_rollouts: int = 100_000
    gan_latent_bound: float = 0.8
    gan_calibration_samples: int = 10_000
    gan_calibration_heading: float = 30.0  # |θ| range of the calibration samples (deg)
    gan_error_quantile: float = 1.0
    estimator_error: tuple[float, float] | None = None  # set by hand instead of calibrated (m, deg)
    # The safe set also bounds |θ| (deg) to the estimator's calibrated range, so that Theorem 1's
    # premise x ∈ X̄ holds wherever V >= 0; None: the paper's |p_y| <= 10 m alone
    heading_limit: float | None = None
    recursive_state_set: bool = True  # X̄_t ∩ f(X̄_{t-1}, u, D) (guardian.sim); False: the paper's X̄_t alone
    bound_method: str = "crown"  # verification method of X̄ on every step (guardian.verify.JITTABLE_METHODS)
    refine_method: str | None = None  # tighter method for the steps that would intervene ("alpha-crown", "bab")
    refine_rounds: int = 4  # "bab" budget per output bound: rounds × batch subdomains
    refine_batch: int = 8
    seed: int = 0

    def value_function_config(self) -> dict:
        """Returns the part of the config that determines V (the cache key)."""
        keys = ["grid_cross_track", "grid_cross_track_nodes", "grid_heading_nodes", "solver_controls",
                "solver_tolerance", "solver_max_iterations", "heading_limit"]
        return {"system": "taxi", **{k: getattr(self, k) for k in keys}}


@dataclass(frozen=True, eq=False)
class HeadingInRadians:
    """A StateBounder for the loop from one whose outputs are [p_y (m), θ (deg)]: θ in radians."""

    bounder: CrownBounder

    @property
    def method(self) -> str:
        """Returns the verification method of the wrapped bounder."""
        return self.bounder.method

    def estimate(self, observation):
        return self.bounder.estimate(observation) * DEGREES_TO_RADIANS

    def bounds(self, observation, eps):
        box = self.bounder.bounds(observation, eps)
        return Box.tree_unflatten(None, (box.lower * DEGREES_TO_RADIANS, box.upper * DEGREES_TO_RADIANS))


CROSS_TRACK_GAIN, HEADING_GAIN = 0.74, 0.44  # nominal rudder gains: degrees per m, per degree


def make_system(config: TaxinetConfig):
    """Returns the filter's (p_y, θ) system with the config's safe set."""
    return taxi_system(heading_limit_deg=config.heading_limit)


def nominal_rudder(x_hat: jax.Array) -> jax.Array:
    """Returns φ = clip(-0.74 p̂_y - 0.44 θ̂, ±12°) in degrees for x̂ = [p_y (m), θ (rad)]."""
    phi = -CROSS_TRACK_GAIN * x_hat[0] - HEADING_GAIN * jnp.rad2deg(x_hat[1])
    return jnp.clip(phi, -MAX_RUDDER_DEG, MAX_RUDDER_DEG)


def nominal_control(x_hat: jax.Array, t=None) -> jax.Array:
    """Returns the nominal control u = tan φ of `nominal_rudder`."""
    return rudder_to_control(nominal_rudder(x_hat))


def models_dir(config: TaxinetConfig) -> Path:
    """Returns the folder of the published NNet files; raises ValueError if they are absent."""
    folder = Path(config.models_dir) if config.models_dir else DEFAULT_MODELS_DIR
    missing = [name for name in (GENERATOR_FILE, TINY_TAXINET_FILE) if not (folder / name).is_file()]
    if missing:
        raise ValueError(f"--camera gan needs {missing} in {folder.resolve()} (set --models-dir)")
    return folder


def build_value_function(config: TaxinetConfig, cache_dir=None):
    """Returns (V, was_cached) on the (p_y, θ) grid of the config (discrete-time DP), the solve
    report and the invariance certificate in V.metadata."""
    grid = Grid((-config.grid_cross_track, -math.pi / 2), (config.grid_cross_track, math.pi / 2),
                (config.grid_cross_track_nodes, config.grid_heading_nodes))
    solver = SolverConfig(num_controls=config.solver_controls, tolerance=config.solver_tolerance,
                          max_iterations=config.solver_max_iterations)
    system = make_system(config)
    build = lambda: with_certificate(solve_discrete(system, grid, solver)[0], system, solver.num_controls)
    return cache.cached_value_function("taxi", config.value_function_config(), build, cache_dir)


def calibrated_region(config: TaxinetConfig) -> Box:
    """Returns the (p_y m, θ rad) box where the camera's estimator error e_x̂ was calibrated."""
    training = TrainingConfig()
    cross_track, heading = ((10.0, config.gan_calibration_heading) if config.camera == "gan"
                            else (training.calibration_cross_track, training.heading_range_deg))
    bound = np.array([cross_track, math.radians(heading)])
    return Box(-bound, bound)


def gan_samples(config: TaxinetConfig, generator: nn.Network, estimator: nn.Network, key: jax.Array, num: int,
                heading_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Returns (true [p_y m, θ deg], TinyTaxiNet's estimates), each (num, 2), on generator images of
    uniform states (|p_y| <= 10 m, |θ| <= heading_range deg, z uniform in the config's bound)."""
    camera = GanCamera(generator, config.gan_latent_bound)
    k_y, k_h, k_z = jax.random.split(key, 3)
    p_y = jax.random.uniform(k_y, (num,), minval=-10.0, maxval=10.0)
    heading = jax.random.uniform(k_h, (num,), minval=-heading_range, maxval=heading_range)
    states = jnp.stack([jnp.zeros(num), p_y, jnp.deg2rad(heading)], axis=1)
    images = jax.vmap(camera.observe)(states, jax.random.split(k_z, num))
    return np.stack([p_y, heading], 1), np.asarray(nn.forward(estimator, images))


def gan_calibration(config: TaxinetConfig, generator: nn.Network, estimator: nn.Network) -> nn.ErrorCalibration:
    """Returns TinyTaxiNet's error calibrated on `gan_samples` (|θ| <= gan_calibration_heading),
    seeded apart from the run."""
    true, estimates = gan_samples(config, generator, estimator, jax.random.PRNGKey(config.seed + 1000),
                                  config.gan_calibration_samples, config.gan_calibration_heading)
    return nn.calibrate_error(true, estimates, quantile=config.gan_error_quantile)


def make_camera(config: TaxinetConfig) -> tuple:
    """Returns (observe(x, key) -> y, estimator network, calibration dict) for the config's camera."""
    if config.camera == "render":
        net, metadata = nn.load_native(DATA_DIR / config.estimator)
        camera = CameraConfig(**metadata["camera_config"])
        observe = lambda x, key: render_observe(x, key, camera)
        return observe, net, metadata["calibration"]
    if config.camera == "gan":
        folder = models_dir(config)
        generator, estimator = nn.load(folder / GENERATOR_FILE), nn.load(folder / TINY_TAXINET_FILE)
        return GanCamera(generator, config.gan_latent_bound).observe, estimator, \
            gan_calibration(config, generator, estimator).as_dict()
    raise ValueError(f"camera must be 'render' or 'gan', got {config.camera!r}")


def make_attack(config: TaxinetConfig, estimator: nn.Network) -> PGD:
    """Returns targeted PGD on the pixels (clipped to [0, 1]) pulling [p̂_y, θ̂ (deg)] to the target."""
    target = jnp.asarray(config.attack_target, dtype=jnp.float32)
    return PGD(lambda y: nn.forward(estimator, y), lambda t: target, config.eps, config.attack_step,
               config.attack_iterations, weights=jnp.asarray(config.attack_weights, jnp.float32),
               warm_start=True, observation_lower=0.0, observation_upper=1.0)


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
        nominal=nominal_control,
        filter=safety_filter,
        dynamics=lambda x, u, d: plant_step(system, x, u, d),
        disturbance=disturbance,
        eps=config.eps,
        sampling_time=system.sampling_time,
        predict=system.enclose if config.recursive_state_set else None,
        refined_bounder=refined_bounder,
    )


def initial_state(config: TaxinetConfig) -> jax.Array:
    """Returns x₀ = [p_x (m), p_y (m), θ (rad)]."""
    p_x, p_y, heading = config.initial_state
    return jnp.array([p_x, p_y, math.radians(heading)], dtype=jnp.float32)


def attack_reach(config: TaxinetConfig, observe, estimator: nn.Network, cross_tracks=(-10.0, -8.0, -5.0),
                 samples: int = 5, iterations: int = 200, restarts: int = 3) -> dict:
    """Returns how far an ε-attack can move the nominal controller's operating point at states
    p_y ∈ `cross_tracks` (m), θ = 0, `samples` camera draws each.

    The nominal rudder is -0.74 r (degrees), r = p̂_y + (0.44/0.74) θ̂ (m, θ̂ in degrees), so the
    unfiltered loop can hold or push the aircraft toward -p_y only where the attacked r >= 0:
    it can leave the runway at p_y = -10 m only if r + Δr >= 0 there. Δr is reported as found by
    PGD (`iterations` sign steps of 0.005 from `restarts` random starts, pixels in [0, 1]) and
    as CROWN's upper bound, which no attack within ε can exceed.
    """
    ratio = HEADING_GAIN / CROSS_TRACK_GAIN
    operating_point = lambda y: jnp.dot(nn.forward(estimator, y), jnp.array([1.0, ratio]))
    gradient = jax.grad(operating_point)
    eps = config.eps

    @jax.jit
    def reach(y, key):
        def ascend(_, delta):
            delta = delta + config.attack_step * jnp.sign(gradient(y + delta))
            return jnp.clip(y + jnp.clip(delta, -eps, eps), 0.0, 1.0) - y

        starts = jax.random.uniform(key, (restarts,) + y.shape, minval=-eps, maxval=eps)
        found = jax.vmap(lambda d: operating_point(y + jax.lax.fori_loop(0, iterations, ascend,
                                                                        jnp.clip(y + d, 0.0, 1.0) - y)))(starts)
        box = crown_bounds(estimator, Box.tree_unflatten(None, (y - eps, y + eps)))
        r = operating_point(y)
        return r, jnp.max(found) - r, box.upper[0] + ratio * box.upper[1] - r

    rows = []
    for p_y in cross_tracks:
        for k in range(samples):
            x = jnp.array([200.0 + 7.0 * k, p_y, 0.0])
            key = jax.random.PRNGKey(config.seed + k)
            r, found, bound = (float(v) for v in reach(observe(x, key), jax.random.fold_in(key, 1)))
            rows.append({"cross_track_m": p_y, "operating_point_m": r, "pgd_shift_m": found,
                         "crown_shift_bound_m": bound})
    edge = [row for row in rows if row["cross_track_m"] == min(cross_tracks)]
    return {
        "rows": rows,
        "edge_pgd_can_hold": any(r["operating_point_m"] + r["pgd_shift_m"] >= 0 for r in edge),
        "edge_any_attack_can_hold": any(r["operating_point_m"] + r["crown_shift_bound_m"] >= 0 for r in edge),
    }


def estimator_error(config: TaxinetConfig, calibration: dict) -> list:
    """Returns e_x̂ [m, deg]: the calibrated one, or the config's hand-set `estimator_error`."""
    return calibration["error"] if config.estimator_error is None else list(config.estimator_error)


def make_bounder(config: TaxinetConfig, estimator: nn.Network, calibration: dict) -> "HeadingInRadians":
    """Returns the `bound_method` bounder of the (p_y, θ) set, inflated by `estimator_error`."""
    error = estimator_error(config, calibration)
    return HeadingInRadians(CrownBounder(estimator, jnp.asarray(error, jnp.float32), config.bound_method))


def make_refined_bounder(config: TaxinetConfig, bounder: "HeadingInRadians") -> "HeadingInRadians | None":
    """Returns the `refine_method` bounder of the steps that would intervene, or None without refinement."""
    if config.refine_method is None:
        return None
    budget = refine_budget(config.refine_method, config.refine_rounds, config.refine_batch)
    return HeadingInRadians(bounder.bounder.with_method(config.refine_method, **budget))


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
    bounder = make_bounder(config, estimator, calibration)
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
    metrics = {
        "scenario": "taxinet",
        "camera": config.camera,
        "eps": config.eps,
        "estimator_error": {"source": "calibrated" if config.estimator_error is None else "set by hand",
                            "error_m_deg": estimator_error(config, calibration), "calibration": calibration},
        "filters": per_filter,
        "attack_reach": attack_reach(config, observe, estimator),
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds the scenario's command-line options."""
    parser.add_argument("--camera", choices=["render", "gan"], default=TaxinetConfig.camera)
    parser.add_argument("--models-dir", default=None, help="folder of the published NNet files (gan)")
    parser.add_argument("--estimator", default=TaxinetConfig.estimator,
                        help="render camera: estimator file in guardian/data/taxinet/")
    parser.add_argument("--eps", type=float, default=TaxinetConfig.eps, help="attack budget ε")
    parser.add_argument("--rollouts", type=int, default=TaxinetConfig.num_rollouts, help="Monte Carlo rollouts")
    parser.add_argument("--seed", type=int, default=TaxinetConfig.seed)
    parser.add_argument("--recursive-state-set", action=argparse.BooleanOptionalAction, default=None,
                        help="intersect X̄ with the prediction of the last one (default: the config's)")
    add_bound_arguments(parser, TaxinetConfig)


def config_from_args(args: argparse.Namespace, base: TaxinetConfig = TaxinetConfig()) -> TaxinetConfig:
    """Returns the config with the command-line options applied."""
    recursive = base.recursive_state_set if args.recursive_state_set is None else args.recursive_state_set
    return dataclasses.replace(base, camera=args.camera, models_dir=args.models_dir or base.models_dir,
                               estimator=args.estimator, eps=args.eps, num_rollouts=args.rollouts, seed=args.seed,
                               recursive_state_set=recursive, **bound_options(args, base))
