"""Regular grids over a box of the state space, the support of a value function."""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from guardian.sets import Box


@dataclass(frozen=True)
class Grid:
    """A regular grid with `shape[i]` nodes from `lower[i]` to `upper[i]` (both included).

    Held as plain tuples so that a Grid is hashable and static under jit.
    """

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    shape: tuple[int, ...]

    def __post_init__(self):
        lower = tuple(float(v) for v in np.atleast_1d(self.lower))
        upper = tuple(float(v) for v in np.atleast_1d(self.upper))
        shape = tuple(int(v) for v in np.atleast_1d(self.shape))
        if not (len(lower) == len(upper) == len(shape)):
            raise ValueError(f"Grid: lower, upper and shape must have one entry per dimension, got "
                             f"{len(lower)}, {len(upper)}, {len(shape)}")
        if not all(np.isfinite(lower)) or not all(np.isfinite(upper)):
            raise ValueError("Grid: bounds must be finite")
        if any(lo >= hi for lo, hi in zip(lower, upper)):
            raise ValueError(f"Grid: need lower < upper in every dimension, got {lower}, {upper}")
        if any(n < 2 for n in shape):
            raise ValueError(f"Grid: need at least 2 nodes per dimension, got shape {shape}")
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)
        object.__setattr__(self, "shape", shape)

    @property
    def ndim(self) -> int:
        """Returns the number of dimensions."""
        return len(self.shape)

    @property
    def spacing(self) -> np.ndarray:
        """Returns the node spacing per dimension, shape (ndim,)."""
        return (np.array(self.upper) - np.array(self.lower)) / (np.array(self.shape) - 1)

    @property
    def box(self) -> Box:
        """Returns the grid's domain as a Box."""
        return Box(np.array(self.lower), np.array(self.upper))

    def coordinates(self, dim: int) -> np.ndarray:
        """Returns the node coordinates along `dim`, shape (shape[dim],)."""
        return self.lower[dim] + np.arange(self.shape[dim]) * self.spacing[dim]

    def nodes(self) -> jnp.ndarray:
        """Returns every node, shape shape + (ndim,)."""
        axes = [self.coordinates(i) for i in range(self.ndim)]
        return jnp.asarray(np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1))  # float32, on the host: no program

    def as_dict(self) -> dict:
        """Returns a JSON-serializable description."""
        return {"lower": list(self.lower), "upper": list(self.upper), "shape": list(self.shape)}
