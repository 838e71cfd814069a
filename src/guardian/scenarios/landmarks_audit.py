"""The landmark scenario as a soundness campaign (`guardian audit landmarks`): both axis filters at once.

The audit harness (guardian.audit) speaks of one filter system, one value function and one Decision
per step; the landmark loop runs one scalar filter per axis. This module presents the pair as one:
the plant as `JointSystem` (state [p_x, p_y, v_x, v_y], control (2,) in [−ū, ū]², disturbance box
D of all four coordinates), V(x) = min(V_x(p_x, v_x), V_y(p_y, v_y)) as `JointValue`, so that
{V >= 0} = Ω*_x × Ω*_y, and the two Decisions as one (`JointDecisionFilter`): intervened where
either axis intervened, Assumption 2 held where it held on every axis that intervened, faults OR-ed.
Theorem 1 on each axis then claims exactly the harness's guarantee: V(x_{t+1}) >= 0 whenever
V(x_t) >= 0, x_t ∈ X̄_t and every intervening axis had Assumption 2.

Initial filter states are drawn from the estimator's calibration domain (the box its calibration
records: the bounding box of its calibration states) ∩ Ω*, each lifted to a loop state with the
history of its constant-velocity past; the audit counts the steps with x ∉ X̄ inside and outside
that domain apart (under the default `calibration_domain = "constrain"` Ω* lies inside it).
Nominal-control times are uniform over the run's duration (the tracker pulls toward the path's
point at that time from wherever the state is). The adversary
replaces the scenario's attack. The harness's hostile nominal controller picks between ū·(1, 1) and
−ū·(1, 1) (its choice of "the control bound" for a vector control).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from guardian.filters import ASSUMPTION_HELD, Decision, SafetyFilter
from guardian.filters.base import ASSUMPTION_FAILED, ASSUMPTION_NOT_CHECKED
from guardian.range_sensor import landmarks
from guardian.reach import Grid
from guardian.reach.assumptions import assumption_maps
from guardian.scenarios import landmarks as scenario
from guardian.scenarios.landmarks_train import calibration, load_or_train
from guardian.sets import Box
from guardian.systems.double_integrator import AXIS_DIMS, DoubleIntegrator

PLANT_ORDER = np.argsort(np.concatenate(AXIS_DIMS))  # axis-major (p_x, v_x, p_y, v_y) -> plant order


@dataclass(frozen=True, eq=False)
class JointSystem:
    """The 4-D double integrator as the harness's filter system: controls (2,), D over all four coordinates."""

    plant: DoubleIntegrator

    state_dim = 4

    @property
    def control_lower(self) -> jax.Array:
        """Returns −ū per axis, shape (2,)."""
        return jnp.array([axis.control_lower for axis in self.plant.axes], jnp.float32)

    @property
    def control_upper(self) -> jax.Array:
        """Returns ū per axis, shape (2,)."""
        return jnp.array([axis.control_upper for axis in self.plant.axes], jnp.float32)

    @property
    def disturbance(self) -> Box:
        """Returns D in the plant's coordinate order (4-D box)."""
        lower = np.concatenate([np.asarray(axis.disturbance.lower) for axis in self.plant.axes])[PLANT_ORDER]
        upper = np.concatenate([np.asarray(axis.disturbance.upper) for axis in self.plant.axes])[PLANT_ORDER]
        return Box(lower, upper)

    def clip_control(self, u) -> jax.Array:
        """Returns u (broadcast to (2,)) clipped to [−ū, ū] per axis."""
        return jnp.clip(jnp.broadcast_to(u, (2,)), self.control_lower, self.control_upper)

    def step(self, x, u, d) -> jax.Array:
        """Returns x⁺ (4,) for u broadcast to (2,)."""
        return self.plant.step(x, jnp.broadcast_to(u, (2,)), d)

    def constraint(self, x) -> jax.Array:
        """Returns c(x) (m), the distance to the nearer wall (negative outside the square)."""
        return self.plant.constraint(x)


@dataclass(frozen=True, eq=False)
class JointValue:
    """V(x) = min over the axes of V_i at (p_i, v_i): >= 0 exactly on Ω*_x × Ω*_y."""

    value_fns: tuple

    @property
    def grid(self) -> Grid:
        """Returns the product of the axis grids in plant order (its box and spacing; no V lives on it)."""
        grids = [v.grid for v in self.value_fns]
        lower, upper, shape = (np.concatenate([getattr(g, name) for g in grids])[PLANT_ORDER]
                               for name in ("lower", "upper", "shape"))
        return Grid(tuple(lower), tuple(upper), tuple(shape))

    @property
    def values(self) -> np.ndarray:
        """Returns every node value of both axes (flat): the range of V."""
        return np.concatenate([np.asarray(v.values).ravel() for v in self.value_fns])

    def interpolate(self, x) -> jax.Array:
        """Returns min(V_x, V_y) at the plant state x (4,)."""
        return jnp.min(scenario.axis_values(self.value_fns, x))


@dataclass(frozen=True, eq=False)
class JointDecisionFilter(SafetyFilter):
    """The axis filters with one Decision per step: controls (2,), the rest reduced over the axes."""

    axes: scenario.AxisFilters

    @property
    def uses_state_set(self) -> bool:
        return self.axes.uses_state_set

    def step(self, state_set: Box, u_nominal: jax.Array) -> Decision:
        """Returns the Decision: intervened if either axis did, Assumption 2 held if it held on every
        intervening axis, Φ the smaller of the axes', faults OR-ed."""
        d = self.axes.step(state_set, u_nominal)
        intervened = jnp.any(d.intervened)
        held = jnp.all(~d.intervened | (d.assumption_2 == ASSUMPTION_HELD))
        assumption_2 = jnp.where(intervened, jnp.where(held, ASSUMPTION_HELD, ASSUMPTION_FAILED), ASSUMPTION_NOT_CHECKED)
        return Decision(d.applied_control, d.nominal_control, jnp.min(d.phi_nominal), jnp.min(d.phi_applied),
                        intervened, d.fault[0] | d.fault[1], assumption_2.astype(jnp.int32), d.bound_method[0])


def landmarks_problem(config=None, cache_dir=None, filter_name: str = "guardian", planted_bug: str | None = None,
                      layout: str = "triangle"):
    """Returns the landmark loop of `layout` (default: the paper's weaker one) around `filter_name`
    ("guardian" or "hj") as an `audit.AuditProblem`, with `planted_bug` planted in each axis filter."""
    from guardian.audit.planted import plant_bug
    from guardian.audit.problem import AuditProblem

    config = scenario.LandmarksConfig() if config is None else config
    value_fns, _ = scenario.build_value_functions(config, cache_dir)
    plant = scenario.make_plant(config)
    assumptions = tuple(assumption_maps(axis, v)
                        for axis, v in zip(scenario.value_systems(config, cache_dir), value_fns))
    axis_filters = scenario.make_filter(config, filter_name, value_fns, assumptions)
    if planted_bug is not None:
        axis_filters = scenario.AxisFilters(tuple(plant_bug(f, planted_bug) for f in axis_filters.filters))
    training = config.training_config(layout)
    net, metadata, _ = load_or_train(training, cache_dir)
    loop = scenario.make_loop(config, layout, JointDecisionFilter(axis_filters),
                              scenario.make_bounder(config, net, metadata))
    landmark_positions = jnp.asarray(landmarks(layout))

    def lift(key, states):
        return jax.vmap(lambda x: scenario.loop_state(x, landmark_positions, config.sampling_time))(states)

    domain = calibration(metadata).domain
    (p_lo, p_hi), v = training.operating_position, training.operating_speed
    region = Box(np.array([p_lo, p_lo, -v, -v]), np.array([p_hi, p_hi, v, v])) if domain is None else domain
    system = JointSystem(plant)
    return AuditProblem(loop, system, JointValue(tuple(value_fns)), None, system.disturbance,
                        filter_state=lambda z: z[:scenario.PLANT_DIM], lift=lift, observation_lower=0.0,
                        time_span=config.duration, initial_region=region, calibration_domain=domain)
