"""The paper's scalar example: x⁺ = x + Ts (u + d) observed through a sigmoid-shaped sensor.

Observation (the authors' code's sign convention, which is self-consistent):
    y = -¼·log(4/(x + 3) - 1) + d_y,  |d_y| <= ε,
inverted without noise by the perfect estimator L(y) = 4·sigmoid(4y) - 3 (increasing). The
attack is the constant bias d_y = +ε, so the estimate sits above the true state and the true
state is at the lower edge of X̄ = [L(ỹ - ε), L(ỹ + ε)]. Nominal control u = x_ref - x̂ with
x_ref = -0.95 for t < 6 s, then +0.95 until 15 s.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from guardian import cache
from guardian.attacks import ConstantBias
from guardian.bounds import MonotoneBounder, PointBounder
from guardian.filters import GuardianFilter, HJFilter, PassThrough
from guardian.guarantee import Premise, loop_premises, statement, value_certified
from guardian.reach import Grid, SolverConfig, solve_discrete, with_certificate
from guardian.reach.assumptions import assumption_maps
from guardian.reach.invariance import interval_of, one_step_invariant_mask, safe_set_mask
from guardian.scenarios.common import assumption_2_counts, step_latency, value_function_record, write_run_files
from guardian.sim import ClosedLoop, Trajectory
from guardian.systems.scalar import scalar_system


@dataclass(frozen=True)
class ScalarConfig:
    """Every setting of the scalar scenario (times in s, states in the units of x)."""

    eps: float = 0.1
    sampling_time: float = 0.01
    disturbance_bound: float = 0.01
    control_bound: float = 1.0
    duration: float = 15.0
    switch_time: float = 6.0
    reference_low: float = -0.95
    reference_high: float = 0.95
    initial_estimate: float = 0.0
    grid_lower: float = -1.5
    grid_upper: float = 1.5
    grid_nodes: int = 601
    num_controls: int = 21
    bounds: str = "exact"  # "exact" (monotone L) or "crown" (CROWN on L as a network)
    seed: int = 0

    @property
    def num_steps(self) -> int:
        """Returns the number of control steps."""
        return int(round(self.duration / self.sampling_time))

    def value_function_config(self) -> dict:
        """Returns the part of the config that determines V (the cache key)."""
        keys = ["sampling_time", "disturbance_bound", "control_bound", "grid_lower", "grid_upper",
                "grid_nodes", "num_controls"]
        return {"system": "scalar", **{k: getattr(self, k) for k in keys}}


def observe(x: jax.Array, key: jax.Array | None = None) -> jax.Array:
    """Returns the noise-free observation y = -¼·log(4/(x+3) - 1), shape (1,) (NaN off (-3, 1))."""
    return -0.25 * jnp.log(4.0 / (x + 3.0) - 1.0)


def perfect_estimator(y: jax.Array) -> jax.Array:
    """Returns L(y) = 4·sigmoid(4y) - 3, the exact inverse of `observe`, shape (1,)."""
    return 4.0 * jax.nn.sigmoid(4.0 * y) - 3.0


def initial_state(config: ScalarConfig) -> jax.Array:
    """Returns the true x₀ whose biased observation gives the estimate x̂₀ = initial_estimate."""
    y_biased = observe(jnp.array([config.initial_estimate]))
    return perfect_estimator(y_biased - config.eps)


def reference(config: ScalarConfig, t: jax.Array) -> jax.Array:
    """Returns x_ref(t): reference_low before switch_time, reference_high after."""
    return jnp.where(t < config.switch_time, config.reference_low, config.reference_high)


def build_value_function(config: ScalarConfig, cache_dir=None):
    """Returns (V, was_cached) for the scalar system on the config's grid (discrete-time DP), the
    solve report and the invariance certificate in V.metadata."""
    system = make_system(config)
    grid = Grid((config.grid_lower,), (config.grid_upper,), (config.grid_nodes,))
    solver = SolverConfig(num_controls=config.num_controls)
    build = lambda: with_certificate(solve_discrete(system, grid, solver)[0], system, solver.num_controls)
    return cache.cached_value_function("scalar", config.value_function_config(), build, cache_dir)


def make_system(config: ScalarConfig):
    """Returns the scalar system of the config."""
    return scalar_system(config.sampling_time, config.disturbance_bound, config.control_bound)


def make_bounder(config: ScalarConfig):
    """Returns the StateBounder of the config: exact monotone bounds, or CROWN on L as a network."""
    if config.bounds == "exact":
        return MonotoneBounder(perfect_estimator)
    if config.bounds == "crown":
        from guardian.scenarios.scalar_network import crown_bounder
        return crown_bounder()
    raise ValueError(f"bounds must be 'exact' or 'crown', got {config.bounds!r}")


def make_loop(config: ScalarConfig, safety_filter, bounder=None) -> ClosedLoop:
    """Returns the closed loop of the scalar scenario around `safety_filter`."""
    system = make_system(config)
    if bounder is None:
        bounder = make_bounder(config) if safety_filter.uses_state_set else PointBounder(perfect_estimator)
    nominal = lambda x_hat, t: (reference(config, t) - x_hat)[0]
    return ClosedLoop(
        observe=observe,
        attack=ConstantBias(config.eps),
        bounder=bounder,
        nominal=nominal,
        filter=safety_filter,
        dynamics=system.step,
        disturbance=system.sample_disturbance,
        eps=config.eps,
        sampling_time=config.sampling_time,
    )


def make_filters(config: ScalarConfig, value_fn, assumptions=None) -> dict:
    """Returns the filters of the scenario by name: none, hj, guardian (checking Assumption 2 at
    its interventions given the AssumptionMaps of V)."""
    system = make_system(config)
    return {
        "none": PassThrough(system.control_lower, system.control_upper),
        "hj": HJFilter(system, value_fn, num_controls=config.num_controls),
        "guardian": GuardianFilter(system, value_fn, num_controls=config.num_controls, assumptions=assumptions),
    }


def simulate(config: ScalarConfig, loop: ClosedLoop) -> Trajectory:
    """Returns the trajectory of `loop` from the scenario's initial state and seed."""
    rollout = jax.jit(loop.rollout, static_argnums=2)
    return rollout(initial_state(config), jax.random.PRNGKey(config.seed), config.num_steps)


def trajectory_metrics(config: ScalarConfig, loop: ClosedLoop, trajectory: Trajectory) -> dict:
    """Returns violations, min margin, interventions, faults, steady-state error, step latency
    (at the first step, and at the first intervening step), and at how many interventions
    Assumption 2 was checked and held."""
    system = make_system(config)
    states = np.asarray(trajectory.states)
    margins = np.asarray(jax.vmap(system.constraint)(jnp.asarray(states)))
    margins = np.where(np.isfinite(states[:, 0]), margins, -np.inf)
    last = states[-int(round(2.0 / config.sampling_time)):, 0]
    control_step = jax.jit(loop.control_step)
    latency = step_latency(control_step, trajectory.perturbed_observations[0], jnp.float32(0.0))
    intervened = np.asarray(trajectory.decisions.intervened)
    extra = {}
    if intervened.any():  # an intervening step also runs the u* search
        k = int(np.argmax(intervened))
        t = jnp.float32(k * config.sampling_time)
        extra["step_time_intervening_ms"] = step_latency(
            control_step, trajectory.perturbed_observations[k], t)["median_ms"]
    extra["assumption_2"] = assumption_2_counts(trajectory.decisions)
    sets, true = trajectory.state_sets, states[:-1]
    covered = (true >= np.asarray(sets.lower)) & (true <= np.asarray(sets.upper))
    if loop.filter.uses_state_set:
        extra["true_state_outside_state_set_steps"] = int(np.sum(~covered.all(axis=1)))
    return {
        **extra,
        "violations": int(np.sum(margins < 0)),
        "min_margin": float(np.min(margins)),
        "interventions": int(np.sum(intervened)),
        "faults": int(np.sum(np.asarray(trajectory.decisions.fault) != 0)),
        "steady_state_distance": float(np.mean(np.abs(last - config.reference_high))),
        "step_time_ms": latency["median_ms"],
        "step_time_p99_ms": latency["p99_ms"],
    }


def bounds_widths(config: ScalarConfig, trajectory: Trajectory) -> dict:
    """Returns the mean and max width of X̄ from exact and from CROWN bounds on the received
    observations of `trajectory` (both sound; CROWN's linear relaxation of the sigmoid is looser)."""
    widths = {}
    for name in ("exact", "crown"):
        bounder = make_bounder(dataclasses.replace(config, bounds=name))
        sets = jax.jit(jax.vmap(lambda y: bounder.bounds(y, config.eps)))(trajectory.perturbed_observations)
        width = np.asarray(sets.width[:, 0])
        widths[name] = {"mean": float(width.mean()), "max": float(width.max())}
    return widths


def value_function_metrics(config: ScalarConfig, value_fn) -> dict:
    """Returns Ω* and the one-step invariant set Ω̄* of V as intervals, on a 1e-4 lattice."""
    system = make_system(config)
    points = np.arange(config.grid_lower, config.grid_upper + 1e-9, 1e-4)[:, None]
    return {
        "safe_set": interval_of(points, safe_set_mask(value_fn, points)),
        "one_step_invariant_set": interval_of(points, one_step_invariant_mask(system, value_fn, points)),
        "grid_spacing": float(value_fn.grid.spacing[0]),
    }


def plot(config: ScalarConfig, trajectories: dict, path: Path) -> None:
    """Writes the figure: true state, estimate and X̄ per filter, with the safe-set bounds."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(trajectories)
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.4 * len(names)), sharex=True)
    axes = np.atleast_1d(axes)
    time = np.arange(config.num_steps) * config.sampling_time
    for ax, name in zip(axes, names):
        traj = trajectories[name]
        sets = traj.state_sets
        if name == "guardian":
            ax.fill_between(time, np.asarray(sets.lower[:, 0]), np.asarray(sets.upper[:, 0]),
                            color="teal", alpha=0.25, label="X̄ (state set)")
        ax.plot(time, np.asarray(traj.states[:-1, 0]), color="k", lw=1.5, label="true state x")
        ax.plot(time, np.asarray(traj.estimates[:, 0]), color="tab:orange", lw=1, ls="--", label="estimate x̂")
        ax.plot(time, np.asarray(reference(config, time)), color="gray", lw=0.8, ls=":", label="x_ref")
        for bound in (-1, 1):
            ax.axhline(bound, color="red", lw=1)
        ax.set_ylim(-1.5, 1.5)
        ax.set_ylabel("x")
        ax.set_title(f"{name} (ε = {config.eps})", fontsize=10)
    axes[0].legend(loc="lower right", fontsize=7, ncol=4)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(config: ScalarConfig, out: Path, cache_dir=None) -> dict:
    """Runs no filter, the HJ filter and GUARDIAN; writes metrics.json, config.json, the figure."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    value_fn, cached = build_value_function(config, cache_dir)
    assumptions = assumption_maps(make_system(config), value_fn)
    trajectories, per_filter = {}, {}
    for name, safety_filter in make_filters(config, value_fn, assumptions).items():
        loop = make_loop(config, safety_filter)
        trajectories[name] = simulate(config, loop)
        per_filter[name] = trajectory_metrics(config, loop, trajectories[name])
    metrics = {
        "scenario": "scalar",
        "eps": config.eps,
        "bounds": config.bounds,
        "filters": per_filter,
        "state_set_width": bounds_widths(config, trajectories["guardian"]),
        "guarantee": statement(
            loop_premises(per_filter["guardian"], float(value_fn.interpolate(initial_state(config))),
                          value_certified(value_fn))
            + [Premise("the sensor is the model y = -¼·log(4/(x + 3) - 1) + d_y", None)], 0.0, config.num_steps),
        "value_function": {**value_function_metrics(config, value_fn), "cached": cached,
                           "hash": value_fn.hash, "assumption_1": assumptions.summary(),
                           **value_function_record("scalar", value_fn)},
    }
    plot(config, trajectories, out / "trajectories.png")
    write_run_files(out, dataclasses.asdict(config), metrics)
    return metrics


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds the scenario's command-line options."""
    parser.add_argument("--eps", type=float, default=ScalarConfig.eps, help="attack budget ε")
    parser.add_argument("--bounds", choices=["exact", "crown"], default=ScalarConfig.bounds)
    parser.add_argument("--seed", type=int, default=ScalarConfig.seed)


def config_from_args(args: argparse.Namespace, base: ScalarConfig = ScalarConfig()) -> ScalarConfig:
    """Returns the config with the command-line options applied."""
    return dataclasses.replace(base, eps=args.eps, bounds=args.bounds, seed=args.seed)
