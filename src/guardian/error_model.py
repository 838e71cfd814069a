"""The estimator error model: calibrated bounds e per band of one state dimension, and the X̄ they give.

An estimator's error often depends on the state (TaxiNet's grows with the heading). Calibrating
one bound per band of a dimension k — band b holds the states whose k-th coordinate lies in
[edges[b], edges[b+1]] — and keeping each band's own δ_b, the true state x of band b satisfies
|x̂ - x| <= e_b except with probability δ_b. Given the verified box [l, u] ∋ x̂ of every estimate
the attack can cause, x therefore lies in

    X̄ = hull over b of ( [l - e_b, u + e_b] ∩ {s : s_k ∈ band b} )

except with probability max_b δ_b (the bands partition the calibrated range, so exactly one
holds x). A band whose piece is empty drops out: its error cannot explain the estimate. With one
band spanning (-∞, ∞) this is the usual X̄ = [l - e, u + e]. States outside the bands' range were
never calibrated; where no band's piece is non-empty X̄ falls back to [l - max e_b, u + max e_b].
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from guardian.nn.calibrate import ErrorCalibration, calibrate_error
from guardian.sets import Box


@dataclass(frozen=True)
class ErrorBands:
    """Calibrations per band of state dimension `dimension`: band b covers [edges[b], edges[b+1]]."""

    dimension: int
    edges: tuple[float, ...]
    calibrations: tuple[ErrorCalibration, ...]

    def __post_init__(self):
        edges = np.asarray(self.edges, dtype=float)
        if len(self.calibrations) != len(edges) - 1 or len(edges) < 2 or not (np.diff(edges) > 0).all():
            raise ValueError(f"ErrorBands: need increasing edges and one calibration per band, got edges {self.edges} "
                             f"and {len(self.calibrations)} calibrations")

    @classmethod
    def single(cls, calibration: ErrorCalibration) -> "ErrorBands":
        """Returns the model of one calibration over the whole state space (X̄ = [l - e, u + e])."""
        return cls(0, (-np.inf, np.inf), (calibration,))

    @property
    def errors(self) -> np.ndarray:
        """Returns e_b for every band, shape (B, n)."""
        return np.stack([np.atleast_1d(c.error) for c in self.calibrations])

    @property
    def miss_probability(self) -> float:
        """Returns δ = max_b δ_b: the per-observation probability that X̄ misses the true state."""
        return max(c.miss_probability for c in self.calibrations)

    def state_set(self, lower: jnp.ndarray, upper: jnp.ndarray) -> Box:
        """Returns X̄ of the module docstring for the verified box [lower, upper] of the estimate, shape (n,)."""
        errors = jnp.asarray(self.errors, dtype=jnp.float32)
        k = self.dimension
        edges = jnp.asarray(self.edges, dtype=jnp.float32)
        low, high = lower[None, :] - errors, upper[None, :] + errors  # (B, n)
        low = low.at[:, k].set(jnp.maximum(low[:, k], edges[:-1]))
        high = high.at[:, k].set(jnp.minimum(high[:, k], edges[1:]))
        nonempty = (low[:, k] <= high[:, k])[:, None]
        widest = jnp.max(errors, axis=0)
        hull_low = jnp.min(jnp.where(nonempty, low, jnp.inf), axis=0)
        hull_high = jnp.max(jnp.where(nonempty, high, -jnp.inf), axis=0)
        any_band = nonempty.any()
        return Box.tree_unflatten(None, (jnp.where(any_band, hull_low, lower - widest),
                                         jnp.where(any_band, hull_high, upper + widest)))

    def as_dict(self) -> dict:
        """Returns a JSON-serializable record (edges, each band's calibration and δ)."""
        return {"dimension": self.dimension, "edges": [float(e) for e in self.edges],
                "bands": [c.as_dict() for c in self.calibrations], "miss_probability": self.miss_probability}

    @classmethod
    def from_dict(cls, data: dict) -> "ErrorBands":
        """Returns the model stored by `as_dict`."""
        return cls(int(data["dimension"]), tuple(float(e) for e in data["edges"]),
                   tuple(ErrorCalibration.from_dict(b) for b in data["bands"]))


def calibrate_bands(true_states, estimates, dimension: int, edges, miss_probability: float | None = None,
                    quantile: float = 1.0) -> ErrorBands:
    """Returns one `calibrate_error` per band of the TRUE state's `dimension` (arrays (N, n)), each at
    `miss_probability` if given (else `quantile`); samples outside the edges are not used."""
    true_states, estimates = np.asarray(true_states, dtype=float), np.asarray(estimates, dtype=float)
    coordinate = true_states[:, dimension]
    calibrations = []
    for b, (low, high) in enumerate(zip(edges[:-1], edges[1:])):
        inside = (coordinate >= low) & ((coordinate < high) | ((b == len(edges) - 2) & (coordinate <= high)))
        if not inside.any():
            raise ValueError(f"calibrate_bands: no sample in band [{low}, {high}] of dimension {dimension}")
        calibrations.append(calibrate_error(true_states[inside], estimates[inside], quantile=quantile,
                                            miss_probability=miss_probability))
    return ErrorBands(dimension, tuple(float(e) for e in edges), tuple(calibrations))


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

