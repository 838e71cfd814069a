"""Calibration of the estimator error e (per state dimension) from held-out samples, with its miss probability.

For N exchangeable samples (the calibration draw and the new observation from the same
distribution), the bound at rank k of the N errors of a dimension (k = N for the maximum) is
exceeded by the new observation's error with probability at most (N - k + 1)/(N + 1) — the
split-conformal argument, which needs no assumption on the error's distribution. Over n
dimensions the union bound gives δ <= n (N - k + 1)/(N + 1): the per-observation probability
that the true state lies outside X̄ for a reason other than the attack. It is a statement about a
fresh draw from the calibration distribution, averaged over the calibration draw; the
`miss_probability_at_confidence` bounds it for this particular draw instead (with probability
CONFIDENCE over the draw, from the Beta law of a conformal bound's coverage).

The calibration also records its state domain: the box of true states it was drawn on (by
default the samples' bounding box). δ speaks of states from that draw; a state outside the box is
outside what the bound was calibrated on. `omega_star_coverage` checks whether a domain covers
Ω* = {V >= 0} of a value function, so that a filter that keeps the state in Ω* keeps it there too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

from guardian.sets import Box

CONFIDENCE = 0.999  # the probability over the calibration draw of `miss_probability_at_confidence`


@dataclass(frozen=True)
class ErrorCalibration:
    """The calibrated error bound e, shape (n,), how it was obtained, δ (recorded with the model), and
    the state domain the samples were drawn on (a box over the true state; None: unknown, which
    covers no state)."""

    error: np.ndarray
    num_samples: int
    quantile: float
    margin: float | tuple[float, ...]
    domain: Box | None = None

    @property
    def rank(self) -> int:
        """Returns k, the 1-based rank of the order statistic taken in each dimension (N for the maximum)."""
        return rank_of_quantile(self.num_samples, self.quantile)

    @property
    def miss_probability(self) -> float:
        """Returns δ: an upper bound on P(|x̂ - x| > e in some dimension) for a fresh exchangeable draw."""
        return min(1.0, len(np.atleast_1d(self.error)) * (self.num_samples - self.rank + 1) / (self.num_samples + 1))

    @property
    def miss_probability_at_confidence(self) -> float:
        """Returns δ' with P(miss probability of this draw's e > δ') <= 1 - CONFIDENCE over the draw (union over dimensions)."""
        n, k = self.num_samples, self.rank
        if n == 0:  # set by hand: nothing is guaranteed
            return 1.0
        per_dimension = stats.beta.ppf(1.0 - (1.0 - CONFIDENCE) / len(np.atleast_1d(self.error)), n - k + 1, k)
        return min(1.0, len(np.atleast_1d(self.error)) * float(per_dimension))

    def contains(self, states) -> np.ndarray:
        """Returns whether each true state (..., n) lies in the domain (all False where it is unknown)."""
        states = np.asarray(states, dtype=float)
        if self.domain is None:
            return np.zeros(states.shape[:-1], bool)
        lower, upper = np.asarray(self.domain.lower, float), np.asarray(self.domain.upper, float)
        return np.all((states >= lower) & (states <= upper), axis=-1)

    def as_dict(self) -> dict:
        """Returns a JSON-serializable dict for a model's metadata (δ included, for the record)."""
        margin = self.margin if np.ndim(self.margin) == 0 else list(self.margin)
        return {"error": np.asarray(self.error).tolist(), "num_samples": self.num_samples,
                "quantile": self.quantile, "margin": margin, "miss_probability": self.miss_probability,
                "miss_probability_at_confidence": self.miss_probability_at_confidence, "confidence": CONFIDENCE,
                "domain": domain_as_dict(self.domain)}

    @classmethod
    def from_dict(cls, data: dict) -> "ErrorCalibration":
        """Returns the calibration stored by `as_dict` (δ is recomputed from N and the quantile; a record
        without a domain gives None)."""
        margin = data["margin"] if np.ndim(data["margin"]) == 0 else tuple(data["margin"])
        return cls(np.asarray(data["error"], dtype=float), int(data["num_samples"]), float(data["quantile"]), margin,
                   domain_from_dict(data.get("domain")))


def domain_as_dict(domain: Box | None) -> dict | None:
    """Returns {"lower": [...], "upper": [...]} of a domain box (None for None)."""
    if domain is None:
        return None
    return {"lower": np.asarray(domain.lower, float).tolist(), "upper": np.asarray(domain.upper, float).tolist()}


def domain_from_dict(data: dict | None) -> Box | None:
    """Returns the domain box of `domain_as_dict` (None for None)."""
    if data is None:
        return None
    return Box(np.asarray(data["lower"], dtype=float), np.asarray(data["upper"], dtype=float))


def omega_star_coverage(domain: Box | None, value_fn) -> dict:
    """Returns how far `domain` (a box in V's coordinates; None: unknown) covers Ω* = {V >= 0} of
    `value_fn` (its `grid` and node `values`): the nodes in Ω*, the fraction of them in the domain,
    and `covers` — whether V < 0 at every point of V's grid outside the domain (off the grid V is
    -inf). The check is exact for the multilinear interpolant: beyond each face of the domain inside
    the grid it asks V <= 0 on the face's slice and V < 0 at every node past it (both necessary, by
    continuity); the interpolant's maximum over a box is at its vertices and it is linear across the
    face's cell, so then V < 0 everywhere past the face. An unknown domain covers nothing."""
    grid = value_fn.grid
    values = np.asarray(value_fn.values, dtype=float)
    lower, upper, shape = (np.asarray(grid.lower, float), np.asarray(grid.upper, float), tuple(grid.shape))
    inside = values >= 0
    record = {"omega_star_nodes": int(inside.sum())}
    if domain is None:
        return {**record, "fraction_in_domain": 0.0, "covers": False}
    lo, hi = np.asarray(domain.lower, float), np.asarray(domain.upper, float)
    if lo.shape != lower.shape:
        raise ValueError(f"omega_star_coverage: the domain has {lo.size} dimensions, V's grid {lower.size}")
    axes = [np.linspace(a, b, n) for a, b, n in zip(lower, upper, shape)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    in_domain = np.all((nodes >= lo) & (nodes <= hi), axis=-1)
    covers = True
    for d, coordinates in enumerate(axes):
        moved = np.moveaxis(values, d, 0)
        for cut, beyond in ((hi[d], coordinates > hi[d]), (lo[d], coordinates < lo[d])):
            if not beyond.any():
                continue
            covers &= bool(np.all(moved[beyond] < 0)) and bool(np.all(_slice_at(moved, coordinates, cut) <= 0))
    fraction = float(in_domain[inside].mean()) if inside.any() else 1.0
    return {**record, "fraction_in_domain": fraction, "covers": covers}


def _slice_at(moved: np.ndarray, coordinates: np.ndarray, cut: float) -> np.ndarray:
    """Returns the interpolant's values on the slice x_0 = `cut` of node values `moved` (axis 0 along
    `coordinates`), `cut` within the coordinates' range."""
    j = int(np.clip(np.searchsorted(coordinates, cut, side="right") - 1, 0, len(coordinates) - 2))
    t = (cut - coordinates[j]) / (coordinates[j + 1] - coordinates[j])
    return (1.0 - t) * moved[j] + t * moved[j + 1]


def rank_of_quantile(num_samples: int, quantile: float) -> int:
    """Returns the 1-based rank k of numpy's "higher" quantile of `num_samples` values."""
    return int(math.ceil(quantile * (num_samples - 1))) + 1


def samples_for_miss_probability(miss_probability: float, dimensions: int) -> int:
    """Returns the smallest N whose maximum error bound has δ = dimensions / (N + 1) <= `miss_probability`."""
    return max(1, math.ceil(dimensions / miss_probability) - 1)


def quantile_for_miss_probability(num_samples: int, miss_probability: float, dimensions: int) -> float:
    """Returns the smallest quantile q whose bound has δ <= `miss_probability` over `num_samples` samples;
    raises ValueError when even the maximum's δ = dimensions / (N + 1) is larger."""
    exceedances = math.floor(miss_probability * (num_samples + 1) / dimensions)  # N - k + 1 allowed
    if exceedances < 1:
        raise ValueError(f"calibrate_error: {num_samples} samples give at best δ = {dimensions / (num_samples + 1):.3g} "
                         f"> {miss_probability:.3g}; need {samples_for_miss_probability(miss_probability, dimensions)}")
    rank = num_samples + 1 - exceedances
    return 1.0 if num_samples == 1 else (rank - 1) / (num_samples - 1)


def calibrate_error(true_states, estimates, quantile: float = 1.0, margin=0.0,
                    miss_probability: float | None = None, domain: Box | None = None) -> ErrorCalibration:
    """Returns e_i = quantile_q |estimate_i - true_i| + margin_i over the N samples, for arrays of shape (N, n).

    The quantile is the order statistic at or above q (as numpy's method "higher"), so q = 1 gives
    the maximum and the bound is never interpolated below an observed error. Given
    `miss_probability`, q is instead the smallest whose δ (module docstring) is at most that
    (ValueError if N is too small for it). `margin` is a scalar or shape (n,), >= 0. `domain` is the
    box of states the samples were drawn on (default: the true states' bounding box).
    """
    true_states, estimates = np.asarray(true_states, dtype=float), np.asarray(estimates, dtype=float)
    if true_states.ndim == 1 and estimates.ndim == 1:  # a scalar state
        true_states, estimates = true_states[:, None], estimates[:, None]
    if true_states.shape != estimates.shape or true_states.ndim != 2 or true_states.shape[0] == 0:
        raise ValueError(f"calibrate_error: true_states and estimates must have the same shape (N, n) with N >= 1, got "
                         f"{true_states.shape} and {estimates.shape}")
    if not (np.isfinite(true_states).all() and np.isfinite(estimates).all()):
        raise ValueError("calibrate_error: true_states and estimates must be finite (found NaN or inf)")
    if not 0.0 < quantile <= 1.0:
        raise ValueError(f"calibrate_error: quantile must be in (0, 1], got {quantile}")
    margin_array = np.broadcast_to(np.asarray(margin, dtype=float), true_states.shape[1:])
    if not np.isfinite(margin_array).all() or (margin_array < 0).any():
        raise ValueError(f"calibrate_error: margin must be finite and >= 0, got {margin}")
    if miss_probability is not None:
        quantile = quantile_for_miss_probability(true_states.shape[0], miss_probability, true_states.shape[1])
    errors = np.abs(estimates - true_states)
    rank = rank_of_quantile(true_states.shape[0], quantile)  # the same rank `miss_probability` counts with
    error = np.partition(errors, rank - 1, axis=0)[rank - 1] + margin_array
    margin_value = float(margin) if np.ndim(margin) == 0 else tuple(float(m) for m in margin_array)
    if domain is None:
        domain = Box(true_states.min(axis=0), true_states.max(axis=0))
    return ErrorCalibration(error, int(true_states.shape[0]), float(quantile), margin_value, domain)
