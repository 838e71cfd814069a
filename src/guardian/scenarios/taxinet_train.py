"""Training of the project's TinyTaxiNet-style estimator on images from the procedural camera.

Run `python -m guardian.scenarios.taxinet_train [--certified] [--out DIR]` to rebuild the weights
shipped in guardian/data/taxinet/. States are drawn uniformly over |p_y| <= 12 m, |θ| <= 30°,
p_x ∈ [0, 2000) m (the centreline dashes repeat every 20 m), each rendered with its own noise
key. The network has TinyTaxiNet's architecture (128-16-8-8-2, ReLU; outputs p_y in m and θ in
degrees) and is fit by `guardian.nn.train_regression`; its error bound e_x̂ is calibrated on
held-out images with `guardian.nn.calibrate_error`, and the width of the CROWN box at the
attack budget is measured on the same held-out images. The calibration uses the held-out
images with |p_y| <= 10 m (the runway, where Theorem 1 needs x_t ∈ X̄_t); beyond the edge the
runway leaves the view and the error grows. `--certified` adds the IBP width penalty of
certified training in a second phase.

The shipped files were trained by this command at commit e1876a8 (seed 0), where it reproduces
them exactly; later code orders the IBP penalty's float operations differently, so a re-run now
gives another network of the same recipe (docs/taxinet.md: how much the runway result varies).
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from guardian import cache, nn
from guardian.files import write_atomic
from guardian.sensors.runway_camera import CameraConfig, observe_batch
from guardian.sets import Box
from guardian.verify import crown_bounds

DATA_DIR = Path(__file__).resolve().parents[1] / "data" / "taxinet"
LAYER_SIZES = (128, 16, 8, 8, 2)


@dataclass(frozen=True)
class TrainingConfig:
    """Data set sizes and ranges, optimizer settings, the certified-training penalty, seed."""

    num_train: int = 30_000
    num_calibration: int = 10_000
    cross_track_range: float = 12.0  # m
    heading_range_deg: float = 30.0
    down_track_range: float = 2000.0  # m
    steps: int = 30_000
    batch_size: int = 256
    learning_rate: float = 1e-3
    penalty_weight: float = 0.0  # 0: plain regression; > 0: second phase with the IBP width penalty
    penalty_steps: int = 30_000
    penalty_learning_rate: float = 5e-4
    eps: float = 0.021  # attack budget used for the penalty and the reported CROWN widths
    quantile: float = 1.0
    calibration_cross_track: float = 10.0  # e_x̂ is calibrated where it is used: on the runway
    seed: int = 0


def sample_states(key: jax.Array, num: int, config: TrainingConfig) -> np.ndarray:
    """Returns `num` plant states [p_x (m), p_y (m), θ (rad)] drawn uniformly, shape (num, 3)."""
    k1, k2, k3 = jax.random.split(key, 3)
    p_x = jax.random.uniform(k1, (num,), minval=0.0, maxval=config.down_track_range)
    p_y = jax.random.uniform(k2, (num,), minval=-config.cross_track_range, maxval=config.cross_track_range)
    heading = jax.random.uniform(k3, (num,), minval=-config.heading_range_deg, maxval=config.heading_range_deg)
    return np.asarray(jnp.stack([p_x, p_y, jnp.deg2rad(heading)], axis=1))


def targets_of(states: np.ndarray) -> np.ndarray:
    """Returns the estimator's targets [p_y (m), θ (deg)] of plant states (N, 3), shape (N, 2)."""
    return np.stack([states[:, 1], np.rad2deg(states[:, 2])], axis=1)


def make_dataset(key: jax.Array, num: int, config: TrainingConfig, camera: CameraConfig):
    """Returns (observations (num, 128), targets (num, 2)) rendered by the procedural camera,
    cached in the artefact cache under the sampling settings, camera and key."""
    ranges = ["cross_track_range", "heading_range_deg", "down_track_range"]
    settings = {"num": num, "key": np.asarray(key).tolist(), "camera": dataclasses.asdict(camera),
                **{name: getattr(config, name) for name in ranges}}
    path = cache.cache_dir() / "taxinet_datasets" / f"{cache.config_key(settings)}.npz"
    if path.exists():
        with np.load(path) as data:
            return data["observations"], data["targets"]
    k_state, k_noise = jax.random.split(key)
    states = sample_states(k_state, num, config)
    observations = np.asarray(observe_batch(jnp.asarray(states), jax.random.split(k_noise, num), camera))
    buffer = io.BytesIO()
    np.savez(buffer, observations=observations, targets=targets_of(states))
    write_atomic(path, buffer.getvalue())
    return observations, targets_of(states)


def crown_widths(net: nn.Network, observations, eps: float) -> np.ndarray:
    """Returns the CROWN box widths over the eps-boxes of the observations, shape (N, 2)."""
    def width(y):
        return crown_bounds(net, Box.tree_unflatten(None, (y - eps, y + eps))).width
    return np.asarray(jax.lax.map(jax.vmap(width), jnp.asarray(observations).reshape(-1, 100, net.input_size))
                      ).reshape(-1, net.output_size)


def width_summary(widths: np.ndarray) -> dict:
    """Returns percentiles (5, 25, 50, 75, 95, max) of the widths per output [p_y m, θ deg]."""
    levels = [5, 25, 50, 75, 95, 100]
    return {name: {f"p{q}": float(np.percentile(widths[:, i], q)) for q in levels}
            for i, name in enumerate(["cross_track_m", "heading_deg"])}


def train(config: TrainingConfig, camera: CameraConfig = CameraConfig()) -> tuple[nn.Network, dict]:
    """Returns (trained estimator, metadata with calibration, widths, losses and the configs)."""
    key = jax.random.PRNGKey(config.seed)
    k_train, k_cal, k_init = jax.random.split(key, 3)
    start = time.perf_counter()
    inputs, targets = make_dataset(k_train, config.num_train, config, camera)
    cal_inputs, cal_targets = make_dataset(k_cal, config.num_calibration, config, camera)
    render_time = time.perf_counter() - start
    net = nn.init_mlp(k_init, LAYER_SIZES,
                      input_normalization=(inputs.mean(0), inputs.std(0) + 1e-3),
                      output_normalization=(targets.mean(0), targets.std(0)))
    start = time.perf_counter()
    net, history = nn.train_regression(net, inputs, targets, steps=config.steps, batch_size=config.batch_size,
                                       learning_rate=config.learning_rate, seed=config.seed)
    losses = {"mse": float(history["mse"][-1000:].mean())}
    if config.penalty_weight > 0:
        net, history = nn.train_regression(
            net, inputs, targets, steps=config.penalty_steps, batch_size=config.batch_size,
            learning_rate=config.penalty_learning_rate, seed=config.seed + 1,
            verified_penalty={"eps": config.eps, "weight": config.penalty_weight, "method": "ibp"})
        losses.update(certified_mse=float(history["mse"][-1000:].mean()),
                      certified_ibp_width=float(history["penalty"][-1000:].mean()))
    train_time = time.perf_counter() - start
    on_runway = np.abs(cal_targets[:, 0]) <= config.calibration_cross_track
    cal_inputs, cal_targets = cal_inputs[on_runway], cal_targets[on_runway]
    estimates = np.asarray(nn.forward(net, jnp.asarray(cal_inputs)))
    calibration = nn.calibrate_error(cal_targets, estimates, quantile=config.quantile)
    errors = np.abs(estimates - cal_targets)
    metadata = {
        "architecture": list(LAYER_SIZES),
        "outputs": ["cross_track_m", "heading_deg"],
        "calibration": calibration.as_dict(),
        "calibration_error_percentiles": {f"p{q}": np.percentile(errors, q, axis=0).tolist()
                                          for q in (50, 90, 99, 99.9, 100)},
        "crown_width_at_eps": {"eps": config.eps,
                               **width_summary(crown_widths(net, cal_inputs[:2000], config.eps))},
        "losses": losses,
        "times_s": {"render": render_time, "train": train_time},
        "training_config": dataclasses.asdict(config),
        "camera_config": dataclasses.asdict(camera),
    }
    return net, metadata


SAMPLE_STATES = {"centre": (200.0, 0.0, 0.0), "right_of_centre": (203.0, -5.0, 0.0),
                 "turned_left": (206.0, 4.0, 15.0), "off_runway": (209.0, -11.0, -20.0)}


def save_sample_images(folder: Path, camera: CameraConfig = CameraConfig()) -> list[Path]:
    """Writes taxinet_<name>.png (the 128×256 render) and taxinet_<name>_8x16.png (the estimator's
    input, enlarged 8×) for each of SAMPLE_STATES ([p_x m, p_y m, θ deg]); returns the paths."""
    import matplotlib.pyplot as plt
    from guardian.sensors.runway_camera import downsample, render

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, (name, (p_x, p_y, heading)) in enumerate(SAMPLE_STATES.items()):
        image = render(jnp.array([p_x, p_y, np.deg2rad(heading)]), jax.random.PRNGKey(k), camera)
        small = np.kron(np.asarray(downsample(image)).reshape(8, 16), np.ones((8, 8)))
        for suffix, data in (("", np.asarray(image)), ("_8x16", small)):
            paths.append(folder / f"taxinet_{name}{suffix}.png")
            plt.imsave(paths[-1], data, cmap="gray", vmin=0.0, vmax=1.0)
    return paths


def main(argv: list[str] | None = None) -> None:
    """Trains the estimator (plain, or with --certified the IBP penalty) and saves it with metadata."""
    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--certified", action="store_true", help="add the IBP width penalty phase")
    parser.add_argument("--penalty-weight", type=float, default=0.05)
    parser.add_argument("--num-train", type=int, default=TrainingConfig.num_train)
    parser.add_argument("--steps", type=int, default=TrainingConfig.steps)
    parser.add_argument("--seed", type=int, default=TrainingConfig.seed)
    parser.add_argument("--out", default=str(DATA_DIR))
    parser.add_argument("--samples", default=None, help="only write sample images to this folder")
    args = parser.parse_args(argv)
    if args.samples:
        print("\n".join(str(p) for p in save_sample_images(Path(args.samples))))
        return
    config = TrainingConfig(num_train=args.num_train, steps=args.steps, seed=args.seed,
                            penalty_weight=args.penalty_weight if args.certified else 0.0)
    net, metadata = train(config)
    name = "estimator_certified.npz" if args.certified else "estimator.npz"
    path = nn.save(net, Path(args.out) / name, metadata=metadata)
    print(f"wrote {path}")
    print({k: metadata[k] for k in ("calibration", "crown_width_at_eps", "losses", "times_s")})


if __name__ == "__main__":
    main()
