"""Every method on graphs: CROWN and IBP sound on every ONNX test model (samples and PGD), max pooling's relaxation
valid, α-CROWN within CROWN and sound, and bab and the MILP on residual, branching and max-pooling graphs sound,
within α-CROWN's box, and the MILP's range attained by the inputs it found."""

import jax
import jax.numpy as jnp
import numpy as np
import onnx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import guardian.nn as gnn
from guardian import draws
from guardian.nn import (AveragePool2d, Conv2d, Dense, Flatten, GlobalAveragePool, MaxPool2d, Network, Pad, ReLU,
                         forward_flat)
from guardian.sets import Box
from guardian.verify import CrownBounder, crown_bounds, ibp_bounds, milp_range, output_bounds
from guardian.verify.relaxations import max_pool_relaxation
from onnx_models import MODELS
from test_verify_soundness import _check, _pgd_extremes


def _load(tmp_path, name, seed):
    path = tmp_path / f"{name}.onnx"
    onnx.save(MODELS[name](seed)[0], path)
    return gnn.load(path)


@pytest.mark.parametrize("name", sorted(MODELS))
@settings(max_examples=3, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow,
                                                                                   HealthCheck.function_scoped_fixture])
@given(radius=st.floats(0.005, 1.0), seed=st.integers(0, 2**16))
def test_graph_outputs_stay_in_bounds(tmp_path, name, radius, seed):
    net = _load(tmp_path, name, seed)
    center = draws.normal(jax.random.PRNGKey(seed), (net.input_size,))
    _check(net, center, radius * jnp.ones(net.input_size), seed)


def test_a_skip_connection_sums_both_branches_exactly():
    """y = W2 relu(W1 x) + x with every ReLU active on the box: an affine map, whose range CROWN gets exactly."""
    key = jax.random.PRNGKey(5)
    w1, w2 = draws.normal(key, (4, 3)), draws.normal(jax.random.fold_in(key, 1), (3, 4))
    net = Network((Dense(w1, 10.0 * jnp.ones(4)), ReLU(), Dense(w2, jnp.zeros(3)), gnn.Add()), (3,),
                  ((0,), (1,), (2,), (3, 0)))
    center, radius = jnp.array([0.1, -0.2, 0.3]), jnp.array([0.05, 0.1, 0.02])
    linear = w2 @ w1 + jnp.eye(3)
    mid, dev = forward_flat(net, center), jnp.abs(linear) @ radius
    box = crown_bounds(net, Box(center - radius, center + radius))
    np.testing.assert_allclose(box.lower, mid - dev, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(box.upper, mid + dev, rtol=1e-5, atol=1e-5)
    ibp = ibp_bounds(net, Box(center - radius, center + radius))
    assert np.all(np.asarray(ibp.width) >= np.asarray(box.width) - 1e-6)


@jax.jit
def _relaxation_gaps(layer, lower, upper, key):
    """Returns (max pool - lower line, upper line - max pool) at random points and both corners of [lower, upper]."""
    choice, (lower_slope, lower_intercept, upper_slope, upper_intercept) = max_pool_relaxation(layer, lower, upper)
    x = lower + (upper - lower) * draws.uniform(key, (256,) + lower.shape)
    x = x.at[0].set(lower).at[1].set(upper)
    y = jax.vmap(layer)(x)
    assert y.shape[1:] == choice.shape[:-1]
    chosen = jnp.sum(jax.vmap(layer.patches)(x) * choice, axis=-1)
    return y - (lower_slope * chosen + lower_intercept), upper_slope * chosen + upper_intercept - y


@pytest.mark.parametrize("kernel, stride, pad", [((2, 2), (2, 2), 0), ((3, 3), (2, 2), 1), ((2, 3), (1, 1), 1)])
@settings(max_examples=10, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**16), width=st.floats(1e-4, 3.0))
def test_max_pool_relaxation_encloses_the_max(kernel, stride, pad, seed, width):
    keys = jax.random.split(jax.random.PRNGKey(seed), 3)
    lower = draws.normal(keys[0], (2, 5, 6))
    upper = lower + width * draws.uniform(keys[1], lower.shape)
    below, above = _relaxation_gaps(MaxPool2d(kernel, stride, ((pad, pad), (pad, pad))), lower, upper, keys[2])
    assert np.all(np.asarray(below) >= -1e-6) and np.all(np.asarray(above) >= -1e-6)


def _global_pool_chain(key):
    return Network((Conv2d(draws.normal(key, (3, 1, 3, 3)), jnp.zeros(3)), ReLU(), GlobalAveragePool(), Flatten(),
                    Dense(draws.normal(key, (2, 3)), jnp.zeros(2))), (1, 4, 4))


def _pad_pool_chain(key):
    return Network((Pad(((0, 0), (1, 1), (0, 1)), 0.2, (1, 4, 4)), Conv2d(draws.normal(key, (2, 1, 3, 3)), jnp.zeros(2)),
                    ReLU(), AveragePool2d((2, 2), (1, 1)), Flatten(), Dense(draws.normal(key, (2, 12)), jnp.zeros(2))),
                   (1, 4, 4))


def _tight_within_crown_and_sound(net, methods, given: dict | None = None) -> dict:
    """Asserts each method's box (and each box in `given`, by name) lies within CROWN's and holds the outputs at
    512 samples and PGD's points of a box of radius 0.05 (all boxes from `output_bounds`, which reuses its
    compiled programs); returns the boxes by method, CROWN's as "crown"."""
    box = _radius_box(net)
    boxes = {"crown": output_bounds(net, box, "crown")}  # padded for rounding, as the others are
    points = jnp.concatenate([box.sample(jax.random.PRNGKey(9), 512), _pgd_extremes(net, box, jax.random.PRNGKey(10))])
    outputs = np.asarray(forward_flat(net, points))
    crown = boxes["crown"]
    for method, tight in [(m, output_bounds(net, box, m)) for m in methods] + list((given or {}).items()):
        assert np.all(np.asarray(tight.lower) >= np.asarray(crown.lower) - 1e-4), method
        assert np.all(np.asarray(tight.upper) <= np.asarray(crown.upper) + 1e-4), method
        assert np.all(outputs >= np.asarray(tight.lower) - 1e-4) and np.all(outputs <= np.asarray(tight.upper) + 1e-4)
        boxes[method] = tight
    return boxes


def _radius_box(net) -> Box:
    """Returns the test box: radius 0.05 about a uniform random centre (seed 8)."""
    center = draws.uniform(jax.random.PRNGKey(8), (net.input_size,))
    return Box(center - 0.05, center + 0.05)


def test_alpha_crown_on_pooling_chains_and_graphs(tmp_path):
    _tight_within_crown_and_sound(_pad_pool_chain(jax.random.PRNGKey(6)), ("alpha-crown",))
    _tight_within_crown_and_sound(_load(tmp_path, "weight_first_matmul", 0), ("alpha-crown",))
    # a skip connection, max pooling, and branches joined by Concat and Sub (LeakyRelu)
    boxes = {name: _tight_within_crown_and_sound(_load(tmp_path, name, 0), ("alpha-crown",))
             for name in ("residual_cnn", "max_pool_cnn", "branches_and_joins")}
    ratios = {name: float(jnp.sum(b["alpha-crown"].width) / jnp.sum(b["crown"].width)) for name, b in boxes.items()}
    assert ratios["residual_cnn"] < 0.95  # 0.905 measured: the optimized slopes tighten CROWN's output pass


def _pooled_residual(key):
    """Returns conv -> ReLU -> max pool 2x2 -> [conv -> ReLU] + the pooled node -> flatten -> dense 2 on 1x4x6."""
    keys = jax.random.split(key, 3)
    conv = lambda k, c_in: Conv2d(draws.normal(k, (2, c_in, 3, 3)) / 3.0, 0.1 * jnp.ones(2), (1, 1), ((1, 1), (1, 1)))
    layers = (conv(keys[0], 1), ReLU(), MaxPool2d((2, 2), (2, 2)), conv(keys[1], 2), ReLU(), gnn.Add(), Flatten(),
              Dense(draws.normal(keys[2], (2, 12)), jnp.zeros(2)))
    return Network(layers, (1, 4, 6), ((0,), (1,), (2,), (3,), (4,), (5, 3), (6,), (7,)))


def _branches(key):
    """Returns two branches of x (3,), LeakyReLU(Dense) and ReLU(Dense), joined by Sub and Concat, then Dense 2."""
    keys = jax.random.split(key, 5)
    layers = (Dense(draws.normal(keys[0], (4, 3)), draws.normal(keys[1], (4,))), gnn.LeakyReLU(0.1),
              Dense(draws.normal(keys[2], (4, 3)), jnp.zeros(4)), ReLU(), gnn.Sub(), gnn.Concat(0, 3),
              Dense(draws.normal(keys[3], (2, 12)) * 0.5, draws.normal(keys[4], (2,))))
    return Network(layers, (3,), ((0,), (1,), (0,), (3,), (2, 4), (2, 5, 4), (6,)))


GRAPHS = {"residual_cnn": lambda path: _load(path, "residual_cnn", 0),
          "branches": lambda path: _branches(jax.random.PRNGKey(2)),
          "max_pool_residual": lambda path: _pooled_residual(jax.random.PRNGKey(3))}


@pytest.mark.parametrize("name", sorted(GRAPHS))
def test_bab_and_milp_bound_graphs_within_alpha_crown_and_the_milp_range_is_attained(tmp_path, name):
    """bab and the MILP on a skip connection, max pooling, and Concat/Sub joins: sound at samples and PGD points,
    inside α-CROWN's box, bab never tighter than the MILP's exact range, and each MILP bound attained (to 1e-4)
    by the network at the input HiGHS found for it."""
    net = GRAPHS[name](tmp_path)
    box = _radius_box(net)
    exact = milp_range(net, box)
    boxes = _tight_within_crown_and_sound(net, ("alpha-crown", "bab"), {"milp": exact.box})
    alpha, bab = boxes["alpha-crown"], boxes["bab"]
    for tight in (bab, exact.box):
        assert np.all(np.asarray(tight.lower) >= np.asarray(alpha.lower) - 1e-4)
        assert np.all(np.asarray(tight.upper) <= np.asarray(alpha.upper) + 1e-4)
    assert np.all(np.asarray(bab.lower) <= np.asarray(exact.box.lower) + 1e-4)
    assert np.all(np.asarray(bab.upper) >= np.asarray(exact.box.upper) - 1e-4)
    assert np.all(np.isfinite(exact.argmin)) and np.all(np.isfinite(exact.argmax))
    for inputs, bound in ((exact.argmin, exact.box.lower), (exact.argmax, exact.box.upper)):
        assert np.all(inputs >= np.asarray(box.lower) - 1e-6) and np.all(inputs <= np.asarray(box.upper) + 1e-6)
        attained = np.diagonal(np.asarray(forward_flat(net, jnp.asarray(inputs, jnp.float32))))
        np.testing.assert_allclose(attained, np.asarray(bound), atol=1e-4, rtol=0)


@pytest.mark.parametrize("name, smooth", [("max_pool_cnn", "Tanh"),
                                          pytest.param("branches_and_joins", "Elu", marks=pytest.mark.slow)])
def test_bab_bounds_graphs_with_smooth_activations_and_the_milp_refuses_them(tmp_path, name, smooth):
    """The max-pool and branching ONNX models (Tanh; Elu, Softplus, Sigmoid): bab keeps those relaxed and stays
    sound; the MILP has no exact encoding of them and says so."""
    net = _load(tmp_path, name, 0)
    _tight_within_crown_and_sound(net, ("bab",))
    with pytest.raises(ValueError, match=f"piecewise-linear.*{smooth}"):
        milp_range(net, Box(-jnp.ones(net.input_size), jnp.ones(net.input_size)))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pad_pool", "global_pool", "pad_average_pool_cnn", "weight_first_matmul"])
def test_bab_and_milp_on_pooling_and_matmul_chains(tmp_path, name):
    chains = {"pad_pool": lambda: _pad_pool_chain(jax.random.PRNGKey(6)),
              "global_pool": lambda: _global_pool_chain(jax.random.PRNGKey(7)),
              "pad_average_pool_cnn": lambda: _load(tmp_path, "pad_average_pool_cnn", 0),
              "weight_first_matmul": lambda: _load(tmp_path, "weight_first_matmul", 0)}
    _tight_within_crown_and_sound(chains[name](), ("bab",) if name == "weight_first_matmul" else ("bab", "milp"))


def test_bounder_on_a_residual_network_jits_and_vmaps(tmp_path):
    net = _load(tmp_path, "residual_cnn", 1)
    bounder = CrownBounder(net, jnp.full((2,), 0.01))
    observations = draws.uniform(jax.random.PRNGKey(7), (4, net.input_size))
    boxes = jax.jit(jax.vmap(bounder.bounds, in_axes=(0, None)))(observations, 0.02)
    single = bounder.bounds(observations[2], 0.02)
    np.testing.assert_allclose(boxes.lower[2], single.lower, rtol=1e-5, atol=1e-5)
    estimates = jax.vmap(bounder.estimate)(observations)
    assert np.all(np.asarray(boxes.lower) <= np.asarray(estimates)) and np.all(np.asarray(estimates) <= np.asarray(boxes.upper))
    tight = jax.jit(jax.vmap(bounder.with_method("alpha-crown").bounds, in_axes=(0, None)))(observations, 0.02)
    assert np.all(np.asarray(tight.lower) >= np.asarray(boxes.lower) - 1e-5)  # graph α-CROWN jits, vmaps, within CROWN
    assert np.all(np.asarray(tight.upper) <= np.asarray(boxes.upper) + 1e-5)
    assert np.all(np.asarray(tight.lower) <= np.asarray(estimates)) and np.all(np.asarray(estimates) <= np.asarray(tight.upper))
