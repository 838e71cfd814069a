"""CrownBounder: verified state bounds for an observation under an eps-bounded attack."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import guardian.nn as gnn
from guardian import draws
from guardian.sets import Box
from guardian.verify import CrownBounder, crown_bounds, ibp_bounds
from guardian.verify.rounding import rounding_error

MODELS = Path(__file__).resolve().parents[1] / ".." / "shared" / "models"


def _net():
    return gnn.init_mlp(jax.random.PRNGKey(0), [4, 16, 16, 2], "tanh")


def test_bounds_are_crown_box_inflated_by_error():
    net, error = _net(), jnp.array([0.5, 0.1])
    y = jnp.array([0.1, -0.2, 0.3, 0.0])
    bounder = CrownBounder(net, error)
    crown = jax.jit(crown_bounds)(net, Box(y - 0.05, y + 0.05))  # one program, not op by op
    pad = jax.jit(rounding_error)(net, Box(y - 0.05, y + 0.05))  # output_bounds' float32 padding
    box = bounder.bounds(y, 0.05)
    np.testing.assert_allclose(box.lower, crown.lower - pad - error, rtol=1e-6)
    np.testing.assert_allclose(box.upper, crown.upper + pad + error, rtol=1e-6)
    np.testing.assert_allclose(bounder.estimate(y), gnn.forward(net, y), rtol=1e-6)
    assert bounder.state_dim == 2 and bool(box.contains(bounder.estimate(y)))
    ibp_box = CrownBounder(net, error, method="ibp").bounds(y, 0.05)
    ibp = jax.jit(ibp_bounds)(net, Box(y - 0.05, y + 0.05))
    np.testing.assert_allclose(ibp_box.lower, ibp.lower - pad - error, rtol=1e-6)


def test_jit_vmap_and_per_input_eps():
    bounder = CrownBounder(_net(), jnp.zeros(2))
    y = jnp.array([0.1, -0.2, 0.3, 0.0])
    eps = jnp.array([0.0, 0.1, 0.02, 0.05])
    jitted = jax.jit(bounder.bounds)(y, eps)
    eager = bounder.bounds(y, eps)
    np.testing.assert_allclose(jitted.lower, eager.lower, rtol=1e-5, atol=1e-6)
    ys = draws.normal(jax.random.PRNGKey(1), (5, 4))
    batch = jax.jit(jax.vmap(bounder.bounds, in_axes=(0, None)))(ys, 0.05)
    assert batch.lower.shape == (5, 2)
    np.testing.assert_allclose(batch.upper[2], bounder.bounds(ys[2], 0.05).upper, rtol=1e-5, atol=1e-6)
    point = bounder.bounds(y, 0.0)
    pad = float(rounding_error(bounder.network, Box(y, y)).max())  # output_bounds' float32 padding
    np.testing.assert_allclose(point.lower, bounder.estimate(y), atol=1e-5 + pad)
    np.testing.assert_allclose(point.upper, bounder.estimate(y), atol=1e-5 + pad)


def test_validation_outside_jit_and_nan_inside_jit():
    bounder = CrownBounder(_net(), jnp.array([0.5, 0.1]))
    y = jnp.array([0.1, -0.2, 0.3, 0.0])
    with pytest.raises(ValueError, match="eps"):
        bounder.bounds(y, -0.1)
    with pytest.raises(ValueError, match="eps"):
        bounder.bounds(y, jnp.nan)
    with pytest.raises(ValueError, match="NaN"):
        bounder.bounds(y.at[1].set(jnp.nan), 0.1)
    with pytest.raises(ValueError, match="shape"):
        bounder.bounds(jnp.zeros(3), 0.1)
    with pytest.raises(ValueError, match="estimator_error"):
        CrownBounder(_net(), jnp.array([-1.0, 0.0]))
    with pytest.raises(ValueError, match="estimator_error"):
        CrownBounder(_net(), jnp.zeros(3))
    jitted = jax.jit(bounder.bounds)
    for bad_y, bad_eps in ((y.at[1].set(jnp.nan), 0.1), (y, -0.1), (y, jnp.nan)):
        box = jitted(bad_y, bad_eps)
        assert np.isnan(box.lower).all() and np.isnan(box.upper).all()
        assert not bool(box.is_valid())


@pytest.mark.skipif(not (MODELS / "TinyTaxiNet.nnet").exists(), reason="../shared/models not found")
def test_taxinet_bounder_with_input_clipping():
    net = gnn.load(MODELS / "TinyTaxiNet.nnet")
    bounder = CrownBounder(net, jnp.array([1.5, 12.0]))
    image = draws.uniform(jax.random.PRNGKey(0), (128,))
    image = image.at[:10].set(0.0)  # pixels at the clip limit: the eps-ball reaches outside [0, 1]
    box = jax.jit(bounder.bounds)(image, 0.021)
    noise = draws.uniform(jax.random.PRNGKey(1), (512, 128), minval=-0.021, maxval=0.021)
    outputs = gnn.forward(net, image + noise)
    assert np.all(outputs >= box.lower) and np.all(outputs <= box.upper)
