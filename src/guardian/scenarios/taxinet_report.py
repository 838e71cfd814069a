"""What a runway run reports: per-run metrics (departures, X̄ widths, interventions, latency, Monte Carlo) and the figure."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from guardian.filters import GuardianFilter
from guardian.montecarlo import replay_rollouts
from guardian.scenarios.common import (assumption_2_counts, bound_method_counts, latency_by_outcome, state_set_widths,
                                      step_latency)
from guardian.sets import Box
from guardian.sim import ClosedLoop, Trajectory
from guardian.systems.taxi import control_to_rudder, taxi_system

if TYPE_CHECKING:
    from guardian.scenarios.taxinet_camera import HeadingInRadians
    from guardian.scenarios.taxinet_config import TaxinetConfig


def state_sets_along(bounder: HeadingInRadians, trajectory: Trajectory, eps: float) -> Box:
    """Returns X̄_t for every received observation of a trajectory (leaves (T, 2))."""
    return jax.jit(jax.vmap(lambda y: bounder.bounds(y, eps)))(trajectory.perturbed_observations)


def latency_parts(config: TaxinetConfig, loop: ClosedLoop, trajectory: Trajectory) -> dict:
    """Returns median/p99 step time (ms) of the whole control step and of its parts:
    CROWN (X̄), Φ(X̄, u_nom) and the u* search, each jitted alone, on the run's observations."""
    y = trajectory.perturbed_observations[config.num_steps // 2]
    state_set = loop.bounder.bounds(y, config.eps)
    u_nominal = loop.nominal(loop.bounder.estimate(y), 0.0)
    parts = {"control_step": step_latency(jax.jit(loop.control_step), y, jnp.float32(0.0))}
    if loop.refined_bounder is not None:
        parts["control_step_by_outcome"] = latency_by_outcome({"loop": loop}, trajectory.perturbed_observations)["loop"]
    if isinstance(loop.filter, GuardianFilter):
        parts["crown"] = step_latency(jax.jit(loop.bounder.bounds), y, config.eps)
        parts["phi"] = step_latency(jax.jit(loop.filter.phi), state_set, u_nominal)
        parts["safe_control_search"] = step_latency(jax.jit(loop.filter.safe_control), state_set, u_nominal)
    return {name: {k: v for k, v in timing.items() if k != "repeats"} for name, timing in parts.items()}


def trajectory_metrics(config: TaxinetConfig, loop: ClosedLoop, trajectory: Trajectory,
                       state_sets: Box, key: jax.Array, value_fn) -> tuple[dict, object]:
    """Returns (metrics of one run, its Monte Carlo result): departures, margins, interventions,
    X̄ outside the safe set, true state outside X̄, faults, rudder range, latency, Monte Carlo.

    The Monte Carlo rollouts start in X̄_0 ∩ Ω* (Theorem 1's hypothesis x_0 ∈ Ω*); the count of
    the paper's literal version, starting anywhere in X̄_0, is reported beside it."""
    system = taxi_system()  # departures are from the runway, whatever the filter's safe set
    states = np.asarray(trajectory.states)
    margins = system.half_width - np.abs(states[:, 1])
    lower, upper = np.asarray(state_sets.lower), np.asarray(state_sets.upper)
    true = states[:-1, 1:]
    covered = np.all((true >= lower) & (true <= upper), axis=1)
    outside_safe = (lower[:, 0] < -system.half_width) | (upper[:, 0] > system.half_width)
    decisions = trajectory.decisions
    controls = np.asarray(decisions.applied_control)
    monte_carlo = replay_rollouts(system, controls, state_sets, key, config.num_rollouts, value_fn=value_fn)
    literal = replay_rollouts(system, controls, state_sets, key, config.num_rollouts)
    metrics = {
        "runway_departures": int(np.sum(margins < 0)),
        "left_runway": bool(np.any(margins < 0)),
        "min_margin_m": float(np.min(margins)),
        "final_state": {"down_track_m": float(states[-1, 0]), "cross_track_m": float(states[-1, 1]),
                        "heading_deg": float(np.rad2deg(states[-1, 2]))},
        "interventions": int(np.sum(np.asarray(decisions.intervened))),
        "assumption_2": assumption_2_counts(decisions),
        "faults": int(np.sum(np.asarray(decisions.fault) != 0)),
        "state_set_outside_safe_steps": np.nonzero(outside_safe)[0].tolist(),
        "state_set_outside_safe_down_track_m": states[:-1, 0][outside_safe].round(2).tolist(),
        "true_state_outside_state_set_steps": int(np.sum(~covered)),
        "state_set_width": state_set_widths(state_sets, ("cross_track_m", "heading_deg"), (1.0, np.rad2deg(1.0))),
        "bound_methods": bound_method_counts(decisions),
        "rudder_deg": {"min": float(control_to_rudder(controls.min())), "max": float(control_to_rudder(controls.max()))},
        "step_time_ms": latency_parts(config, loop, trajectory),
        "monte_carlo": monte_carlo.summary(),
        "monte_carlo_from_all_of_first_state_set": literal.summary(),
    }
    return metrics, monte_carlo


def plot(config: TaxinetConfig, runs: dict, path: Path) -> None:
    """Writes trajectories.png: p_y over p_x, unfiltered dashed, GUARDIAN solid, X̄ shaded,
    the envelope and sample paths of GUARDIAN's Monte Carlo rollouts light, runway edges."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4.2))
    guardian = runs["guardian"]
    p_x = np.asarray(guardian["trajectory"].states[:, 0])
    sets = guardian["state_sets"]
    mc = guardian["monte_carlo"]
    ax.fill_between(p_x[:-1], np.asarray(sets.lower[:, 0]), np.asarray(sets.upper[:, 0]), color="teal",
                    alpha=0.2, lw=0, label="GUARDIAN X̄ (p_y)")
    ax.fill_between(p_x, mc.envelope_lower[:, 0], mc.envelope_upper[:, 0], color="mediumturquoise", alpha=0.35,
                    lw=0, label=f"{mc.num_rollouts:,} Monte Carlo rollouts (envelope)")
    for path_ in mc.sample_paths[:50]:
        ax.plot(p_x, path_[:, 0], color="mediumturquoise", lw=0.3, alpha=0.5)
    for name, style, color in (("none", "--", "tab:purple"), ("guardian", "-", "k")):
        states = np.asarray(runs[name]["trajectory"].states)
        ax.plot(states[:, 0], states[:, 1], ls=style, color=color, lw=1.6,
                label="unfiltered" if name == "none" else "GUARDIAN")
    for edge in (-10.0, 10.0):
        ax.axhline(edge, color="red", lw=1.2)
    ax.set_xlabel("down-track position p_x (m)")
    ax.set_ylabel("cross-track error p_y (m)")
    ax.set_ylim(-config.grid_cross_track, config.grid_cross_track)
    ax.set_title(f"TaxiNet under PGD (ε = {config.eps}), camera: {config.camera}", fontsize=10)
    ax.legend(loc="upper left", fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
