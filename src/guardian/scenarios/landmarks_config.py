"""The landmark scenario's settings: `LandmarksConfig`, its named layouts, filters, paths and estimators,
and the quick and circle variants (m, s, m/s, m/s²); see `guardian.scenarios.landmarks` for the experiment."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from guardian.scenarios.landmarks_train import TrainingConfig

LAYOUT_NAMES = ("square", "triangle")
FILTER_NAMES = ("hj", "guardian")
PATH_NAMES = ("paper", "circle")
PLANT_DIM = 4  # [p_x, p_y, v_x, v_y]; the loop state appends two past measurements
MAX_REDRAWS = 100  # per trajectory, of an initial offset that leaves Ω*
ESTIMATORS = {"project": {"estimator_hidden": (256, 256), "estimator_training_noise": 0.01},  # the committed weights
              "authors": {"estimator_hidden": (256, 256, 256), "estimator_training_noise": 0.1}}  # trained on demand


@dataclass(frozen=True)
class LandmarksConfig:
    """Every setting of the landmark scenario (m, s, m/s, m/s²)."""

    layouts: tuple[str, ...] = LAYOUT_NAMES  # named layouts or custom "x1,y1;x2,y2;..." (>= 3 landmarks)
    filters: tuple[str, ...] = FILTER_NAMES
    num_trajectories: int = 20
    duration: float = 40.0  # the paper's path: on the circle at 7.8 s, past all four edges by 34.8 s, one lap by 38.6 s
    sampling_time: float = 0.1
    control_bound: float = 5.0
    disturbance_bound: float = 1e-5
    safe_lower: float = 0.0
    safe_upper: float = 10.0
    eps: float = 0.05
    path: str = "paper"  # "paper": straight, fillet, circle from rest at the centre; "circle": the circle only
    circle_centre: tuple[float, float] = (5.0, 5.0)
    circle_radius: float = 4.9
    speed: float = 1.0  # cruise speed along the path
    fillet_radius: float = 2.0  # "paper" path: the arc from the straight segment onto the circle (not published)
    path_acceleration: float = 0.5  # "paper" path: from rest to `speed` on the straight segment
    tracking_position_gain: float = 3.0  # k_p (1/s²) of the "paper" path's tracker
    tracking_velocity_gain: float = 1.0  # k_d (1/s)
    tracking_acceleration_bound: float = 1.0  # the tracker's clip per axis (the filter's U stays ±control_bound)
    radial_gain: float = 1.0  # "circle" controller: 1/s, desired radial speed per metre of radial error
    velocity_gain: float = 4.0  # "circle" controller: 1/s, acceleration per m/s of velocity error
    initial_offset: float = 0.1  # std of the initial position offset from the path's start (m)
    attack_velocity_weight: float = 1.0  # PGD's weight on v̂ staying at the clean estimate's (0: position only)
    pgd_iterations: int = 30
    pgd_step_fraction: float = 0.25  # PGD step = fraction · ε
    position_grid_lower: float = -1.0
    position_grid_upper: float = 11.0
    velocity_grid_bound: float = 6.0
    grid_nodes: tuple[int, int] = (61, 61)  # 0.2 m × 0.2 m/s
    num_controls: int = 21
    solver_tolerance: float = 1e-4
    # "axes": each axis's DP inflates its successor boxes by (m, m/s) on each side (SolverConfig.successor_margin;
    # 0.15 of a cell), so that `guardian certify landmarks` certifies {V >= 0}
    solver_margin: tuple[float, float] = (0.03, 0.03)
    value_function: str = "axes"  # "axes": a 2-D V and a scalar filter per axis; "joint": one 4-D V, the 2-input filter
    joint_grid_nodes: tuple[int, int] = (17, 17)  # "joint": (positions, velocities) per axis: 0.75 m × 0.75 m/s, 17⁴ nodes
    joint_num_controls: int = 5  # "joint": per input, of the DP's and the filter's coarse 5² control lattice
    joint_certificate: bool = False  # "joint": attach the invariance certificate (costly in 4-D; landmarks_joint)
    analysis_nodes: int = 40  # positions per axis of the κ / vol(X̄) grid (cell centres)
    calibration_domain: str = "constrain"  # "constrain": V's safe set is the square ∩ the estimators' calibration
    # domain (landmarks_domain); "report": the square alone, metrics record how much of Ω* the domain covers
    estimator_seed: int = 0
    estimator_hidden: tuple[int, ...] = (256, 256)  # the committed weights; (256, 256, 256): the authors'
    estimator_training_noise: float = 0.01  # std of training range noise (m); 0.1: the authors'
    bound_method: str = "crown"  # verification method of X̄ on every step (guardian.verify.JITTABLE_METHODS)
    refine_method: str | None = None  # tighter method for the steps that would intervene ("alpha-crown", "bab")
    refine_rounds: int = 4  # "bab" budget per output bound: rounds × batch subdomains
    refine_batch: int = 8
    refine_tolerance: float = 0.001  # "bab" stops once within this fraction of CROWN's width of the exact range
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
                "num_controls", "solver_tolerance", "solver_margin"]
        return {"system": "double_integrator_axis", **{k: getattr(self, k) for k in keys}}

    def training_config(self, layout: str) -> TrainingConfig:
        """Returns the estimator training config of `layout` (the committed weights use the defaults)."""
        return TrainingConfig(layout=layout, seed=self.estimator_seed, sampling_time=self.sampling_time,
                              control_bound=self.control_bound, hidden=tuple(self.estimator_hidden),
                              training_noise=self.estimator_training_noise)


def quick(config: LandmarksConfig) -> LandmarksConfig:
    """Returns a small version of `config` for tests and smoke runs: four trajectories past the first
    edge the paper's path comes within 0.1 m of (the top one, at 11.7 s)."""
    return dataclasses.replace(config, num_trajectories=4, duration=15.0, analysis_nodes=8, latency_repeats=20)


def circle_config(config: LandmarksConfig) -> LandmarksConfig:
    """Returns `config` on this project's earlier experiment: the circle controller on a circle of
    radius 3.5 m (1.5 m from every edge) for 25 s."""
    return dataclasses.replace(config, path="circle", circle_radius=3.5, duration=25.0)
