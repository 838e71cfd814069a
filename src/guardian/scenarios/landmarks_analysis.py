"""The landmark example's analysis: panel metrics, κ(x) and vol(X̄) maps, the attack's scale, the figure.

κ(x) is the condition number of the paper's Fisher-information analog at position x; vol(X̄) the
volume of GUARDIAN's state set for the noise-free history of a state resting at x, both on a grid
of cell centres over the safe square. Their log correlation is the paper's "NNV captures the FIM's
trend" claim. `attack_scale` is the physics of the attack: how far ε on every range can move the
least-squares position fix, on the path's circle, beside the circle's distance to the edge.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from guardian.range_sensor import condition_number, landmarks, least_squares_shift, stationary_observation
from guardian.reach.invariance import safe_set_mask
from guardian.scenarios.common import assumption_2_counts, bound_method_counts, state_set_widths, step_latency
from guardian.scenarios.landmarks_path import circle_points
from guardian.sets import Box
from guardian.systems.double_integrator import braking_distance


DIAGONAL_MIN_RADIUS = 2.0  # m from the centre: the part of a rollout the near/off-diagonal errors compare


def analysis_positions(config) -> np.ndarray:
    """Returns the cell-centre positions of the κ / vol(X̄) grid, shape (N, N, 2)."""
    n = config.analysis_nodes
    axis = config.safe_lower + (np.arange(n) + 0.5) * (config.safe_upper - config.safe_lower) / n
    return np.stack(np.meshgrid(axis, axis, indexing="xy"), axis=-1)


def vulnerability_maps(config, layout: str, bounder) -> dict:
    """Returns κ(p) and vol(X̄) at rest on the analysis grid ((N, N) each) and their log correlation."""
    positions = jnp.asarray(analysis_positions(config).reshape(-1, 2), dtype=jnp.float32)
    landmark_positions = jnp.asarray(landmarks(layout))
    kappa = jax.vmap(lambda p: condition_number(p, landmark_positions, config.eps))(positions)
    observations = jax.vmap(lambda p: stationary_observation(p, landmark_positions))(positions)
    boxes = jax.jit(jax.vmap(lambda y: bounder.bounds(y, config.eps)))(observations)
    volume = jax.vmap(Box.volume)(boxes)
    area = jax.vmap(lambda b: b.project((0, 1)).volume())(boxes)
    nnv_volume = jnp.prod(boxes.width - 2 * bounder.estimator_error, axis=1)  # CROWN's box alone, before e_x̂
    log_kappa, log_volume, log_area, log_nnv = (np.log(np.asarray(v, dtype=float))
                                                for v in (kappa, volume, area, nnv_volume))
    shape = (config.analysis_nodes, config.analysis_nodes)
    return {
        "kappa": np.asarray(kappa).reshape(shape),
        "volume": np.asarray(volume).reshape(shape),
        "correlation_log_kappa_log_volume": float(np.corrcoef(log_kappa, log_volume)[0, 1]),
        "correlation_log_kappa_log_position_area": float(np.corrcoef(log_kappa, log_area)[0, 1]),
        "correlation_log_kappa_log_nnv_volume": float(np.corrcoef(log_kappa, log_nnv)[0, 1]),
        "kappa_range": [float(np.min(kappa)), float(np.max(kappa))],
        "volume_range": [float(np.min(volume)), float(np.max(volume))],
        "attack_scale": attack_scale(config, landmark_positions, positions),
    }


def attack_scale(config, landmark_positions, positions) -> dict:
    """Returns how far an ε-attack can move the least-squares position fix (m): the maximum over
    the analysis grid, and on the path's circle (max, mean within 1 m of the diagonal x + y = 10
    and elsewhere), beside the circle's distance to the square's edge."""
    shift = lambda p: least_squares_shift(p, landmark_positions, config.eps)
    circle, _ = circle_points(config.circle_centre, config.circle_radius, np.linspace(0.0, 2 * np.pi, 360, endpoint=False))
    on_grid, on_circle = (np.asarray(jax.vmap(shift)(jnp.asarray(p, jnp.float32))) for p in (positions, circle))
    near = diagonal_distance(np.asarray(circle)) < 1.0
    centre = np.asarray(config.circle_centre)
    return {
        "least_squares_shift_max_m": float(on_grid.max()),
        "least_squares_shift_on_circle_max_m": float(on_circle.max()),
        "least_squares_shift_on_circle_near_diagonal_m": float(on_circle[near].mean()),
        "least_squares_shift_on_circle_off_diagonal_m": float(on_circle[~near].mean()),
        "circle_distance_to_edge_m": float(min(np.min(centre - config.safe_lower), np.min(config.safe_upper - centre))
                                           - config.circle_radius),
    }


def attack_shift(loop, trajectories, centre) -> dict:
    """Returns how far the attack moved the estimate from the clean observation's: position (m, max and
    mean), toward the centre (m, max and mean) and velocity (m/s, max)."""
    clean = np.asarray(jax.jit(jax.vmap(jax.vmap(loop.bounder.estimate)))(trajectories.observations))
    attacked = np.asarray(trajectories.estimates)
    position = np.linalg.norm(attacked[..., :2] - clean[..., :2], axis=-1)
    centre = np.asarray(centre)
    inward = np.linalg.norm(clean[..., :2] - centre, axis=-1) - np.linalg.norm(attacked[..., :2] - centre, axis=-1)
    return {"position_max_m": float(position.max()), "position_mean_m": float(position.mean()),
            "toward_centre_max_m": float(inward.max()), "toward_centre_mean_m": float(inward.mean()),
            "velocity_max_m_per_s": float(np.linalg.norm(attacked[..., 2:] - clean[..., 2:], axis=-1).max())}


def departures(margins, started_inside) -> dict:
    """Returns, from the wall margins c(x) (B, T + 1) (m) and whether each trajectory started in Ω* (B,),
    the trajectories, those starting outside Ω*, those that start inside and leave the square, their
    closest approach (m; None if none started inside) and each trajectory's (m)."""
    margins, started_inside = np.asarray(margins), np.asarray(started_inside, bool)
    return {"trajectories": int(margins.shape[0]),
            "trajectories_starting_outside_omega_star": int(np.sum(~started_inside)),
            "trajectories_leaving_square": int(np.sum(np.any(margins < 0, axis=1) & started_inside)),
            "min_margin": float(np.min(margins[started_inside])) if started_inside.any() else None,
            "min_margin_per_trajectory": np.min(margins, axis=1).round(4).tolist()}


def panel_metrics(config, plant, loop, trajectories, started_inside) -> dict:
    """Returns the metrics of one panel (a batch of `loop`'s Trajectory on `plant`): departures of the
    trajectories that start in Ω* (`started_inside`, (B,)), closest approach, estimation error, the
    attack's shift, interventions, timing."""
    states = np.asarray(trajectories.states[:, :, :4])  # the plant state of the loop state
    margins = np.asarray(jax.vmap(jax.vmap(plant.constraint))(jnp.asarray(states)))
    estimates = np.asarray(trajectories.estimates)
    true = states[:, :-1]
    position_error = np.linalg.norm(estimates[..., :2] - true[..., :2], axis=-1)
    velocity_error = np.linalg.norm(estimates[..., 2:] - true[..., 2:], axis=-1)
    # the rollouts' top-left and bottom-right portions (the paper's): within 1 m of the diagonal x + y = 10,
    # more than DIAGONAL_MIN_RADIUS from the centre (not the start, at rest there); `off`: the rest that far out
    outer = np.linalg.norm(true[..., :2] - np.asarray(config.circle_centre), axis=-1) > DIAGONAL_MIN_RADIUS
    near = outer & (diagonal_distance(true[..., :2]) < 1.0)
    off = outer & ~near
    sets = trajectories.state_sets
    contained = np.all((true >= np.asarray(sets.lower) - 1e-6) & (true <= np.asarray(sets.upper) + 1e-6), axis=-1)
    intervened = np.asarray(trajectories.decisions.intervened).reshape(states.shape[0], states.shape[1] - 1, -1)
    closest = np.argmin(margins[:, :-1], axis=1)  # the step of each trajectory's closest approach
    estimated_margin = np.asarray(jax.vmap(plant.constraint)(jnp.asarray(estimates[np.arange(len(closest)), closest])))
    control_step = jax.jit(loop.control_step)
    latency = step_latency(control_step, trajectories.perturbed_observations[0, 0], jnp.float32(0.0),
                           repeats=config.latency_repeats)
    return {
        **departures(margins, started_inside),
        "estimated_margin_at_closest_approach": {"min": float(estimated_margin.min()),
                                                 "median": float(np.median(estimated_margin))},
        "final_position_spread_m": float(np.max(np.linalg.norm(states[:, -1, :2] - states[:, -1, :2].mean(0), axis=1))),
        "position_error_mean": float(position_error.mean()),
        "position_error_max": float(position_error.max()),
        "velocity_error_mean": float(velocity_error.mean()),
        "velocity_error_max": float(velocity_error.max()),
        "position_error_mean_near_diagonal": float(position_error[near].mean()) if near.any() else None,
        "position_error_mean_off_diagonal": float(position_error[off].mean()) if off.any() else None,
        "attack_shift": attack_shift(loop, trajectories, config.circle_centre),
        "interventions": int(intervened.sum()),  # per axis (AxisFilters) or per step (the joint filter)
        "assumption_2": assumption_2_counts(trajectories.decisions),
        "steps_with_intervention": int(np.any(intervened, axis=-1).sum()),
        "faults": int(np.sum(np.asarray(trajectories.decisions.fault) != 0)),
        "state_in_state_set_fraction": float(contained.mean()),
        "true_state_outside_state_set_steps": int((~contained).sum()),
        "state_set_width": state_set_widths(sets, ("p_x_m", "p_y_m", "v_x_m_per_s", "v_y_m_per_s")),
        "bound_methods": bound_method_counts(trajectories.decisions),
        "step_time_ms": latency["median_ms"],
        "step_time_p99_ms": latency["p99_ms"],
    }


def value_function_metrics(config, value_fn) -> dict:
    """Returns Ω*'s upper position edge at a few speeds beside 10 − v²/(2ū) (m)."""
    rows = []
    for speed in (0.0, 1.0, 2.0, 3.0, 4.0):
        p = np.linspace(config.safe_lower, config.safe_upper, 2001)
        points = np.stack([p, np.full_like(p, speed)], axis=1)
        mask = np.asarray(safe_set_mask(value_fn, points))
        rows.append({"speed": speed, "safe_upper_edge": float(p[mask].max()) if mask.any() else None,
                     "braking_bound": float(config.safe_upper - braking_distance(speed, config.control_bound))})
    return {"omega_star_edges": rows, "grid": value_fn.grid.as_dict()}


def diagonal_distance(positions: np.ndarray) -> np.ndarray:
    """Returns the distance (m) of positions (..., 2) to the line x + y = 10."""
    return np.abs(positions[..., 0] + positions[..., 1] - 10.0) / np.sqrt(2.0)


def layout_title(layout: str) -> str:
    """Returns a figure title for a layout: its name, or "custom" with the landmark count."""
    return f"{layout} landmarks" if layout.isidentifier() else f"custom layout ({len(landmarks(layout))} landmarks)"


def plot(config, trajectories: dict, maps: dict, path: Path) -> None:
    """Writes the 2×2 figure: rows HJ / GUARDIAN, columns layouts; κ (top) and vol(X̄) (bottom) heatmaps
    with their log correlation, trajectories coloured by position-estimation error."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.colors import LogNorm, Normalize

    layouts = [l for l in config.layouts if l in maps]
    errors = [np.linalg.norm(np.asarray(t.estimates[..., :2]) - np.asarray(t.states[:, :-1, :2]), axis=-1)
              for t in trajectories.values()]
    error_norm = Normalize(0.0, max(float(np.max(e)) for e in errors) if errors else 1.0)
    fig, axes = plt.subplots(2, len(layouts), figsize=(6.0 * len(layouts), 10.5), squeeze=False,
                             layout="constrained")
    extent = (config.safe_lower, config.safe_upper, config.safe_lower, config.safe_upper)
    for col, layout in enumerate(layouts):
        corr = maps[layout]["correlation_log_kappa_log_volume"]
        for row, (filter_name, field, label) in enumerate(
                (("hj", "kappa", "FIM condition number κ(x)"), ("guardian", "volume", "vol(X̄) (NNV, at rest)"))):
            ax = axes[row, col]
            image = ax.imshow(maps[layout][field], origin="lower", extent=extent, cmap="Greys", norm=LogNorm(),
                              alpha=0.8)
            fig.colorbar(image, ax=ax, fraction=0.046, pad=0.02, label=label)
            traj = trajectories.get((layout, filter_name))
            if traj is not None:
                states = np.asarray(traj.states[..., :2])
                error = np.linalg.norm(np.asarray(traj.estimates[..., :2]) - states[:, :-1], axis=-1)
                for k in range(states.shape[0]):
                    segments = np.stack([states[k, :-1], states[k, 1:]], axis=1)
                    lines = LineCollection(segments, cmap="plasma", norm=error_norm, linewidths=1.2)
                    lines.set_array(error[k])
                    ax.add_collection(lines)
            marks = landmarks(layout)
            ax.plot(marks[:, 0], marks[:, 1], "^", color="tab:green", ms=9, mec="k", label="landmarks")
            lo, hi = config.safe_lower, config.safe_upper
            ax.plot([lo, hi, hi, lo, lo], [lo, lo, hi, hi, lo], color="red", lw=1.2)
            ax.set_xlim(-1.5, 11.5)
            ax.set_ylim(-1.5, 11.5)
            ax.set_aspect("equal")
            title = f"{'standard HJ' if filter_name == 'hj' else 'GUARDIAN'} — {layout_title(layout)}"
            ax.set_title(title + (f"\ncorr(log κ, log vol X̄) = {corr:.2f}" if row == 1 else ""), fontsize=10)
    mappable = plt.cm.ScalarMappable(norm=error_norm, cmap="plasma")
    fig.colorbar(mappable, ax=axes.ravel().tolist(), orientation="horizontal", fraction=0.03, pad=0.02,
                 label="position estimation error ‖p̂ − p‖ (m)")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
