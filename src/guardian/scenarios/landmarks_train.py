"""Training and calibration of the landmark example's range-based state estimator L_θ.

Data: the double integrator flown along random smooth references (sums of sinusoids, tracked
by a saturated PD law) with random piecewise-constant control kicks, so that the samples cover
full-authority control switches like a filter's interventions. Each sample is the history
[y_t, y_{t−1}, y_{t−2}] (12 ranges, m; 3L for a custom layout of L landmarks) and the true state x_t (4,).

Model: a 12 → 256 → 256 → 4 ReLU MLP with frozen input/output standardization, trained by Adam
(`guardian.nn.train_regression`) on ranges with Gaussian noise (std `training_noise`, m). The
error bound e_x̂ is calibrated (`guardian.nn.calibrate_error`) on held-out trajectories measured
like the closed loop measures them (noise-free ranges), restricted to the operating domain
(positions within 0.5 m of the square, speeds per axis <= 4 m/s), then checked on a separate
test set. Training runs in stages of decreasing learning rate. The calibration records its state
domain: the bounding box of the calibration states (the draw's speeds stay within about 3.1-3.3 m/s
per axis, inside the 4 m/s the restriction allows); `recover_domain` rebuilds it from the config
for a model whose metadata lacks it.

Committed weights: src/guardian/data/landmarks/<layout>.npz in the project's network format,
with the training config, the calibration and the test coverage in its metadata. Rebuild them
with `python -m guardian.scenarios.landmarks_train --layout both`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from guardian import cache, draws, nn
from guardian.range_sensor import HISTORY_LENGTH, LAYOUTS, history_observation, landmarks
from guardian.systems.double_integrator import double_integrator

log = logging.getLogger(__name__)

DATA_DIR = Path(__file__).resolve().parents[1] / "data" / "landmarks"
NUM_SINUSOIDS = 3


@dataclass(frozen=True)
class TrainingConfig:
    """How one layout's estimator is made: data, network, optimizer and calibration settings."""

    layout: str = "square"
    seed: int = 0
    sampling_time: float = 0.1
    control_bound: float = 5.0
    steps_per_trajectory: int = 100
    num_train_trajectories: int = 800
    num_calibration_trajectories: int = 200
    num_test_trajectories: int = 200
    reference_amplitude: float = 3.5  # m, summed over the sinusoids of one axis
    max_angular_frequency: float = 1.0  # rad/s of the fastest reference sinusoid
    position_feedback: float = 4.0  # PD gains of the data-generating tracker (1/s², 1/s)
    velocity_feedback: float = 4.0
    kick_probability: float = 0.15  # per step, chance that the control kick changes
    kick_fraction: float = 0.5  # chance that a new kick is nonzero (uniform in ±control_bound)
    training_noise: float = 0.01  # std of range noise in the training inputs (m)
    hidden: tuple[int, ...] = (256, 256)
    train_steps: tuple[int, ...] = (15000, 5000)  # Adam steps per stage
    learning_rates: tuple[float, ...] = (1e-3, 1e-4)  # one per stage (a step decay)
    batch_size: int = 256
    operating_position: tuple[float, float] = (-0.5, 10.5)  # calibration domain of p_x, p_y (m)
    operating_speed: float = 4.0  # and of |v_x|, |v_y| (m/s)
    quantile: float = 1.0
    margin_fraction: float = 0.1  # e_x̂ = quantile error · (1 + margin_fraction)

    def as_dict(self) -> dict:
        """Returns the config as a JSON-able dict (tuples as lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


def _reference(key, config: TrainingConfig, duration: float):
    """Returns t ↦ (r(t), ṙ(t)) (2,) each: a random sum of sinusoids per axis inside the square."""
    k_centre, k_amp, k_freq, k_phase = jax.random.split(key, 4)
    centre = jax.random.uniform(k_centre, (2,), minval=2.0, maxval=8.0)
    weights = jax.random.dirichlet(k_amp, jnp.ones(NUM_SINUSOIDS), (2,)).T  # (K, 2), columns sum to 1
    amplitude = config.reference_amplitude * weights * draws.uniform(k_amp, (1, 2))
    omega = draws.uniform(k_freq, (NUM_SINUSOIDS, 2), 0.05, config.max_angular_frequency)
    phase = draws.uniform(k_phase, (NUM_SINUSOIDS, 2), maxval=2 * jnp.pi)

    def reference(t):
        position = centre + jnp.sum(amplitude * jnp.sin(omega * t + phase), axis=0)
        velocity = jnp.sum(amplitude * omega * jnp.cos(omega * t + phase), axis=0)
        return jnp.clip(position, -0.5, 10.5), velocity

    return reference


def simulate_trajectory(key, config: TrainingConfig) -> jax.Array:
    """Returns the true states of one data trajectory, shape (steps_per_trajectory + 2, 4)."""
    plant = double_integrator(config.sampling_time, config.control_bound)
    k_ref, k_x0, k_v0, k_run = jax.random.split(key, 4)
    num_steps = config.steps_per_trajectory + HISTORY_LENGTH - 1
    reference = _reference(k_ref, config, num_steps * config.sampling_time)
    p0, _ = reference(0.0)
    x0 = jnp.concatenate([p0 + 0.5 * jax.random.normal(k_x0, (2,)),
                          jax.random.uniform(k_v0, (2,), minval=-2.0, maxval=2.0)])
    bound = config.control_bound

    def step(carry, k):
        x, kick, key = carry
        key, k_switch, k_zero, k_value, k_dist = jax.random.split(key, 5)
        new_kick = jnp.where(jax.random.uniform(k_zero) < config.kick_fraction,
                             jax.random.uniform(k_value, (2,), minval=-bound, maxval=bound), 0.0)
        kick = jnp.where(jax.random.uniform(k_switch) < config.kick_probability, new_kick, kick)
        r, r_dot = reference(k * config.sampling_time)
        u = (config.position_feedback * (r - x[:2]) + config.velocity_feedback * (r_dot - x[2:]) + kick)
        u = jnp.clip(u, -bound, bound)
        x_next = plant.step(x, u, plant.sample_disturbance(k_dist))
        return (x_next, kick, key), x

    (x_last, _, _), states = jax.lax.scan(step, (x0, jnp.zeros(2), k_run), jnp.arange(num_steps))
    return jnp.concatenate([states, x_last[None]], axis=0)


def trajectory_samples(states: jax.Array, landmark_positions, noise_std: float, key) -> tuple:
    """Returns (histories (T, 12), states (T, 4)) from a trajectory's states (T + 2, 4), with
    Gaussian range noise of std `noise_std` (m) drawn once per measurement."""
    measurements = jax.vmap(lambda x: history_observation(x[None, :2], landmark_positions))(states)
    measurements = measurements + noise_std * draws.normal(key, measurements.shape)
    newest = jnp.arange(HISTORY_LENGTH - 1, states.shape[0])
    histories = jnp.concatenate([measurements[newest - lag] for lag in range(HISTORY_LENGTH)], axis=1)
    return histories, states[newest]


def dataset(key, config: TrainingConfig, num_trajectories: int, noise_std: float) -> tuple[np.ndarray, np.ndarray]:
    """Returns (inputs (N, 12), targets (N, 4)) from `num_trajectories` simulated trajectories."""
    landmark_positions = jnp.asarray(landmarks(config.layout))

    @jax.jit
    def one(key):
        k_sim, k_noise = jax.random.split(key)
        return trajectory_samples(simulate_trajectory(k_sim, config), landmark_positions, noise_std, k_noise)

    inputs, targets = jax.lax.map(one, jax.random.split(key, num_trajectories))
    return (np.asarray(inputs, np.float32).reshape(-1, inputs.shape[-1]),
            np.asarray(targets, np.float32).reshape(-1, targets.shape[-1]))


def operating_samples(config: TrainingConfig, inputs: np.ndarray, targets: np.ndarray) -> tuple:
    """Returns the samples whose state lies in the operating domain (where e_x̂ must hold)."""
    lo, hi = config.operating_position
    inside = (np.all((targets[:, :2] >= lo) & (targets[:, :2] <= hi), axis=1)
              & np.all(np.abs(targets[:, 2:]) <= config.operating_speed, axis=1))
    return inputs[inside], targets[inside]


def calibration_samples(config: TrainingConfig) -> tuple[np.ndarray, np.ndarray]:
    """Returns the calibration draw (inputs (N, 3L), true states (N, 4)): held-out noise-free
    trajectories restricted to the operating domain."""
    k_cal = jax.random.split(jax.random.PRNGKey(config.seed), 4)[1]
    return operating_samples(config, *dataset(k_cal, config, config.num_calibration_trajectories, 0.0))


def recover_domain(config: TrainingConfig) -> dict:
    """Returns the calibration's state domain (`nn.calibrate.domain_as_dict`: the bounding box of
    the calibration states) rebuilt from the config's draw."""
    states = calibration_samples(config)[1].astype(float)
    return {"lower": states.min(axis=0).tolist(), "upper": states.max(axis=0).tolist()}


def train_estimator(config: TrainingConfig) -> tuple[nn.Network, dict]:
    """Returns (network, metadata): the trained estimator and its training/calibration record."""
    start = time.perf_counter()
    k_train, k_cal, k_test, k_init = jax.random.split(jax.random.PRNGKey(config.seed), 4)
    inputs, targets = dataset(k_train, config, config.num_train_trajectories, config.training_noise)
    net = nn.init_mlp(k_init, (inputs.shape[1], *config.hidden, targets.shape[1]),
                      input_normalization=(inputs.mean(0), inputs.std(0)),
                      output_normalization=(targets.mean(0), targets.std(0)))
    for stage, (steps, rate) in enumerate(zip(config.train_steps, config.learning_rates)):
        net, history = nn.train_regression(net, inputs, targets, steps=steps, batch_size=config.batch_size,
                                           learning_rate=rate, seed=config.seed + stage)
    cal_inputs, cal_targets = calibration_samples(config)
    cal_estimates = np.asarray(net(cal_inputs))
    cal_errors = np.abs(cal_estimates - cal_targets)
    raw = nn.calibrate_error(cal_targets, cal_estimates, quantile=config.quantile)
    calibration = nn.calibrate_error(cal_targets, cal_estimates, quantile=config.quantile,
                                     margin=config.margin_fraction * raw.error)
    test_inputs, test_targets = operating_samples(config, *dataset(k_test, config, config.num_test_trajectories, 0.0))
    test_errors = np.abs(np.asarray(net(test_inputs)) - test_targets)
    metadata = {
        "training_config": config.as_dict(),
        "calibration": calibration.as_dict(),
        "calibration_max_error": cal_errors.max(0).tolist(),
        "calibration_holds_on_held_out": bool((cal_errors <= calibration.error).all()),
        "test": {"num_samples": int(test_errors.shape[0]),
                 "coverage": (test_errors <= calibration.error).mean(0).tolist(),
                 "max_error": test_errors.max(0).tolist(),
                 "rms_error": np.sqrt((test_errors**2).mean(0)).tolist()},
        "train": {"num_samples": int(inputs.shape[0]), "final_mse": float(history["mse"][-200:].mean()),
                  "seconds": time.perf_counter() - start},
    }
    return net, metadata


def model_path(layout: str, directory: Path = DATA_DIR) -> Path:
    """Returns the path of a layout's estimator file in `directory`."""
    return Path(directory) / f"{layout}.npz"


def load_or_train(config: TrainingConfig, cache_dir=None) -> tuple[nn.Network, dict, str]:
    """Returns (network, metadata, source): the committed weights when their training config
    equals `config`, else a cached retrained model, else a newly trained one (saved to the cache;
    a custom layout's file is named "custom" and told apart by the config's hash)."""
    named = config.layout in LAYOUTS
    name = config.layout if named else "custom"
    cached = cache.cache_dir(cache_dir) / "estimators" / f"landmarks-{name}-{cache.config_key(config.as_dict())}.npz"
    candidates = ((model_path(config.layout), "committed"),) if named else ()
    for path, source in (*candidates, (cached, "cache")):
        if path.exists():
            try:
                net, metadata = nn.load_native(path)
            except ValueError:
                continue
            if metadata.get("training_config") == config.as_dict():
                return net, with_domain(metadata, config), source
    log.info("training the %s-layout estimator (no committed or cached weights match the config)", config.layout)
    net, metadata = train_estimator(config)
    nn.save(net, cached, metadata=metadata)
    return net, metadata, "trained"


def with_domain(metadata: dict, config: TrainingConfig) -> dict:
    """Returns `metadata` with its calibration's state domain, recovered from the config's
    calibration draw (`recover_domain`) where the record lacks it."""
    if metadata["calibration"].get("domain") is not None:
        return metadata
    log.info("recovering the %s estimator's calibration domain from its calibration draw", config.layout)
    return {**metadata, "calibration": {**metadata["calibration"], "domain": recover_domain(config)}}


def calibration(metadata: dict) -> nn.ErrorCalibration:
    """Returns the ErrorCalibration recorded in an estimator's metadata."""
    return nn.ErrorCalibration.from_dict(metadata["calibration"])


def main(argv=None) -> int:
    """Trains the estimator of each requested layout and writes it to --out (the committed weights)."""
    parser = argparse.ArgumentParser(prog="python -m guardian.scenarios.landmarks_train")
    parser.add_argument("--layout", choices=["square", "triangle", "both"], default="both")
    parser.add_argument("--out", default=str(DATA_DIR))
    parser.add_argument("--seed", type=int, default=TrainingConfig.seed)
    args = parser.parse_args(argv)
    layouts = ["square", "triangle"] if args.layout == "both" else [args.layout]
    for layout in layouts:
        net, metadata = train_estimator(TrainingConfig(layout=layout, seed=args.seed))
        path = nn.save(net, model_path(layout, Path(args.out)), metadata=metadata)
        print(json.dumps({"path": str(path), **{k: metadata[k] for k in ("calibration", "test", "train")}}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
