"""The runway scenario's cameras and estimators: the procedural camera with the shipped estimator, the
published generator with TinyTaxiNet, their calibrations and error draws, and the bounder wrapper that
turns the estimator's degrees into the filter's radians."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from guardian import nn
from guardian.nn import published
from guardian.nn.published import GENERATOR_FILE, TINY_TAXINET_FILE
from guardian.error_model import BandedBounder
from guardian.scenarios import taxinet_errors
from guardian.scenarios.taxinet_train import DATA_DIR, TrainingConfig
from guardian.sensors.cell_bounder import CellBounder
from guardian.sensors.cell_table import cached_cell_table
from guardian.sensors.runway_camera import CameraConfig, GanCamera, observe as render_observe
from guardian.sensors.sensor_model import SensorModel
from guardian.sets import Box

if TYPE_CHECKING:
    from guardian.scenarios.taxinet_config import TaxinetConfig

DEVELOPMENT_MODELS_DIR = Path(__file__).resolve().parents[3] / ".." / "shared" / "models"  # beside a checkout
DEGREES_TO_RADIANS = np.array([1.0, math.pi / 180.0], dtype=np.float32)


@dataclass(frozen=True, eq=False)
class HeadingInRadians:
    """A StateBounder for the loop from one whose outputs are [p_y (m), θ (deg)]: θ in radians."""

    bounder: BandedBounder

    @property
    def method(self) -> str:
        """Returns the verification method of the wrapped bounder."""
        return self.bounder.method

    @property
    def miss_probability(self) -> float:
        """Returns δ of the wrapped bounder's error model."""
        return self.bounder.miss_probability

    def estimate(self, observation):
        return self.bounder.estimate(observation) * DEGREES_TO_RADIANS

    def bounds(self, observation, eps):
        box = self.bounder.bounds(observation, eps)
        return Box.tree_unflatten(None, (box.lower * DEGREES_TO_RADIANS, box.upper * DEGREES_TO_RADIANS))


def models_dir(config: TaxinetConfig) -> Path:
    """Returns the folder of the published NNet files: `models_dir` if set, else the cache's (`guardian models`
    fills it), else a development checkout's ../shared/models; raises ValueError where they are absent."""
    if config.models_dir:
        folder = Path(config.models_dir)
    else:
        folder = next((f for f in (published.models_folder(), DEVELOPMENT_MODELS_DIR) if not published.missing(f)),
                      published.models_folder())
    absent = [name for name in (GENERATOR_FILE, TINY_TAXINET_FILE) if not (folder / name).is_file()]
    if absent:
        raise ValueError(f"--camera gan needs {absent} in {folder.resolve()}: run `guardian models` to fetch the "
                         "published files into the cache, or set --models-dir to a folder holding them")
    return folder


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


def error_draw_function(config: TaxinetConfig, estimator: nn.Network):
    """Returns draw(num, seed) -> (true [p_y m, θ deg], estimates), each (num, 2), for the config's camera."""
    if config.camera == "gan":
        generator = nn.load(models_dir(config) / GENERATOR_FILE)
        return lambda num, seed: gan_samples(config, generator, estimator, jax.random.PRNGKey(seed), num,
                                             config.gan_calibration_heading)
    return lambda num, seed: taxinet_errors.error_draw(num, seed, config.estimator)


def generator_sensor_model(config: TaxinetConfig, generator: nn.Network) -> SensorModel:
    """Returns the published generator as a SensorModel: z in ±gan_latent_bound, s = [p_y (m), θ (deg)] over the
    generator's own input clip (±11 m, ±30°, so states beyond it observe as its boundary), pixels in [0, 1]."""
    clip = generator.layers[0]
    lower, upper = np.asarray(clip.lower, float), np.asarray(clip.upper, float)
    bound = config.gan_latent_bound
    return SensorModel(generator, (-bound, -bound), (bound, bound), lower[2:], upper[2:], 0.0, 1.0)


def camera_model_bounder(config: TaxinetConfig, estimator: nn.Network, cache_dir=None) -> tuple:
    """Returns (HeadingInRadians(CellBounder), record): X̄ from the generator's cell table (cached), and what it
    rests on, for metrics.json. Needs --camera gan."""
    if config.camera != "gan":
        raise ValueError("error_model 'camera-model' needs camera 'gan' (the camera must be the generator network)")
    if config.refine_method is not None:
        raise ValueError("error_model 'camera-model' has no refinement (refine_method must be None)")
    generator = nn.load(models_dir(config) / GENERATOR_FILE)
    sensor = generator_sensor_model(config, generator)
    table, cached = cached_cell_table("taxinet-gan", sensor, None, cache_dir, counts=config.camera_model_cells,
                                      noise_splits=config.camera_model_noise_splits,
                                      rounds=config.camera_model_rounds, batch=config.camera_model_batch)
    bounder = CellBounder(table, estimator, block=config.camera_model_block, max_blocks=config.camera_model_max_blocks)
    record = {"source": "camera model", "sound": True, "model": "camera-model",
              "table": {"cells": list(table.counts), "cell_width_m_deg": table.cell_width.tolist(),
                        "noise_splits": config.camera_model_noise_splits, "rounds": config.camera_model_rounds,
                        "batch": config.camera_model_batch, "cached": cached,
                        "build_seconds": table.metadata.get("build_seconds"),
                        "bytes": int(table.observation_lower.nbytes + table.observation_upper.nbytes),
                        "median_pixel_width": float(np.median(table.observation_upper - table.observation_lower))},
              "rounding_allowance": bounder.rounding,
              "premises": ["the camera is the generator (float32 within the rounding allowance of its real value)",
                           f"the latent z within ±{config.gan_latent_bound}", "the attack within ε (‖ỹ − y‖∞ <= ε)"]}
    return HeadingInRadians(bounder), record
