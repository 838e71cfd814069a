"""The camera-model table of `guardian bench`: the runway's control step with X̄ from the camera model's cell
table beside the same step with CROWN's X̄ (TinyTaxiNet inflated by its calibrated error).

Both loops are timed in turn on the same observations (those GUARDIAN received in a camera-model run of
`num_steps` steps), by outcome (`latency_by_outcome`), and their bounders alone likewise. Needs the
published pair (../shared/models or `models_dir`); builds the cell table if it is not cached.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from guardian.scenarios.common import call_times, latency_by_outcome


def run(num_steps: int = 60, models_dir: str | None = None) -> dict:
    """Returns {"control_step": by loop and outcome, "bounder": by loop}: median and p99 (ms)."""
    from guardian.scenarios import taxinet

    config = taxinet.TaxinetConfig(camera="gan", models_dir=models_dir, error_model="camera-model",
                                   num_steps=num_steps)
    value_fn, _ = taxinet.build_value_function(config)
    observe, estimator, calibration = taxinet.make_camera(config)
    bounders = {"camera-model": taxinet.make_bounder(config, estimator, calibration),
                "crown": taxinet.make_bounder(dataclasses.replace(config, error_model="held-out"), estimator,
                                              calibration)}
    guardian = taxinet.make_filters(config, value_fn)["guardian"]
    loops = {name: taxinet.make_loop(config, guardian, observe, bounder) for name, bounder in bounders.items()}
    rollout = jax.jit(loops["camera-model"].rollout, static_argnums=2)
    observations = rollout(taxinet.initial_state(config), jax.random.PRNGKey(0), num_steps).perturbed_observations
    steps = latency_by_outcome(loops, observations)
    alone = {name: jax.jit(lambda y, b=bounder: b.bounds(y, config.eps)) for name, bounder in bounders.items()}
    times = {name: [] for name in alone}
    for y in observations:  # in turn, so a change of load hits both alike
        for name, bounds in alone.items():
            times[name].extend(call_times(bounds, y, repeats=10))
    return {"control_step": steps, "bounder": {name: {"median_ms": float(np.median(t) * 1e3),
                                                       "p99_ms": float(np.percentile(t, 99) * 1e3)}
                                                for name, t in times.items()}}


def markdown(results: dict) -> list[str]:
    """Returns docs/performance.md's lines for these results."""
    names = {"camera-model": "camera model", "crown": "CROWN + calibrated e"}
    lines = ["| X̄ | control step by outcome, median (p99) | the bounder alone, median (p99) |", "| --- | --- | --- |"]
    for name, label in names.items():
        steps = " / ".join(f"{outcome}: {v['median_ms']:.2f} ({v['p99_ms']:.2f}), {v['steps']} steps"
                           for outcome, v in results["control_step"][name].items())
        alone = results["bounder"][name]
        lines.append(f"| {label} | {steps} | {alone['median_ms']:.2f} ({alone['p99_ms']:.2f}) |")
    return lines
