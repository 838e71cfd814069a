"""The continuous-time value function from `hj_reachability`, for comparison with the DP solver.

The discrete map x⁺ = f_d(x, d) + g(x) u is read as a forward-Euler step of
    ẋ = (f_d(x, 0) - x) / Ts + (g(x) / Ts) u + (∂f_d/∂d / Ts) d,
which is exact in the limit Ts → 0 for systems written as x⁺ = x + Ts·(...), as all of this
project's are. The backward reachable tube of {c < 0} is then solved with the control
maximizing and the disturbance minimizing the value; U ⊂ Rᵐ is the system's control box
(hj_reachability's optimal control of a box for a control-affine Hamiltonian: each input at the
bound the sign of ∇Vᵀ g_i picks).
"""

from __future__ import annotations

import hj_reachability as hj
import jax
import jax.numpy as jnp
import numpy as np

from guardian.reach.grid import Grid
from guardian.reach.value_function import ValueFunction
from guardian.systems.base import ControlAffineSystem


class _ContinuousDynamics(hj.ControlAndDisturbanceAffineDynamics):
    """The continuous-time reading of a discrete control-affine system."""

    def __init__(self, system: ControlAffineSystem):
        self.system = system
        D = system.disturbance
        super().__init__(
            control_mode="max",
            disturbance_mode="min",
            control_space=hj.sets.Box(jnp.asarray(system.control_box.lower, jnp.float32),
                                      jnp.asarray(system.control_box.upper, jnp.float32)),
            disturbance_space=hj.sets.Box(jnp.asarray(D.lower), jnp.asarray(D.upper)),
        )

    def open_loop_dynamics(self, state, time):
        zero = jnp.zeros(self.system.state_dim)
        return (self.system.drift(state, zero) - state) / self.system.sampling_time

    def control_jacobian(self, state, time):
        return self.system.control_gain(state) / self.system.sampling_time  # (n, m)

    def disturbance_jacobian(self, state, time):
        zero = jnp.zeros(self.system.state_dim)
        return jax.jacfwd(lambda d: self.system.drift(state, d))(zero) / self.system.sampling_time


def solve_continuous(
    system: ControlAffineSystem,
    grid: Grid,
    horizon: float,
    accuracy: str = "very_high",
    periodic_dims: tuple[int, ...] | None = None,
) -> ValueFunction:
    """Returns V(x) = value of the backward reachable tube over `horizon` seconds, on `grid`."""
    domain = hj.sets.Box(jnp.asarray(grid.lower), jnp.asarray(grid.upper))
    hj_grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        domain, grid.shape, periodic_dims=periodic_dims)
    expected = np.stack(np.meshgrid(*[grid.coordinates(i) for i in range(grid.ndim)], indexing="ij"), -1)
    if not np.allclose(np.asarray(hj_grid.states), expected, atol=1e-5):
        raise ValueError("hj_reachability placed its nodes differently from the Grid; "
                         "use non-periodic dimensions")
    constraint = jax.vmap(system.constraint)(hj_grid.states.reshape(-1, grid.ndim)).reshape(grid.shape)
    settings = hj.SolverSettings.with_accuracy(
        accuracy, hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
    values = hj.step(settings, _ContinuousDynamics(system), hj_grid, 0.0, constraint, -float(horizon),
                     progress_bar=False)
    meta = {"solver": "hj_reachability", "horizon": float(horizon), "accuracy": accuracy}
    return ValueFunction(grid, jnp.asarray(values), meta)
