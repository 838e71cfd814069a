"""The landmark example's nominal paths and the controllers that track them (m, s, m/s, m/s²).

The paper's path, as the authors' published code flies it: start at rest at the centre c of the
10 × 10 m square, accelerate at `acceleration` along a straight segment to the right until the
cruise `speed`, turn left onto the circle of radius R about c through a fillet (an arc of radius
r_f tangent to both), then go round the circle counter-clockwise at the cruise speed. The
straight segment ends at c + (L, 0) with L = √((R − r_f)² − r_f²); the fillet's centre is
c + (L, r_f) and it meets the circle at polar angle φ = atan2(r_f, L) about c.

Its tracker (the authors' controller): u = r̈ + k_p (r − p̂) + k_d (ṙ − v̂), clipped to
±`acceleration_bound` per axis — well inside the filter's control set.

The circle controller (this project's earlier default, kept as `path = "circle"`) follows the
circle from any point: a desired velocity along the tangent plus a radial correction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np


@dataclass(frozen=True)
class PaperPath:
    """The straight segment, fillet and circle of the paper's path, flown from rest."""

    centre: tuple[float, float] = (5.0, 5.0)
    radius: float = 4.9
    fillet_radius: float = 2.0  # not published: its feed-forward at 1 m/s is half the tracker's ±1 m/s² clip
    speed: float = 1.0
    acceleration: float = 0.5  # along the straight segment, from rest to `speed`

    def __post_init__(self):
        if not 0 < self.fillet_radius < self.radius / 2:
            raise ValueError(f"PaperPath: fillet_radius must be in (0, radius/2), got {self.fillet_radius}")
        if self.speed <= 0 or self.acceleration <= 0 or self.speed**2 / (2 * self.acceleration) > self.straight_length:
            raise ValueError("PaperPath: speed and acceleration must be > 0 and reach the speed on the straight segment")

    @property
    def straight_length(self) -> float:
        """Returns L (m), the length of the straight segment from the centre."""
        return math.sqrt((self.radius - self.fillet_radius) ** 2 - self.fillet_radius**2)

    @property
    def join_angle(self) -> float:
        """Returns φ (rad), the polar angle about the centre where the fillet meets the circle."""
        return math.atan2(self.fillet_radius, self.straight_length)

    @property
    def fillet_length(self) -> float:
        """Returns the fillet's arc length (m): it turns the heading from 0 to φ + π/2."""
        return self.fillet_radius * (self.join_angle + math.pi / 2)

    def arc_length(self, t):
        """Returns (s, ṡ, s̈) at time t (s): distance along the path (m), speed, acceleration."""
        ramp = self.speed / self.acceleration
        accelerating = t < ramp
        s = jnp.where(accelerating, 0.5 * self.acceleration * t**2,
                      0.5 * self.speed * ramp + self.speed * (t - ramp))
        return s, jnp.where(accelerating, self.acceleration * t, self.speed), jnp.where(accelerating, self.acceleration, 0.0)

    def reference(self, t):
        """Returns (r, ṙ, r̈) at time t (s), each (2,): position (m), velocity, acceleration."""
        s, s_dot, s_ddot = self.arc_length(jnp.asarray(t, jnp.float32))
        centre = jnp.asarray(self.centre, jnp.float32)
        length, fillet = self.straight_length, self.fillet_length
        on_fillet, on_circle = (s > length) & (s <= length + fillet), s > length + fillet
        # the polar angle about the current arc's centre, and that centre and radius
        fillet_angle = -math.pi / 2 + (s - length) / self.fillet_radius
        circle_angle = self.join_angle + (s - length - fillet) / self.radius
        angle = jnp.where(on_circle, circle_angle, fillet_angle)
        radius = jnp.where(on_circle, self.radius, self.fillet_radius)
        arc_centre = jnp.where(on_circle, centre, centre + jnp.array([length, self.fillet_radius], jnp.float32))
        outward = jnp.stack([jnp.cos(angle), jnp.sin(angle)])
        tangent = jnp.stack([-jnp.sin(angle), jnp.cos(angle)])
        on_arc = on_fillet | on_circle
        position = jnp.where(on_arc, arc_centre + radius * outward, centre + jnp.stack([s, 0.0 * s]))
        direction = jnp.where(on_arc, tangent, jnp.array([1.0, 0.0], jnp.float32))
        centripetal = jnp.where(on_arc, -s_dot**2 / radius * outward, 0.0)
        return position, s_dot * direction, s_ddot * direction + centripetal


def tracking_controller(path: PaperPath, position_gain: float, velocity_gain: float, acceleration_bound: float):
    """Returns (x̂, t) ↦ u (2,): feed-forward r̈ plus PD feedback on the estimate, clipped per axis."""
    def nominal(x_hat, t):
        r, r_dot, r_ddot = path.reference(t)
        u = r_ddot + position_gain * (r - x_hat[:2]) + velocity_gain * (r_dot - x_hat[2:])
        return jnp.clip(u, -acceleration_bound, acceleration_bound)
    return nominal


def circle_controller(centre, radius: float, speed: float, radial_gain: float, velocity_gain: float,
                      control_bound: float):
    """Returns (x̂, t) ↦ u (2,): follow the circle counter-clockwise at `speed` from the estimate.

    Desired velocity = speed along the tangent + radial_gain · (R − r̂) along the outward normal;
    u = velocity_gain · (v_des − v̂) − (speed²/R) · normal (centripetal feed-forward), clipped.
    """
    centre = jnp.asarray(centre, dtype=jnp.float32)

    def nominal(x_hat, t):
        offset = x_hat[:2] - centre
        distance = jnp.maximum(jnp.linalg.norm(offset), 1e-3)
        normal = offset / distance
        tangent = jnp.array([-normal[1], normal[0]])
        v_des = speed * tangent + radial_gain * (radius - distance) * normal
        u = velocity_gain * (v_des - x_hat[2:]) - speed**2 / radius * normal
        return jnp.clip(u, -control_bound, control_bound)

    return nominal


def circle_points(centre, radius: float, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Returns (positions, outward unit normals) on the circle at `angles` (rad), each (N, 2)."""
    normal = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return np.asarray(centre) + radius * normal, normal


def path_starts(config) -> np.ndarray:
    """Returns the undisturbed initial plant states (B, 4) of a landmarks config: at rest at the paper
    path's start (the centre), or evenly spaced on the circle moving along it."""
    num = config.num_trajectories
    if config.path == "paper":
        return np.tile(np.array([*config.circle_centre, 0.0, 0.0]), (num, 1))
    on_circle, normal = circle_points(config.circle_centre, config.circle_radius, 2 * np.pi * np.arange(num) / num)
    return np.concatenate([on_circle, config.speed * np.stack([-normal[:, 1], normal[:, 0]], axis=1)], axis=1)
