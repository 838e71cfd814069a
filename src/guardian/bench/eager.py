"""The eager-call table of `guardian bench`: the public entry points called directly, outside `jax.jit`.

For `output_bounds` with every jit-able method on the render camera's estimator (128 pixels, ε = 0.021)
and for `GuardianFilter.step` on the runway's V, the first call (it compiles), the second call and the
same call under `jax.jit` (median of `repeats`), all in one run: the second direct call should cost
about what the jitted one does (`guardian.compiled`).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from guardian.scenarios import taxinet
from guardian.scenarios.common import call_times
from guardian.sets import Box
from guardian.verify import JITTABLE_METHODS, output_bounds

EPS = 0.021


def _row(name: str, direct, jitted, args, repeats: int) -> dict:
    start = time.perf_counter()
    jax.block_until_ready(direct(*args))
    first = time.perf_counter() - start
    second = float(np.median(call_times(direct, *args, repeats=repeats, warmup=0)))
    compiled = float(np.median(call_times(jitted, *args, repeats=repeats)))
    return {"entry_point": name, "first_call_ms": first * 1e3, "second_call_ms": second * 1e3,
            "jitted_ms": compiled * 1e3, "second_over_jitted": second / compiled}


def run(repeats: int = 20) -> list[dict]:
    """Returns one row per entry point: first, second (direct) and jitted call times (ms) and their ratio."""
    config = taxinet.TaxinetConfig()
    observe, estimator, _ = taxinet.make_camera(config)
    y = jnp.asarray(observe(jnp.array([0.0, -2.0, 0.05]), jax.random.PRNGKey(0)), jnp.float32)
    box = Box(y - EPS, y + EPS)
    rows = []
    for method in JITTABLE_METHODS:
        direct = lambda b, method=method: output_bounds(estimator, b, method)
        rows.append(_row(f"output_bounds(…, '{method}')", direct, jax.jit(direct), (box,), repeats))
    value_fn, _ = taxinet.build_value_function(config)
    safety_filter = taxinet.make_filters(config, value_fn)["guardian"]
    state_set = Box(jnp.array([-6.0, -0.1]), jnp.array([-4.0, 0.1]))
    u = jnp.float32(-0.2)
    rows.append(_row("GuardianFilter.step", safety_filter.step, jax.jit(safety_filter.step), (state_set, u), repeats))
    return rows


def markdown(rows: list[dict]) -> list[str]:
    """Returns performance.md's lines for these rows."""
    lines = ["", "## Entry points called directly (outside jax.jit)", "",
             "| entry point | first call ms | second call ms | jitted ms | second / jitted |", "| --- | --- | --- | --- | --- |"]
    lines += [f"| {r['entry_point']} | {r['first_call_ms']:.0f} | {r['second_call_ms']:.3f} | {r['jitted_ms']:.3f} | "
              f"{r['second_over_jitted']:.2f} |" for r in rows]
    return lines
