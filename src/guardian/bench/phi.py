"""The authors' sampled Φ against the sound Φ on the runway: latency, and how often the sampled Φ accepts an unsafe control."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from guardian.filters import GuardianFilter
from guardian.filters.sampled import SampledGuardianFilter
from guardian.scenarios.common import step_latency
from guardian.sets import Box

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
