"""Discrete-time control-affine systems x⁺ = f_d(x, d) + g(x) u, u ∈ U ⊂ Rᵐ a box (the paper's eq. 1).

A control is an array of shape (m,); where m = 1 a scalar is accepted and read as shape (1,)
(`ControlAffineSystem.as_control`), so one-input systems keep their scalar API on the same code.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from guardian import draws
from guardian.sets import Box

# Relative outward padding applied to every enclosure so that float32 rounding in the interval
# arithmetic cannot make an enclosure miss a reachable point (rounding errors are ~1e-7 relative).
ENCLOSURE_PADDING = 1e-6


def pad_outward(box: Box) -> Box:
    """Returns `box` widened by ENCLOSURE_PADDING · (1 + |bound|) on each side."""
    return Box.tree_unflatten(
        None,
        (
            box.lower - ENCLOSURE_PADDING * (1.0 + jnp.abs(box.lower)),
            box.upper + ENCLOSURE_PADDING * (1.0 + jnp.abs(box.upper)),
        ),
    )


@dataclass(frozen=True)
class ControlAffineSystem:
    """Base class: a discrete-time system with control u in the box U = [control_lower, control_upper].

    `control_lower`, `control_upper` have shape (m,), or are scalars for m = 1 (kept as given;
    `control_box` is always the Box of shape (m,)). Subclasses implement `drift(x, d)` (f_d),
    `control_gain(x)` (g, shape (n, m)), `constraint(x)` (c(x) >= 0 on the safe set) and
    `enclose(state_box, u, disturbance_box)` (a sound box around f(X, u, D) for one control u).
    `sampling_time` Ts (s) links the discrete map to the continuous-time one used by the
    hj_reachability adapter: ẋ ≈ (f(x, u, d) - x) / Ts.
    """

    sampling_time: float
    control_lower: float | np.ndarray
    control_upper: float | np.ndarray
    disturbance: Box = field(repr=False)

    def __post_init__(self):
        lower, upper = np.asarray(self.control_lower, float), np.asarray(self.control_upper, float)
        if lower.shape != upper.shape or lower.ndim > 1 or lower.size == 0:
            raise ValueError(f"control_lower and control_upper must be scalars or of one shape (m,), "
                             f"got {lower.shape} and {upper.shape}")
        if not (np.isfinite(lower).all() and np.isfinite(upper).all() and (lower <= upper).all()):
            raise ValueError(f"control bounds must be finite with lower <= upper, got {lower} and {upper}")

    @property
    def state_dim(self) -> int:
        """Returns n, the state dimension."""
        return self.disturbance.dim

    @property
    def control_dim(self) -> int:
        """Returns m, the number of control inputs."""
        return int(np.size(self.control_lower))

    @property
    def control_box(self) -> Box:
        """Returns U as a Box of shape (m,)."""
        m = self.control_dim
        return Box(np.reshape(np.asarray(self.control_lower, float), (m,)),
                   np.reshape(np.asarray(self.control_upper, float), (m,)))

    @property
    def control_bounds(self) -> tuple[float | np.ndarray, float | np.ndarray]:
        """Returns (u_lo, u_hi) as given (scalars or shape (m,))."""
        return (self.control_lower, self.control_upper)

    def as_control(self, u) -> jax.Array:
        """Returns u as shape (m,): a scalar or any array of m elements is reshaped."""
        return jnp.reshape(jnp.asarray(u), (self.control_dim,))

    def as_controls(self, controls) -> jax.Array:
        """Returns a batch of controls as shape (K, m); for m = 1 a shape (K,) batch is accepted."""
        return jnp.reshape(jnp.asarray(controls), (-1, self.control_dim))

    def drift(self, x: jax.Array, d: jax.Array) -> jax.Array:
        """Returns f_d(x, d), shape (n,)."""
        raise NotImplementedError

    def control_gain(self, x: jax.Array) -> jax.Array:
        """Returns g(x), shape (n, m)."""
        raise NotImplementedError

    def constraint(self, x: jax.Array) -> jax.Array:
        """Returns c(x), a scalar that is >= 0 exactly on the safe set C."""
        raise NotImplementedError

    def enclose(self, state_box: Box, u: jax.Array, disturbance_box: Box | None = None) -> Box:
        """Returns a box containing f(s, u, d) for every s in state_box and d in disturbance_box
        (u one control, shape (m,) or a scalar for m = 1)."""
        raise NotImplementedError

    def enclose_control_box(self, state_box: Box, control_box: Box, disturbance_box: Box | None = None) -> Box:
        """Returns a box containing f(s, u, d) for every s in state_box, u in control_box, d in D.

        f is affine in u for fixed (s, d), so over a box of u it lies in the convex hull of its
        values at the box's 2^m corners; the hull of the corners' enclosures therefore holds it.
        """
        corners = control_box.vertices()
        boxes = jax.vmap(lambda u: self.enclose(state_box, u, disturbance_box))(corners)
        return Box.tree_unflatten(None, (jnp.min(boxes.lower, axis=0), jnp.max(boxes.upper, axis=0)))

    def step(self, x: jax.Array, u: jax.Array, d: jax.Array) -> jax.Array:
        """Returns x⁺ = f_d(x, d) + g(x) u, shape (n,)."""
        return self.drift(x, d) + self.control_gain(x) @ self.as_control(u)

    def clip_control(self, u: jax.Array) -> jax.Array:
        """Returns u clipped to U, in u's shape."""
        box = self.control_box
        return jnp.reshape(jnp.clip(self.as_control(u), box.lower, box.upper), jnp.shape(u))

    def sample_disturbance(self, key: jax.Array, shape: tuple[int, ...] = ()) -> jax.Array:
        """Returns disturbances drawn uniformly from D, shape shape + (n,)."""
        u = draws.uniform(key, shape + (self.state_dim,))
        return self.disturbance.lower + u * self.disturbance.width

    def check_state(self, x) -> np.ndarray:
        """Returns x as a float array after checking it has shape (n,) and no NaN (API boundary)."""
        x = np.asarray(x, dtype=float)
        if x.shape != (self.state_dim,):
            raise ValueError(f"state must have shape ({self.state_dim},), got {x.shape}")
        if np.isnan(x).any():
            raise ValueError("state contains NaN")
        return x


@dataclass(frozen=True)
class LinearSystem(ControlAffineSystem):
    """x⁺ = A x + B u + E d + c, with the exact enclosure of interval arithmetic.

    `A` (n, n), `B` (n, m) (or (n,) for one input, stored as (n, 1)), `E` (n, n), `offset` (n,),
    and the safe set as the box
    `safe_box`: c(x) = min_i min(x_i - safe_lo_i, safe_hi_i - x_i) for the dimensions where
    the safe box is finite (a signed distance to the box's faces, inside).
    """

    A: np.ndarray = field(default=None, repr=False)
    B: np.ndarray = field(default=None, repr=False)
    E: np.ndarray = field(default=None, repr=False)
    offset: np.ndarray = field(default=None, repr=False)
    safe_box: Box = field(default=None, repr=False)

    def __post_init__(self):
        super().__post_init__()
        B = np.asarray(self.B, dtype=float)
        object.__setattr__(self, "B", B.reshape(B.shape[0], -1))
        if self.B.shape[1] != self.control_dim:
            raise ValueError(f"B has {self.B.shape[1]} columns, the control bounds {self.control_dim} inputs")

    def drift(self, x, d):
        return jnp.asarray(self.A) @ x + jnp.asarray(self.E) @ d + jnp.asarray(self.offset)

    def control_gain(self, x):
        return jnp.asarray(self.B, dtype=jnp.result_type(x, float))

    def constraint(self, x):
        lo, hi = np.asarray(self.safe_box.lower), np.asarray(self.safe_box.upper)
        finite_lo, finite_hi = np.isfinite(lo), np.isfinite(hi)
        margins = jnp.concatenate([(x - lo)[finite_lo], (hi - x)[finite_hi]])
        return jnp.min(margins)

    def enclose(self, state_box, u, disturbance_box=None):
        D = self.disturbance if disturbance_box is None else disturbance_box
        A, E = jnp.asarray(self.A), jnp.asarray(self.E)
        control = jnp.asarray(self.B) @ self.as_control(u)
        center = A @ state_box.center + E @ D.center + control + jnp.asarray(self.offset)
        radius = jnp.abs(A) @ (0.5 * state_box.width) + jnp.abs(E) @ (0.5 * D.width)
        return pad_outward(Box.tree_unflatten(None, (center - radius, center + radius)))
