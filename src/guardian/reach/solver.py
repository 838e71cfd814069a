"""The discrete-time HJ dynamic program of the paper's eq. (programming), iterated to a fixed point.

    V_k(x) = min( c(x), max_{u ∈ U} min_{d ∈ D} V_{k+1}(f(x, u, d)) ),   V_T = c,   U ⊂ Rᵐ a box.

The inner minimum over d is taken soundly: f({x}, u, D) is enclosed in a box and the exact
minimum of the interpolant of V_{k+1} over that box is used, so the computed V never exceeds
the value of the interpolated game. The maximum over u is over a tensor lattice of U
(`num_controls` per input, both bounds included: num_controls^m controls per node).

Optionally (`SolverConfig.successor_margin` = r > 0) every successor box is inflated by r on each
side: V is then the value of the same game against D ⊕ [-r, r] per step, so {V >= 0} is a smaller
set whose nodes keep their successors r away from {V < V(x)}: a margin for the cells between nodes
that `guardian.reach.certify` checks. A margin on the value instead, V_k = min(c, max_u min_d
V_{k+1}(f) - δ), has no fixed point: V(x) <= V(x⁺) - δ along the best successors, so every iterate
is below max c - kδ.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import jax
import jax.numpy as jnp
import numpy as np

from guardian.compiled import compiled_function
from guardian.reach.grid import Grid
from guardian.reach.value_function import ValueFunction
from guardian.sets import Box
from guardian.systems.base import ControlAffineSystem


BACKUP_CHUNK = 2**21  # (node, control) pairs per batch of a DP backup: bounds its memory (~5 KB a pair on a 4-D grid)


@dataclass(frozen=True)
class SolverConfig:
    """Settings of the dynamic program: control lattice size, tolerance, iteration cap, and the
    successor margin r (state units, one for every dimension or one per dimension; 0: none)."""

    num_controls: int = 21
    tolerance: float = 1e-6
    max_iterations: int = 2000
    successor_margin: float | tuple[float, ...] = 0.0


@dataclass(frozen=True)
class SolveReport:
    """How a solve ended: iterations run, final sup-norm change, whether it converged."""

    iterations: int
    residual: float
    converged: bool
    window: int


def control_lattice(system: ControlAffineSystem, num: int) -> jnp.ndarray:
    """Returns the tensor lattice of `num` evenly spaced values per input from u_lo to u_hi (both
    included), shape (num**m, m)."""
    if num < 2:
        raise ValueError(f"num_controls must be >= 2 to include both bounds, got {num}")
    return system.control_box.lattice(num)


@compiled_function
def successor_boxes(system: ControlAffineSystem, state_boxes: Box, controls: jax.Array) -> Box:
    """Returns the enclosures f(X, u, D) for every state box X (leaves (N, n)) and control u
    (shape (C, m)), leaves (N, C, n); called eagerly, one program per system, compiled on first use (op by
    op, XLA may round a bound differently from the compiled programs that use the boxes)."""
    def per_box(lower, upper):
        return jax.vmap(lambda u: system.enclose(Box.tree_unflatten(None, (lower, upper)), u))(controls)
    return jax.vmap(per_box)(state_boxes.lower, state_boxes.upper)


def fitting_window(grid: Grid, values: jax.Array, boxes: Box) -> int:
    """Returns the smallest window (cells per dimension) that every box (leaves (..., n)) fits in
    `ValueFunction.min_over_small_box`, so that its minimum is exact: the widest box's extent in
    cells, raised until the method itself reports that every box fits (float rounding at nodes)."""
    width = np.asarray(boxes.upper) - np.asarray(boxes.lower)  # float32, as Box.width
    cells_spanned = np.ceil(np.max(width.reshape(-1, grid.ndim), axis=0) / grid.spacing)
    window = int(max(1, cells_spanned.max()))

    @functools.partial(jax.jit, static_argnums=2)
    def fits(values, boxes, window):
        flat = Box.tree_unflatten(None, tuple(a.reshape(-1, grid.ndim) for a in (boxes.lower, boxes.upper)))
        return jnp.all(jax.vmap(lambda b: ValueFunction(grid, values).min_over_small_box(b, window)[1])(flat))

    while not bool(fits(values, boxes, window)):
        window += 1
    return window


def node_successors(system: ControlAffineSystem, grid: Grid, controls: jax.Array,
                    margin: np.ndarray) -> tuple[jax.Array, Box]:
    """Returns c at the grid's nodes (shape grid.shape) and their successor boxes f({x}, u, D) inflated by
    `margin` for every control (leaves (N, C, n), N nodes in C order), computed by one compiled program."""
    @jax.jit
    def program(nodes, controls, margin):
        nodes = nodes.reshape(-1, grid.ndim)
        boxes = successor_boxes(system, Box.tree_unflatten(None, (nodes, nodes)), controls)
        constraint = jax.vmap(system.constraint)(nodes).reshape(grid.shape)
        return constraint, Box.tree_unflatten(None, (boxes.lower - margin, boxes.upper + margin))

    return program(grid.nodes(), controls, margin)


def solve_discrete(
    system: ControlAffineSystem,
    grid: Grid,
    config: SolverConfig = SolverConfig(),
    metadata: dict | None = None,
) -> tuple[ValueFunction, SolveReport]:
    """Returns the fixed point V of the discrete-time DP on `grid` and how the solve went (the
    report also in V.metadata["solve_report"]).

    Successors that leave the grid take the grid's minimum of c (off the grid is unsafe), so the
    grid should extend past the safe set by at least one step of the dynamics.
    """
    if grid.ndim != system.state_dim:
        raise ValueError(f"grid has {grid.ndim} dimensions, system has {system.state_dim}")
    margin = np.asarray(config.successor_margin, np.float32)
    if margin.shape not in ((), (grid.ndim,)) or (margin < 0).any() or not np.isfinite(margin).all():
        raise ValueError(f"successor_margin must be finite, >= 0 and a scalar or one per dimension ({grid.ndim}), "
                         f"got {config.successor_margin}")
    controls = control_lattice(system, config.num_controls)
    terminal, boxes = node_successors(system, grid, controls, margin)
    off_grid = float(np.min(np.asarray(terminal)))
    window = fitting_window(grid, terminal, boxes)

    # The successor boxes and c are arguments, not closure constants: XLA would constant-fold them.
    def backup(values, boxes, constraint):
        vf = ValueFunction(grid, values)
        box_min = lambda b: vf.min_over_small_box(b, window)[0]
        successor = jax.lax.map(jax.vmap(box_min), boxes, batch_size=max(1, BACKUP_CHUNK // controls.shape[0]))
        successor = jnp.where(jnp.isneginf(successor), off_grid, successor)
        return jnp.minimum(constraint, jnp.max(successor, axis=1).reshape(grid.shape))

    @jax.jit
    def iterate(values, boxes, constraint):
        def cond(state):
            _, residual, k = state
            return (residual > config.tolerance) & (k < config.max_iterations)

        def body(state):
            v, _, k = state
            v_next = backup(v, boxes, constraint)
            return v_next, jnp.max(jnp.abs(v_next - v)), k + 1

        return jax.lax.while_loop(cond, body, (values, jnp.inf, 0))

    values, residual, iterations = iterate(terminal, boxes, terminal)
    report = SolveReport(int(iterations), float(residual), bool(residual <= config.tolerance), window)
    meta = {"solver": "discrete_dp", "solver_config": asdict(config), **(metadata or {})}
    return ValueFunction(grid, values, meta, {"solve_report": asdict(report)}), report
