"""The planar double integrator of the paper's landmark example, and its two scalar-input axes.

State x = [p_x, p_y, v_x, v_y], control u = [u_x, u_y], disturbance d = [d_px, d_py, d_vx, d_vy]:

    p⁺ = p + Ts (v + ½ Ts u + d_p),   v⁺ = v + Ts (u + d_v),   ‖u‖∞ <= ū,  ‖d‖∞ <= d̄.

The axes do not interact, so the plant splits exactly into two scalar-input subsystems
(p_i, v_i; u_i), each a `LinearSystem` with its own value function and filter (the paper's
decomposition). `AXIS_DIMS[i]` are the plant-state indices of axis i.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from guardian.sets import Box
from guardian.systems.base import LinearSystem

AXIS_DIMS = ((0, 2), (1, 3))  # (p_x, v_x) and (p_y, v_y) in the plant state


def axis_system(
    sampling_time: float = 0.1,
    control_bound: float = 5.0,
    disturbance_bound: float = 1e-5,
    safe_lower: float = 0.0,
    safe_upper: float = 10.0,
) -> LinearSystem:
    """Returns one axis (p, v; u): p⁺ = p + Ts v + ½Ts² u + Ts d_p, v⁺ = v + Ts u + Ts d_v.

    Safe set: safe_lower <= p <= safe_upper, v unconstrained, so c(x) is the distance of p to
    the nearer wall (the safe box's v bounds are infinite).
    """
    Ts = float(sampling_time)
    return LinearSystem(
        sampling_time=Ts,
        control_lower=-float(control_bound),
        control_upper=float(control_bound),
        disturbance=Box(np.full(2, -disturbance_bound), np.full(2, disturbance_bound)),
        A=np.array([[1.0, Ts], [0.0, 1.0]]),
        B=np.array([0.5 * Ts**2, Ts]),
        E=Ts * np.eye(2),
        offset=np.zeros(2),
        safe_box=Box(np.array([safe_lower, -np.inf]), np.array([safe_upper, np.inf])),
    )


def braking_distance(speed, control_bound: float = 5.0):
    """Returns v²/(2ū) (m), the continuous-time stopping distance at full deceleration."""
    return np.asarray(speed) ** 2 / (2.0 * control_bound)


@dataclass(frozen=True)
class DoubleIntegrator:
    """The 4-D plant: two identical-in-form axes, `axes[i]` acting on `AXIS_DIMS[i]`."""

    axes: tuple[LinearSystem, LinearSystem]

    @property
    def sampling_time(self) -> float:
        """Returns Ts (s)."""
        return self.axes[0].sampling_time

    @property
    def control_bound(self) -> float:
        """Returns ū, the bound on each of |u_x|, |u_y|."""
        return self.axes[0].control_upper

    def step(self, x: jax.Array, u: jax.Array, d: jax.Array) -> jax.Array:
        """Returns x⁺ (4,) for x (4,), u (2,) and d (4,), each axis by its subsystem."""
        x_next = jnp.zeros_like(x)
        for i, (axis, dims) in enumerate(zip(self.axes, AXIS_DIMS)):
            dims = np.asarray(dims)
            x_next = x_next.at[dims].set(axis.step(x[dims], u[i], d[dims]))
        return x_next

    def constraint(self, x: jax.Array) -> jax.Array:
        """Returns c(x) = min over axes of the wall distance (m), >= 0 exactly on the safe square."""
        return jnp.minimum(*(axis.constraint(x[np.asarray(dims)]) for axis, dims in zip(self.axes, AXIS_DIMS)))

    def joint_system(self) -> LinearSystem:
        """Returns the whole plant as one 4-D LinearSystem with the two inputs u = [u_x, u_y] (for a
        joint value function and the 2-input filter, beside the per-axis decomposition)."""
        n = 2 * self.axes[0].state_dim
        A, E, B = np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, len(self.axes)))
        lower, upper, d_lower, d_upper = (np.zeros(n) for _ in range(4))
        for i, (axis, dims) in enumerate(zip(self.axes, AXIS_DIMS)):
            block = np.ix_(dims, dims)
            A[block], E[block], B[list(dims), i] = axis.A, axis.E, axis.B[:, 0]
            lower[list(dims)], upper[list(dims)] = axis.safe_box.lower, axis.safe_box.upper
            d_lower[list(dims)], d_upper[list(dims)] = axis.disturbance.lower, axis.disturbance.upper
        return LinearSystem(
            sampling_time=self.sampling_time,
            control_lower=np.array([axis.control_lower for axis in self.axes], dtype=float),
            control_upper=np.array([axis.control_upper for axis in self.axes], dtype=float),
            disturbance=Box(d_lower, d_upper), A=A, B=B, E=E, offset=np.zeros(n), safe_box=Box(lower, upper))

    def sample_disturbance(self, key: jax.Array, shape: tuple[int, ...] = ()) -> jax.Array:
        """Returns d drawn uniformly from D, shape shape + (4,)."""
        keys = jax.random.split(key, 2)
        d = jnp.zeros(shape + (4,))
        for k, axis, dims in zip(keys, self.axes, AXIS_DIMS):
            d = d.at[..., np.asarray(dims)].set(axis.sample_disturbance(k, shape))
        return d


def double_integrator(
    sampling_time: float = 0.1,
    control_bound: float = 5.0,
    disturbance_bound: float = 1e-5,
    safe_lower: float = 0.0,
    safe_upper: float = 10.0,
) -> DoubleIntegrator:
    """Returns the paper's plant with safe set [safe_lower, safe_upper]² (m)."""
    axis = axis_system(sampling_time, control_bound, disturbance_bound, safe_lower, safe_upper)
    return DoubleIntegrator((axis, axis))
