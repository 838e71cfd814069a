"""The runway scenario's settings: `TaxinetConfig`, at the bottom of the runway's modules (each imports it).

Lengths in m, angles in degrees unless a name ends in _rad; see `guardian.scenarios.taxinet` for the
experiment these settings run.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TaxinetConfig:
    """Every setting of the runway scenario (lengths m, angles degrees unless named *_rad)."""

    camera: str = "render"  # "render" (procedural camera, project estimator) or "gan" (published pair)
    models_dir: str | None = None  # for "gan"; default ../shared/models
    estimator: str = "estimator_certified.npz"  # for "render": a file in guardian/data/taxinet/
    eps: float = 0.021
    attack: str = "state-target"  # or "rudder-target" (the authors'): guardian.scenarios.taxinet_control
    attack_step: float = 0.005
    attack_iterations: int = 40
    # PGD's target [p_y m, θ deg] lies far along (0.74, 0.44), the nominal controller's gains, so
    # the loss gradient is that of -φ: the attack turns the aircraft toward -p_y (left edge here)
    attack_target: tuple[float, float] = (740.0, 440.0)
    attack_weights: tuple[float, float] = (1.0, 1.0)
    rudder_target: float = 7.0  # deg, the "rudder-target" attack's goal for the nominal rudder
    attack_clip_observation: bool = True  # project ỹ onto the valid pixel range [0, 1]
    nominal_rudder_limit: float = 12.0  # |φ_nominal| (deg); the filter's controls span ±12° either way
    smoothing: float = 0.0  # w of the nominal's x̂_t = (1 - w) L(ỹ_t) + w f(x̂_{t-1}, u_{t-1}) (guardian.sim)
    initial_state: tuple[float, float, float] = (200.0, -5.0, 0.0)  # [p_x m, p_y m, θ deg]
    num_steps: int = 150
    grid_cross_track: float = 14.0
    # V's grid (0.0625 m × 0.75°) and DP, whose successor boxes are inflated by `solver_margin` (m, deg) on
    # each side (SolverConfig.successor_margin; 0.15 of a cell), so that `guardian certify taxinet` certifies {V >= 0}
    grid_cross_track_nodes: int = 449
    grid_heading_nodes: int = 241
    solver_controls: int = 11
    solver_tolerance: float = 1e-4
    solver_max_iterations: int = 2000
    solver_margin: tuple[float, float] = (0.009375, 0.1125)
    filter_controls: int = 21
    filter_refine: int = 11
    num_rollouts: int = 100_000
    report_attack_reach: bool = True  # measure `attack_reach` (15 strong PGD runs) into metrics.json
    gan_latent_bound: float = 0.8
    gan_calibration_samples: int = 10_000
    gan_calibration_heading: float = 30.0  # |θ| range of the calibration samples (deg)
    gan_error_quantile: float = 1.0
    estimator_error: tuple[float, float] | None = None  # set by hand instead of calibrated (m, deg): not sound
    # The error model of X̄ (guardian.error_model, guardian.scenarios.taxinet_errors): "held-out" — the
    # estimator's own calibration (the maximum over its held-out images); "global" — one bound from a
    # draw of `error_samples` images at `miss_probability`; "bands" — one bound per band of the true
    # heading (`heading_bands`, deg), each at `miss_probability`; "cells" — one bound per cell of the grid
    # `error_cells` over the true (p_y m, θ deg), each on its own stratified draw at `miss_probability`
    # (Mondrian calibration; X̄ holds only states of the grid: beyond it x ∈ X̄ is a failed premise)
    error_model: str = "held-out"
    # "camera-model" (camera "gan" only): X̄ from the generator's cell table, no error term (guardian.sensors.cell_bounder)
    camera_model_cells: tuple[int, int] = (88, 120)  # cells over the generator's ±11 m × ±30°: 0.25 m × 0.5°
    camera_model_noise_splits: int = 8  # latent pieces per dimension of each cell's bound, then
    camera_model_rounds: int = 56  # rounds of bisecting the `camera_model_batch` loosest pieces (guardian.verify.forward)
    camera_model_batch: int = 4
    camera_model_block: int = 8  # cells per dimension of the online test's first level
    camera_model_max_blocks: int = 8  # first-level blocks whose cells are tested one by one
    error_region: str = "runway"  # calibrate on |p_y| <= 10 m ("runway") or on its states in Ω* ("safe-set")
    miss_probability: float = 1e-4  # δ per observation of the "global" and "bands" models, per cell of "cells"
    heading_bands: tuple[float, ...] = (-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0)
    error_cells: tuple[tuple[float, ...], tuple[float, ...]] = ((-10.0, -5.0, 0.0, 5.0, 10.0),
                                                                (-30.0, -15.0, 0.0, 15.0, 30.0))
    error_samples: int = 200_000
    error_seed: int = 1
    # The safe set also bounds |θ| (deg) to the estimator's calibrated range, so that Theorem 1's
    # premise x ∈ X̄ holds wherever V >= 0; None: the paper's |p_y| <= 10 m alone
    heading_limit: float | None = None
    recursive_state_set: bool = True  # X̄_t ∩ f(X̄_{t-1}, u, D) (guardian.sim); False: the paper's X̄_t alone
    bound_method: str = "crown"  # verification method of X̄ on every step (guardian.verify.JITTABLE_METHODS)
    refine_method: str | None = None  # tighter method for the steps that would intervene ("alpha-crown", "bab")
    refine_rounds: int = 12  # "bab" budget per output bound: rounds × batch subdomains (docs/performance.md)
    refine_batch: int = 2
    refine_tolerance: float = 0.001  # "bab" stops once within this fraction of CROWN's width of the exact range
    seed: int = 0

    def value_function_config(self) -> dict:
        """Returns the part of the config that determines V (the cache key)."""
        keys = ["grid_cross_track", "grid_cross_track_nodes", "grid_heading_nodes", "solver_controls",
                "solver_tolerance", "solver_max_iterations", "solver_margin", "heading_limit"]
        return {"system": "taxi", **{k: getattr(self, k) for k in keys}}
