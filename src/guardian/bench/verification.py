"""The verification-method table of `guardian bench`: how tight and how fast each method is on the runway estimators.

For TinyTaxiNet (the published network, on generator images) and the render camera's estimator
(on rendered images), at the paper's ε = 0.021, over `num` observations of random on-runway states:
each method's width per output divided by the exact (MILP) width — median and max — and its
median / p99 time per jitted call (the network closed over, as in the control loop). Also the
runway filter step with and without the refinement policy: passing and intervening steps apart.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from guardian.scenarios import taxinet
from guardian.scenarios.common import call_times, latency_by_outcome, refine_budget
from guardian.sets import Box
from guardian.verify import output_bounds

EPS = 0.021
REFINEMENT = refine_budget(taxinet.TaxinetConfig(refine_method="bab"))  # the runway scenario's bab refinement
METHOD_BUDGETS = {"ibp": {}, "crown": {}, "alpha-crown": {}, "bab 8x4": {"rounds": 8, "batch": 4},
                  f"bab {REFINEMENT['rounds']}x{REFINEMENT['batch']} tol {REFINEMENT['tolerance']:g}": REFINEMENT,
                  "bab 16x16": {"rounds": 16, "batch": 16}}
OUTPUTS = ("cross_track", "heading")


def runway_observations(camera: str, num: int, seed: int = 0) -> tuple[np.ndarray, object]:
    """Returns (observations (num, 128), estimator) of `camera` ("render" or "gan") at uniform on-runway states
    (|p_y| <= 10 m, |θ| <= 30°)."""
    config = taxinet.TaxinetConfig(camera=camera)
    observe, estimator, _ = taxinet.make_camera(config)
    keys = jax.random.split(jax.random.PRNGKey(seed), 3)
    cross = jax.random.uniform(keys[0], (num,), minval=-10.0, maxval=10.0)
    heading = jnp.deg2rad(jax.random.uniform(keys[1], (num,), minval=-30.0, maxval=30.0))
    states = jnp.stack([jnp.full(num, 200.0), cross, heading], axis=1)
    images = jax.vmap(observe)(states, jax.random.split(keys[2], num))
    return np.asarray(images, np.float32), estimator


def method_table(net, observations: np.ndarray, repeats: int = 3) -> dict:
    """Returns per method: width / MILP width per output (median, max) and time per call (median, p99 ms)."""
    exact, milp_times = [], []
    for y in observations:
        start = time.perf_counter()
        exact.append(output_bounds(net, Box(y - EPS, y + EPS), "milp"))
        milp_times.append(time.perf_counter() - start)
    exact_width = np.stack([np.asarray(box.width) for box in exact])
    rows = {"milp": {"time_ms": {"median": float(np.median(milp_times) * 1e3),
                                 "p99": float(np.percentile(milp_times, 99) * 1e3)}}}
    for name, budget in METHOD_BUDGETS.items():
        method = name.split()[0]
        call = jax.jit(lambda lo, hi, m=method, b=budget: output_bounds(net, Box.tree_unflatten(None, (lo, hi)), m, **b))
        widths, times = [], []
        for y in observations:
            lower, upper = jnp.asarray(y - EPS), jnp.asarray(y + EPS)
            widths.append(np.asarray(call(lower, upper).width))
            times.extend(call_times(call, lower, upper, repeats=repeats, warmup=0))
        ratios = np.stack(widths) / np.maximum(exact_width, 1e-9)
        rows[name] = {"width_ratio": {out: {"median": float(np.median(ratios[:, i])), "max": float(np.max(ratios[:, i]))}
                                      for i, out in enumerate(OUTPUTS)},
                      "time_ms": {"median": float(np.median(times) * 1e3), "p99": float(np.percentile(times, 99) * 1e3)}}
    rows["exact_width_median"] = {out: float(np.median(exact_width[:, i])) for i, out in enumerate(OUTPUTS)}
    return rows


def refinement_latency(refine_method: str = "bab") -> dict:
    """Returns the runway control step's latency on the shipped scenario's PGD run (render camera), by
    outcome, with CROWN alone and with `refine_method` on the steps that would intervene."""
    config = taxinet.TaxinetConfig()
    value_fn, _ = taxinet.build_value_function(config)
    observe, estimator, calibration = taxinet.make_camera(config)
    bounder = taxinet.make_bounder(config, estimator, calibration)
    safety_filter = taxinet.make_filters(config, value_fn)["guardian"]
    loop = taxinet.make_loop(config, safety_filter, observe, bounder)
    trajectory = jax.jit(loop.rollout, static_argnums=2)(taxinet.initial_state(config), jax.random.PRNGKey(0),
                                                          config.num_steps)
    refined = dataclasses.replace(config, refine_method=refine_method)
    tight_loop = taxinet.make_loop(refined, safety_filter, observe, bounder,
                                   taxinet.make_refined_bounder(refined, bounder))
    observations = trajectory.perturbed_observations
    return latency_by_outcome({"crown": loop, f"crown, {refine_method} when intervening": tight_loop}, observations)


def run(num: int = 100) -> dict:
    """Returns the method tables of both runway networks and the refinement latency."""
    tables = {}
    for name, camera in (("tiny_taxinet_published", "gan"), ("render_estimator", "render")):
        observations, net = runway_observations(camera, num)
        tables[name] = method_table(net, observations)
    return {"eps": EPS, "observations": num, "networks": tables, "refinement_step_ms": refinement_latency()}


def markdown(results: dict) -> list[str]:
    """Returns docs/performance.md's lines for these results."""
    lines = ["", f"## Verification methods (runway estimators, ε = {results['eps']}, {results['observations']} "
             "on-runway observations)", "",
             "Width of each method's box over the exact (MILP) range, per output: median (max); time per "
             "jitted call. `bab RxB`: R rounds of B subdomains per output bound (`tol t`: stopped once within t × "
             "CROWN's width of the exact range; the runway's refinement budget).", "",
             "| network | method | cross-track ratio | heading ratio | median ms | p99 ms |",
             "| --- | --- | --- | --- | --- | --- |"]
    for network, rows in results["networks"].items():
        for method, row in rows.items():
            if method == "exact_width_median":
                continue
            ratio = lambda out: (f"{row['width_ratio'][out]['median']:.3f} ({row['width_ratio'][out]['max']:.2f})"
                                 if "width_ratio" in row else "1 (exact)")
            lines.append(f"| {network} | {method} | {ratio('cross_track')} | {ratio('heading')} | "
                         f"{row['time_ms']['median']:.3f} | {row['time_ms']['p99']:.3f} |")
    lines += ["", "Runway control step (render camera, the shipped PGD run's observations), by outcome:", "",
              "| policy | outcome | steps | median ms | p99 ms |", "| --- | --- | --- | --- | --- |"]
    for policy, outcomes in results["refinement_step_ms"].items():
        for outcome, row in outcomes.items():
            lines.append(f"| {policy} | {outcome} | {row['steps']} | {row['median_ms']:.3f} | {row['p99_ms']:.3f} |")
    return lines
