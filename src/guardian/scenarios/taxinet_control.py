"""The runway scenario's nominal controller and its attacks: state-target and rudder-target PGD, and
how far an ε-attack can move the controller's operating point (`attack_reach`).

The nominal rudder is φ = clip(-0.74 p̂_y - 0.44 θ̂, ±limit) in degrees (limit 12° here; the
authors' code clips it to ±7° while the filter may use ±12°). Two attacks, both the paper's PGD
(step 0.005, 40 steps, warm-started from the last step's perturbation):
- "state-target" (this project's): the estimate [p̂_y, θ̂ (deg)] is pulled toward a target far along
  (0.74, 0.44), so the loss gradient is that of -φ: the rudder is pushed toward the near (-p_y) edge;
- "rudder-target" (the authors'): the loss is (φ_raw(L(ỹ)) - 7°)², φ_raw the unclipped nominal
  rudder (the clipped one has no gradient past the clip), which steers toward the far (+p_y) edge,
  15 m away from the start at p_y = -5 m.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from guardian import draws, nn
from guardian.attacks import PGD
from guardian.sets import Box
from guardian.systems.taxi import rudder_to_control
from guardian.verify import crown_bounds

if TYPE_CHECKING:
    from guardian.scenarios.taxinet_config import TaxinetConfig

CROSS_TRACK_GAIN, HEADING_GAIN = 0.74, 0.44  # nominal rudder gains: degrees per m, per degree
ATTACKS = ("state-target", "rudder-target")


def raw_rudder(estimate_m_deg: jax.Array) -> jax.Array:
    """Returns the unclipped nominal rudder -0.74 p̂_y - 0.44 θ̂ (deg) of estimates [..., (p̂_y m, θ̂ deg)]."""
    return -CROSS_TRACK_GAIN * estimate_m_deg[..., 0] - HEADING_GAIN * estimate_m_deg[..., 1]


def nominal_rudder(x_hat: jax.Array, limit_deg: float = 12.0) -> jax.Array:
    """Returns φ = clip(-0.74 p̂_y - 0.44 θ̂, ±limit_deg) in degrees for x̂ = [p_y (m), θ (rad)]."""
    return jnp.clip(raw_rudder(jnp.stack([x_hat[0], jnp.rad2deg(x_hat[1])])), -limit_deg, limit_deg)


def make_nominal(config: TaxinetConfig):
    """Returns the nominal control u(x̂, t) = tan φ of `nominal_rudder` with the config's rudder limit."""
    return lambda x_hat, t=None: rudder_to_control(nominal_rudder(x_hat, config.nominal_rudder_limit))


def make_attack(config: TaxinetConfig, estimator: nn.Network) -> PGD:
    """Returns the config's PGD on the pixels (projected onto [0, 1] unless `attack_clip_observation` is off)."""
    bounds = (0.0, 1.0) if config.attack_clip_observation else (-jnp.inf, jnp.inf)
    common = dict(eps=config.eps, step_size=config.attack_step, iterations=config.attack_iterations, warm_start=True,
                  observation_lower=bounds[0], observation_upper=bounds[1])
    if config.attack == "state-target":
        target = jnp.asarray(config.attack_target, dtype=jnp.float32)
        return PGD(lambda y: nn.forward(estimator, y), lambda t: target,
                   weights=jnp.asarray(config.attack_weights, jnp.float32), **common)
    if config.attack == "rudder-target":
        target = jnp.asarray([config.rudder_target], dtype=jnp.float32)
        return PGD(lambda y: raw_rudder(nn.forward(estimator, y))[..., None], lambda t: target, **common)
    raise ValueError(f"attack must be one of {ATTACKS}, got {config.attack!r}")


def attack_reach(config: TaxinetConfig, observe, estimator: nn.Network, cross_tracks=(-10.0, -8.0, -5.0),
                 samples: int = 5, iterations: int = 200, restarts: int = 3) -> dict:
    """Returns how far an ε-attack can move the nominal controller's operating point at states
    p_y ∈ `cross_tracks` (m), θ = 0, `samples` camera draws each.

    The nominal rudder is -0.74 r (degrees), r = p̂_y + (0.44/0.74) θ̂ (m, θ̂ in degrees), so the
    unfiltered loop can hold or push the aircraft toward -p_y only where the attacked r >= 0:
    it can leave the runway at p_y = -10 m only if r + Δr >= 0 there. Δr is reported as found by
    PGD (`iterations` sign steps of 0.005 from `restarts` random starts, pixels in [0, 1]) and
    as CROWN's upper bound, which no attack within ε can exceed.
    """
    ratio = HEADING_GAIN / CROSS_TRACK_GAIN
    operating_point = lambda y: jnp.dot(nn.forward(estimator, y), jnp.array([1.0, ratio]))
    gradient = jax.grad(operating_point)
    eps = config.eps

    @jax.jit
    def reach(y, key):
        def ascend(_, delta):
            delta = delta + config.attack_step * jnp.sign(gradient(y + delta))
            return jnp.clip(y + jnp.clip(delta, -eps, eps), 0.0, 1.0) - y

        starts = draws.uniform(key, (restarts,) + y.shape, -eps, eps)
        found = jax.vmap(lambda d: operating_point(y + jax.lax.fori_loop(0, iterations, ascend,
                                                                        jnp.clip(y + d, 0.0, 1.0) - y)))(starts)
        box = crown_bounds(estimator, Box.tree_unflatten(None, (y - eps, y + eps)))
        r = operating_point(y)
        return r, jnp.max(found) - r, box.upper[0] + ratio * box.upper[1] - r

    rows = []
    for p_y in cross_tracks:
        for k in range(samples):
            x = jnp.array([200.0 + 7.0 * k, p_y, 0.0])
            key = jax.random.PRNGKey(config.seed + k)
            r, found, bound = (float(v) for v in reach(observe(x, key), jax.random.fold_in(key, 1)))
            rows.append({"cross_track_m": p_y, "operating_point_m": r, "pgd_shift_m": found,
                         "crown_shift_bound_m": bound})
    edge = [row for row in rows if row["cross_track_m"] == min(cross_tracks)]
    return {
        "rows": rows,
        "edge_pgd_can_hold": any(r["operating_point_m"] + r["pgd_shift_m"] >= 0 for r in edge),
        "edge_any_attack_can_hold": any(r["operating_point_m"] + r["crown_shift_bound_m"] >= 0 for r in edge),
    }
