"""Large held-out draws of the render estimator's error, for calibrating e with a stated miss probability.

A draw renders `num` images of states uniform in the calibrated region (|p_y| <= 10 m, |θ| <=
30°, p_x in [0, 2000] m, fresh camera noise each) and records the true [p_y (m), θ (deg)] and the
estimate. It is computed in chunks of `CHUNK` images, each seeded by (seed, chunk index) and kept
in the artefact cache, so a draw of 10⁶ images can be extended or resumed and is bit-for-bit the
same wherever it runs.

`error_bands` turns a draw into the run's error model (`guardian.error_model.ErrorBands`): one
bound ("global") or one per band of the true heading ("bands"), each at the config's miss
probability δ, over the whole draw ("runway") or over its states in Ω* ("safe-set"); or one per cell
of the grid `error_cells` over the true (p_y, θ) ("cells"), each on a stratified draw of its own
(`cell_draw`: `samples_per_cell` images uniform in the cell, seeded by (seed, cell, chunk)). For the render
camera the models of the default settings are shipped in guardian/data/taxinet/error_models.json
(keyed by every setting that determines them, V's hash for "safe-set"), so a run needs no draw;
other settings are computed from the (cached) draw.

`python -m guardian.scenarios.taxinet_study` draws, ships and compares them.
"""

from __future__ import annotations

import dataclasses
import io
import json
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from guardian import cache, nn
from guardian.files import write_atomic
from guardian.error_model import ErrorBands, calibrate_bands
from guardian.nn.calibrate import ErrorCalibration, calibrate_error, samples_for_miss_probability
from guardian.progress import progress
from guardian.scenarios.taxinet_train import DATA_DIR, TrainingConfig, sample_states, targets_of
from guardian.sensors.runway_camera import CameraConfig, observe_batch

CHUNK = 10_000  # images per cached chunk
SHIPPED = DATA_DIR / "error_models.json"
ERROR_MODELS = ("held-out", "global", "bands", "cells", "camera-model")  # camera-model: guardian.scenarios.taxinet_camera
ERROR_REGIONS = ("runway", "safe-set")


def region_config() -> TrainingConfig:
    """Returns the sampling settings of a draw: the training ranges with |p_y| <= the calibrated 10 m."""
    training = TrainingConfig()
    return dataclasses.replace(training, cross_track_range=training.calibration_cross_track)


def load_estimator(estimator: str) -> tuple[nn.Network, CameraConfig]:
    """Returns the render estimator `estimator` (a file in guardian/data/taxinet/) and its camera."""
    net, metadata = nn.load_native(DATA_DIR / estimator)
    return net, CameraConfig(**metadata["camera_config"])


def cell_states(key: jax.Array, num: int, cell: tuple[tuple[float, float], tuple[float, float]]) -> np.ndarray:
    """Returns `num` plant states [p_x (m), p_y (m), θ (rad)] uniform in the cell ((p_y m), (θ deg)) of
    the grid, p_x uniform in the training range, shape (num, 3)."""
    (y_low, y_high), (h_low, h_high) = cell
    k1, k2, k3 = jax.random.split(key, 3)
    p_x = jax.random.uniform(k1, (num,), minval=0.0, maxval=TrainingConfig().down_track_range)
    p_y = jax.random.uniform(k2, (num,), minval=y_low, maxval=y_high)
    heading = jax.random.uniform(k3, (num,), minval=h_low, maxval=h_high)
    return np.asarray(jnp.stack([p_x, p_y, jnp.deg2rad(heading)], axis=1))


def _chunk(net: nn.Network, camera: CameraConfig, seed: int, index: int, estimator: str,
           cell: tuple | None = None, cell_index: int = 0) -> np.ndarray:
    """Returns chunk `index` of the draw `seed`: rows [p_y, θ (deg), p̂_y, θ̂ (deg)], shape (CHUNK, 4);
    of states uniform in `region_config()`, or in `cell` ((p_y m), (θ deg)) of a stratified draw."""
    settings = {"estimator": estimator, "seed": seed, "index": index, "chunk": CHUNK,
                "camera": dataclasses.asdict(camera), "region": dataclasses.asdict(region_config())}
    if cell is not None:
        settings = {**settings, "cell": [list(map(float, c)) for c in cell], "cell_index": cell_index}
    path = cache.cache_dir() / "taxinet_errors" / f"{cache.config_key(settings)}.npy"
    if path.exists():
        return np.load(path)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), index)
    if cell is not None:
        key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), 1_000_000 + cell_index), index)
    k_state, k_noise = jax.random.split(key)
    states = sample_states(k_state, CHUNK, region_config()) if cell is None else cell_states(k_state, CHUNK, cell)
    observations = observe_batch(jnp.asarray(states), jax.random.split(k_noise, CHUNK), camera)
    estimates = np.asarray(jax.jit(lambda y: nn.forward(net, y))(observations))
    rows = np.concatenate([targets_of(states), estimates], axis=1).astype(np.float32)
    buffer = io.BytesIO()
    np.save(buffer, rows)
    write_atomic(path, buffer.getvalue())
    return rows


def error_draw(num: int, seed: int, estimator: str = "estimator_certified.npz") -> tuple[np.ndarray, np.ndarray]:
    """Returns (true [p_y m, θ deg], estimates), each (num, 2), of draw `seed` (num rounded up to CHUNK)."""
    net, camera = load_estimator(estimator)
    chunks = -(-num // CHUNK)
    rows = np.concatenate([_chunk(net, camera, seed, i, estimator)
                           for i in progress(range(chunks), f"error draw {seed}", total=chunks)])
    return rows[:, :2], rows[:, 2:]


def cells_of(edges) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """Returns the cells ((p_y m), (θ deg)) of the grid `edges` = (p_y edges, θ edges), in C order."""
    return [((edges[0][i], edges[0][i + 1]), (edges[1][j], edges[1][j + 1]))
            for i in range(len(edges[0]) - 1) for j in range(len(edges[1]) - 1)]


def cell_draw(num_per_cell: int, seed: int, edges, estimator: str = "estimator_certified.npz") -> tuple:
    """Returns (true [p_y m, θ deg], estimates), each (C·num, 2), of the stratified draw `seed`: `num_per_cell`
    (rounded up to CHUNK) states uniform in each cell of the grid `edges` = (p_y edges, θ edges), cell by cell."""
    net, camera = load_estimator(estimator)
    chunks = -(-num_per_cell // CHUNK)
    cells = cells_of(edges)
    work = [(c, cell, i) for c, cell in enumerate(cells) for i in range(chunks)]
    rows = np.concatenate([_chunk(net, camera, seed, i, estimator, cell, c)
                           for c, cell, i in progress(work, f"cell draw {seed}", total=len(work))])
    return rows[:, :2], rows[:, 2:]


def samples_per_cell(config) -> int:
    """Returns the images drawn per cell of the "cells" model: the fewest whose maximum meets
    `miss_probability` over the two outputs, rounded up to whole chunks."""
    return -(-samples_for_miss_probability(config.miss_probability, 2) // CHUNK) * CHUNK


def model_key(config, value_hash: str | None) -> dict:
    """Returns every setting that determines a drawn error model (the shipped file's key)."""
    if config.error_model == "cells":
        keys = ["camera", "estimator", "error_model", "miss_probability", "error_cells", "error_seed"]
        cells = (len(config.error_cells[0]) - 1) * (len(config.error_cells[1]) - 1)
        return {**{k: getattr(config, k) for k in keys}, "draw": "stratified", "chunk": CHUNK,
                "error_samples": cells * samples_per_cell(config)}  # the stratified draw's total
    keys = ["camera", "estimator", "error_model", "error_region", "miss_probability", "heading_bands",
            "error_samples", "error_seed"]
    return {**{k: getattr(config, k) for k in keys}, "value_function": value_hash if config.error_region ==
            "safe-set" else None, "chunk": CHUNK}


def in_safe_set(value_fn, true_m_deg: np.ndarray) -> np.ndarray:
    """Returns whether each true state [p_y m, θ deg] (N, 2) lies in Ω* = {V >= 0} (off the grid: no)."""
    states = jnp.asarray(np.stack([true_m_deg[:, 0], np.deg2rad(true_m_deg[:, 1])], 1), jnp.float32)
    return np.asarray(jax.jit(jax.vmap(value_fn.interpolate))(states) >= 0.0)


def fit(config, true: np.ndarray, estimates: np.ndarray, members: np.ndarray | None = None) -> ErrorBands:
    """Returns the config's error model fitted to a draw (true, estimates in m, deg; `members`: the cell
    each sample was drawn in, for "cells")."""
    if config.error_model == "cells":
        return calibrate_bands(true, estimates, (0, 1), config.error_cells, miss_probability=config.miss_probability,
                               members=members)
    if config.error_model == "global":
        return ErrorBands.single(calibrate_error(true, estimates, miss_probability=config.miss_probability))
    if config.error_model == "bands":
        return calibrate_bands(true, estimates, 1, config.heading_bands, miss_probability=config.miss_probability)
    raise ValueError(f"error_model must be one of {ERROR_MODELS}, got {config.error_model!r}")


def error_bands(config, calibration: dict, draw: Callable[[int, int], tuple], value_fn) -> tuple[ErrorBands, str]:
    """Returns (the config's error model, where it came from: "held-out", "set by hand", "shipped" or "drawn").

    `calibration` is the estimator's own record, `draw(num, seed)` returns (true, estimates) of a fresh
    draw, `value_fn` is V (used for "safe-set"). A hand-set `estimator_error` overrides everything and
    has no miss probability (δ = 1). `value_fn` may be None unless the region is "safe-set"."""
    if config.estimator_error is not None:
        hand_set = ErrorCalibration(np.asarray(config.estimator_error, float), 0, 1.0, 0.0)
        return ErrorBands.single(hand_set), "set by hand"
    if config.error_model == "held-out":
        return ErrorBands.single(ErrorCalibration.from_dict(calibration)), "held-out"
    if config.error_region not in ERROR_REGIONS:
        raise ValueError(f"error_region must be one of {ERROR_REGIONS}, got {config.error_region!r}")
    if config.error_model == "cells" and (config.camera != "render" or config.error_region != "runway"):
        raise ValueError("error_model 'cells' needs camera 'render' and error_region 'runway' (its cells are its region)")
    key = cache.config_key(model_key(config, value_fn.hash if config.error_region == "safe-set" else None))
    shipped = json.loads(SHIPPED.read_text()) if SHIPPED.exists() else {}
    if key in shipped:
        return ErrorBands.from_dict(shipped[key]["model"]), "shipped"
    if config.error_model == "cells":
        num = samples_per_cell(config)
        true, estimates = cell_draw(num, config.error_seed, config.error_cells, config.estimator)
        return fit(config, true, estimates, np.repeat(np.arange(len(true) // num), num)), "drawn"
    true, estimates = draw(config.error_samples, config.error_seed)
    if config.error_region == "safe-set":
        inside = in_safe_set(value_fn, true)
        true, estimates = true[inside], estimates[inside]
    return fit(config, true, estimates), "drawn"


def miss_rate(bands: ErrorBands, true: np.ndarray, estimates: np.ndarray) -> dict:
    """Returns how often the true state [p_y m, θ deg] lies outside X̄ built from the exact estimate
    (no attack: [l, u] = {x̂}) over a fresh draw, beside the model's δ."""
    sets = jax.jit(jax.vmap(lambda x_hat: bands.state_set(x_hat, x_hat)))(jnp.asarray(estimates, jnp.float32))
    lower, upper = np.asarray(sets.lower), np.asarray(sets.upper)
    missed = ~np.all((true >= lower - 1e-5) & (true <= upper + 1e-5), axis=1)
    cells, held = (np.asarray(a) for a in jax.jit(jax.vmap(bands.explains))(jnp.asarray(true, jnp.float32),
                                                                            jnp.asarray(estimates, jnp.float32)))
    per_cell = [{"samples": int((cells == c).sum()), "misses": int((~held & (cells == c)).sum()),
                 "miss_probability": float(d)} for c, d in enumerate(bands.miss_probabilities)]
    return {"samples": int(len(true)), "misses": int(missed.sum()), "rate": float(missed.mean()),
            "miss_probability": bands.miss_probability, "outside_cells": int((cells < 0).sum()),
            "cell_misses": int((~held & (cells >= 0)).sum()), "per_cell": per_cell}
