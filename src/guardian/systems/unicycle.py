"""The unicycle, a two-input system: x = [p_x (m), p_y (m), θ (rad)], u = [v (m/s), ω (rad/s)].

    p_x⁺ = p_x + Ts (v cos θ + d_x),   p_y⁺ = p_y + Ts (v sin θ + d_y),   θ⁺ = θ + Ts (ω + d_θ),

with (v, ω) in a box and d in a box D. The safe set keeps the position in the square
|p_x|, |p_y| <= half_width and the heading in |θ| <= heading_limit: value-function grids are not
periodic, so the grid must hold every heading the filter may steer to (as the taxi's heading
limit does).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from guardian.sets import Box
from guardian.systems.base import ControlAffineSystem, pad_outward
from guardian.systems.taxi import interval_sin


def interval_cos(lower, upper):
    """Returns (min, max) of cos over [lower, upper] (radians): sin over the interval shifted by π/2."""
    return interval_sin(lower + 0.5 * math.pi, upper + 0.5 * math.pi)


@dataclass(frozen=True)
class UnicycleSystem(ControlAffineSystem):
    """x⁺ = x + Ts (g(x) u + d) with g(x) = [[cos θ, 0], [sin θ, 0], [0, 1]]; c(x) is the smaller of
    the distance to the square's walls (m) and half_width · (1 - |θ| / heading_limit)."""

    half_width: float = 1.0
    heading_limit: float = math.pi

    def drift(self, x, d):
        return x + self.sampling_time * d

    def control_gain(self, x):
        zero = jnp.zeros((), dtype=jnp.result_type(x, float))
        return self.sampling_time * jnp.stack([
            jnp.stack([jnp.cos(x[2]), zero]),
            jnp.stack([jnp.sin(x[2]), zero]),
            jnp.stack([zero, zero + 1.0]),
        ])

    def constraint(self, x):
        walls = self.half_width - jnp.maximum(jnp.abs(x[0]), jnp.abs(x[1]))
        return jnp.minimum(walls, self.half_width * (1.0 - jnp.abs(x[2]) / self.heading_limit))

    def enclose(self, state_box, u, disturbance_box=None):
        D = self.disturbance if disturbance_box is None else disturbance_box
        Ts = self.sampling_time
        speed, turn_rate = self.as_control(u)
        cos_lo, cos_hi = interval_cos(state_box.lower[2], state_box.upper[2])
        sin_lo, sin_hi = interval_sin(state_box.lower[2], state_box.upper[2])
        # v·[a, b] is [v a, v b] for v >= 0 and [v b, v a] for v < 0
        vx = jnp.stack([speed * cos_lo, speed * cos_hi])
        vy = jnp.stack([speed * sin_lo, speed * sin_hi])
        lower = state_box.lower + Ts * (jnp.stack([jnp.min(vx), jnp.min(vy), turn_rate]) + D.lower)
        upper = state_box.upper + Ts * (jnp.stack([jnp.max(vx), jnp.max(vy), turn_rate]) + D.upper)
        return pad_outward(Box.tree_unflatten(None, (lower, upper)))


def unicycle_system(
    sampling_time: float = 0.1,
    speed_bounds: tuple[float, float] = (-1.0, 1.0),
    turn_rate_bound: float = 1.0,
    disturbance_bound: tuple[float, float, float] = (0.01, 0.01, 0.01),
    half_width: float = 1.0,
    heading_limit: float = math.pi,
) -> UnicycleSystem:
    """Returns the unicycle with v ∈ speed_bounds (m/s), |ω| <= turn_rate_bound (rad/s),
    |d_x|, |d_y| (m/s), |d_θ| (rad/s) <= disturbance_bound, in the square of `half_width` (m)."""
    bound = np.asarray(disturbance_bound, dtype=float)
    return UnicycleSystem(
        sampling_time=float(sampling_time),
        control_lower=np.array([speed_bounds[0], -turn_rate_bound], dtype=float),
        control_upper=np.array([speed_bounds[1], turn_rate_bound], dtype=float),
        disturbance=Box(-bound, bound),
        half_width=float(half_width),
        heading_limit=float(heading_limit),
    )
