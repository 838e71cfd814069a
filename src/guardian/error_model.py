"""The estimator error model: calibrated bounds e per cell of a grid over state dimensions, and the X̄ they give.

An estimator's error often depends on the state (TaxiNet's grows with the heading and near the
runway's edges). Calibrating one bound per cell c of a grid over some state dimensions — cell c
holds the states whose coordinates k_1, ..., k_d lie in its intervals — and keeping each cell's own
δ_c (Mondrian conformal calibration: a cell's bound is calibrated on its own samples), a true state
x of cell c satisfies |x̂ - x| <= e_c except with probability δ_c, whatever the closed loop's
distribution over the cells (the probability is over a state drawn in the cell as the calibration
drew it, and the sensor noise). Given the verified box [l, u] ∋ x̂ of every estimate the attack can
cause, x therefore lies in

    X̄ = hull over c of ( [l - e_c, u + e_c] ∩ cell c )

except with probability δ = max_c δ_c (the cells partition the calibrated region R, so exactly one
holds x). A cell whose piece is empty drops out: its error cannot explain the estimate. With one
cell spanning (-∞, ∞) this is the usual X̄ = [l - e, u + e]; with one dimension it is a model per
band of that dimension.

States outside R were never calibrated: X̄ holds only states of R, so for the others x ∈ X̄ is a
failed premise, not a miss at rate δ (`cell_index` is -1 there; the audit counts those steps
apart). Where no cell's piece is non-empty (x ∉ R, or a miss) X̄ falls back to
[l - max e_c, u + max e_c], unclipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from guardian.nn.calibrate import ErrorCalibration, calibrate_error
from guardian.sets import Box


def _grid_of(dimensions, edges) -> tuple[tuple[int, ...], tuple[tuple[float, ...], ...]]:
    """Returns (dimensions, edges per dimension) from one dimension with its edges, or tuples of them."""
    if np.ndim(dimensions) == 0:
        return (int(dimensions),), (tuple(float(e) for e in edges),)
    return tuple(int(k) for k in dimensions), tuple(tuple(float(e) for e in row) for row in edges)


@dataclass(frozen=True)
class ErrorBands:
    """Calibrations per cell of the grid over state dimensions `dimensions` (an int: one dimension):
    `edges[j]` are the cell edges along dimensions[j]; the cells are in C order (the last dimension
    fastest), cell (i_1, ..., i_d) covering [edges[j][i_j], edges[j][i_j + 1]] along each."""

    dimensions: tuple[int, ...]
    edges: tuple[tuple[float, ...], ...]
    calibrations: tuple[ErrorCalibration, ...]

    def __post_init__(self):
        dimensions, edges = _grid_of(self.dimensions, self.edges)
        object.__setattr__(self, "dimensions", dimensions)
        object.__setattr__(self, "edges", edges)
        shape = tuple(len(row) - 1 for row in edges)
        increasing = all(len(row) >= 2 and (np.diff(row) > 0).all() for row in edges)
        if len(dimensions) != len(edges) or len(set(dimensions)) != len(dimensions) or not increasing \
                or len(self.calibrations) != int(np.prod(shape)):
            raise ValueError(f"ErrorBands: need distinct dimensions, increasing edges for each and one calibration "
                             f"per cell, got dimensions {dimensions}, edges {edges} and {len(self.calibrations)} "
                             f"calibrations")

    @classmethod
    def single(cls, calibration: ErrorCalibration) -> "ErrorBands":
        """Returns the model of one calibration over the whole state space (X̄ = [l - e, u + e])."""
        return cls(0, (-np.inf, np.inf), (calibration,))

    @property
    def shape(self) -> tuple[int, ...]:
        """Returns the number of cells along each of `dimensions`."""
        return tuple(len(row) - 1 for row in self.edges)

    @property
    def errors(self) -> np.ndarray:
        """Returns e_c for every cell, shape (C, n)."""
        return np.stack([np.atleast_1d(c.error) for c in self.calibrations])

    @property
    def cell_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Returns each cell's lower and upper edges along `dimensions`, each shape (C, d)."""
        return cell_bounds(self.edges)

    @property
    def miss_probabilities(self) -> np.ndarray:
        """Returns δ_c of every cell, shape (C,)."""
        return np.array([c.miss_probability for c in self.calibrations])

    @property
    def miss_probability(self) -> float:
        """Returns δ = max_c δ_c: the per-observation probability that X̄ misses a true state of R."""
        return max(c.miss_probability for c in self.calibrations)

    def state_set(self, lower: jnp.ndarray, upper: jnp.ndarray) -> Box:
        """Returns X̄ of the module docstring for the verified box [lower, upper] of the estimate, shape (n,)."""
        errors = jnp.asarray(self.errors, dtype=jnp.float32)
        cell_lower, cell_upper = (jnp.asarray(b, dtype=jnp.float32) for b in self.cell_bounds)
        k = jnp.asarray(self.dimensions)
        low, high = lower[None, :] - errors, upper[None, :] + errors  # (C, n)
        low = low.at[:, k].set(jnp.maximum(low[:, k], cell_lower))
        high = high.at[:, k].set(jnp.minimum(high[:, k], cell_upper))
        nonempty = jnp.all(low[:, k] <= high[:, k], axis=1)[:, None]
        widest = jnp.max(errors, axis=0)
        hull_low = jnp.min(jnp.where(nonempty, low, jnp.inf), axis=0)
        hull_high = jnp.max(jnp.where(nonempty, high, -jnp.inf), axis=0)
        any_cell = nonempty.any()
        return Box.tree_unflatten(None, (jnp.where(any_cell, hull_low, lower - widest),
                                         jnp.where(any_cell, hull_high, upper + widest)))

    def cell_index(self, state: jnp.ndarray) -> jnp.ndarray:
        """Returns the index (C order) of the cell that holds `state` (n,), -1 outside every cell (jit-able)."""
        flat, inside = jnp.int32(0), jnp.bool_(True)
        for k, row in zip(self.dimensions, self.edges):
            edges = jnp.asarray(row, dtype=jnp.float32)
            coordinate = state[k]
            # [edges[i], edges[i + 1]), the last cell closed: as `calibrate_bands` assigns samples
            i = jnp.clip(jnp.searchsorted(edges, coordinate, side="right") - 1, 0, len(row) - 2)
            inside = inside & (coordinate >= edges[0]) & (coordinate <= edges[-1])
            flat = flat * (len(row) - 1) + i.astype(jnp.int32)
        return jnp.where(inside, flat, -1)

    def explains(self, state: jnp.ndarray, estimate: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        """Returns (the cell of `state`, whether |estimate - state| <= e of that cell): δ_c's event; False
        outside every cell (jit-able)."""
        cell = self.cell_index(state)
        error = jnp.asarray(self.errors, dtype=jnp.float32)[jnp.maximum(cell, 0)]
        return cell, (cell >= 0) & jnp.all(jnp.abs(estimate - state) <= error)

    def as_dict(self) -> dict:
        """Returns a JSON-serializable record (dimensions, edges, each cell's calibration and δ)."""
        return {"dimensions": list(self.dimensions), "edges": [[float(e) for e in row] for row in self.edges],
                "cells": [c.as_dict() for c in self.calibrations], "miss_probability": self.miss_probability}

    @classmethod
    def from_dict(cls, data: dict) -> "ErrorBands":
        """Returns the model stored by `as_dict` (or by its 1-D form: "dimension", flat "edges", "bands")."""
        if "dimension" in data:
            return cls(int(data["dimension"]), tuple(data["edges"]),
                       tuple(ErrorCalibration.from_dict(b) for b in data["bands"]))
        return cls(tuple(data["dimensions"]), tuple(tuple(row) for row in data["edges"]),
                   tuple(ErrorCalibration.from_dict(c) for c in data["cells"]))


def cell_bounds(edges) -> tuple[np.ndarray, np.ndarray]:
    """Returns the lower and upper edges of each cell (C order) of the grid `edges` (one row per dimension), each (C, d)."""
    shape = tuple(len(row) - 1 for row in edges)
    index = np.indices(shape).reshape(len(shape), -1).T  # (C, d), C order
    lower = np.stack([np.asarray(row, float)[index[:, j]] for j, row in enumerate(edges)], 1)
    upper = np.stack([np.asarray(row, float)[index[:, j] + 1] for j, row in enumerate(edges)], 1)
    return lower, upper


def cell_members(true_states, dimensions, edges) -> np.ndarray:
    """Returns the cell index (C order) of each TRUE state (N, n), -1 outside every cell (numpy)."""
    dimensions, edges = _grid_of(dimensions, edges)
    true_states = np.asarray(true_states, dtype=float)
    flat, inside = np.zeros(len(true_states), int), np.ones(len(true_states), bool)
    for k, row in zip(dimensions, edges):
        coordinate = true_states[:, k]
        i = np.clip(np.searchsorted(np.asarray(row), coordinate, side="right") - 1, 0, len(row) - 2)
        inside &= (coordinate >= row[0]) & (coordinate <= row[-1])
        flat = flat * (len(row) - 1) + i
    return np.where(inside, flat, -1)


def calibrate_bands(true_states, estimates, dimensions, edges, miss_probability: float | None = None,
                    quantile: float = 1.0, members=None) -> ErrorBands:
    """Returns one `calibrate_error` per cell of the TRUE state's grid over `dimensions` (an int with
    its edges, or tuples of them; arrays (N, n)), each at `miss_probability` if given (else
    `quantile`); samples outside every cell are not used. `members` (N,) gives each sample's cell
    where it was drawn per cell (a stratified draw; ValueError if a sample lies outside its cell)."""
    true_states, estimates = np.asarray(true_states, dtype=float), np.asarray(estimates, dtype=float)
    dimensions, edges = _grid_of(dimensions, edges)
    found = cell_members(true_states, dimensions, edges)
    if members is not None:
        members = np.asarray(members, int)
        stray = found != members
        if stray.any():  # on a shared edge float32 rounding may put a sample in the next cell: only there
            lower, upper = cell_bounds(edges)
            coordinates = true_states[:, list(dimensions)]
            slack = 1e-5 * (1.0 + np.abs(coordinates))
            outside = (coordinates < lower[members] - slack) | (coordinates > upper[members] + slack)
            if (stray[:, None] & outside).any():
                raise ValueError("calibrate_bands: a sample lies outside the cell it was drawn in")
    else:
        members = found
    shape = tuple(len(row) - 1 for row in edges)
    calibrations = []
    for cell in range(int(np.prod(shape))):
        inside = members == cell
        if not inside.any():
            where = [(row[i], row[i + 1]) for row, i in zip(edges, np.unravel_index(cell, shape))]
            raise ValueError(f"calibrate_bands: no sample in cell {where} of dimensions {dimensions}")
        calibrations.append(calibrate_error(true_states[inside], estimates[inside], quantile=quantile,
                                            miss_probability=miss_probability))
    return ErrorBands(dimensions, edges, tuple(calibrations))


@dataclass(frozen=True, eq=False)
class BandedBounder:
    """A StateBounder: X̄ from `bounder`'s verified box of the estimate (its own error must be 0) and `bands`."""

    bounder: object  # a CrownBounder with estimator_error 0
    bands: ErrorBands

    @property
    def method(self) -> str:
        """Returns the verification method of the wrapped bounder."""
        return self.bounder.method

    @property
    def network(self):
        """Returns the estimator network."""
        return self.bounder.network

    @property
    def miss_probability(self) -> float:
        """Returns δ of the error model: the per-observation probability that X̄ misses the true state."""
        return self.bands.miss_probability

    def with_method(self, method: str, **budget) -> "BandedBounder":
        """Returns the same error model over another verification method."""
        return BandedBounder(self.bounder.with_method(method, **budget), self.bands)

    def estimate(self, observation):
        return self.bounder.estimate(observation)

    def bounds(self, observation, eps) -> Box:
        box = self.bounder.bounds(observation, eps)
        return self.bands.state_set(box.lower, box.upper)

    def error_cell(self, observation, state) -> tuple:
        """Returns (the cell of the true `state`, whether the estimate of `observation` is within that
        cell's e of it): the event that δ_c bounds (`ErrorBands.explains`)."""
        return self.bands.explains(state, self.bounder.estimate(observation))

