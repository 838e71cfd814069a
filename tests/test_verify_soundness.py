"""Soundness under attack: random and PGD-maximized points of the box never leave the bounds."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from guardian import draws
from guardian.nn import (Clip, Conv2d, Dense, Elu, Flatten, LeakyReLU, Network, Normalization, ReLU, Reshape, Sigmoid,
                         Softplus, Tanh, forward_flat)
from guardian.sets import Box
from guardian.verify import crown_bounds, ibp_bounds
from guardian.verify.relaxations import RELAXATIONS

ACTIVATIONS = {"relu": ReLU, "leaky_relu": lambda: LeakyReLU(0.1), "sigmoid": Sigmoid, "tanh": Tanh}
PGD_STEPS = 30
TOL = 1e-4  # float32 rounding on outputs of order 1-10


def _mlp(key, sizes, activation):
    layers, keys = [], jax.random.split(key, len(sizes))
    for k, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        weight_key, bias_key = jax.random.split(keys[k])
        layers.append(Dense(draws.normal(weight_key, (fan_out, fan_in)) * 1.5 / np.sqrt(fan_in),
                            0.5 * draws.normal(bias_key, (fan_out,))))
        if k < len(sizes) - 2:
            layers.append(ACTIVATIONS[activation]())
    return Network(tuple(layers), (sizes[0],))


def _cnn(key, activation):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    layers = (
        Conv2d(draws.normal(k1, (3, 1, 3, 3)) * 0.5, 0.1 * draws.normal(k2, (3,)), (1, 1), ((1, 1), (1, 1))),
        ACTIVATIONS[activation](),
        Conv2d(draws.normal(k3, (2, 3, 3, 3)) * 0.3, jnp.zeros(2), (2, 2), ((1, 0), (0, 1))),
        ACTIVATIONS[activation](),
        Flatten(),
    )
    size = 2 * 3 * 4
    return Network(layers + (Dense(draws.normal(k4, (2, size)) / np.sqrt(size), jnp.zeros(2)),), (1, 6, 8))


def _pgd_extremes(net, box, key):
    """Returns points of the box pushed by projected gradient ascent/descent on each output, (2 m, n)."""
    m = net.output_size
    start = box.sample(key, 2 * m)
    signs = jnp.concatenate([jnp.ones(m), -jnp.ones(m)])
    targets = jnp.concatenate([jnp.arange(m), jnp.arange(m)])
    step = 0.1 * box.width

    def objective(x, sign, target):
        return sign * forward_flat(net, x)[target]

    def ascend(x, sign, target):
        def body(_, x):
            return jnp.clip(x + step * jnp.sign(jax.grad(objective)(x, sign, target)), box.lower, box.upper)
        return jax.lax.fori_loop(0, PGD_STEPS, body, x)

    return jax.vmap(ascend)(start, signs, targets)


@jax.jit
def _bounds_and_outputs(net, lower, upper, key):
    """Returns (CROWN box, IBP box, outputs at random, PGD and (for n <= 6) vertex points of the box)."""
    box = Box.tree_unflatten(None, (lower, upper))
    key_sample, key_pgd = jax.random.split(key)
    points = [box.sample(key_sample, 256), _pgd_extremes(net, box, key_pgd)]
    if box.dim <= 6:
        points.append(box.vertices())
    return crown_bounds(net, box), ibp_bounds(net, box), forward_flat(net, jnp.concatenate(points))


def _check(net, center, radius, seed):
    crown, ibp, outputs = _bounds_and_outputs(net, center - radius, center + radius, jax.random.PRNGKey(seed))
    outputs = np.asarray(outputs)
    tol = TOL * (1.0 + np.abs(outputs).max())
    for bounds in (crown, ibp):
        assert np.isfinite(np.asarray(bounds.lower)).all() and np.isfinite(np.asarray(bounds.upper)).all()
        assert np.all(outputs >= np.asarray(bounds.lower) - tol), (outputs.min(0), bounds.lower)
        assert np.all(outputs <= np.asarray(bounds.upper) + tol), (outputs.max(0), bounds.upper)


# Structures are fixed per test case (one compilation each); hypothesis draws weights, box and radius.
MLP_STRUCTURES = [(3, [16], "relu"), (2, [8, 8], "leaky_relu"), (4, [8, 8, 8], "sigmoid"), (1, [16, 16], "tanh")]
DRAWS = dict(radius=st.floats(0.005, 2.0), seed=st.integers(0, 2**16))


@pytest.mark.parametrize("inputs, hidden, activation", MLP_STRUCTURES)
@settings(max_examples=6, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(**DRAWS)
def test_mlp_outputs_stay_in_bounds(inputs, hidden, activation, radius, seed):
    key = jax.random.PRNGKey(seed)
    net = _mlp(key, [inputs, *hidden, 3], activation)
    center = draws.normal(jax.random.fold_in(key, 1), (inputs,))
    radii = radius * draws.uniform(jax.random.fold_in(key, 2), (inputs,), minval=0.2, maxval=1.0)
    _check(net, center, radii, seed)


@pytest.mark.parametrize("activation", ["leaky_relu", "sigmoid"])
@settings(max_examples=3, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(**DRAWS)
def test_cnn_outputs_stay_in_bounds(activation, radius, seed):
    key = jax.random.PRNGKey(seed)
    net = _cnn(key, activation)
    center = draws.uniform(jax.random.fold_in(key, 1), (net.input_size,))
    _check(net, center, 0.2 * radius, seed)


def _dense(key, fan_in, fan_out):
    weight_key, bias_key = jax.random.split(key)
    return Dense(draws.normal(weight_key, (fan_out, fan_in)) * 1.5 / np.sqrt(fan_in),
                 0.5 * draws.normal(bias_key, (fan_out,)))


# Layer orders that take other paths through CROWN: offsets of non-Dense layers before an
# activation, activations back to back or last, clipping inside the network, reshapes.
LAYER_ORDERS = {
    "normalization_first": lambda k: (Normalization(jnp.array([2.0, 0.5, 1.0]), jnp.array([0.1, -0.2, 1.0])),
                                      _dense(k[0], 3, 16), ReLU(), _dense(k[1], 16, 16), Tanh(), _dense(k[2], 16, 2)),
    "normalization_before_activation": lambda k: (_dense(k[0], 3, 16), Normalization(jnp.linspace(0.5, 2.0, 16),
                                                  jnp.linspace(-1.0, 1.0, 16)), LeakyReLU(0.1), _dense(k[1], 16, 2)),
    "clip_inside": lambda k: (_dense(k[0], 3, 16), Clip(jnp.array(-0.3), jnp.array(0.4)), _dense(k[1], 16, 8), ReLU(),
                              _dense(k[2], 8, 2)),
    "activations_back_to_back_and_last": lambda k: (_dense(k[0], 3, 16), ReLU(), Tanh(), _dense(k[1], 16, 4),
                                                    Sigmoid()),
    "two_dense_then_reshape": lambda k: (_dense(k[0], 3, 8), _dense(k[1], 8, 16), ReLU(), Reshape((4, 4)), Flatten(),
                                         _dense(k[2], 16, 2)),
}


@pytest.mark.parametrize("order", LAYER_ORDERS)
def test_other_layer_orders_stay_in_bounds(order):
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    net = Network(LAYER_ORDERS[order](keys), (3,))
    for seed, radius in enumerate([0.01, 0.3, 1.5]):
        _check(net, draws.normal(jax.random.fold_in(keys[0], seed), (3,)), radius * jnp.ones(3), seed)


def test_network_without_activations_gets_the_exact_range():
    keys = jax.random.split(jax.random.PRNGKey(8), 2)
    net = Network((_dense(keys[0], 3, 8), _dense(keys[1], 8, 2)), (3,))
    weight = net.layers[1].weight @ net.layers[0].weight
    center, radius = jnp.array([0.2, -0.1, 0.5]), jnp.array([0.1, 0.3, 0.05])
    mid, dev = forward_flat(net, center), jnp.abs(weight) @ radius
    box = jax.jit(crown_bounds)(net, Box(center - radius, center + radius))
    np.testing.assert_allclose(box.lower, mid - dev, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(box.upper, mid + dev, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("layer", [ReLU(), LeakyReLU(0.2), Sigmoid(), Tanh(), Softplus(), Elu(0.7), Elu(1.0)], ids=repr)
def test_relaxations_enclose_the_activation(layer):
    key = jax.random.PRNGKey(0)
    ends = 6.0 * draws.normal(key, (2, 2000))
    ends = ends.at[:, :10].set(jnp.array([[-1e-7, 0.0, 2.0, -3.0, 1.0, -1.0, 0.0, -5.0, 4.0, -2e-6],
                                           [1e-7, 0.0, 2.0 + 1e-6, -3.0, 1.0 + 1e-3, 1.0, 5.0, -4.99, 8.0, 2e-6]]))
    lower, upper = jnp.minimum(ends[0], ends[1]), jnp.maximum(ends[0], ends[1])
    lower_slope, lower_intercept, upper_slope, upper_intercept = RELAXATIONS[type(layer)](layer, lower, upper)
    t = jnp.linspace(0.0, 1.0, 201)[:, None]
    x = lower + t * (upper - lower)
    y = layer(x)
    tol = 1e-6 * (1.0 + jnp.abs(x))  # float32 rounding
    assert np.all(lower_slope * x + lower_intercept <= y + tol)
    assert np.all(upper_slope * x + upper_intercept >= y - tol)


def test_crown_tighter_than_ibp_on_deep_relu_net():
    net = _mlp(jax.random.PRNGKey(3), [4, 32, 32, 32, 2], "relu")
    box = Box(-0.2 * jnp.ones(4), 0.2 * jnp.ones(4))
    crown, ibp = jax.jit(crown_bounds)(net, box), jax.jit(ibp_bounds)(net, box)
    assert np.all(crown.width <= ibp.width + 1e-6) and np.mean(crown.width) < np.mean(ibp.width)
