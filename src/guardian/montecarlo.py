"""Monte Carlo validation of Theorem 1: replay a run's controls on states sampled from its X̄_t.

As in the paper's runway experiment: x'_0 ~ U(X̄_0), x'_{t+1} = P_{X̄_{t+1}}(f(x'_t, u_t, d_t)) with
d_t ~ U(D) and P the projection (clip) into the box X̄_{t+1}, so that every x'_t is a state the
received observation allows. A rollout departs when c(x'_t) < 0 at some t (including the state
after the last control, which has no X̄ to project into). Any ControlAffineSystem works; the
rollouts are batched with vmap inside one lax.scan over time.

Theorem 1 assumes x_0 ∈ Ω* = {V >= 0}. Given `value_fn`, x'_0 is drawn from X̄_0 ∩ Ω* by rejection
(`oversample` × num_rollouts candidates, the first num_rollouts accepted ones kept); rollouts
whose start is rejected are reported apart and never counted as departures.

Where there is more than one JAX device (`devices`, default all local ones), the rollouts are
sharded across them along the rollout axis (`guardian.sharding`); the result is the single-device
one. One device: unsharded.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from guardian.sets import Box
from guardian.sharding import constrain, rollout_sharding
from guardian.systems.base import ControlAffineSystem


@dataclass(frozen=True)
class MonteCarloResult:
    """Outcome of the replay: departures out of num_rollouts, per-rollout min of c, the envelope
    of all rollouts per step (lower/upper (T+1, n)), a few sample paths (K, T+1, n), the wall
    time (s) of the compiled replay and of its compilation, and the devices it ran on."""

    num_rollouts: int
    departures: int
    rejected_starts: int
    min_constraint: np.ndarray
    envelope_lower: np.ndarray
    envelope_upper: np.ndarray
    sample_paths: np.ndarray
    wall_time_s: float
    compile_time_s: float
    num_devices: int = 1

    def summary(self) -> dict:
        """Returns the JSON-able headline numbers."""
        return {"num_rollouts": self.num_rollouts, "departures": self.departures,
                "rejected_starts": self.rejected_starts,
                "min_margin": float(np.min(self.min_constraint)) if self.min_constraint.size else None,
                "wall_time_s": self.wall_time_s,
                "compile_time_s": self.compile_time_s, "num_devices": self.num_devices}


def project(x: jax.Array, box: Box) -> jax.Array:
    """Returns x clipped into `box` (shape (n,)); an invalid box (NaN, crossed) leaves x as is."""
    valid = box.is_valid()
    return jnp.where(valid, jnp.clip(x, box.lower, box.upper), x)


def _initial_states(first, key, num_rollouts, value_fn, oversample):
    """Returns (x'_0 (N, n), accepted (N,)): uniform in X̄_0, restricted to V >= 0 given value_fn."""
    if value_fn is None:
        return first.sample(key, num_rollouts), jnp.ones(num_rollouts, bool)
    candidates = first.sample(key, oversample * num_rollouts)
    accepted = jax.vmap(value_fn.interpolate)(candidates) >= 0
    order = jnp.argsort(~accepted, stable=True)[:num_rollouts]
    return candidates[order], accepted[order]


def _replay(system, controls, lower, upper, key, num_rollouts, num_paths, value_fn, oversample, sharding):
    """Returns (min c per rollout (N,), accepted starts (N,), envelope lower, upper (T+1, n),
    sample paths (K, T+1, n)); rejected starts get min c = +inf and stay out of the envelope.
    `sharding` (None: one device) splits the rollout axis of the states and disturbances."""
    shard = constrain(sharding)
    first = Box.tree_unflatten(None, (lower[0], upper[0]))
    if value_fn is not None:  # Ω* lies on V's grid: an unbounded X̄_0 is sampled where it meets the grid
        grid = value_fn.grid
        first = first.clip_to(Box(jnp.asarray(grid.lower, jnp.float32), jnp.asarray(grid.upper, jnp.float32)))
    key_init, key_dist = jax.random.split(key)
    x0, accepted = _initial_states(first, key_init, num_rollouts, value_fn, oversample)
    x0, accepted = shard(jnp.where(accepted[:, None], x0, x0[0])), shard(accepted)
    constraint = jax.vmap(system.constraint)
    num_steps = controls.shape[0]
    # X̄_{t+1} for t = 0..T-2; the last successor is not projected (an infinite box).
    next_lower = jnp.concatenate([lower[1:], jnp.full_like(lower[:1], -jnp.inf)])
    next_upper = jnp.concatenate([upper[1:], jnp.full_like(upper[:1], jnp.inf)])

    def step(carry, inputs):
        x, worst = carry
        u, lo, hi, k = inputs
        d = shard(system.sample_disturbance(k, (num_rollouts,)))
        box = Box.tree_unflatten(None, (lo, hi))
        x = shard(jax.vmap(lambda s, dist: project(system.step(s, u, dist), box))(x, d))
        worst = jnp.minimum(worst, constraint(x))
        return (x, worst), (x.min(axis=0), x.max(axis=0), x[:num_paths])

    keys = jax.random.split(key_dist, num_steps)
    (_, worst), (lo_env, hi_env, paths) = jax.lax.scan(
        step, (x0, constraint(x0)), (controls, next_lower, next_upper, keys))
    lo_env = jnp.concatenate([x0.min(axis=0)[None], lo_env])
    hi_env = jnp.concatenate([x0.max(axis=0)[None], hi_env])
    paths = jnp.concatenate([x0[None, :num_paths], paths]).transpose(1, 0, 2)
    return jnp.where(accepted, worst, jnp.inf), accepted, lo_env, hi_env, paths


def replay_rollouts(
    system: ControlAffineSystem,
    controls,
    state_sets: Box,
    key: jax.Array,
    num_rollouts: int = 100_000,
    num_paths: int = 200,
    value_fn=None,
    oversample: int = 4,
    devices=None,
) -> MonteCarloResult:
    """Returns the replay of `controls` (T,) through the state sets X̄_t (Box, leaves (T, n)),
    starting in X̄_0 ∩ {value_fn >= 0} when `value_fn` is given, sharded across `devices`
    (default: every local device; `guardian.sharding`).

    The wall time covers sampling, simulation and counting; compilation is timed apart.
    """
    controls = jnp.asarray(controls, dtype=jnp.float32).reshape(-1)
    lower = jnp.asarray(state_sets.lower, dtype=jnp.float32)
    upper = jnp.asarray(state_sets.upper, dtype=jnp.float32)
    if lower.shape != (controls.shape[0], system.state_dim):
        raise ValueError(f"state_sets must have leaves of shape ({controls.shape[0]}, "
                         f"{system.state_dim}), got {lower.shape}")
    num_paths = min(num_paths, num_rollouts)
    replay = partial(_replay, system, num_rollouts=int(num_rollouts), num_paths=int(num_paths),
                     value_fn=value_fn, oversample=int(oversample), sharding=rollout_sharding(devices))
    start = time.perf_counter()
    compiled = jax.jit(replay).lower(controls, lower, upper, key).compile()
    compile_time = time.perf_counter() - start
    start = time.perf_counter()
    worst, accepted, lo_env, hi_env, paths = jax.block_until_ready(compiled(controls, lower, upper, key))
    wall = time.perf_counter() - start
    num_devices = len(worst.sharding.device_set)
    worst, accepted = np.asarray(worst), np.asarray(accepted)
    return MonteCarloResult(int(np.sum(accepted)), int(np.sum(worst < 0)), int(np.sum(~accepted)),
                            worst[accepted], np.asarray(lo_env),
                            np.asarray(hi_env), np.asarray(paths), float(wall), float(compile_time), num_devices)
