"""A procedural runway camera y = h(x, d^y) in JAX, TaxiNet's downsampling, and the GAN camera.

The renderer traces one ray per sub-pixel from a pinhole camera at height `camera_height` on the
aircraft's centreline, pitched down by `pitch_deg`, yawed with the heading θ, onto the ground plane:
a runway of half-width `runway_half_width` (asphalt, white edge lines, a dashed white centreline)
in grass, a horizon and a sky, fading into haze with distance. The sensor noise d^y is a PRNG key
that draws the scene's lighting (overall gain, asphalt/grass/line/sky brightness), texture phase
and per-pixel noise. World frame: x down the runway, y to the left, z up; the aircraft state is
[p_x (m), p_y (m), θ (rad)] with θ > 0 turning toward +y.

TaxiNet's downsampling (Katz et al. 2022): the 128×256 image is cut into 16×16 blocks, each
replaced by the mean of its 16 brightest pixels, the 8×16 result shifted to mean 0.5, clipped to
[0, 1] and flattened row by row into 128 inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp

from guardian import draws

BLOCK = 16  # TaxiNet's downsampling block (pixels)
BRIGHTEST = 16  # pixels averaged per block


@dataclass(frozen=True)
class CameraConfig:
    """Camera geometry, scene and noise ranges (lengths m, angles degrees, brightness in [0, 1])."""

    width: int = 256
    height: int = 128
    supersample: int = 2  # sub-pixels per pixel side (anti-aliasing)
    horizontal_fov_deg: float = 90.0
    camera_height: float = 3.0
    pitch_deg: float = 8.0
    runway_half_width: float = 10.0
    edge_line_width: float = 0.6
    edge_line_inset: float = 0.3  # distance from the runway edge to the line's outer side
    centre_line_width: float = 0.5
    dash_length: float = 10.0
    dash_period: float = 20.0
    haze_distance: float = 400.0
    asphalt: float = 0.30
    grass: float = 0.45
    line: float = 0.90
    sky: float = 0.80
    gain_range: float = 0.25  # lighting gain in [1 - r, 1 + r]
    brightness_jitter: float = 0.08  # per-material brightness offset in ±jitter
    texture_contrast: float = 0.12
    pixel_noise: float = 0.04  # upper bound of the per-pixel Gaussian σ

    @property
    def focal_length(self) -> float:
        """Returns the focal length in pixels."""
        return 0.5 * self.width / math.tan(math.radians(0.5 * self.horizontal_fov_deg))

    @property
    def observation_dim(self) -> int:
        """Returns the number of downsampled inputs (8·16 = 128)."""
        return (self.width // BLOCK) * (self.height // BLOCK)


def _hash(ix: jax.Array, iy: jax.Array, seed: jax.Array) -> jax.Array:
    """Returns pseudo-random values in [0, 1) for integer lattice points (same shape)."""
    n = (ix * 374761393 + iy * 668265263 + seed * 1274126177).astype(jnp.uint32)
    n = (n ^ (n >> 13)) * jnp.uint32(1274126177)
    n = n ^ (n >> 16)
    return n.astype(jnp.float32) / jnp.float32(2**32)


def _value_noise(x: jax.Array, y: jax.Array, scale: float, seed: jax.Array) -> jax.Array:
    """Returns smooth value noise in [-0.5, 0.5) at ground points (x, y) with cells of `scale` m."""
    u, v = x / scale, y / scale
    iu, iv = jnp.floor(u), jnp.floor(v)
    fu, fv = u - iu, v - iv
    fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
    iu, iv = iu.astype(jnp.int32), iv.astype(jnp.int32)
    a, b = _hash(iu, iv, seed), _hash(iu + 1, iv, seed)
    c, d = _hash(iu, iv + 1, seed), _hash(iu + 1, iv + 1, seed)
    return (a + (b - a) * fu) * (1 - fv) + (c + (d - c) * fu) * fv - 0.5


def _scene(key: jax.Array | None, config: CameraConfig) -> dict:
    """Returns the randomized scene parameters (the sensor noise d^y); nominal ones for key None."""
    if key is None:
        return {"gain": 1.0, "asphalt": config.asphalt, "grass": config.grass, "line": config.line,
                "sky": config.sky, "seed": jnp.int32(0), "noise": 0.0, "noise_key": jax.random.PRNGKey(0)}
    keys = jax.random.split(key, 8)
    jitter = lambda k: jax.random.uniform(k, (), minval=-1.0, maxval=1.0) * config.brightness_jitter
    return {
        "gain": 1.0 + jax.random.uniform(keys[0], (), minval=-1.0, maxval=1.0) * config.gain_range,
        "asphalt": config.asphalt + jitter(keys[1]),
        "grass": config.grass + jitter(keys[2]),
        "line": config.line + jitter(keys[3]),
        "sky": config.sky + jitter(keys[4]),
        "seed": jax.random.randint(keys[5], (), 0, 2**20),
        "noise": jax.random.uniform(keys[6], ()) * config.pixel_noise,
        "noise_key": keys[7],
    }


def _rays(state: jax.Array, config: CameraConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Returns world ray directions (dx, dy, dz) for every sub-pixel, each (H·s, W·s)."""
    s = config.supersample
    rows = (jnp.arange(config.height * s) + 0.5) / s
    cols = (jnp.arange(config.width * s) + 0.5) / s
    a = (cols[None, :] - 0.5 * config.width) / config.focal_length  # to the right
    b = (0.5 * config.height - rows[:, None]) / config.focal_length  # up
    heading, pitch = state[2], math.radians(config.pitch_deg)
    ch, sh, cp, sp = jnp.cos(heading), jnp.sin(heading), math.cos(pitch), math.sin(pitch)
    forward = (cp * ch, cp * sh, -sp)
    right = (sh, -ch, 0.0)
    up = (sp * ch, sp * sh, cp)
    return tuple(forward[i] + a * right[i] + b * up[i] for i in range(3))


@partial(jax.jit, static_argnums=2)
def render(state: jax.Array, key: jax.Array | None, config: CameraConfig = CameraConfig()) -> jax.Array:
    """Returns the anti-aliased grayscale image, shape (height, width), values in [0, 1].

    `state` = [p_x (m), p_y (m), θ (rad)]; `key` draws lighting, texture and pixel noise
    (None: the nominal scene without noise). Jitted (one program per config) and vmap-able.
    """
    scene = _scene(key, config)
    dx, dy, dz = _rays(state, config)
    below = dz < -1e-6
    distance = jnp.where(below, config.camera_height / jnp.where(below, -dz, 1.0), jnp.inf)
    gx = state[0] + jnp.where(below, distance * dx, 0.0)
    gy = state[1] + jnp.where(below, distance * dy, 0.0)
    lateral = jnp.abs(gy)
    half = config.runway_half_width
    line_outer = half - config.edge_line_inset
    on_runway = lateral <= half
    edge_line = (lateral <= line_outer) & (lateral >= line_outer - config.edge_line_width)
    dash = jnp.mod(gx, config.dash_period) < config.dash_length
    centre_line = (lateral <= 0.5 * config.centre_line_width) & dash
    texture = (_value_noise(gx, gy, 1.5, scene["seed"]) + 0.5 * _value_noise(gx, gy, 0.4, scene["seed"] + 7))
    asphalt = scene["asphalt"] * (1.0 + config.texture_contrast * texture)
    grass = scene["grass"] * (1.0 + 2.0 * config.texture_contrast * texture)
    ground = jnp.where(on_runway, asphalt, grass)
    ground = jnp.where(edge_line | centre_line, scene["line"], ground)
    haze_weight = jnp.exp(-distance / config.haze_distance)
    elevation = jnp.clip(dz / jnp.sqrt(dx**2 + dy**2 + dz**2), 0.0, 1.0)
    sky = scene["sky"] * (0.9 + 0.4 * elevation) - 0.3 * elevation
    horizon_haze = 0.85 * scene["sky"]
    image = jnp.where(below, haze_weight * ground + (1 - haze_weight) * horizon_haze, sky)
    s = config.supersample
    image = image.reshape(config.height, s, config.width, s).mean(axis=(1, 3))
    image = scene["gain"] * image
    image = image + scene["noise"] * draws.normal(scene["noise_key"], image.shape)
    return jnp.clip(image, 0.0, 1.0)


def downsample(image: jax.Array) -> jax.Array:
    """Returns TaxiNet's 8×16 input from a (128, 256) image: top-16 block means, mean shifted
    to 0.5, clipped to [0, 1], flattened row by row, shape (128,)."""
    rows, cols = image.shape[0] // BLOCK, image.shape[1] // BLOCK
    blocks = image.reshape(rows, BLOCK, cols, BLOCK).transpose(0, 2, 1, 3).reshape(rows, cols, BLOCK * BLOCK)
    small = jax.lax.top_k(blocks, BRIGHTEST)[0].mean(axis=-1)
    return jnp.clip(small - small.mean() + 0.5, 0.0, 1.0).reshape(-1)


@partial(jax.jit, static_argnums=2)
def observe(state: jax.Array, key: jax.Array | None, config: CameraConfig = CameraConfig()) -> jax.Array:
    """Returns the camera's observation y = h(x, d^y): the downsampled image, shape (128,)."""
    return downsample(render(state, key, config))


@partial(jax.jit, static_argnums=(2, 3))
def observe_batch(states: jax.Array, keys: jax.Array, config: CameraConfig = CameraConfig(),
                  chunk: int = 64) -> jax.Array:
    """Returns observations for states (N, 3) and keys (N, 2), shape (N, 128), in chunks."""
    n = states.shape[0]
    pad = (-n) % chunk
    states = jnp.concatenate([states, jnp.repeat(states[-1:], pad, 0)]).reshape(-1, chunk, 3)
    keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, 0)]).reshape(-1, chunk, keys.shape[-1])
    per_chunk = jax.vmap(lambda x, k: downsample(render(x, k, config)))
    ys = jax.lax.map(lambda args: per_chunk(*args), (states, keys))
    return ys.reshape(-1, ys.shape[-1])[:n]


@dataclass(frozen=True, eq=False)
class GanCamera:
    """The published generator as a camera: y = G(z1, z2, p_y (m), θ (deg)), z ~ U[-z_max, z_max]².

    The latent z is the sensor noise d^y. `generator` is a `guardian.nn` network mapping (4,)
    to the 128 pixels; the state is [p_x, p_y, θ (rad)].
    """

    generator: object
    latent_bound: float = 0.8

    def observe(self, state: jax.Array, key: jax.Array) -> jax.Array:
        """Returns the generated 8×16 image for the state, shape (128,), values clipped to [0, 1]."""
        z = jax.random.uniform(key, (2,), minval=-self.latent_bound, maxval=self.latent_bound)
        inputs = jnp.concatenate([z, jnp.stack([state[1], jnp.rad2deg(state[2])])])
        return jnp.clip(self.generator(inputs), 0.0, 1.0)
