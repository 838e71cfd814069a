"""The taxiing aircraft of the paper's "Taxinet Safety" section, and its cross-track/heading part.

Plant (x = [p_x, p_y, θ]: down-track m, cross-track m, heading rad):
    p_x⁺ = p_x + Ts (v cos θ + d_x),  p_y⁺ = p_y + Ts (v sin θ + d_y),
    θ⁺ = θ + Ts (v/ℓ · tan φ + d_θ),  φ ∈ [-12°, 12°] the rudder angle.
p_x does not affect safety (|p_y| <= 10 m), so the filter's system is the (p_y, θ) part, which is
control-affine in u = tan φ ∈ [-tan 12°, tan 12°]. Inside this module θ is in radians; the
estimator's heading output is in degrees and is converted where it enters the loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from guardian.sets import Box
from guardian.systems.base import ControlAffineSystem, pad_outward

SPEED = 5.0  # v, m/s
WHEELBASE = 5.0  # ℓ, m
SAMPLING_TIME = 0.1  # Ts, s
MAX_RUDDER_DEG = 12.0  # |φ| <= 12°
RUNWAY_HALF_WIDTH = 10.0  # safe set |p_y| <= 10 m
DISTURBANCE_BOUND = (0.02, 0.02, 0.01)  # |d_x|, |d_y| (m/s), |d_θ| (rad/s)


def interval_sin(lower: jax.Array, upper: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Returns (min, max) of sin over [lower, upper] (radians), exact up to float rounding.

    sin is monotone between consecutive extrema, so the range is spanned by the endpoint values
    plus +1 where some π/2 + 2kπ lies in the interval and -1 where some -π/2 + 2kπ does.
    """
    two_pi = 2.0 * math.pi

    def contains(peak):
        k = jnp.ceil((lower - peak) / two_pi)
        return peak + k * two_pi <= upper

    s_lo, s_hi = jnp.sin(lower), jnp.sin(upper)
    wide = (upper - lower) >= two_pi
    low = jnp.where(contains(-0.5 * math.pi) | wide, -1.0, jnp.minimum(s_lo, s_hi))
    high = jnp.where(contains(0.5 * math.pi) | wide, 1.0, jnp.maximum(s_lo, s_hi))
    return low, high


def rudder_to_control(phi_deg: jax.Array) -> jax.Array:
    """Returns u = tan(φ) for the rudder angle φ in degrees."""
    return jnp.tan(jnp.deg2rad(phi_deg))


def control_to_rudder(u: jax.Array) -> jax.Array:
    """Returns the rudder angle φ (degrees) with tan(φ) = u."""
    return jnp.rad2deg(jnp.arctan(u))


@dataclass(frozen=True)
class TaxiSystem(ControlAffineSystem):
    """The (p_y, θ) part of the taxiing aircraft, x = [p_y (m), θ (rad)], u = tan φ.

    p_y⁺ = p_y + Ts (v sin θ + d_y), θ⁺ = θ + Ts (v/ℓ · u + d_θ); c(x) = half_width - |p_y|, or
    with a `heading_limit` (rad) c(x) = min(half_width - |p_y|, half_width (1 - |θ| / heading_limit)):
    the safe set then also keeps θ where the estimator's error bound was calibrated.
    """

    speed: float = SPEED
    wheelbase: float = WHEELBASE
    half_width: float = RUNWAY_HALF_WIDTH
    heading_limit: float | None = None

    def drift(self, x, d):
        Ts = self.sampling_time
        return jnp.stack([x[0] + Ts * (self.speed * jnp.sin(x[1]) + d[0]), x[1] + Ts * d[1]])

    def control_gain(self, x):
        zero = jnp.zeros((), dtype=jnp.result_type(x, float))
        return jnp.stack([zero, zero + self.sampling_time * self.speed / self.wheelbase])[:, None]

    def constraint(self, x):
        runway = self.half_width - jnp.abs(x[0])
        if self.heading_limit is None:
            return runway
        return jnp.minimum(runway, self.half_width * (1.0 - jnp.abs(x[1]) / self.heading_limit))

    def enclose(self, state_box, u, disturbance_box=None):
        D = self.disturbance if disturbance_box is None else disturbance_box
        Ts = self.sampling_time
        u = self.as_control(u)[0]
        sin_lo, sin_hi = interval_sin(state_box.lower[1], state_box.upper[1])
        lower = jnp.stack([
            state_box.lower[0] + Ts * (self.speed * sin_lo + D.lower[0]),
            state_box.lower[1] + Ts * (self.speed / self.wheelbase * u + D.lower[1]),
        ])
        upper = jnp.stack([
            state_box.upper[0] + Ts * (self.speed * sin_hi + D.upper[0]),
            state_box.upper[1] + Ts * (self.speed / self.wheelbase * u + D.upper[1]),
        ])
        return pad_outward(Box.tree_unflatten(None, (lower, upper)))


def taxi_system(
    sampling_time: float = SAMPLING_TIME,
    max_rudder_deg: float = MAX_RUDDER_DEG,
    disturbance_bound: tuple[float, float, float] = DISTURBANCE_BOUND,
    half_width: float = RUNWAY_HALF_WIDTH,
    heading_limit_deg: float | None = None,
) -> TaxiSystem:
    """Returns the (p_y, θ) system with u = tan φ ∈ [-tan φ_max, tan φ_max], D = [±d_y, ±d_θ],
    and the safe set |p_y| <= half_width (and |θ| <= heading_limit_deg where given)."""
    u_max = math.tan(math.radians(max_rudder_deg))
    bound = np.array(disturbance_bound[1:], dtype=float)
    return TaxiSystem(
        sampling_time=float(sampling_time),
        control_lower=-u_max,
        control_upper=u_max,
        disturbance=Box(-bound, bound),
        half_width=float(half_width),
        heading_limit=None if heading_limit_deg is None else math.radians(heading_limit_deg),
    )


def plant_disturbance_box(disturbance_bound: tuple[float, float, float] = DISTURBANCE_BOUND) -> Box:
    """Returns D of the 3-D plant: [±d_x, ±d_y, ±d_θ]."""
    bound = np.array(disturbance_bound, dtype=float)
    return Box(-bound, bound)


def plant_step(system: TaxiSystem, x: jax.Array, u: jax.Array, d: jax.Array) -> jax.Array:
    """Returns the 3-D plant state [p_x, p_y, θ]⁺ for u = tan φ and d = [d_x, d_y, d_θ]."""
    p_x = x[0] + system.sampling_time * (system.speed * jnp.cos(x[2]) + d[0])
    lateral = system.step(x[1:], u, d[1:])
    return jnp.concatenate([p_x[None], lateral])
