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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

CONFIDENCE = 0.999  # the probability over the calibration draw of `miss_probability_at_confidence`


@dataclass(frozen=True)
class ErrorCalibration:
    """The calibrated error bound e, shape (n,), how it was obtained, and δ (recorded with the model)."""

    error: np.ndarray
    num_samples: int
    quantile: float
    margin: float | tuple[float, ...]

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

    def as_dict(self) -> dict:
        """Returns a JSON-serializable dict for a model's metadata (δ included, for the record)."""
        margin = self.margin if np.ndim(self.margin) == 0 else list(self.margin)
        return {"error": np.asarray(self.error).tolist(), "num_samples": self.num_samples,
                "quantile": self.quantile, "margin": margin, "miss_probability": self.miss_probability,
                "miss_probability_at_confidence": self.miss_probability_at_confidence, "confidence": CONFIDENCE}

    @classmethod
    def from_dict(cls, data: dict) -> "ErrorCalibration":
        """Returns the calibration stored by `as_dict` (δ is recomputed from N and the quantile)."""
        margin = data["margin"] if np.ndim(data["margin"]) == 0 else tuple(data["margin"])
        return cls(np.asarray(data["error"], dtype=float), int(data["num_samples"]), float(data["quantile"]), margin)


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
                    miss_probability: float | None = None) -> ErrorCalibration:
    """Returns e_i = quantile_q |estimate_i - true_i| + margin_i over the N samples, for arrays of shape (N, n).

    The quantile is the order statistic at or above q (as numpy's method "higher"), so q = 1 gives
    the maximum and the bound is never interpolated below an observed error. Given
    `miss_probability`, q is instead the smallest whose δ (module docstring) is at most that
    (ValueError if N is too small for it). `margin` is a scalar or shape (n,), >= 0.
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
    return ErrorCalibration(error, int(true_states.shape[0]), float(quantile), margin_value)
