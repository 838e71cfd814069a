"""Axis-aligned boxes, the set representation of GUARDIAN's state bounds X̄ and of D."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from guardian import draws


def _is_concrete(value) -> bool:
    """Returns True where `value` holds numbers now (not a tracer inside jit/vmap)."""
    return not isinstance(value, jax.core.Tracer)


@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True)
class Box:
    """The box {x : lower <= x <= upper}; `lower`, `upper` have shape (n,).

    Shapes are validated always; values (NaN, lower > upper) only when concrete, so a Box
    can be built inside `jax.jit`. A NaN in a traced Box makes every query pessimistic:
    `contains` is False and `is_valid` is False.
    """

    lower: jax.Array
    upper: jax.Array

    def __post_init__(self):
        lower, upper = self.lower, self.upper
        if not (hasattr(lower, "shape") and hasattr(upper, "shape")):
            lower, upper = jnp.asarray(lower, dtype=float), jnp.asarray(upper, dtype=float)
            object.__setattr__(self, "lower", lower)
            object.__setattr__(self, "upper", upper)
        if lower.shape != upper.shape:
            raise ValueError(
                f"Box: lower and upper must have the same shape, got {lower.shape} and {upper.shape}"
            )
        if lower.ndim != 1:
            raise ValueError(f"Box: lower and upper must be 1-D arrays of shape (n,), got {lower.shape}")
        if _is_concrete(lower) and _is_concrete(upper):
            lo, hi = np.asarray(lower), np.asarray(upper)
            if np.isnan(lo).any() or np.isnan(hi).any():
                raise ValueError(f"Box: bounds contain NaN (lower={lo}, upper={hi})")
            if (lo > hi).any():
                raise ValueError(f"Box: lower > upper in dimensions {np.nonzero(lo > hi)[0].tolist()}")

    # pytree protocol: unflattening must not validate (leaves may be placeholders).
    def tree_flatten(self):
        return (self.lower, self.upper), None

    @classmethod
    def tree_unflatten(cls, aux, children):
        box = object.__new__(cls)
        object.__setattr__(box, "lower", children[0])
        object.__setattr__(box, "upper", children[1])
        return box

    @classmethod
    def point(cls, x) -> "Box":
        """Returns the zero-width box {x}."""
        x = jnp.atleast_1d(jnp.asarray(x, dtype=float))
        return cls(x, x)

    @classmethod
    def from_center(cls, center, radius) -> "Box":
        """Returns [center - radius, center + radius]; radius >= 0, scalar or shape (n,)."""
        center = jnp.atleast_1d(jnp.asarray(center, dtype=float))
        radius = jnp.broadcast_to(jnp.asarray(radius, dtype=float), center.shape)
        return cls(center - radius, center + radius)

    @property
    def dim(self) -> int:
        """Returns the number of dimensions n."""
        return self.lower.shape[0]

    @property
    def center(self) -> jax.Array:
        """Returns the midpoint, shape (n,)."""
        return 0.5 * (self.lower + self.upper)

    @property
    def width(self) -> jax.Array:
        """Returns upper - lower, shape (n,)."""
        return self.upper - self.lower

    def volume(self) -> jax.Array:
        """Returns the product of the widths (0 for a degenerate box)."""
        return jnp.prod(self.width)

    def is_valid(self) -> jax.Array:
        """Returns True where every bound is finite-or-infinite but not NaN and lower <= upper."""
        return jnp.all(self.lower <= self.upper)

    def contains(self, x) -> jax.Array:
        """Returns True where the point x (shape (n,)) lies in the box; NaN is never contained."""
        x = jnp.asarray(x)
        return jnp.all((x >= self.lower) & (x <= self.upper))

    def contains_box(self, other: "Box") -> jax.Array:
        """Returns True where `other` is a subset of this box."""
        return jnp.all((other.lower >= self.lower) & (other.upper <= self.upper))

    def intersect(self, other: "Box") -> "Box":
        """Returns the intersection; where it is empty, the bounds cross (check `is_valid`)."""
        _check_same_dim(self, other)
        return Box.tree_unflatten(
            None, (jnp.maximum(self.lower, other.lower), jnp.minimum(self.upper, other.upper))
        )

    def clip_to(self, other: "Box") -> "Box":
        """Returns this box with each bound clipped into `other` (never empty: a face if disjoint)."""
        _check_same_dim(self, other)
        lower = jnp.clip(self.lower, other.lower, other.upper)
        upper = jnp.clip(self.upper, other.lower, other.upper)
        return Box.tree_unflatten(None, (jnp.minimum(lower, upper), upper))

    def project(self, dims: Sequence[int]) -> "Box":
        """Returns the projection onto the dimensions `dims` (a static sequence of indices)."""
        dims = np.asarray(dims, dtype=int)
        if dims.ndim != 1 or (dims < 0).any() or (dims >= self.dim).any():
            raise ValueError(f"Box.project: dims must index 0..{self.dim - 1}, got {dims.tolist()}")
        return Box(self.lower[dims], self.upper[dims])

    def inflate(self, margin) -> "Box":
        """Returns [lower - margin, upper + margin]; margin >= 0, scalar or shape (n,)."""
        margin = jnp.asarray(margin)
        if margin.ndim not in (0, 1) or (margin.ndim == 1 and margin.shape != self.lower.shape):
            raise ValueError(f"Box.inflate: margin must be a scalar or shape {self.lower.shape}")
        if _is_concrete(margin) and (np.asarray(margin) < 0).any():
            raise ValueError("Box.inflate: margin must be >= 0")
        return Box(self.lower - margin, self.upper + margin)

    def vertices(self) -> jax.Array:
        """Returns the 2**n corners, shape (2**n, n)."""
        n = self.dim
        bits = (np.arange(2**n)[:, None] >> np.arange(n)[None, :]) & 1
        return jnp.where(bits.astype(bool), self.upper, self.lower)

    def lattice(self, num: int) -> jax.Array:
        """Returns the tensor lattice of `num` evenly spaced points per dimension, both bounds
        included, shape (num**n, n) (first dimension slowest)."""
        axes = [jnp.linspace(self.lower[i], self.upper[i], num) for i in range(self.lower.shape[0])]
        return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))

    def sample(self, key: jax.Array, num: int) -> jax.Array:
        """Returns `num` points drawn uniformly from the box, shape (num, n)."""
        u = draws.uniform(key, (num, self.dim))
        return self.lower + u * self.width


def _check_same_dim(a: Box, b: Box) -> None:
    if a.lower.shape != b.lower.shape:
        raise ValueError(f"Box: dimensions differ ({a.lower.shape} vs {b.lower.shape})")
