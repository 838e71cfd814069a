"""The filter step's latency in each scenario: the whole jitted step, its parts (bounds, Φ, u* search) and vmapped batches."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from guardian.filters import GuardianFilter
from guardian.scenarios.common import step_latency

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
