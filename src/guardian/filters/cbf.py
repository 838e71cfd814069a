"""The measurement-robust CBF baselines of the paper's comparison: MR-CBF, R-CBF and R-CBF-QP.

All three are safety filters  u* = argmin_{u ∈ [u_lo, u_hi]} (u - u_nom)²  subject to one CBF
constraint of the form

    a + b·u - c·|u| >= 0        (c >= 0; c = 0 makes it a QP, c > 0 an SOCP)

evaluated at a state estimate x̂. The constraint comes from the continuous-time CBF condition
L_f h + L_g h·u >= -α h, which is the discrete condition h(x⁺) - h(x) >= -γ h(x) to first order
in Ts with α = γ/Ts: for the discrete system x⁺ = f_d(x, d) + g(x)u the Lie derivatives use the
continuous-time equivalents f(x) = (f_d(x, 0) - x)/Ts and g(x)/Ts (the disturbance d is not
modelled by these filters, as in their papers). One exact closed form (`solve_closed_form`) solves
the program for scalar u and is the jitted runtime path of all three filters; `solve_cvxpy` solves
the same program with cvxpy (ECOS for the SOCP, Clarabel for the QP), for any number of inputs,
and is available to the filters through `solver="cvxpy"` (a host callback) for cross-checks.

A program with no feasible u (the constraint cannot hold inside the input bounds) is a failed
solve: the filter applies the control that maximizes the constraint's slack a + b·u - c·|u| over
[u_lo, u_hi] (ties broken toward u_nom) and sets FAULT_CBF_INFEASIBLE in the Decision.

How each filter reads the state set it is given: MR-CBF and R-CBF-QP take x̂ = center of X̄ and
the error bound e = half its width (the smallest ball around an estimate that holds X̄, so both
use exactly GUARDIAN's state bounds); R-CBF has `uses_state_set = False`, so the loop hands it
the zero-width box at the estimator's x̂ and it needs no error bound. In every Decision,
`phi_nominal` and `phi_applied` hold the constraint's slack (1/s; >= 0 means satisfied) at the
nominal and the applied control.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from guardian import draws
from guardian.filters.base import (
    FAULT_CBF_INFEASIBLE, FAULT_INVALID_NOMINAL, FAULT_INVALID_STATE_SET, FAULT_NONE, Decision,
    SafetyFilter,
)
from guardian.sets import Box
from guardian.systems.base import ControlAffineSystem

TIE_TOLERANCE = 1e-9  # slack values this close count as equal when breaking ties toward u_nominal


class CBFConstraint(NamedTuple):
    """The constraint a + b·u - c·|u| >= 0 on a scalar u (a, b, c scalar arrays, c >= 0)."""

    a: jax.Array
    b: jax.Array
    c: jax.Array

    def slack(self, u):
        """Returns a + b·u - c·|u| (>= 0 where the constraint holds)."""
        return self.a + self.b * u - self.c * jnp.abs(u)


def unit_ball_barrier(x: jax.Array) -> jax.Array:
    """Returns h(x) = 1 - ‖x‖², the barrier of the authors' code for the safe set |x| <= 1."""
    return 1.0 - jnp.sum(x ** 2)


def lie_derivatives(system: ControlAffineSystem, barrier: Callable, x: jax.Array):
    """Returns (h(x), L_f h(x), L_g h(x)) with f = (f_d(x, 0) - x)/Ts and g = g(x)/Ts: h and L_f h
    scalars, L_g h = ∇hᵀ g of shape (m,)."""
    ts = system.sampling_time
    h, grad = jax.value_and_grad(barrier)(x)
    drift = (system.drift(x, jnp.zeros_like(x)) - x) / ts
    gain = system.control_gain(x) / ts
    return h, jnp.dot(grad, drift), grad @ gain


def unit_ball_lipschitz(alpha, center, radius):
    """Returns (L_{L_f h}, L_{L_g h}, L_{α∘h}) of h = 1 - x² on ẋ = u over [x̂ - e, x̂ + e].

    L_f h = 0, so its constant is 0; L_g h = -2x has constant 2 everywhere; α∘h = α(1 - x²) has
    derivative -2αx, so its constant over the ball is 2α(|x̂| + e) (local constants, which Dean et
    al. allow and which make MR-CBF less conservative than global ones).
    """
    reach = jnp.max(jnp.abs(center) + radius)
    return jnp.zeros(()), jnp.full((), 2.0), 2.0 * alpha * reach


def _piece_interval(a, slope, lower, upper):
    """Returns (lo, hi) of {u ∈ [lower, upper] : a + slope·u >= 0}; lo > hi when empty."""
    safe = jnp.where(slope == 0, 1.0, slope)
    root = -a / safe
    lo = jnp.where(slope > 0, jnp.maximum(lower, root), lower)
    hi = jnp.where(slope < 0, jnp.minimum(upper, root), upper)
    empty = (slope == 0) & (a < 0)
    return jnp.where(empty, jnp.inf, lo), jnp.where(empty, -jnp.inf, hi)


def feasible_interval(constraint: CBFConstraint, u_lower, u_upper):
    """Returns (lo, hi), the feasible controls {u ∈ [u_lower, u_upper] : slack >= 0}; lo > hi if none.

    The slack is concave and piecewise linear (slope b + c left of 0, b - c right of it), so the
    feasible set is one interval: the union of the two pieces' intervals.
    """
    a, b, c = constraint
    left_lo, left_hi = _piece_interval(a, b + c, u_lower, jnp.minimum(u_upper, 0.0))
    right_lo, right_hi = _piece_interval(a, b - c, jnp.maximum(u_lower, 0.0), u_upper)
    left_ok, right_ok = left_lo <= left_hi, right_lo <= right_hi
    lo = jnp.minimum(jnp.where(left_ok, left_lo, jnp.inf), jnp.where(right_ok, right_lo, jnp.inf))
    hi = jnp.maximum(jnp.where(left_ok, left_hi, -jnp.inf), jnp.where(right_ok, right_hi, -jnp.inf))
    return lo, hi


def max_slack_control(constraint: CBFConstraint, u_nominal, u_lower, u_upper):
    """Returns argmax of the slack over [u_lower, u_upper] (a bound or 0), ties toward u_nominal."""
    candidates = jnp.stack([jnp.asarray(u_lower, jnp.float32), jnp.asarray(u_upper, jnp.float32),
                            jnp.clip(0.0, u_lower, u_upper).astype(jnp.float32)])
    slack = constraint.slack(candidates)
    near_best = slack >= jnp.max(slack) - TIE_TOLERANCE
    return candidates[jnp.argmin(jnp.where(near_best, jnp.abs(candidates - u_nominal), jnp.inf))]


def solve_closed_form(constraint: CBFConstraint, u_nominal, u_lower, u_upper):
    """Returns (u*, feasible): the exact minimizer of (u - u_nom)² over the feasible interval.

    Where the interval is empty, u* is the max-slack control and feasible is False.
    """
    lo, hi = feasible_interval(constraint, u_lower, u_upper)
    feasible = lo <= hi
    u_star = jnp.clip(u_nominal, jnp.where(feasible, lo, u_lower), jnp.where(feasible, hi, u_upper))
    fallback = max_slack_control(constraint, u_nominal, u_lower, u_upper)
    return jnp.where(feasible, u_star, fallback), feasible


def solve_cvxpy(a, b, c, u_nominal, u_lower, u_upper):
    """Returns (u*, feasible) of min ‖u - u_nom‖² s.t. a + b·u - c‖u‖₂ >= 0, u_lo <= u <= u_hi.

    `b` and `u_nominal` have shape (m,) or are scalars; u* has the shape of `u_nominal` (NaN when
    infeasible). Solved by ECOS (an SOCP) when c > 0, by Clarabel (a QP) when c == 0.
    """
    import cvxpy as cp

    u_nominal = np.asarray(u_nominal, dtype=float)
    b = np.broadcast_to(np.asarray(b, dtype=float), np.atleast_1d(u_nominal).shape)
    u = cp.Variable(b.shape[0])
    expression = float(a) + b @ u
    if float(c) > 0:
        expression = expression - float(c) * cp.norm(u, 2)
    problem = cp.Problem(cp.Minimize(cp.sum_squares(u - np.atleast_1d(u_nominal))),
                         [expression >= 0, u >= u_lower, u <= u_upper])
    problem.solve(solver=cp.ECOS if float(c) > 0 else cp.CLARABEL)
    feasible = problem.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
    value = u.value if feasible else np.full(b.shape, np.nan)
    return np.reshape(value, u_nominal.shape), feasible


def _solve_cvxpy_callback(constraint: CBFConstraint, u_nominal, u_lower, u_upper):
    """Returns solve_closed_form's outputs computed by cvxpy on the host (jit-able callback)."""

    def host(a, b, c, u_nom):
        u, ok = solve_cvxpy(a, b, c, u_nom, u_lower, u_upper)
        return np.float32(u), np.bool_(ok)

    shapes = (jax.ShapeDtypeStruct((), jnp.float32), jax.ShapeDtypeStruct((), jnp.bool_))
    u, feasible = jax.pure_callback(host, shapes, *constraint, u_nominal, vmap_method="sequential")
    fallback = max_slack_control(constraint, u_nominal, u_lower, u_upper)
    return jnp.where(feasible, u, fallback), feasible


@dataclass(frozen=True, eq=False)
class CBFFilter(SafetyFilter):
    """Shared step of the CBF filters: build the constraint at x̂, solve it, fall back, report.

    Subclasses implement `constraint(center, radius, u_nominal)`; `alpha` (1/s) is the linear
    class-K gain α, the discrete-time γ = α·Ts; `solver` is "closed_form" or "cvxpy".
    """

    system: ControlAffineSystem
    alpha: float
    barrier: Callable = unit_ball_barrier
    solver: str = "closed_form"

    def __post_init__(self):
        if self.system.control_dim != 1:
            raise ValueError(f"the CBF baselines take one control input, the system has {self.system.control_dim}")
        if self.solver not in ("closed_form", "cvxpy"):
            raise ValueError(f"solver must be 'closed_form' or 'cvxpy', got {self.solver!r}")
        if not self.alpha > 0:
            raise ValueError(f"alpha must be > 0, got {self.alpha}")

    def constraint(self, center: jax.Array, radius: jax.Array, u_nominal) -> CBFConstraint:
        """Returns the filter's CBF constraint at estimate `center` with error bound `radius`."""
        raise NotImplementedError

    def solve(self, constraint: CBFConstraint, u_nominal):
        """Returns (u*, feasible) of the filter's program with the configured solver."""
        lo, hi = self.system.control_lower, self.system.control_upper
        if self.solver == "cvxpy":
            return _solve_cvxpy_callback(constraint, u_nominal, lo, hi)
        return solve_closed_form(constraint, u_nominal, lo, hi)

    def step(self, state_set: Box, u_nominal: jax.Array) -> Decision:
        """Returns the Decision: u_nom if it satisfies the constraint, else the program's u*.

        An invalid X̄ (NaN, crossed bounds) gives u = 0 clipped to the bounds (hold still) with
        FAULT_INVALID_STATE_SET | FAULT_CBF_INFEASIBLE; a non-finite u_nom is replaced by 0.
        """
        lo, hi = self.system.control_lower, self.system.control_upper
        u_nominal = jnp.asarray(u_nominal, dtype=jnp.float32).reshape(())
        nominal_ok = jnp.isfinite(u_nominal)
        u_nom = jnp.clip(jnp.where(nominal_ok, u_nominal, 0.0), lo, hi)
        valid = state_set.is_valid()
        lower = jnp.where(valid, state_set.lower, 0.0).astype(jnp.float32)
        upper = jnp.where(valid, state_set.upper, 0.0).astype(jnp.float32)
        center, radius = 0.5 * (lower + upper), 0.5 * (upper - lower)
        constraint = self.constraint(center, radius, u_nom)
        u_star, feasible = self.solve(constraint, u_nom)
        hold = jnp.clip(0.0, lo, hi).astype(jnp.float32)
        applied = jnp.where(valid, u_star, hold).astype(jnp.float32)
        phi_nominal = jnp.where(nominal_ok & valid, constraint.slack(u_nom), -jnp.inf)
        phi_applied = jnp.where(valid, constraint.slack(applied), -jnp.inf)
        intervened = ~(phi_nominal >= 0)
        fault = (jnp.where(valid, FAULT_NONE, FAULT_INVALID_STATE_SET)
                 | jnp.where(nominal_ok, FAULT_NONE, FAULT_INVALID_NOMINAL)
                 | jnp.where(feasible & valid, FAULT_NONE, FAULT_CBF_INFEASIBLE)).astype(jnp.int32)
        return Decision(applied, u_nominal, phi_nominal.astype(jnp.float32),
                        phi_applied.astype(jnp.float32), intervened, fault)


@dataclass(frozen=True, eq=False)
class MRCBFFilter(CBFFilter):
    """MR-CBF: Dean, Taylor, Cosner, Recht, Ames, "Guaranteeing Safety of Learned Perception
    Modules via Measurement-Robust Control Barrier Functions", CoRL 2020 (arXiv 2010.16001).

    Constraint at x̂ with error bound e (an SOCP for vector u):
        L_f h(x̂) + L_g h(x̂)u - e(L_{L_f h} + L_{α∘h}) - e·L_{L_g h}·‖u‖ >= -α h(x̂),
    i.e. a = L_f h + α h - e(L_{L_f h} + L_{α∘h}), b = L_g h, c = e·L_{L_g h}. `lipschitz(alpha,
    center, radius)` returns the three Lipschitz constants over the error ball (for the scalar
    example `unit_ball_lipschitz`). x̂ and e are the center and half-width of X̄.
    """

    lipschitz: Callable = unit_ball_lipschitz

    def constraint(self, center, radius, u_nominal):
        h, lf_h, lg_h = lie_derivatives(self.system, self.barrier, center)
        lg_h = lg_h.reshape(())  # one input (checked at construction)
        e = jnp.max(radius)
        lip_lf_h, lip_lg_h, lip_alpha_h = self.lipschitz(self.alpha, center, radius)
        return CBFConstraint(lf_h + self.alpha * h - e * (lip_lf_h + lip_alpha_h), lg_h, e * lip_lg_h)


def rcbf_constraint(system, barrier, alpha, x_hat, gamma1, gamma2) -> CBFConstraint:
    """Returns the R-CBF constraint L_f h + L_g h·u + α h - γ₁‖L_g h‖ - γ₂‖L_g h‖² >= 0 at x̂."""
    h, lf_h, lg_h = lie_derivatives(system, barrier, x_hat)
    lg_h = lg_h.reshape(())  # one input (CBFFilter checks m = 1)
    a = lf_h + alpha * h - gamma1 * jnp.abs(lg_h) - gamma2 * lg_h ** 2
    return CBFConstraint(a, lg_h, jnp.zeros_like(a))


@dataclass(frozen=True, eq=False)
class RCBFFilter(CBFFilter):
    """R-CBF: Nanayakkara, Ames, Tabuada, "Safety Under State Uncertainty: Robustifying Control
    Barrier Functions", arXiv 2508.17226 (2025).

    QP constraint at the point estimate x̂ with the robustness function ρ(y) = k₁y + k₂y²:
        L_f h(x̂) + L_g h(x̂)u + α h(x̂) - k₁‖L_g h(x̂)‖ - k₂‖L_g h(x̂)‖² >= 0.
    Fixed gains, no error bound needed: the loop hands it the zero-width box at x̂. With errors
    above what ρ covers it renders only an inflated safe set invariant.
    """

    k1: float = 1.4
    k2: float = 0.09
    uses_state_set = False

    def constraint(self, center, radius, u_nominal):
        return rcbf_constraint(self.system, self.barrier, self.alpha, center, self.k1, self.k2)


@dataclass(frozen=True, eq=False)
class RCBFQPFilter(CBFFilter):
    """R-CBF-QP with online gain adaptation: Daş, Nanayakkara, Tan, Bena, Burdick, Tabuada, Ames,
    "Safe Navigation under State Uncertainty: Online Adaptation for Robust Control Barrier
    Functions", arXiv 2508.19159 (2025).

    Robustness term γ₁‖L_g h‖ + γ₂²‖L_g h‖² ("we use gamma_2^2 as in the paper", the authors'
    safety_filterRAL_final.py in github.com/ersindas/robust-CBFs). Each step, as that code does:
    for every (γ₁, γ₂) on the grid `gamma_values`² (default 60 × 60 on [1e-3, 1]), σ(γ) =
    max_s |k_γ(x_s) - k_γ(x̂)|, the largest change of the safe control k_γ over `num_samples`
    states x_s in the error ball [x̂ - e, x̂ + e] (default 80; for one state dimension an even
    lattice including both ends, in place of the code's uniform random draws; k_γ is this filter's
    bounded program, where the code drops the input bounds), and (γ₁, γ₂) minimizes the code's
    eq. (16) cost max(e·σ - γ₁, 0)/(2γ₂ + 1e-9), first minimizer in the code's order (γ₂ outer,
    γ₁ inner). `sigma_times_error=False` and `regularization=0.1` give the cost of the authors'
    earlier notebook (simulations/optim_unicycle.ipynb): max(σ - γ₁, 0)/(2γ₂) + 0.1(γ₁ + γ₂).
    The R-CBF constraint with the chosen gains is then enforced at x̂. x̂ and e are the center
    and half-width of X̄.
    """

    gamma_values: tuple = tuple(np.linspace(1e-3, 1.0, 60))
    num_samples: int = 80
    sigma_times_error: bool = True
    regularization: float = 0.0

    def _safe_control(self, x, gamma1, gamma2, u_nominal):
        """Returns the R-CBF safe control k_γ(x) (closed form, fallback where infeasible)."""
        constraint = rcbf_constraint(self.system, self.barrier, self.alpha, x, gamma1, gamma2 ** 2)
        return solve_closed_form(constraint, u_nominal, self.system.control_lower,
                                 self.system.control_upper)[0]

    def sample_offsets(self, dim: int) -> jax.Array:
        """Returns (num_samples, dim) offsets in [-1, 1]^dim that scale by e around x̂."""
        if dim == 1:
            return jnp.linspace(-1.0, 1.0, self.num_samples)[:, None]
        return draws.uniform(jax.random.PRNGKey(0), (self.num_samples, dim), minval=-1.0)

    def adapted_gains(self, center, radius, u_nominal):
        """Returns (γ₁, γ₂, cost) chosen on the grid for estimate `center`, error bound `radius`."""
        values = jnp.asarray(self.gamma_values, jnp.float32)
        g1, g2 = jnp.tile(values, len(values)), jnp.repeat(values, len(values))
        samples = center + radius * self.sample_offsets(center.shape[0])
        scale = jnp.max(radius) if self.sigma_times_error else 1.0

        def cost(gamma1, gamma2):
            k_hat = self._safe_control(center, gamma1, gamma2, u_nominal)
            k_samples = jax.vmap(lambda x: self._safe_control(x, gamma1, gamma2, u_nominal))(samples)
            sigma = jnp.max(jnp.abs(k_samples - k_hat))
            inflation = jnp.maximum(scale * sigma - gamma1, 0.0) / (2.0 * gamma2 + 1e-9)
            return inflation + self.regularization * (gamma1 + gamma2)

        costs = jax.vmap(cost)(g1, g2)
        best = jnp.argmin(costs)
        return g1[best], g2[best], costs[best]

    def constraint(self, center, radius, u_nominal):
        gamma1, gamma2, _ = self.adapted_gains(center, radius, u_nominal)
        return rcbf_constraint(self.system, self.barrier, self.alpha, center, gamma1, gamma2 ** 2)
