"""The offline table of a sensor model: per state cell, sound bounds on the observation and the estimate.

The sensor's state domain is cut into a uniform grid of cells; for each cell c, over every state s
in c and every noise z in the noise box, the table bounds the observation y = clip(h(z, s)) and,
given an estimator L, the estimate L(y). Each cell's box (noise box × cell) is bounded by forward-mode
linear bounds with input splitting (`guardian.verify.forward`): the noise box split `noise_splits`
times per noise dimension, then `rounds` × `batch` bisections of the pieces that stretch the bounds most.

The bounds hold the network in real arithmetic: they are computed in float64 and rounded outward to
float32. (The float32 evaluation of the network differs from it by a rounding error the state
bounder allows for, `guardian.sensors.cell_bounder`.) `build_cell_table` takes minutes for 10⁴
cells; `cached_cell_table` keeps the result in the artefact cache, keyed by the networks and settings.
"""

from __future__ import annotations

import hashlib
import io
import json
import time
from dataclasses import dataclass, field
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from guardian import cache
from guardian.files import write_atomic
from guardian.nn.network import Clip, Network, compose
from guardian.progress import progress
from guardian.sensors.sensor_model import SensorModel
from guardian.sets import Box
from guardian.verify.forward import forward_bounds


@dataclass(frozen=True, eq=False)
class CellTable:
    """Cells of the grid `counts` over [state_lower, state_upper] (row-major: the last state dimension fastest)
    with observation bounds (C, m) and, optionally, estimate bounds (C, n)."""

    state_lower: np.ndarray
    state_upper: np.ndarray
    counts: tuple[int, ...]
    observation_lower: np.ndarray
    observation_upper: np.ndarray
    estimate_lower: np.ndarray | None = None
    estimate_upper: np.ndarray | None = None
    clips_state: bool = True
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "counts", tuple(int(c) for c in self.counts))
        shape = (self.num_cells,)
        if self.observation_lower.shape[:1] != shape or self.observation_lower.shape != self.observation_upper.shape:
            raise ValueError(f"CellTable: observation bounds must be ({self.num_cells}, m) alike, got "
                             f"{self.observation_lower.shape} and {self.observation_upper.shape}")
        if (self.estimate_lower is None) != (self.estimate_upper is None):
            raise ValueError("CellTable: give both estimate bounds or neither")

    @property
    def num_cells(self) -> int:
        """Returns C, the number of cells."""
        return int(np.prod(self.counts))

    @property
    def cell_width(self) -> np.ndarray:
        """Returns the width of a cell per state dimension, shape (s,)."""
        return (np.asarray(self.state_upper) - np.asarray(self.state_lower)) / np.asarray(self.counts)

    def cell_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Returns (lower, upper) of every cell's state box, (C, s) float32; with `clips_state` the cells on the
        domain's boundary reach to ±inf there (a state beyond it observes as the boundary does)."""
        index = np.stack(np.meshgrid(*(np.arange(c) for c in self.counts), indexing="ij"), -1).reshape(-1, len(self.counts))
        edges = [np.linspace(lo, hi, c + 1) for lo, hi, c in zip(self.state_lower, self.state_upper, self.counts)]
        lower = np.stack([edges[d][index[:, d]] for d in range(len(self.counts))], 1)
        upper = np.stack([edges[d][index[:, d] + 1] for d in range(len(self.counts))], 1)
        if self.clips_state:
            lower = np.where(index == 0, -np.inf, lower)
            upper = np.where(index == np.asarray(self.counts) - 1, np.inf, upper)
        return _round_down(lower), _round_up(upper)

    def save(self, path) -> None:
        """Writes the table to an .npz file (atomically)."""
        arrays = {"state_lower": self.state_lower, "state_upper": self.state_upper, "counts": np.asarray(self.counts),
                  "observation_lower": self.observation_lower, "observation_upper": self.observation_upper}
        if self.estimate_lower is not None:
            arrays |= {"estimate_lower": self.estimate_lower, "estimate_upper": self.estimate_upper}
        buffer = io.BytesIO()
        np.savez(buffer, **arrays, clips_state=np.asarray(self.clips_state),
                 metadata=np.asarray(json.dumps(self.metadata, default=str)))
        write_atomic(path, buffer.getvalue())

    @classmethod
    def load(cls, path) -> "CellTable":
        """Returns the table saved at `path`."""
        with np.load(path) as data:
            estimate = ("estimate_lower" in data.files)
            return cls(data["state_lower"], data["state_upper"], tuple(data["counts"]), data["observation_lower"],
                       data["observation_upper"], data["estimate_lower"] if estimate else None,
                       data["estimate_upper"] if estimate else None, bool(data["clips_state"]),
                       json.loads(str(data["metadata"])))


def _round_down(values) -> np.ndarray:
    """Returns float32 values <= `values` (float64), the nearest ones."""
    rounded = np.asarray(values, np.float64).astype(np.float32)
    return np.where(rounded > values, np.nextafter(rounded, np.float32(-np.inf)), rounded)


def _round_up(values) -> np.ndarray:
    """Returns float32 values >= `values` (float64), the nearest ones."""
    rounded = np.asarray(values, np.float64).astype(np.float32)
    return np.where(rounded < values, np.nextafter(rounded, np.float32(np.inf)), rounded)


def _as_float64(net: Network) -> Network:
    return jax.tree.map(lambda leaf: jnp.asarray(leaf, jnp.float64), net)


def _per_dimension(value, n: int) -> tuple[int, ...]:
    values = (int(value),) * n if np.ndim(value) == 0 else tuple(int(v) for v in value)
    if len(values) != n or min(values) < 1:
        raise ValueError(f"need a positive int or {n} positive ints, got {value}")
    return values


@partial(jax.jit, static_argnums=(3, 4, 5))
def _chunk_bounds(net: Network, lower, upper, splits, rounds, batch):
    """Returns the forward bounds (k, m) of each cell box (k, n) of a chunk (one program per network structure)."""
    bounds = jax.vmap(lambda lo, hi: forward_bounds(net, Box.tree_unflatten(None, (lo, hi)), splits, rounds, batch))
    box = bounds(lower, upper)
    return box.lower, box.upper


def build_cell_table(sensor: SensorModel, counts, noise_splits=8, rounds: int = 24, batch: int = 4,
                     estimator: Network | None = None, chunk: int = 16) -> CellTable:
    """Returns the table of `sensor` on the grid of `counts` cells per state dimension (each cell's box bounded
    over `noise_splits` pieces per noise dimension refined by `rounds` × `batch` bisections), with the estimate
    bounds of `estimator` when given. Computed in float64 in chunks of `chunk` cells (one compiled program)."""
    counts = _per_dimension(counts, sensor.state_dim)
    splits = _per_dimension(noise_splits, sensor.noise_dim) + (1,) * sensor.state_dim
    start = time.perf_counter()
    state_lower, state_upper = np.asarray(sensor.state_lower), np.asarray(sensor.state_upper)
    edges = [np.linspace(lo, hi, c + 1) for lo, hi, c in zip(state_lower, state_upper, counts)]
    index = np.stack(np.meshgrid(*(np.arange(c) for c in counts), indexing="ij"), -1).reshape(-1, len(counts))
    cell_lower = np.stack([edges[d][index[:, d]] for d in range(len(counts))], 1)
    cell_upper = np.stack([edges[d][index[:, d] + 1] for d in range(len(counts))], 1)
    num = len(index)
    padded = -(-num // chunk) * chunk
    with jax.enable_x64(True):
        networks = [_as_float64(sensor.network)]
        if estimator is not None:
            clip = Clip(-np.inf if sensor.observation_lower is None else sensor.observation_lower,
                        np.inf if sensor.observation_upper is None else sensor.observation_upper)
            networks.append(_as_float64(compose(sensor.network, Network((clip,), sensor.network.output_shape),
                                                estimator)))
        noise_lower = np.broadcast_to(sensor.noise_lower, (padded, sensor.noise_dim))
        noise_upper = np.broadcast_to(sensor.noise_upper, (padded, sensor.noise_dim))
        lower = np.concatenate([noise_lower, np.pad(cell_lower, ((0, padded - num), (0, 0)), mode="edge")], 1)
        upper = np.concatenate([noise_upper, np.pad(cell_upper, ((0, padded - num), (0, 0)), mode="edge")], 1)
        results = [([], []) for _ in networks]
        for first in progress(range(0, padded, chunk), "cell table", total=padded // chunk):
            lo, hi = jnp.asarray(lower[first:first + chunk]), jnp.asarray(upper[first:first + chunk])
            for net, (lows, highs) in zip(networks, results):
                low, high = _chunk_bounds(net, lo, hi, splits, rounds, batch)
                lows.append(np.asarray(low, np.float64))
                highs.append(np.asarray(high, np.float64))
    bounds = [(np.concatenate(lows)[:num], np.concatenate(highs)[:num]) for lows, highs in results]
    observation_low, observation_high = bounds[0]
    limits = (-np.inf if sensor.observation_lower is None else sensor.observation_lower,
              np.inf if sensor.observation_upper is None else sensor.observation_upper)
    observation_low, observation_high = np.clip(observation_low, *limits), np.clip(observation_high, *limits)
    estimate = bounds[1] if estimator is not None else (None, None)
    metadata = {"counts": list(counts), "noise_splits": list(splits[:sensor.noise_dim]), "rounds": rounds,
                "batch": batch, "noise_lower": list(sensor.noise_lower), "noise_upper": list(sensor.noise_upper),
                "build_seconds": time.perf_counter() - start}
    return CellTable(state_lower, state_upper, counts, _round_down(observation_low), _round_up(observation_high),
                     None if estimate[0] is None else _round_down(estimate[0]),
                     None if estimate[1] is None else _round_up(estimate[1]), sensor.clips_state, metadata)


def network_hash(net: Network) -> str:
    """Returns a short hash of a network's structure and weights."""
    digest = hashlib.sha256(repr(net).encode())
    for leaf in jax.tree.leaves(net):
        digest.update(np.asarray(leaf, np.float32).tobytes())
    return digest.hexdigest()[:16]


def cached_cell_table(name: str, sensor: SensorModel, estimator: Network | None, directory=None, **settings):
    """Returns (table, was_cached): `build_cell_table(sensor, estimator=estimator, **settings)` through the artefact
    cache, keyed by both networks, the sensor's boxes and the settings."""
    key = {"sensor": network_hash(sensor.network), "estimator": None if estimator is None else network_hash(estimator),
           "noise": [sensor.noise_lower, sensor.noise_upper], "state": [sensor.state_lower, sensor.state_upper],
           "observation": [sensor.observation_lower, sensor.observation_upper],
           **{k: np.asarray(v).tolist() for k, v in settings.items()}}
    path = cache.cache_dir(directory) / "cell_tables" / f"{name}-{cache.config_key(key)}.npz"
    if path.exists():
        try:
            return CellTable.load(path), True
        except (OSError, ValueError, KeyError):
            path.unlink()
    table = build_cell_table(sensor, estimator=estimator, **settings)
    table.save(path)
    return table, False
