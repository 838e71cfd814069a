"""The network type: layers as pytrees, forward pass on one input or a batch, jit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from guardian import draws
from guardian.nn import (
    Clip, Conv2d, Dense, Flatten, LeakyReLU, Network, Normalization, ReLU, Reshape, Sigmoid, Tanh, forward, forward_flat,
)


def _conv_reference(x, weight, bias, stride, padding):
    """Returns the cross-correlation by explicit loops (numpy), x (C, H, W)."""
    x = np.pad(x, ((0, 0), padding[0], padding[1]))
    out_c, _, kh, kw = weight.shape
    out_h = (x.shape[1] - kh) // stride[0] + 1
    out_w = (x.shape[2] - kw) // stride[1] + 1
    y = np.zeros((out_c, out_h, out_w))
    for o in range(out_c):
        for i in range(out_h):
            for j in range(out_w):
                patch = x[:, i * stride[0] : i * stride[0] + kh, j * stride[1] : j * stride[1] + kw]
                y[o, i, j] = np.sum(patch * weight[o]) + bias[o]
    return y


def _small_cnn():
    key = jax.random.PRNGKey(0)
    k1, k2, k3 = jax.random.split(key, 3)
    return Network((
        Normalization(2.0, -1.0),
        Conv2d(draws.normal(k1, (3, 2, 3, 2)), jnp.arange(3.0), (2, 1), ((1, 0), (2, 1))),
        LeakyReLU(0.1),
        Flatten(),
        Dense(draws.normal(k2, (4, 3 * 2 * 7)), draws.normal(k3, (4,))),
        Tanh(),
        Reshape((2, 2)),
    ), (2, 5, 5))


def test_conv2d_matches_loop_reference():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 6, 7)).astype(np.float32)
    weight, bias = rng.normal(size=(3, 2, 3, 2)).astype(np.float32), rng.normal(size=3).astype(np.float32)
    layer = Conv2d(weight, bias, (2, 3), ((1, 2), (0, 1)))
    np.testing.assert_allclose(layer(jnp.asarray(x)), _conv_reference(x, weight, bias, (2, 3), ((1, 2), (0, 1))),
                               rtol=1e-5, atol=1e-5)


def test_activations_and_elementwise_layers():
    x = jnp.linspace(-3, 3, 13)
    np.testing.assert_allclose(ReLU()(x), np.maximum(x, 0))
    np.testing.assert_allclose(LeakyReLU(0.2)(x), np.where(x >= 0, x, 0.2 * x), rtol=1e-6)
    np.testing.assert_allclose(Sigmoid()(x), 1 / (1 + np.exp(-x)), rtol=1e-6)
    np.testing.assert_allclose(Tanh()(x), np.tanh(x), rtol=1e-6)
    np.testing.assert_allclose(Clip(-1.0, 2.0)(x), np.clip(x, -1, 2))
    np.testing.assert_allclose(Normalization(0.5, 1.0)(x), 0.5 * x + 1.0)
    with pytest.raises(ValueError, match="negative_slope"):
        LeakyReLU(2.0)


def test_forward_single_and_batch_and_jit():
    net = _small_cnn()
    assert net.input_shape == (2, 5, 5) and net.output_shape == (2, 2) and net.output_size == 4
    xs = draws.normal(jax.random.PRNGKey(1), (7, 2, 5, 5))
    batch = forward(net, xs)
    assert batch.shape == (7, 2, 2)
    np.testing.assert_allclose(forward(net, xs[3]), batch[3], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(jax.jit(forward)(net, xs), batch, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(net(xs), batch)
    np.testing.assert_allclose(forward_flat(net, xs.reshape(7, -1)), batch.reshape(7, 4), rtol=1e-6)
    with pytest.raises(ValueError, match="input shape"):
        forward(net, jnp.zeros((5, 5)))


def test_network_is_a_pytree():
    net = _small_cnn()
    leaves, treedef = jax.tree.flatten(net)
    assert len(leaves) == 2 + 2 + 2  # normalization, conv, dense
    rebuilt = jax.tree.unflatten(treedef, leaves)
    x = jnp.ones((2, 5, 5))
    np.testing.assert_allclose(forward(rebuilt, x), forward(net, x))
    doubled = jax.tree.map(lambda a: 2 * a, net)
    assert np.allclose(doubled.layers[4].weight, 2 * net.layers[4].weight)
    grads = jax.grad(lambda n: jnp.sum(forward(n, x)))(net)
    assert jax.tree.structure(grads) == treedef


def test_shape_mismatch_is_rejected():
    with pytest.raises(ValueError, match="do not chain"):
        Network((Dense(jnp.ones((3, 4)), jnp.zeros(3)), Dense(jnp.ones((2, 5)), jnp.zeros(2))), (4,))
    with pytest.raises(ValueError, match="Dense"):
        Dense(jnp.ones((3, 4)), jnp.zeros(4))
