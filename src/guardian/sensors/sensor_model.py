"""A sensor given as a network: y = clip(h(z, s)), with its noise box and the state it reads.

`network` maps [z (noise_dim), s (state_dim)] to the observation; z is the sensor noise d^y of
the paper's y = h(x, d^y), confined to the box [noise_lower, noise_upper]; s are the state
coordinates the sensor reads, in the network's own units (the runway generator: p_y in m, θ in
degrees). The observation is clipped to [observation_lower, observation_upper] where given (a
camera's pixel range). `state_lower`/`state_upper` is the state domain that a cell table tiles.

`clips_state` says whether the network clamps s to that domain itself (an NNet input `Clip` with
exactly these limits, as the published generator has): then a state beyond the domain observes
exactly as the nearest state on its boundary does, so the cells on the boundary stand for
everything beyond it, and the model holds for every state. Without it, a state bounder built on
the model holds only for states inside the domain (a premise it reports).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from guardian.nn.network import Clip, Network


def _floats(values) -> tuple[float, ...]:
    return tuple(float(v) for v in np.atleast_1d(values))


@dataclass(frozen=True, eq=False)
class SensorModel:
    """y = clip(network([z, s]), observation_lower, observation_upper), z in the noise box, s in the state domain."""

    network: Network
    noise_lower: tuple[float, ...]
    noise_upper: tuple[float, ...]
    state_lower: tuple[float, ...]
    state_upper: tuple[float, ...]
    observation_lower: float | None = None
    observation_upper: float | None = None

    def __post_init__(self):
        for name in ("noise_lower", "noise_upper", "state_lower", "state_upper"):
            object.__setattr__(self, name, _floats(getattr(self, name)))
        if len(self.noise_lower) != len(self.noise_upper) or len(self.state_lower) != len(self.state_upper):
            raise ValueError("SensorModel: lower and upper bounds of the noise and of the state must have equal lengths")
        if self.network.input_shape != (self.noise_dim + self.state_dim,):
            raise ValueError(f"SensorModel: the network must take [z ({self.noise_dim}), s ({self.state_dim})] as one "
                             f"vector, got input shape {self.network.input_shape}")
        if not (np.less_equal(self.noise_lower, self.noise_upper).all() and
                np.less(self.state_lower, self.state_upper).all()):
            raise ValueError("SensorModel: need noise_lower <= noise_upper and state_lower < state_upper")

    @property
    def noise_dim(self) -> int:
        """Returns the number of noise inputs z."""
        return len(self.noise_lower)

    @property
    def state_dim(self) -> int:
        """Returns the number of state inputs s."""
        return len(self.state_lower)

    @property
    def observation_size(self) -> int:
        """Returns the number of observation entries."""
        return self.network.output_size

    @property
    def clips_state(self) -> bool:
        """Returns whether the network's leading Clip clamps s to exactly [state_lower, state_upper]."""
        first = self.network.layers[0] if self.network.layers else None
        if not isinstance(first, Clip) or [i for i, s in enumerate(self.network.inputs) if 0 in s] != [0]:
            return False
        lower = np.broadcast_to(np.asarray(first.lower), self.network.input_shape)[self.noise_dim:]
        upper = np.broadcast_to(np.asarray(first.upper), self.network.input_shape)[self.noise_dim:]
        return bool(np.allclose(lower, self.state_lower, rtol=0, atol=1e-6)
                    and np.allclose(upper, self.state_upper, rtol=0, atol=1e-6))

    def clip_observation(self, y: jax.Array) -> jax.Array:
        """Returns y clipped to the observation range (unchanged where none is given)."""
        low = -jnp.inf if self.observation_lower is None else self.observation_lower
        high = jnp.inf if self.observation_upper is None else self.observation_upper
        return jnp.clip(y, low, high)

    def observe(self, state: jax.Array, noise: jax.Array) -> jax.Array:
        """Returns the observation (observation_size,) of state s (state_dim,) under noise z (noise_dim,)."""
        inputs = jnp.concatenate([jnp.asarray(noise, jnp.float32), jnp.asarray(state, jnp.float32)])
        return self.clip_observation(self.network(inputs).reshape(-1))

    def sample_noise(self, key: jax.Array) -> jax.Array:
        """Returns z uniform in the noise box, shape (noise_dim,)."""
        return jax.random.uniform(key, (self.noise_dim,), minval=jnp.asarray(self.noise_lower),
                                  maxval=jnp.asarray(self.noise_upper))
