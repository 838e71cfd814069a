"""The camera-model state bounder on the published generator: `python benchmarks/bench_camera_model.py [out.json]`.

Three measurements, written as JSON (default benchmarks/out/camera_model.json):
1. `cell_bounds`: the median pixel-interval width of one 0.25 m × 0.5° cell (p_y ∈ [−4.25, −4] m,
   θ ∈ [12, 12.5]°, z ∈ [−0.8, 0.8]²) by forward mode with a uniform latent split and with the
   refinement of the loosest pieces, at equal and larger budgets, beside the range of 20,000 samples.
2. `state_sets`: X̄'s width on a region table (p_y ∈ [−7, −1] m × θ ∈ [5, 20]°, 24 × 30 cells) for
   each table setting, over 30 random states in [−5.5, −2.5] m × [8, 17]° with random z and a random
   ±ε attack, at ε = 0, 0.021 and 0.05; misses (x ∉ X̄) are counted.
3. `latency`: `guardian bench --only camera-model`'s table (`guardian.bench.camera`): the runway's jitted
   control step by outcome, and the bounder alone, with the camera model's X̄ and with CROWN's.
4. `float32_deviation`: the largest |G in float32 − G in float64| over 100,000 uniform (z, state) samples,
   against the state bounder's allowance η.
5. `table_soundness`: 10⁶ uniform (cell, z) points of the runway's default table: images outside their
   cell's bounds (the table holds every one if 0).
`python benchmarks/bench_camera_model.py OUT.json PART ...` runs the named parts only, merging into OUT.json.
Needs ../shared/models. Part 3 builds the full table if it is not cached (about 20 minutes on 2 cores).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from guardian import nn
from guardian.bench import camera as bench_camera
from guardian.runtime import use_synchronous_dispatch
from guardian.scenarios.common import environment
from guardian.sensors.cell_bounder import ROUNDING_ALLOWANCE, CellBounder
from guardian.sensors.cell_table import build_cell_table
from guardian.sensors.sensor_model import SensorModel
from guardian.sets import Box
from guardian.verify.forward import forward_bounds

MODELS = Path(__file__).resolve().parents[1] / ".." / "shared" / "models"
CELL = Box(jnp.array([-0.8, -0.8, -4.25, 12.0]), jnp.array([0.8, 0.8, -4.0, 12.5]))
BUDGETS = {"uniform 16x16 (256 pieces)": ((16, 16, 1, 1), 0, 4), "uniform 32x32 (1024)": ((32, 32, 1, 1), 0, 4),
           "8x8 + 24 x 4 bisections (256)": ((8, 8, 1, 1), 24, 4), "8x8 + 56 x 4 bisections (512)": ((8, 8, 1, 1), 56, 4)}
TABLES = {"uniform 16x16": (16, 0), "8x8 + 24 x 4": (8, 24), "8x8 + 56 x 4": (8, 56)}


def cell_bounds(generator) -> dict:
    images = jax.vmap(generator)(CELL.sample(jax.random.PRNGKey(0), 20_000))
    rows = {"sampled range": float(np.median(np.asarray(images.max(0) - images.min(0))))}
    for name, (splits, rounds, batch) in BUDGETS.items():
        bounds = jax.jit(lambda b: forward_bounds(generator, b, splits, rounds, batch))
        jax.block_until_ready(bounds(CELL))
        start = time.perf_counter()
        box = jax.block_until_ready(bounds(CELL))
        rows[name] = {"median_width": float(np.median(np.asarray(box.width))), "seconds": time.perf_counter() - start}
    return rows


def state_sets(generator, estimator) -> dict:
    sensor = SensorModel(generator, (-0.8, -0.8), (0.8, 0.8), (-7.0, 5.0), (-1.0, 20.0), 0.0, 1.0)
    rows = {}
    for name, (splits, rounds) in TABLES.items():
        start = time.perf_counter()
        table = build_cell_table(sensor, (24, 30), noise_splits=splits, rounds=rounds, batch=4)
        build = time.perf_counter() - start
        bounds = jax.jit(CellBounder(table, estimator, max_blocks=45).bounds)
        row = {"build_seconds": build, "median_pixel_width": float(np.median(table.observation_upper -
                                                                              table.observation_lower))}
        for eps in (0.0, 0.021, 0.05):
            key, widths, misses = jax.random.PRNGKey(0), [], 0
            for _ in range(30):
                key, k1, k2, k3, k4 = jax.random.split(key, 5)
                state = jnp.array([jax.random.uniform(k1, minval=-5.5, maxval=-2.5),
                                   jax.random.uniform(k2, minval=8.0, maxval=17.0)])
                clean = sensor.observe(state, sensor.sample_noise(k3))
                attacked = jnp.clip(clean + eps * jnp.sign(jax.random.normal(k4, clean.shape)), 0.0, 1.0)
                state_set = bounds(attacked, eps)
                misses += int(not bool(state_set.contains(state)))
                widths.append(np.asarray(state_set.width))
            widths = np.array(widths)
            row[f"eps={eps}"] = {"median_width_m_deg": np.median(widths, 0).tolist(),
                                 "p90_width_m_deg": np.percentile(widths, 90, 0).tolist(), "misses": misses}
        rows[name] = row
    return rows


def table_soundness(generator, num: int = 1_000_000) -> dict:
    """Returns how many of `num` uniform (cell, z) points of the runway's default table fall outside their cell's
    pixel bounds (float32 images; cells clipped to the generator's domain)."""
    from guardian.scenarios import taxinet
    from guardian.scenarios.taxinet_camera import camera_model_bounder

    config = taxinet.TaxinetConfig(camera="gan", error_model="camera-model")
    table = camera_model_bounder(config, nn.load(MODELS / "TinyTaxiNet.nnet"))[0].bounder.table
    lower, upper = table.cell_boxes()
    lower, upper = np.maximum(lower, table.state_lower), np.minimum(upper, table.state_upper)
    observe = jax.jit(jax.vmap(lambda z, s: jnp.clip(generator(jnp.concatenate([z, s])), 0.0, 1.0)))
    outside, key = 0, jax.random.PRNGKey(3)
    for _ in range(num // 100_000):
        key, k1, k2, k3 = jax.random.split(key, 4)
        cells = np.asarray(jax.random.randint(k1, (100_000,), 0, table.num_cells))
        states = lower[cells] + np.asarray(jax.random.uniform(k2, (100_000, 2))) * (upper - lower)[cells]
        noise = jax.random.uniform(k3, (100_000, 2), minval=-0.8, maxval=0.8)
        images = np.asarray(observe(noise, jnp.asarray(states, jnp.float32)))
        outside += int(np.sum(np.any((images < table.observation_lower[cells]) |
                                     (images > table.observation_upper[cells]), axis=1)))
    return {"points": num // 100_000 * 100_000, "cells": table.num_cells, "points_outside": outside}


def float32_deviation(generator) -> dict:
    key = jax.random.PRNGKey(2)
    low, high = jnp.array([-0.8, -0.8, -11.0, -30.0]), jnp.array([0.8, 0.8, 11.0, 30.0])
    inputs = jax.random.uniform(key, (100_000, 4), minval=low, maxval=high)
    single = np.asarray(jax.jit(jax.vmap(generator))(inputs))
    with jax.enable_x64(True):
        wide = jax.tree.map(lambda leaf: jnp.asarray(leaf, jnp.float64), generator)
        double = np.asarray(jax.jit(jax.vmap(wide))(jnp.asarray(np.asarray(inputs), jnp.float64)))
    return {"samples": 100_000, "max_abs_deviation": float(np.abs(single - double).max()),
            "allowance": ROUNDING_ALLOWANCE}


def state_set_table(result: dict) -> str:
    """Returns the markdown table of `state_sets` (and the single cell's width per budget) in docs/taxinet.md."""
    cell = result["cell_bounds"]
    lines = ["| latent pieces per cell | one cell's median pixel interval | region table: median pixel interval, build | "
             "X̄ median (p90) at ε = 0 | at ε = 0.021 | at ε = 0.05 | x ∉ X̄ |", "| --- | --- | --- | --- | --- | --- | --- |"]
    budgets = {"uniform 16x16": "uniform 16x16 (256 pieces)", "8x8 + 24 x 4": "8x8 + 24 x 4 bisections (256)",
               "8x8 + 56 x 4": "8x8 + 56 x 4 bisections (512)"}
    fmt = lambda w: f"{w[0]:.2f} m × {w[1]:.1f}°"
    for name, row in result["state_sets"].items():
        cells = [f"{fmt(row[f'eps={e}']['median_width_m_deg'])} ({fmt(row[f'eps={e}']['p90_width_m_deg'])})"
                 for e in (0.0, 0.021, 0.05)]
        misses = sum(row[f"eps={e}"]["misses"] for e in (0.0, 0.021, 0.05))
        lines.append(f"| {budgets[name]} | {cell[budgets[name]]['median_width']:.3f} | "
                     f"{row['median_pixel_width']:.3f}, {row['build_seconds']:.0f} s | " + " | ".join(cells)
                     + f" | {misses} of 90 |")
    return "\n".join(lines) + f"\n\n(The 20,000-sample range of that cell's pixels: {cell['sampled range']:.3f}.)"


def main(out: str = "benchmarks/out/camera_model.json", *only: str) -> dict:
    """Runs every part (or those named in `only`), merging into `out` if it exists."""
    use_synchronous_dispatch()
    generator = nn.load(MODELS / "taxinet_gan_generator.nnet")
    estimator = nn.load(MODELS / "TinyTaxiNet.nnet")
    parts = {"cell_bounds": lambda: cell_bounds(generator), "state_sets": lambda: state_sets(generator, estimator),
             "latency": bench_camera.run, "float32_deviation": lambda: float32_deviation(generator),
             "table_soundness": lambda: table_soundness(generator)}
    result = json.loads(Path(out).read_text()) if only and Path(out).exists() else {}
    result["machine"] = environment()
    for name, part in parts.items():
        if not only or name in only:
            result[name] = part()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    if "cell_bounds" in result and "state_sets" in result:
        print(state_set_table(result))
    return result


if __name__ == "__main__":
    main(*sys.argv[1:])
