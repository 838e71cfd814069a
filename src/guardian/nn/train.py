"""Estimator training: MLP initialization and mini-batched regression with optax (Adam)."""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from guardian import draws
from guardian.nn.network import Clip, Dense, LeakyReLU, Network, Normalization, ReLU, Sigmoid, Tanh, forward_flat
from guardian.sets import Box
from guardian.verify.crown import crown_bounds
from guardian.verify.ibp import ibp_bounds

ACTIVATIONS = {"relu": ReLU, "leaky_relu": LeakyReLU, "sigmoid": Sigmoid, "tanh": Tanh}
_PENALTY_BOUNDS = {"ibp": ibp_bounds, "crown": crown_bounds}


def _normalization(mean_std, size, invert):
    mean, std = (np.broadcast_to(np.asarray(v, dtype=float), (size,)) for v in mean_std)
    if (std <= 0).any():
        raise ValueError("init_mlp: normalization std must be > 0")
    return Normalization(std, mean) if invert else Normalization(1.0 / std, -mean / std)


def init_mlp(key: jax.Array, sizes: Sequence[int], activation: str = "relu",
             input_normalization=None, output_normalization=None) -> Network:
    """Returns an MLP sizes[0] -> ... -> sizes[-1] (linear output), He/LeCun-normal weights, zero biases.

    `input_normalization=(mean, std)` prepends x -> (x - mean) / std; `output_normalization=(mean, std)`
    appends y -> y * std + mean (so the network is trained on standardized targets implicitly).
    Both are frozen during `train_regression`.
    """
    if activation not in ACTIVATIONS:
        raise ValueError(f"init_mlp: activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
    if len(sizes) < 2 or min(sizes) < 1:
        raise ValueError(f"init_mlp: sizes must list >= 2 positive layer sizes, got {list(sizes)}")
    gain = 2.0 if activation in ("relu", "leaky_relu") else 1.0
    layers = [_normalization(input_normalization, sizes[0], invert=False)] if input_normalization is not None else []
    keys = jax.random.split(key, len(sizes) - 1)
    for k, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        weight = draws.normal(keys[k], (fan_out, fan_in)) * np.sqrt(gain / fan_in)
        layers.append(Dense(weight, jnp.zeros(fan_out)))
        if k < len(sizes) - 2:
            layers.append(ACTIVATIONS[activation]())
    if output_normalization is not None:
        layers.append(_normalization(output_normalization, sizes[-1], invert=True))
    return Network(tuple(layers), (sizes[0],))


def _trainable_labels(net: Network) -> Network:
    """Returns a pytree like `net` labelling each leaf "train", or "frozen" for normalization and clip layers."""
    labels = [jax.tree.map(lambda _: "frozen" if isinstance(layer, (Normalization, Clip)) else "train", layer)
              for layer in net.layers]
    return Network.tree_unflatten(net.tree_flatten()[1], labels)


def train_regression(net: Network, inputs, targets, *, steps: int, batch_size: int, learning_rate: float,
                     seed: int, weight_decay: float = 0.0, verified_penalty: dict | None = None):
    """Returns (trained network, history) after `steps` Adam(W) steps on the mean squared error.

    inputs (N, n_in) flattened, targets (N, m). Mini-batches of `batch_size` are drawn with
    replacement; the whole loop is one `lax.scan`. `verified_penalty={"eps": float or (n_in,),
    "weight": float, "method": "ibp" (default) or "crown"}` adds weight x the mean output width of
    the certified bounds over Box(x - eps, x + eps) for the batch inputs x (certified training).
    history: {"loss", "mse", "penalty"}, each a numpy array of shape (steps,).
    """
    inputs = jnp.asarray(inputs, jnp.float32).reshape(-1, net.input_size)
    targets = jnp.asarray(targets, jnp.float32).reshape(inputs.shape[0], -1)
    if targets.shape[1] != net.output_size:
        raise ValueError(f"train_regression: targets must have {net.output_size} columns, got {targets.shape[1]}")
    if not (np.isfinite(np.asarray(inputs)).all() and np.isfinite(np.asarray(targets)).all()):
        raise ValueError("train_regression: inputs and targets must be finite")
    penalty = dict(verified_penalty or {})
    if verified_penalty is not None and ({"eps", "weight"} - set(penalty) or penalty.get("method", "ibp") not in _PENALTY_BOUNDS):
        raise ValueError(f"train_regression: verified_penalty needs 'eps' and 'weight' (and optional 'method' "
                         f"in {sorted(_PENALTY_BOUNDS)}), got {verified_penalty}")
    bounds_fn = _PENALTY_BOUNDS[penalty.get("method", "ibp")]
    eps = jnp.broadcast_to(jnp.asarray(penalty.get("eps", 0.0), jnp.float32), (net.input_size,))
    penalty_weight = float(penalty.get("weight", 0.0))

    def loss_fn(params, x, y):
        mse = jnp.mean((forward_flat(params, x) - y) ** 2)
        if not verified_penalty:
            return mse, (mse, jnp.zeros(()))
        boxes = Box.tree_unflatten(None, (x - eps, x + eps))
        width = jnp.mean(jax.vmap(lambda box: bounds_fn(params, box).width)(boxes))
        return mse + penalty_weight * width, (mse, width)

    adam = optax.adamw(learning_rate, weight_decay=weight_decay) if weight_decay else optax.adam(learning_rate)
    labels = _trainable_labels(net)  # passed as a function: optax would call a callable Network on the params
    optimizer = optax.multi_transform({"train": adam, "frozen": optax.set_to_zero()}, lambda params: labels)

    def step(carry, key):
        params, opt_state = carry
        index = jax.random.randint(key, (batch_size,), 0, inputs.shape[0])
        (loss, (mse, width)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, inputs[index], targets[index])
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), (loss, mse, width)

    run = jax.jit(lambda params, keys: jax.lax.scan(step, (params, optimizer.init(params)), keys))
    (net, _), (loss, mse, width) = run(net, jax.random.split(jax.random.PRNGKey(seed), steps))
    return net, {"loss": np.asarray(loss), "mse": np.asarray(mse), "penalty": np.asarray(width)}
