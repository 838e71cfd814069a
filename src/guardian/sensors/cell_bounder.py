"""The camera-model state bounder: X̄ = the hull of the state cells that could have produced ỹ.

A state s can have produced the received observation ỹ under an attack of budget ε only if some
noise z gives a clean observation y = clip(h(z, s)) with ‖y − ỹ‖∞ <= ε. The cell table
(`guardian.sensors.cell_table`) bounds y over each cell and the noise box, [lo, hi], so a cell
holding s passes the *observation test*

    lo − ε − η <= ỹ <= hi + ε + η   (every entry),

with η the allowance for the float32 evaluation of h (the table holds h in real arithmetic). It must
also pass the *estimate test*: the estimator's verified box over the ball ‖y − ỹ‖∞ <= ε + η holds
L(y), and so must meet the cell's estimate bounds. X̄ is the hull of the passing cells' state
boxes; nothing is calibrated, so X̄ holds the true state whenever the premises hold (the sensor is
the model, z in its box, the attack within ε, the float32 error within η), with no miss probability.

No passing cell means ỹ is inconsistent with the model: X̄ is NaN, which the filter reports as
FAULT_INVALID_STATE_SET and handles by its fallback (the whole grid as X̄).

The test runs in two levels inside the one jitted step: blocks of `block` cells per state dimension,
each with the hull of its cells' bounds, are tested first; the cells of up to `max_blocks` passing
blocks are then tested one by one. Where more blocks pass, X̄ is the hull of the passing blocks (sound,
coarser). Cost per step: (blocks + max_blocks · block^s) · m comparisons, and one CROWN call for the estimate test.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from guardian.nn.network import Network, forward_flat
from guardian.sensors.cell_table import CellTable
from guardian.sets import Box
from guardian.verify.methods import output_bounds

ROUNDING_ALLOWANCE = 1e-4  # η: observation units; the generator's float32 deviation measured is <= 1e-6
ESTIMATE_ALLOWANCE = 1e-3  # estimate units: the float32 CROWN box of the estimator misses its output by <= 1e-4


def _blocks(table: CellTable, block: int):
    """Returns the two-level layout: (block members (NB, b^s) cell indices, -1 for padding; block bounds of the
    observation (NB, m) as center, radius and of the estimate (NB, n) as lower, upper or None; block state boxes
    (NB, s) lower, upper)."""
    counts = np.asarray(table.counts)
    num_blocks = -(-counts // block)
    index = np.arange(table.num_cells).reshape(table.counts)
    padded = np.full(tuple(num_blocks * block), -1)
    padded[tuple(slice(0, c) for c in counts)] = index
    s = len(counts)
    shape = sum(((nb, block) for nb in num_blocks), ())
    order = tuple(range(0, 2 * s, 2)) + tuple(range(1, 2 * s, 2))
    members = padded.reshape(shape).transpose(order).reshape(int(np.prod(num_blocks)), block ** s)
    valid = members >= 0

    def merge(values, reduce, fill):
        gathered = np.where(valid[:, :, None], values[np.maximum(members, 0)], fill)
        return reduce(gathered, axis=1)

    observation = _center_radius(merge(table.observation_lower, np.min, np.inf),
                                 merge(table.observation_upper, np.max, -np.inf))
    estimate = None if table.estimate_lower is None else (merge(table.estimate_lower, np.min, np.inf),
                                                          merge(table.estimate_upper, np.max, -np.inf))
    lower, upper = table.cell_boxes()
    boxes = (np.where(valid[:, :, None], lower[np.maximum(members, 0)], np.inf).min(1),
             np.where(valid[:, :, None], upper[np.maximum(members, 0)], -np.inf).max(1))
    return members, observation, estimate, boxes


def _center_radius(lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Returns float32 (center, radius) with [center - radius, center + radius] ⊇ [lower, upper] (radius rounded up)."""
    center = (0.5 * (lower.astype(np.float64) + upper)).astype(np.float32)
    radius = np.maximum(upper - center.astype(np.float64), center.astype(np.float64) - lower)
    rounded = radius.astype(np.float32)
    return center, np.where(rounded < radius, np.nextafter(rounded, np.float32(np.inf)), rounded)


def _observation_pass(center, radius, observation, eps, allowance):
    """Returns whether each entry's bounds (center, radius (..., m)) pass the observation test: (...,)."""
    return jnp.max(jnp.abs(observation - center) - radius - eps, axis=-1) <= allowance


def _estimate_pass(lower, upper, box: Box):
    """Returns whether each entry's estimate bounds (..., n) meet the box: (...,)."""
    return jnp.all((lower <= box.upper) & (upper >= box.lower), axis=-1)


@dataclass(frozen=True, eq=False)
class CellBounder:
    """A StateBounder from a cell table and the estimator L: `estimate(ỹ)` = L(ỹ); `bounds(ỹ, ε)` = X̄ (module docstring).

    X̄ is in the sensor model's state coordinates. `estimate_method` is the verification method of the
    estimate test ("crown"); `rounding` is η and `estimate_rounding` the allowance on the estimator's box.
    """

    table: CellTable
    network: Network
    block: int = 8
    max_blocks: int = 8
    estimate_method: str = "crown"
    rounding: float = ROUNDING_ALLOWANCE
    estimate_rounding: float = ESTIMATE_ALLOWANCE
    method = "camera-model"
    miss_probability = 0.0

    def __post_init__(self):
        if self.table.observation_lower.shape[-1] != self.network.input_size:
            raise ValueError(f"CellBounder: the table's observations have {self.table.observation_lower.shape[-1]} "
                             f"entries, the estimator takes {self.network.input_size}")
        if self.table.estimate_lower is not None and self.table.estimate_lower.shape[-1] != self.network.output_size:
            raise ValueError("CellBounder: the table's estimate bounds do not match the estimator's outputs")
        if self.block < 1 or self.max_blocks < 1:
            raise ValueError("CellBounder: block and max_blocks must be >= 1")
        members, observation, estimate, boxes = _blocks(self.table, self.block)
        lower, upper = self.table.cell_boxes()
        arrays = {"members": members, "block_observation": observation, "block_estimate": estimate,
                  "block_boxes": boxes, "cell_boxes": (lower, upper),
                  "cell_observation": _center_radius(self.table.observation_lower, self.table.observation_upper)}
        object.__setattr__(self, "_arrays", arrays)

    @property
    def state_dim(self) -> int:
        """Returns s, the number of state coordinates of X̄."""
        return len(self.table.counts)

    def estimate(self, observation: jax.Array) -> jax.Array:
        """Returns x̂ = L(ỹ), shape (n,)."""
        return forward_flat(self.network, jnp.asarray(observation, jnp.float32))

    def bounds(self, observation: jax.Array, eps) -> Box:
        """Returns X̄ ∋ every state whose cell passes both tests for (ỹ, ε); NaN where none passes (a fault)."""
        arrays, table = self._arrays, self.table
        y = jnp.asarray(observation, jnp.float32)
        eps = jnp.broadcast_to(jnp.asarray(eps, jnp.float32), y.shape)
        fault = jnp.isnan(y).any() | ~(eps >= 0).all()
        ball = Box.tree_unflatten(None, (y - eps - self.rounding, y + eps + self.rounding))
        estimate_box = output_bounds(self.network, ball, self.estimate_method).inflate(
            self.estimate_rounding) if table.estimate_lower is not None else None

        def passing(observation_bounds, estimate_bounds):  # (center, radius) (..., m); (lower, upper) (..., n)
            ok = _observation_pass(*observation_bounds, y, eps, self.rounding)
            if estimate_bounds is not None:
                ok = ok & _estimate_pass(*estimate_bounds, estimate_box)
            return ok

        block_estimate = arrays["block_estimate"]
        block_ok = passing(arrays["block_observation"], block_estimate)  # (NB,)
        chosen = jnp.nonzero(block_ok, size=self.max_blocks, fill_value=0)[0]
        chosen_ok = jnp.arange(self.max_blocks) < block_ok.sum()
        members = jnp.asarray(arrays["members"])[chosen]  # (K, b^s)
        cells = jnp.maximum(members, 0)
        estimate_bounds = None if table.estimate_lower is None else (jnp.asarray(table.estimate_lower)[cells],
                                                                     jnp.asarray(table.estimate_upper)[cells])
        cell_ok = passing(tuple(jnp.asarray(b)[cells] for b in arrays["cell_observation"]),
                          estimate_bounds) & (members >= 0) & chosen_ok[:, None]
        cell_lower, cell_upper = (jnp.asarray(b)[cells] for b in arrays["cell_boxes"])
        fine = _hull(cell_ok.reshape(-1), cell_lower.reshape(-1, self.state_dim), cell_upper.reshape(-1, self.state_dim))
        coarse = _hull(block_ok, *(jnp.asarray(b) for b in arrays["block_boxes"]))
        overflow = block_ok.sum() > self.max_blocks
        lower = jnp.where(overflow, coarse.lower, fine.lower)
        upper = jnp.where(overflow, coarse.upper, fine.upper)
        empty = ~block_ok.any() | fault | (~overflow & ~cell_ok.any())
        return Box.tree_unflatten(None, (jnp.where(empty, jnp.nan, lower), jnp.where(empty, jnp.nan, upper)))


def _hull(ok, lower, upper) -> Box:
    """Returns the hull of the boxes (k, s) where `ok` (k,); (+inf, -inf) where none is."""
    return Box.tree_unflatten(None, (jnp.min(jnp.where(ok[:, None], lower, jnp.inf), axis=0),
                                     jnp.max(jnp.where(ok[:, None], upper, -jnp.inf), axis=0)))

