"""Estimator utilities: MLP init, regression training (with the certified penalty), error calibration."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from guardian import draws
from guardian.nn import ErrorCalibration, Normalization, calibrate_error, forward, init_mlp, train_regression
from guardian.sets import Box
from guardian.verify import ibp_bounds


def _data(num=512):
    x = draws.uniform(jax.random.PRNGKey(0), (num, 2), minval=-2, maxval=2) + jnp.array([10.0, 0.0])
    y = jnp.stack([jnp.sin(x[:, 0]) + 0.5 * x[:, 1], x[:, 0] * 0.1 + 3.0], axis=1)
    return x, y


def test_init_mlp_layers_and_normalization():
    net = init_mlp(jax.random.PRNGKey(0), [2, 8, 8, 2], "tanh", input_normalization=([10.0, 0.0], [2.0, 1.0]),
                   output_normalization=(3.0, 0.5))
    assert [type(layer).__name__ for layer in net.layers] == ["Normalization", "Dense", "Tanh", "Dense", "Tanh",
                                                               "Dense", "Normalization"]
    np.testing.assert_allclose(net.layers[0](jnp.array([12.0, 1.0])), [1.0, 1.0])
    np.testing.assert_allclose(net.layers[-1](jnp.array([0.0, 2.0])), [3.0, 4.0])
    with pytest.raises(ValueError, match="activation"):
        init_mlp(jax.random.PRNGKey(0), [2, 2], "gelu")


def test_train_regression_fits_and_keeps_normalization_frozen():
    x, y = _data()
    net = init_mlp(jax.random.PRNGKey(1), [2, 32, 32, 2], input_normalization=(x.mean(0), x.std(0)),
                   output_normalization=(y.mean(0), y.std(0)))
    trained, history = train_regression(net, x, y, steps=400, batch_size=64, learning_rate=3e-3, seed=0,
                                        weight_decay=1e-4)
    assert history["loss"].shape == (400,)
    assert history["loss"][-50:].mean() < 0.2 * history["loss"][:10].mean()
    assert np.mean((forward(trained, x) - y) ** 2) < 0.05
    for before, after in zip(net.layers, trained.layers):
        if isinstance(before, Normalization):
            np.testing.assert_array_equal(before.scale, after.scale)
            np.testing.assert_array_equal(before.shift, after.shift)


def test_verified_penalty_shrinks_certified_width():
    x, y = _data(256)
    net = init_mlp(jax.random.PRNGKey(2), [2, 16, 2], input_normalization=(x.mean(0), x.std(0)))
    eps = jnp.array([0.1, 0.05])
    plain, _ = train_regression(net, x, y, steps=200, batch_size=32, learning_rate=3e-3, seed=0)
    certified, history = train_regression(net, x, y, steps=200, batch_size=32, learning_rate=3e-3, seed=0,
                                          verified_penalty={"eps": eps, "weight": 1.0})
    assert history["penalty"][-1] > 0

    def width(trained):
        boxes = Box.tree_unflatten(None, (x - eps, x + eps))
        return float(jnp.mean(jax.vmap(lambda box: ibp_bounds(trained, box).width)(boxes)))

    assert width(certified) < width(plain)
    with pytest.raises(ValueError, match="verified_penalty"):
        train_regression(net, x, y, steps=1, batch_size=4, learning_rate=1e-3, seed=0, verified_penalty={"eps": 0.1})


def test_calibrate_error_quantile_margin_and_metadata():
    rng = np.random.default_rng(0)
    true = rng.normal(size=(1000, 2))
    errors = rng.normal(size=(1000, 2)) * np.array([0.1, 2.0])
    calibration = calibrate_error(true, true + errors)
    np.testing.assert_allclose(calibration.error, np.abs(errors).max(0), rtol=1e-12)
    assert calibration.num_samples == 1000 and calibration.quantile == 1.0
    q99 = calibrate_error(true, true + errors, quantile=0.99, margin=[0.5, 1.0])
    assert np.all(q99.error - np.array([0.5, 1.0]) <= calibration.error)
    assert np.mean(np.abs(errors) <= q99.error - np.array([0.5, 1.0]), axis=0).min() >= 0.99
    restored = ErrorCalibration.from_dict(json.loads(json.dumps(q99.as_dict())))
    np.testing.assert_allclose(restored.error, q99.error)
    assert restored.margin == (0.5, 1.0) and restored.quantile == 0.99
    scalar = calibrate_error(np.zeros(5), np.arange(5.0))
    assert scalar.error.shape == (1,) and scalar.error[0] == 4.0


@pytest.mark.parametrize("true, estimate, match", [
    (np.zeros((3, 2)), np.zeros((3, 3)), "same shape"),
    (np.zeros((0, 2)), np.zeros((0, 2)), "N >= 1"),
    (np.zeros((3, 2)), np.full((3, 2), np.nan), "NaN"),
])
def test_calibrate_error_validates(true, estimate, match):
    with pytest.raises(ValueError, match=match):
        calibrate_error(true, estimate)
    with pytest.raises(ValueError, match="quantile"):
        calibrate_error(np.zeros((3, 2)), np.zeros((3, 2)), quantile=0.0)
    with pytest.raises(ValueError, match="margin"):
        calibrate_error(np.zeros((3, 2)), np.zeros((3, 2)), margin=-1.0)
