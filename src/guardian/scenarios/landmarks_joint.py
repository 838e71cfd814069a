"""The landmark plant with one joint value function over (p_x, p_y, v_x, v_y) and the 2-input filter.

Beside the per-axis decomposition of `guardian.scenarios.landmarks` (one 2-D V per axis, a scalar
filter per axis on X̄'s projection), `value_function = "joint"` solves the discrete-time DP once on
the whole plant, `DoubleIntegrator.joint_system()` (u = [u_x, u_y] on a `joint_num_controls`² lattice),
and runs GuardianFilter / HJFilter with u ∈ R² on the 4-D X̄, as the authors' code does. 61⁴ nodes
do not fit a small machine, so the joint grid is coarser: `joint_grid_nodes` = (positions, velocities)
per axis over the same bounds as the axis grid.

How the two relate. The safe set is a product and the axes decouple (dynamics, U and D are products),
so the exact joint value is min(V_x, V_y). On grids the joint V is the more conservative one: when the
joint grid is the product of a 2-D grid G with itself and the joint lattice the product of the axis
lattice, every DP iterate of the joint problem is <= min(V_x^G, V_y^G) at every node, V^G the axis V on
G. By induction from V_0 = c = min(c_x, c_y): the multilinear interpolant of min(a_i, b_j) on a product
cell is <= each of the two axis interpolants (a convex combination of minima), so its minimum over a
product successor box is <= the smaller of the axes' box minima, and the maximum over a product lattice
of min(φ_x(u_x), φ_y(u_y)) is min(max φ_x, max φ_y). It is strictly less where the two axis values
cross inside a cell. The iterates decrease from c, so the relation holds at the fixed point up to the
stopping tolerance (`relation_to_axes` measures it; tests check it on a small grid).

The invariance certificate (`with_certificate`) of a 4-D V costs a box minimum over every successor
of every cell meeting {V >= 0} for each of joint_num_controls² controls, each reading the box's eight
3-D faces, then up to three rounds of bisection into 16 parts: `joint_certificate` attaches it (off
by default: on 9⁴ nodes it did not finish in 3 CPU-minutes on two cores; docs/landmarks.md).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from guardian import cache
from guardian.nn.calibrate import domain_as_dict
from guardian.filters import GuardianFilter, HJFilter
from guardian.reach import Grid, SolverConfig, ValueFunction, solve_discrete, with_certificate
from guardian.reach.invariance import safe_set_mask
from guardian.scenarios.common import value_function_record
from guardian.scenarios.landmarks_analysis import value_function_metrics
from guardian.sets import Box
from guardian.systems.double_integrator import AXIS_DIMS, DoubleIntegrator, braking_distance

VALUE_FUNCTION_KINDS = ("axes", "joint")
JOINT_DIMS = ((0, 1, 2, 3),)  # the joint V reads the whole plant state [p_x, p_y, v_x, v_y]


def value_dims(value_fns) -> tuple[tuple[int, ...], ...]:
    """Returns the plant-state indices each of `value_fns` reads: AXIS_DIMS for the two axis V's,
    JOINT_DIMS for one joint V."""
    return JOINT_DIMS if len(value_fns) == 1 and value_fns[0].grid.ndim == 4 else AXIS_DIMS


def axis_grid(config, nodes: tuple[int, int]) -> Grid:
    """Returns the 2-D (p, v) grid of `nodes` = (positions, velocities) over the config's grid bounds."""
    return Grid((config.position_grid_lower, -config.velocity_grid_bound),
                (config.position_grid_upper, config.velocity_grid_bound), tuple(nodes))


def joint_grid(config) -> Grid:
    """Returns the 4-D (p_x, p_y, v_x, v_y) grid: the product of `axis_grid(config, joint_grid_nodes)`
    with itself, shape (P, P, V, V) for joint_grid_nodes = (P, V)."""
    g = axis_grid(config, config.joint_grid_nodes)
    pair = lambda values: (values[0], values[0], values[1], values[1])
    return Grid(pair(g.lower), pair(g.upper), pair(g.shape))


def joint_value_function_config(config) -> dict:
    """Returns the part of the config that determines the joint V (its cache key)."""
    keys = ["sampling_time", "control_bound", "disturbance_bound", "safe_lower", "safe_upper",
            "position_grid_lower", "position_grid_upper", "velocity_grid_bound", "joint_grid_nodes",
            "joint_num_controls", "joint_certificate", "solver_tolerance"]
    return {"system": "double_integrator_joint", **{k: getattr(config, k) for k in keys}}


def solve_joint(config, plant: DoubleIntegrator, constraint: Box | None = None) -> ValueFunction:
    """Returns the joint V of the config's plant on `joint_grid` (the DP on `plant.joint_system()`, its
    safe box intersected with `constraint` where given, a `joint_num_controls`² control lattice), with
    its solve report and, given `joint_certificate`, its invariance certificate in the metadata."""
    system = plant.joint_system()
    if constraint is not None:
        safe = system.safe_box
        system = dataclasses.replace(system, safe_box=Box(
            np.maximum(np.asarray(safe.lower, float), np.asarray(constraint.lower, float)),
            np.minimum(np.asarray(safe.upper, float), np.asarray(constraint.upper, float))))
    solver = SolverConfig(num_controls=config.joint_num_controls, tolerance=config.solver_tolerance)
    value_fn = solve_discrete(system, joint_grid(config), solver)[0]
    return with_certificate(value_fn, system, solver.num_controls) if config.joint_certificate else value_fn


def build_joint_value_function(config, plant: DoubleIntegrator, cache_dir=None,
                               constraint: Box | None = None) -> tuple[ValueFunction, bool]:
    """Returns (joint V, was_cached): `solve_joint` through the artefact cache (`constraint`, the
    plant-state box the safe set is intersected with, in the key where given)."""
    key = joint_value_function_config(config)
    if constraint is not None:
        key = {**key, "calibration_domain": domain_as_dict(constraint)}
    return cache.cached_value_function("double_integrator_joint", key,
                                       lambda: solve_joint(config, plant, constraint), cache_dir)


def joint_filter(config, plant: DoubleIntegrator, name: str, value_fn: ValueFunction,
                 assumptions=None) -> GuardianFilter:
    """Returns the 2-input filter `name` ("hj" or "guardian") on the 4-D plant state: u* searched on a
    `joint_num_controls`² lattice refined locally (GuardianFilter's default num_refine per input);
    given AssumptionMaps, GUARDIAN checks Assumption 2 at its interventions."""
    cls = {"hj": HJFilter, "guardian": GuardianFilter}[name]
    return cls(plant.joint_system(), value_fn, num_controls=config.joint_num_controls,
               assumptions=assumptions if name == "guardian" else None)


def relation_to_axes(joint_fn: ValueFunction, axis_fns) -> dict:
    """Returns how the joint V compares with min(V_x, V_y) of the axis V's (2-D each) interpolated at
    the joint grid's nodes: the largest excess V_joint − min (<= 0 up to the stopping tolerance when
    the axis grid is the joint grid's factor; see the module docstring), the mean and largest deficit,
    and the fraction of nodes in each Ω*."""
    nodes = np.asarray(joint_fn.grid.nodes()).reshape(-1, 4)
    per_axis = [np.asarray(jax.jit(jax.vmap(v.interpolate))(nodes[:, list(dims)]))
                for v, dims in zip(axis_fns, AXIS_DIMS)]
    axes_min = np.minimum(*per_axis)
    joint = np.asarray(joint_fn.values).reshape(-1)
    finite = np.isfinite(axes_min)
    gap = joint[finite] - axes_min[finite]
    return {"axis_grid": [list(v.grid.shape) for v in axis_fns],
            "max_joint_minus_axes_min": float(gap.max()), "mean_axes_min_minus_joint": float(-gap.mean()),
            "max_axes_min_minus_joint": float(-gap.min()),
            "omega_star_node_fraction": {"joint": float(np.mean(joint >= 0)),
                                         "axes_min": float(np.mean(axes_min >= 0))}}


def joint_value_function_metrics(config, value_fn: ValueFunction) -> dict:
    """Returns the joint Ω*'s upper p_x edge at a few speeds v_x (at p_y = 5 m, v_y = 0) beside
    10 − v²/(2ū) (m), and the grid."""
    rows = []
    p = np.linspace(config.safe_lower, config.safe_upper, 2001)
    middle = 0.5 * (config.safe_lower + config.safe_upper)
    for speed in (0.0, 1.0, 2.0, 3.0, 4.0):
        points = np.stack([p, np.full_like(p, middle), np.full_like(p, speed), np.zeros_like(p)], axis=1)
        mask = np.asarray(safe_set_mask(value_fn, points))
        rows.append({"speed": speed, "safe_upper_edge": float(p[mask].max()) if mask.any() else None,
                     "braking_bound": float(config.safe_upper - braking_distance(speed, config.control_bound))})
    return {"omega_star_edges": rows, "grid": value_fn.grid.as_dict()}


def value_function_entry(config, value_fns, cached, assumptions, axis_fns) -> dict:
    """Returns metrics.json's "value_function" of a landmark run: which ("axes" or "joint"), its grid,
    solve time (s, of the build that made the cached entry), Ω*'s edges, Assumption 1 (`assumptions`,
    one AssumptionMaps per V), solve reports and certificates; for "joint" also `relation_to_axes`
    against the per-axis V's `axis_fns`."""
    joint = config.value_function == "joint"
    entry = {"kind": config.value_function,
             **(joint_value_function_metrics if joint else value_function_metrics)(config, value_fns[0]),
             "cached": cached, "hash": value_fns[0].hash,
             "build_seconds": [v.metadata.get("build_seconds") for v in value_fns],
             "assumption_1": [m.summary() for m in assumptions],
             "axes": [value_function_record(f"landmarks {'joint V' if joint else f'axis {i}'}", v)
                      for i, v in enumerate(value_fns)]}
    if joint:
        entry["relation_to_axes"] = relation_to_axes(value_fns[0], axis_fns)
    return entry

def parse_joint_grid(text: str) -> tuple[int, int]:
    """Returns (positions, velocities) of `--joint-grid "P,V"` (raises ValueError unless two integers >= 2)."""
    nodes = tuple(int(v) for v in text.split(","))
    if len(nodes) != 2 or min(nodes) < 2:
        raise ValueError(f"landmarks: --joint-grid must be P,V with two integers >= 2, got {text!r}")
    return nodes
