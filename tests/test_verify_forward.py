"""Forward-mode linear bounds and input splitting: sound on random and PGD points, never looser than IBP,
tighter as the box is split; the split grid covers the box exactly."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from guardian import nn
from guardian.nn import Clip, Dense, Network, ReLU, forward_flat
from guardian.sets import Box
from guardian.verify import ibp_bounds, output_bounds
from guardian.verify.forward import forward_bounds, split_box
from test_verify_graphs import _load
from test_verify_soundness import MLP_STRUCTURES, _mlp, _pgd_extremes

TOL = 1e-4


@jax.jit
def _bounds_and_points(net, lower, upper, key):
    """Returns (forward box, over 3 splits per dim, that refined by 6 x 2 bisections, IBP box, outputs at random,
    PGD and vertex points)."""
    box = Box.tree_unflatten(None, (lower, upper))
    key_sample, key_pgd = jax.random.split(key)
    points = [box.sample(key_sample, 256), _pgd_extremes(net, box, key_pgd), box.vertices()]
    return (forward_bounds(net, box), forward_bounds(net, box, splits=3),
            forward_bounds(net, box, splits=3, rounds=6, batch=2), ibp_bounds(net, box),
            forward_flat(net, jnp.concatenate(points)))


def _assert_holds(box, outputs):
    tol = TOL * (1.0 + np.abs(outputs).max())
    assert np.all(outputs >= np.asarray(box.lower) - tol), (outputs.min(0), box.lower)
    assert np.all(outputs <= np.asarray(box.upper) + tol), (outputs.max(0), box.upper)


@pytest.mark.parametrize("inputs, hidden, activation", MLP_STRUCTURES)
@settings(max_examples=6, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(radius=st.floats(0.005, 2.0), seed=st.integers(0, 2**16))
def test_forward_bounds_hold_every_point_and_are_never_looser_than_ibp(inputs, hidden, activation, radius, seed):
    key = jax.random.PRNGKey(seed)
    net = _mlp(key, [inputs, *hidden, 3], activation)
    center = jax.random.normal(jax.random.fold_in(key, 1), (inputs,))
    radii = radius * jax.random.uniform(jax.random.fold_in(key, 2), (inputs,), minval=0.2, maxval=1.0)
    whole, split, refined, ibp, outputs = _bounds_and_points(net, center - radii, center + radii,
                                                             jax.random.PRNGKey(seed))
    outputs = np.asarray(outputs)
    for box in (whole, split, refined):
        assert np.isfinite(np.asarray(box.lower)).all() and np.isfinite(np.asarray(box.upper)).all()
        _assert_holds(box, outputs)
    slack = 1e-5 * (1.0 + np.abs(np.asarray(ibp.upper)).max())
    assert np.all(np.asarray(whole.lower) >= np.asarray(ibp.lower) - slack)
    assert np.all(np.asarray(whole.upper) <= np.asarray(ibp.upper) + slack)
    assert np.all(np.asarray(split.lower) >= np.asarray(whole.lower) - slack)  # pieces' bounds within the whole's
    assert np.all(np.asarray(split.upper) <= np.asarray(whole.upper) + slack)
    assert np.all(np.asarray(refined.lower) >= np.asarray(split.lower)) and np.all(
        np.asarray(refined.upper) <= np.asarray(split.upper))  # refining never loosens


@pytest.mark.parametrize("name", ["residual_cnn", "max_pool_cnn", "branches_and_joins"])
def test_forward_bounds_on_graphs_hold_sampled_points(tmp_path, name):
    net = _load(tmp_path, name, 3)
    center = jax.random.uniform(jax.random.PRNGKey(0), (net.input_size,))
    box = Box(center - 0.05, center + 0.05)
    bounds = jax.jit(forward_bounds)(net, box)
    points = jnp.concatenate([box.sample(jax.random.PRNGKey(1), 512), _pgd_extremes(net, box, jax.random.PRNGKey(2))])
    _assert_holds(bounds, np.asarray(forward_flat(net, points)))


def test_splitting_tightens_the_bounds_toward_the_range():
    net = _mlp(jax.random.PRNGKey(4), [2, 32, 32, 2], "relu")
    box = Box(jnp.array([-1.0, -1.0]), jnp.array([1.0, 1.0]))
    widths = [float(np.sum(np.asarray(output_bounds(net, box, "forward", splits=k).width))) for k in (1, 4, 16)]
    grid = box.lattice(101)
    outputs = np.asarray(forward_flat(net, grid))
    sampled = float(np.sum(outputs.max(0) - outputs.min(0)))
    assert widths[0] > widths[1] > widths[2] >= sampled - 1e-4
    assert widths[2] < 1.2 * sampled  # 256 pieces: within 20 % of the range on this network


def test_refining_the_loosest_pieces_beats_a_uniform_split_of_the_same_budget(shared_dir):
    generator = nn.load(shared_dir / "models" / "taxinet_gan_generator.nnet")
    box = Box(jnp.array([-0.8, -0.8, -4.25, 12.0]), jnp.array([0.8, 0.8, -4.0, 12.5]))
    uniform = jax.jit(lambda b: forward_bounds(generator, b, splits=(16, 16, 1, 1)))(box)  # 256 pieces
    refined = jax.jit(lambda b: forward_bounds(generator, b, splits=(8, 8, 1, 1), rounds=24, batch=4))(box)  # 256
    images = np.asarray(forward_flat(generator, box.sample(jax.random.PRNGKey(0), 20_000)))
    _assert_holds(refined, images)
    assert float(np.median(np.asarray(refined.width))) < 0.75 * float(np.median(np.asarray(uniform.width)))


def test_split_box_tiles_the_box():
    box = Box(jnp.array([-1.0, 0.0, 2.0]), jnp.array([1.0, 0.5, 2.0]))
    pieces = split_box(box, (4, 2, 1))
    lower, upper = np.asarray(pieces.lower), np.asarray(pieces.upper)
    assert lower.shape == (8, 3)
    np.testing.assert_allclose(np.prod(upper[:, :2] - lower[:, :2], axis=1).sum(), 2.0 * 0.5, rtol=1e-6)
    np.testing.assert_array_equal(lower.min(0), np.asarray(box.lower))
    np.testing.assert_array_equal(upper.max(0), np.asarray(box.upper))  # the last piece ends exactly at the upper face
    with pytest.raises(ValueError):
        split_box(box, (2, 2))


def test_a_leading_clip_is_applied_to_the_box_exactly():
    net = Network((Clip(jnp.array([-1.0, -1.0]), jnp.array([1.0, 1.0])), Dense(jnp.array([[1.0, -1.0]]), jnp.zeros(1)),
                   ReLU()), (2,))
    bounds = forward_bounds(net, Box(jnp.array([0.5, -5.0]), jnp.array([5.0, -0.5])))
    np.testing.assert_allclose([float(bounds.lower[0]), float(bounds.upper[0])], [1.0, 2.0], atol=1e-6)


def test_forward_bounds_of_the_published_generator_hold_sampled_images(shared_dir):
    generator = nn.load(shared_dir / "models" / "taxinet_gan_generator.nnet")
    box = Box(jnp.array([-0.8, -0.8, -4.25, 12.0]), jnp.array([0.8, 0.8, -4.0, 12.5]))
    bounds = jax.jit(lambda b: forward_bounds(generator, b, splits=(8, 8, 1, 1)))(box)
    images = np.asarray(forward_flat(generator, box.sample(jax.random.PRNGKey(0), 20_000)))
    _assert_holds(bounds, images)
    assert float(np.median(np.asarray(bounds.width))) < 0.25
