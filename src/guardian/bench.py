"""`guardian bench`: the suite — step latency, sound vs sampled Φ, solvers, CROWN scaling, verification methods, control
inputs, landmarks joint vs per-axis V.

Everything is measured in one run on one machine and written to DIR/bench.json, DIR/*.png and
a Markdown table DIR/performance.md. Nothing here is asserted by the tests; the numbers are
what this machine measured.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from guardian import bench_camera, bench_controls, bench_landmarks, bench_tight
from guardian.filters import GuardianFilter
from guardian.filters.sampled import SampledGuardianFilter
from guardian.reach import Grid, SolverConfig, ValueFunction, solve_continuous, solve_discrete
from guardian.scenarios.common import environment, step_latency, write_json
from guardian.sets import Box

log = logging.getLogger(__name__)


def _timed(fn):
    start = time.perf_counter()
    result = fn()
    return result, time.perf_counter() - start


# ----- 1. filter step latency ---------------------------------------------------------------
def _parts_latency(bounder, safety_filter, observation, eps, u_nominal, repeats) -> dict:
    """Returns latency of the whole step and of its parts: bounds (CROWN), Φ, u* search."""
    state_set = bounder.bounds(observation, eps)
    whole = jax.jit(lambda y, u: safety_filter.step(bounder.bounds(y, eps), u))
    parts = {
        "step": step_latency(whole, observation, u_nominal, repeats=repeats),
        "bounds": step_latency(jax.jit(lambda y: bounder.bounds(y, eps)), observation, repeats=repeats),
    }
    if isinstance(safety_filter, GuardianFilter):  # composite filters (landmarks) report the whole step
        parts["phi"] = step_latency(jax.jit(safety_filter.phi), state_set, u_nominal, repeats=repeats)
        parts["safe_control"] = step_latency(jax.jit(safety_filter.safe_control), state_set, u_nominal,
                                             repeats=repeats)
    batched = {}
    for batch in (1, 100, 10_000):
        ys = jnp.broadcast_to(observation, (batch,) + observation.shape)
        us = jnp.broadcast_to(u_nominal, (batch,) + jnp.shape(u_nominal))
        fn = jax.jit(jax.vmap(lambda y, u: safety_filter.step(bounder.bounds(y, eps), u)))
        timing = step_latency(fn, ys, us, repeats=max(3, repeats // 20))
        batched[str(batch)] = {**timing, "steps_per_s": batch / (timing["median_ms"] * 1e-3)}
    return {**parts, "batched": batched}


def scalar_latency(repeats: int) -> dict:
    """Returns the scalar scenario's step latency with exact and with CROWN bounds."""
    from guardian.scenarios import scalar

    config = scalar.ScalarConfig()
    value_fn, _ = scalar.build_value_function(config)
    safety_filter = scalar.make_filters(config, value_fn)["guardian"]
    y = scalar.observe(jnp.array([-0.9])) + config.eps
    out = {}
    for bounds in ("exact", "crown"):
        bounder = scalar.make_bounder(scalar.ScalarConfig(bounds=bounds))
        out[bounds] = _parts_latency(bounder, safety_filter, y, config.eps, jnp.float32(-1.0), repeats)
    return out


def taxinet_latency(repeats: int) -> dict:
    """Returns the taxinet step latency (rendered camera, CROWN on TinyTaxiNet's architecture) at
    the run's start, p_y = -5 m, with the nominal rudder pushing off the runway (an intervention)."""
    from guardian.scenarios import taxinet

    config = taxinet.TaxinetConfig()
    value_fn, _ = taxinet.build_value_function(config)
    safety_filter = taxinet.make_filters(config, value_fn)["guardian"]
    observe, estimator, calibration = taxinet.make_camera(config)
    bounder = taxinet.make_bounder(config, estimator, calibration)
    y = observe(taxinet.initial_state(config), jax.random.PRNGKey(0))
    return {"render": _parts_latency(bounder, safety_filter, y, config.eps,
                                     jnp.float32(safety_filter.system.control_lower), repeats)}


def landmarks_latency(repeats: int) -> dict:
    """Returns the landmark step latency (both axis filters, CROWN on the 12-range MLP) per layout,
    on the circle with the nominal acceleration pushing outward at full bound."""
    from guardian.scenarios import landmarks
    from guardian.scenarios.landmarks_train import load_or_train
    from guardian.verify import CrownBounder

    config = landmarks.quick(landmarks.LandmarksConfig())
    value_fns, _ = landmarks.build_value_functions(config)
    safety_filter = landmarks.make_filter(config, "guardian", value_fns)
    out = {}
    for layout in config.layouts:
        net, metadata, _ = load_or_train(config.training_config(layout))
        bounder = CrownBounder(net, np.asarray(metadata["calibration"]["error"], dtype=np.float32))
        z0 = landmarks.initial_states(config, layout)[0]
        y = landmarks.observe_history(jnp.asarray(landmarks.landmarks(layout)))(z0)
        u_out = jnp.sign(z0[:2] - jnp.asarray(config.circle_centre)) * config.control_bound
        out[layout] = _parts_latency(bounder, safety_filter, y, config.eps, u_out.astype(jnp.float32), repeats)
    return out


# ----- 2. the authors' sampled Φ vs the sound Φ ------------------------------------------------
def sampled_vs_sound(system, value_fn, boxes: list[Box], num_controls: int, num_states: int,
                     num_disturbances: int, trials: int, seed: int, repeats: int) -> dict:
    """Returns latency ratio and how often the sampled Φ accepts a control that is not safe.

    A control u is *unsafe-but-accepted* for X̄ when the sampled Φ(X̄, u) >= 0 while some state
    s ∈ X̄ and disturbance d ∈ D found by search give V(f(s, u, d)) < 0. The search tries the
    box's vertices and random points with D's vertices, then projected gradient descent on s.
    """
    sound = GuardianFilter(system, value_fn, num_controls=num_controls, num_refine=11)
    sampled = SampledGuardianFilter(system, value_fn, num_controls=num_controls, num_refine=0,
                                    num_states=num_states, num_disturbances=num_disturbances)
    passing, intervening = _passing_and_intervening(sound, boxes)
    u0 = jnp.float32(0.0)
    timing = {}
    for name, flt in (("sound", sound), ("sampled", sampled)):
        timing[name] = {
            "phi": step_latency(jax.jit(flt.phi), passing, u0, repeats=repeats),
            "passing_step": step_latency(jax.jit(flt.step), passing, u0, repeats=repeats),
            "intervening_step": step_latency(jax.jit(flt.step), intervening, u0, repeats=repeats),
        }
    key = jax.random.PRNGKey(seed)
    controls = jnp.linspace(system.control_lower, system.control_upper, num_controls)
    disturbances = system.disturbance.vertices()

    def worst_successor(box, u, key):
        points = jnp.concatenate([box.vertices(), box.sample(key, 256)])
        def value(s):
            return jnp.min(jax.vmap(lambda d: value_fn.interpolate(system.step(s, u, d)))(disturbances))
        grad = jax.grad(value)
        def descend(_, s):
            return jnp.clip(s - 0.05 * box.width * jnp.sign(grad(s)), box.lower, box.upper)
        best = points[jnp.argmin(jax.vmap(value)(points))]
        best = jax.lax.fori_loop(0, 20, descend, best)
        return jnp.minimum(jnp.min(jax.vmap(value)(points)), value(best))

    check = jax.jit(lambda box, u, key: (sampled.phi(box, u), sound.phi(box, u), worst_successor(box, u, key)))

    @jax.jit
    def to_the_edge(box, u):
        """Returns the box moved along the first coordinate as far toward the grid's nearer end
        as the sampled Φ still accepts u (bisection): where an unsound acceptance would show."""
        grid = value_fn.grid.box
        centre = box.center[0]
        end = jnp.where(centre < 0.5 * (grid.lower[0] + grid.upper[0]), grid.lower[0] - box.lower[0],
                        grid.upper[0] - box.upper[0])
        moved = lambda t: Box.tree_unflatten(None, (box.lower.at[0].add(t * end), box.upper.at[0].add(t * end)))

        def bisect(_, interval):
            good, bad = interval
            mid = 0.5 * (good + bad)
            ok = sampled.phi(moved(mid), u) >= 0
            return jnp.where(ok, mid, good), jnp.where(ok, bad, mid)

        good, _ = jax.lax.fori_loop(0, 20, bisect, (jnp.float32(0.0), jnp.float32(1.0)))
        return moved(good)

    counts = {kind: dict.fromkeys(("trials", "sampled_accepted", "sampled_unsafe_but_accepted",
                                    "sound_accepted", "sound_unsafe_but_accepted"), 0)
              for kind in ("random", "at_the_edge")}
    for i in range(trials):
        key, k_box, k_u, k_search = jax.random.split(key, 4)
        base = boxes[i % len(boxes)]
        shift = (jax.random.uniform(k_box, base.lower.shape) - 0.5) * base.width
        box = Box.tree_unflatten(None, (base.lower + shift, base.upper + shift))
        u = controls[jax.random.randint(k_u, (), 0, num_controls)]
        for kind, trial_box in (("random", box), ("at_the_edge", to_the_edge(box, u))):
            phi_sampled, phi_sound, worst = (float(v) for v in check(trial_box, u, k_search))
            row = counts[kind]
            row["trials"] += 1
            row["sampled_accepted"] += phi_sampled >= 0
            row["sampled_unsafe_but_accepted"] += (phi_sampled >= 0) and (worst < 0)
            row["sound_accepted"] += phi_sound >= 0
            row["sound_unsafe_but_accepted"] += (phi_sound >= 0) and (worst < 0)
    return {
        "latency_ms": {name: {part: t["median_ms"] for part, t in parts.items()} for name, parts in timing.items()},
        "p99_ms": {name: {part: t["p99_ms"] for part, t in parts.items()} for name, parts in timing.items()},
        "sound_speedup": {part: timing["sampled"][part]["median_ms"] / timing["sound"][part]["median_ms"]
                          for part in timing["sound"]},
        "value_lookups_per_step_sampled": num_states ** system.state_dim
        * num_disturbances ** system.state_dim * num_controls,
        "soundness": counts,
    }


def _passing_and_intervening(sound: GuardianFilter, boxes: list[Box]) -> tuple[Box, Box]:
    """Returns the first box where u = 0 passes the sound filter and the first where it does not."""
    phis = [float(sound.phi(box, jnp.float32(0.0))) for box in boxes]
    passing = next(box for box, phi in zip(boxes, phis) if phi >= 0)
    intervening = next(box for box, phi in zip(boxes, phis) if phi < 0)
    return passing, intervening


def taxi_comparison(quick: bool, repeats: int) -> dict:
    """Returns the sampled-vs-sound comparison on the taxi system at the authors' settings."""
    from guardian.scenarios import taxinet

    config = taxinet.TaxinetConfig()
    value_fn, _ = taxinet.build_value_function(config)
    from guardian.systems.taxi import taxi_system

    boxes = [Box(np.array([lo, -th]), np.array([lo + w, th]))
             for lo, w, th in [(-9.5, 4.0, 0.2), (4.0, 5.5, 0.3), (-2.0, 3.0, 0.15), (7.5, 2.0, 0.1)]]
    return sampled_vs_sound(taxi_system(), value_fn, boxes, num_controls=30, num_states=15,
                            num_disturbances=15, trials=200 if quick else 2000, seed=0, repeats=repeats)


# ----- 3. value function solves ----------------------------------------------------------------
def solver_comparison(quick: bool) -> list[dict]:
    """Returns wall time, iterations and max |V_dp - V_hj| on the safe set, per system and grid."""
    from guardian.systems.double_integrator import axis_system
    from guardian.systems.scalar import scalar_system
    from guardian.systems.taxi import taxi_system

    cases = [("scalar", scalar_system(), Grid((-1.5,), (1.5,), (n,)), 2.0) for n in (301, 601)]
    cases += [("landmark axis", axis_system(), Grid((-1.0, -6.0), (11.0, 6.0), (n, n)), 3.0)
              for n in ((51, 101) if quick else (51, 101, 201))]
    cases += [("taxi", taxi_system(), Grid((-14.0, -np.pi / 2), (14.0, np.pi / 2), (n, n)), 8.0)
              for n in ((51,) if quick else (51, 101, 201))]
    rows = []
    for name, system, grid, horizon in cases:
        log.info("solving %s on %s", name, grid.shape)
        (dp, report), dp_time = _timed(lambda: solve_discrete(system, grid, SolverConfig(num_controls=11)))
        jax.block_until_ready(dp.values)
        hj_vf, hj_time = _timed(lambda: jax.block_until_ready(solve_continuous(system, grid, horizon)))
        dp_values, hj_values = np.asarray(dp.values), np.asarray(hj_vf.values)
        safe = (dp_values >= 0) | (hj_values >= 0)
        rows.append({
            "system": name, "grid": list(grid.shape), "dp_seconds": dp_time,
            "dp_iterations": report.iterations, "dp_converged": report.converged,
            "hj_seconds": hj_time, "hj_horizon_s": horizon,
            "max_abs_difference_on_safe_set": float(np.max(np.abs(dp_values - hj_values)[safe])) if safe.any() else None,
            "safe_fraction_dp": float((dp_values >= 0).mean()), "safe_fraction_hj": float((hj_values >= 0).mean()),
        })
    return rows


# ----- 4. verification scaling -----------------------------------------------------------------
def crown_scaling(quick: bool, repeats: int) -> dict:
    """Returns CROWN latency vs network size and batch size, and IBP/CROWN width ratios."""
    from guardian.nn import init_mlp
    from guardian.verify import crown_bounds, ibp_bounds

    shapes = [(2, 64), (2, 256), (4, 256)] + ([] if quick else [(2, 1024), (4, 1024)])
    rows = []
    for depth, width in shapes:
        net = init_mlp(jax.random.PRNGKey(depth * width), [12] + [width] * depth + [4])
        y = jnp.linspace(-1, 1, 12)
        box = Box.tree_unflatten(None, (y - 0.05, y + 0.05))
        single = step_latency(jax.jit(lambda b: crown_bounds(net, b)), box, repeats=repeats)
        batch = min(1000, max(10, int(2e8 // (depth * width**2))))  # CROWN holds width x width per layer and box
        boxes = Box.tree_unflatten(None, (jnp.broadcast_to(box.lower, (batch, 12)), jnp.broadcast_to(box.upper, (batch, 12))))
        batched = step_latency(jax.jit(jax.vmap(lambda b: crown_bounds(net, b))), boxes, repeats=max(3, repeats // 20))
        crown = crown_bounds(net, box)
        ibp = ibp_bounds(net, box)
        rows.append({
            "depth": depth, "width": width, "parameters": int(sum(np.size(p) for p in jax.tree_util.tree_leaves(net))),
            "single_median_ms": single["median_ms"], "batch": batch,
            "boxes_per_s": batch / (batched["median_ms"] * 1e-3),
            "ibp_over_crown_width": float(jnp.mean(ibp.width / jnp.maximum(crown.width, 1e-12))),
        })
    return {"networks": rows}


def grid_scaling(repeats: int) -> list[dict]:
    """Returns GUARDIAN's filter-step latency (fixed state set) against the taxi grid size."""
    from guardian.systems.taxi import taxi_system

    system = taxi_system()
    box = Box(np.array([-6.0, -0.1]), np.array([-2.0, 0.1]))
    rows = []
    for n in (51, 101, 201, 401):
        grid = Grid((-14.0, -np.pi / 2), (14.0, np.pi / 2), (n, n))
        values = jax.vmap(system.constraint)(grid.nodes().reshape(-1, 2)).reshape(grid.shape)
        value_fn = ValueFunction(grid, values)
        flt = GuardianFilter(system, value_fn)
        timing = step_latency(jax.jit(flt.step), box, jnp.float32(0.0), repeats=repeats)
        rows.append({"grid": [n, n], "nodes": n * n, "step_median_ms": timing["median_ms"],
                     "value_bytes": int(values.size * 4),
                     "range_table_bytes": int(np.asarray(value_fn.range_minima).nbytes)})
    return rows


def fitted_growth(xs, ys) -> float:
    """Returns the slope of log y against log x (the exponent of the growth)."""
    return float(np.polyfit(np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float)), 1)[0])


def plot_scaling(results: dict, path: Path) -> None:
    """Writes the scaling figure: step latency vs grid nodes, CROWN latency vs parameters."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    grid_rows = results["grid_scaling"]
    axes[0].loglog([r["nodes"] for r in grid_rows], [r["step_median_ms"] for r in grid_rows], "o-")
    axes[0].set_xlabel("grid nodes (taxi V)")
    axes[0].set_ylabel("filter step median (ms)")
    axes[0].set_title(f"slope {results['growth']['step_vs_nodes']:.2f}")
    nets = results["verification"]["networks"]
    axes[1].loglog([r["parameters"] for r in nets], [r["single_median_ms"] for r in nets], "s-")
    axes[1].set_xlabel("network parameters")
    axes[1].set_ylabel("CROWN single call (ms)")
    axes[1].set_title(f"slope {results['growth']['crown_vs_parameters']:.2f}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown_table(results: dict) -> str:
    """Returns docs/performance.md's text for these results."""
    env = results["environment"]
    lines = [
        "# Performance", "",
        f"Measured by `guardian bench` on {env['processor']} ({env['cpu_count']} cores), JAX "
        f"{env['jax']} ({env['backend']}). Medians of jitted calls after warm-up.", "",
        "## Filter step", "",
        "An intervening step (the nominal control pushes toward the boundary, so Φ and the u* search "
        "both run); Φ alone is the cost of a passing step's check. Landmarks: both axis filters.", "",
        "| scenario | variant | step ms (p99) | bounds ms | Φ ms | u* ms | steps/s at batch 10,000 |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    cell = lambda row, part: f"{row[part]['median_ms']:.4f}" if part in row else "—"
    for scenario, rows in results["latency"].items():
        for name, row in rows.items():
            lines.append(f"| {scenario} | {name} | {row['step']['median_ms']:.4f} ({row['step']['p99_ms']:.4f}) | "
                         f"{cell(row, 'bounds')} | {cell(row, 'phi')} | {cell(row, 'safe_control')} | "
                         f"{row['batched']['10000']['steps_per_s']:.0f} |")
    cmp = results["sampled_phi"]
    lines += ["", "## Sound Φ vs the authors' sampled Φ (taxi, 15 states², 15 disturbances², 30 controls)", "",
              "| call | sound median ms | sampled median ms | sound p99 ms | sampled p99 ms | speed-up |",
              "| --- | --- | --- | --- | --- | --- |"]
    for part in cmp["sound_speedup"]:
        lines.append(f"| {part} | {cmp['latency_ms']['sound'][part]:.3f} | {cmp['latency_ms']['sampled'][part]:.3f} | "
                     f"{cmp['p99_ms']['sound'][part]:.3f} | {cmp['p99_ms']['sampled'][part]:.3f} | "
                     f"{cmp['sound_speedup'][part]:.0f}x |")
    lines += ["", f"- the sampled Φ makes {cmp['value_lookups_per_step_sampled']:,} value lookups per intervening step "
              "(every control of its lattice); the sound filter evaluates Φ once on a passing step",
              *[f"- {kind.replace('_', ' ')} (X̄, u) pairs ({row['trials']}): the sampled Φ accepted "
                f"{row['sampled_accepted']}, of which {row['sampled_unsafe_but_accepted']} were unsafe (a state in X̄ "
                f"and a disturbance reach V < 0); the sound Φ accepted {row['sound_accepted']}, unsafe: "
                f"{row['sound_unsafe_but_accepted']}" for kind, row in cmp["soundness"].items()],
              "- (at the edge: each random box moved toward the grid's nearer end as far as the sampled Φ "
              "still accepts u, by bisection)", "",
              "## Value function solves: discrete DP vs hj_reachability", "",
              "| system | grid | DP s | DP iterations | hj s | max abs(V_dp - V_hj) on the safe set |",
              "| --- | --- | --- | --- | --- | --- |"]
    for row in results["solvers"]:
        diff = row["max_abs_difference_on_safe_set"]
        lines.append(f"| {row['system']} | {'x'.join(map(str, row['grid']))} | {row['dp_seconds']:.2f} | "
                     f"{row['dp_iterations']} | {row['hj_seconds']:.2f} | {diff if diff is None else f'{diff:.4f}'} |")
    lines += ["", "## CROWN", "", "| depth x width | parameters | single call ms | boxes/s (batch) | IBP/CROWN width |",
              "| --- | --- | --- | --- | --- |"]
    for row in results["verification"]["networks"]:
        lines.append(f"| {row['depth']}x{row['width']} | {row['parameters']:,} | {row['single_median_ms']:.4f} | "
                     f"{row['boxes_per_s']:.0f} ({row['batch']}) | {row['ibp_over_crown_width']:.2f} |")
    lines += ["", "## Scaling", "", "| grid | step ms | V MB | range-minimum table MB |", "| --- | --- | --- | --- |"]
    for row in results["grid_scaling"]:
        lines.append(f"| {row['grid'][0]}x{row['grid'][1]} | {row['step_median_ms']:.4f} | "
                     f"{row['value_bytes'] / 1e6:.2f} | {row['range_table_bytes'] / 1e6:.2f} |")
    growth = results["growth"]
    lines += ["", f"Fitted growth: step latency ∝ nodes^{growth['step_vs_nodes']:.2f} (the exact box minimum "
              f"reads the box's faces and 2^n entries of a range-minimum table, so its cost grows with "
              f"the grid's side, not its number of nodes); "
              f"CROWN latency ∝ parameters^{growth['crown_vs_parameters']:.2f}.", "", "![scaling](scaling.png)"]
    return "\n".join(lines + bench_tight.markdown(results["verification_methods"])
                     + bench_controls.markdown(results["control_inputs"])
                     + bench_landmarks.markdown(results["landmarks_joint"]) + [""])


def run(out: Path, quick: bool = False, only: str | None = None) -> dict:
    """Runs the whole suite (or only its "verification-methods", "control-inputs", "landmarks-joint" or "camera-model"
    table);
    writes bench.json, scaling.png and performance.md into `out` (<table>.json and .md for a table alone)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    repeats = 50 if quick else 300
    results = {"environment": environment(), "quick": quick}
    tables = {"landmarks-joint": (lambda: bench_landmarks.run(out, quick), bench_landmarks.markdown),
              "control-inputs": (lambda: bench_controls.run(repeats), bench_controls.markdown),
              "verification-methods": (lambda: bench_tight.run(num=20 if quick else 100), bench_tight.markdown)}
    if only == "camera-model":  # named only: it needs the published pair and builds its cell table if not cached
        tables = {only: (bench_camera.run, bench_camera.markdown)}
    for name, (measure, markdown) in tables.items():
        if only in (None, name):
            key = name.replace("-", "_")
            results[key] = measure()
            if only == name:
                write_json(out / f"{key}.json", results)
                (out / f"{key}.md").write_text("\n".join(markdown(results[key])))
                return results
    results["latency"] = {"scalar": scalar_latency(repeats), "landmarks": landmarks_latency(repeats),
                          "taxinet": taxinet_latency(repeats)}
    results["sampled_phi"] = taxi_comparison(quick, repeats=max(5, repeats // 10))
    results["solvers"] = solver_comparison(quick)
    results["verification"] = crown_scaling(quick, repeats)
    results["grid_scaling"] = grid_scaling(repeats)
    results["growth"] = {
        "step_vs_nodes": fitted_growth([r["nodes"] for r in results["grid_scaling"]],
                                       [r["step_median_ms"] for r in results["grid_scaling"]]),
        "crown_vs_parameters": fitted_growth([r["parameters"] for r in results["verification"]["networks"]],
                                             [r["single_median_ms"] for r in results["verification"]["networks"]]),
    }
    write_json(out / "bench.json", results)
    plot_scaling(results, out / "scaling.png")
    (out / "performance.md").write_text(markdown_table(results))
    return results
