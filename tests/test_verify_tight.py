"""The tight methods: α-CROWN and branch-and-bound are sound, within CROWN's box, and BaB reaches the exact (MILP) range."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_verify_soundness import _mlp, _pgd_extremes

from guardian.nn import Dense, LeakyReLU, Network, Sigmoid, forward_flat
from guardian.sets import Box
from guardian.verify import METHODS, CrownBounder, crown_bounds, output_bounds
from guardian.verify.graph import backward, crown_slopes, prepare, relax, rows_to_box, stacked_identity, with_slopes

TOL = 1e-5  # float32 rounding, relative to 1 + |output|


@partial(jax.jit, static_argnames=("method", "rounds", "batch"))  # a tolerance passed is traced: one bab program
def _bounds(net, lower, upper, method, rounds=8, batch=8, tolerance=0.0):
    budget = {"rounds": rounds, "batch": batch, "tolerance": tolerance} if method == "bab" else {}
    return output_bounds(net, Box.tree_unflatten(None, (lower, upper)), method, **budget)


@jax.jit
def _outputs(net, lower, upper, key):
    box = Box.tree_unflatten(None, (lower, upper))
    points = [box.sample(key, 256), _pgd_extremes(net, box, jax.random.fold_in(key, 1))]
    if box.dim <= 6:
        points.append(box.vertices())
    return forward_flat(net, jnp.concatenate(points))


def _inside(inner: Box, outer: Box, scale):
    tol = TOL * (1.0 + scale)
    return np.all(np.asarray(inner.lower) >= np.asarray(outer.lower) - tol) and \
        np.all(np.asarray(inner.upper) <= np.asarray(outer.upper) + tol)


def _taxinet_shaped(seed):
    return _mlp(jax.random.PRNGKey(seed), [128, 16, 8, 8, 2], "relu")


STRUCTURES = [([3, 8, 8, 2], "relu"), ([2, 6, 6, 6, 2], "leaky_relu"), ([3, 8, 8, 2], "sigmoid")]


@pytest.mark.parametrize("sizes, activation", STRUCTURES)
@settings(max_examples=5, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(radius=st.floats(0.01, 1.5), seed=st.integers(0, 2**16))
def test_tight_methods_are_sound_and_inside_crown(sizes, activation, radius, seed):
    key = jax.random.PRNGKey(seed)
    net = _mlp(key, sizes, activation)
    center = jax.random.normal(jax.random.fold_in(key, 1), (sizes[0],))
    lower, upper = center - radius, center + radius
    outputs = np.asarray(_outputs(net, lower, upper, key))
    scale = np.abs(outputs).max()
    crown = _bounds(net, lower, upper, "crown")
    for method in ("alpha-crown", "bab"):
        box = _bounds(net, lower, upper, method)
        assert _inside(Box(outputs.min(0), outputs.max(0)), box, scale), method
        assert _inside(box, crown, scale), method


def _close_to(box: Box, exact: Box, relative=1e-4):
    """Returns whether every bound of `box` is within `relative` (of 1 + |bound|) of `exact`'s."""
    scale = 1.0 + np.abs(np.concatenate([np.asarray(exact.lower), np.asarray(exact.upper)]))
    gaps = np.abs(np.concatenate([np.asarray(box.lower - exact.lower), np.asarray(box.upper - exact.upper)]))
    return np.all(gaps <= relative * scale), gaps / scale


@settings(max_examples=6, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(radius=st.floats(0.05, 1.0), seed=st.integers(0, 2**16))
def test_bab_converges_to_the_milp_range_on_small_relu_networks(radius, seed):
    key = jax.random.PRNGKey(seed)
    net = _mlp(key, [3, 8, 8, 2], "relu")
    center = jax.random.normal(jax.random.fold_in(key, 1), (3,))
    lower, upper = center - radius, center + radius
    exact = output_bounds(net, Box(lower, upper), "milp")
    close, gaps = _close_to(_bounds(net, lower, upper, "bab", rounds=128, batch=32, tolerance=0.0), exact)
    assert close, gaps


@settings(max_examples=6, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(radius=st.floats(0.05, 1.0), seed=st.integers(0, 2**16))
def test_bab_with_a_tolerance_stops_that_close_to_the_milp_range_and_stays_sound(radius, seed):
    tolerance = 0.05  # stops these searches well before they converge
    key = jax.random.PRNGKey(seed)
    net = _mlp(key, [3, 8, 8, 2], "relu")
    center = jax.random.normal(jax.random.fold_in(key, 1), (3,))
    box = Box(center - radius, center + radius)
    exact, crown = output_bounds(net, box, "milp"), _bounds(net, box.lower, box.upper, "crown")
    bab = _bounds(net, box.lower, box.upper, "bab", rounds=128, batch=32, tolerance=tolerance)
    scale = 1.0 + float(np.abs(np.concatenate([exact.lower, exact.upper])).max())
    assert _inside(exact, bab, scale)
    allowed = tolerance * np.asarray(crown.width) + TOL * scale
    assert np.all(np.asarray(exact.lower - bab.lower) <= allowed)
    assert np.all(np.asarray(bab.upper - exact.upper) <= allowed)


@pytest.mark.slow  # full size; test_bab_converges_to_the_milp_range_on_small_relu_networks runs by default
@pytest.mark.parametrize("seed", [0, 1])
def test_bab_converges_to_the_milp_range_on_a_taxinet_shaped_network(seed):
    net = _taxinet_shaped(seed)
    x = jax.random.uniform(jax.random.PRNGKey(100 + seed), (128,))
    lower, upper = x - 0.02, x + 0.02
    exact = output_bounds(net, Box(lower, upper), "milp")
    bab = _bounds(net, lower, upper, "bab", rounds=128, batch=32)
    close, gaps = _close_to(bab, exact)
    assert close, gaps
    crown, alpha = _bounds(net, lower, upper, "crown"), _bounds(net, lower, upper, "alpha-crown")
    assert np.all(np.asarray(alpha.width) <= np.asarray(crown.width) + 1e-5)
    assert np.all(np.asarray(bab.width) <= np.asarray(alpha.width) + 1e-5)


def test_every_method_contains_the_sampled_outputs():
    net = _taxinet_shaped(3)
    x = jax.random.uniform(jax.random.PRNGKey(3), (128,))
    lower, upper = x - 0.02, x + 0.02
    outputs = np.asarray(_outputs(net, lower, upper, jax.random.PRNGKey(4)))
    observed = Box(outputs.min(0), outputs.max(0))
    boxes = {method: (output_bounds(net, Box(lower, upper), method) if method == "milp" else _bounds(net, lower, upper, method))
             for method in METHODS}
    for method, box in boxes.items():
        assert _inside(observed, box, np.abs(outputs).max()), method
    widths = {method: float(np.sum(np.asarray(box.width))) for method, box in boxes.items()}
    assert widths["milp"] <= widths["bab"] + 1e-4 <= widths["alpha-crown"] + 2e-4 <= widths["crown"] + 3e-4
    assert widths["crown"] <= widths["ibp"] + 1e-4


@pytest.mark.slow  # the convergence tests stay in the default run
def test_more_budget_never_loosens_bab():
    net = _taxinet_shaped(4)
    x = jax.random.uniform(jax.random.PRNGKey(5), (128,))
    widths = [float(np.sum(np.asarray(_bounds(net, x - 0.03, x + 0.03, "bab", rounds=r, batch=8).width)))
              for r in (0, 6)]
    assert widths[0] >= widths[1] - 1e-5 and widths[1] < widths[0]  # the rounds tighten this box


def test_bab_splits_leaky_relu_and_keeps_sigmoid_relaxed():
    keys = jax.random.split(jax.random.PRNGKey(9), 3)
    net = Network((Dense(jax.random.normal(keys[0], (8, 2)), jax.random.normal(keys[1], (8,))), LeakyReLU(0.1),
                   Dense(jax.random.normal(keys[2], (8, 8)), jnp.zeros(8)), Sigmoid(),
                   Dense(jnp.ones((1, 8)), jnp.zeros(1))), (2,))
    lower, upper = -jnp.ones(2), jnp.ones(2)
    grid = jnp.stack(jnp.meshgrid(jnp.linspace(-1, 1, 101), jnp.linspace(-1, 1, 101)), -1).reshape(-1, 2)
    outputs = np.asarray(forward_flat(net, grid))
    box = _bounds(net, lower, upper, "bab")
    assert np.asarray(box.lower)[0] <= outputs.min() + 1e-5 and outputs.max() <= np.asarray(box.upper)[0] + 1e-5
    with pytest.raises(ValueError, match="piecewise-linear"):
        output_bounds(net, Box(lower, upper), "milp")


def test_backward_with_crown_slopes_reproduces_crown():
    """The prepared graph computes the network; the backward pass with CROWN's slopes given explicitly per row, for
    explicit objective rows, is CROWN's box."""
    net = _taxinet_shaped(5)
    x = jax.random.uniform(jax.random.PRNGKey(6), (128,))
    box = Box(x - 0.02, x + 0.02)
    graph = prepare(net, box)
    np.testing.assert_allclose(forward_flat(net, x), graph(x), rtol=1e-5, atol=1e-5)
    relaxed = relax(graph)
    relaxations = with_slopes(graph, relaxed, crown_slopes(graph, relaxed, 4))
    bound = backward(graph, graph.output, stacked_identity(graph.shapes[-1]), relaxations).bound
    crown = crown_bounds(net, box)
    np.testing.assert_allclose(rows_to_box(bound).lower, crown.lower, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(rows_to_box(bound).upper, crown.upper, rtol=1e-5, atol=1e-5)


def test_output_bounds_refuses_an_unknown_method():
    net = _mlp(jax.random.PRNGKey(0), [2, 4, 1], "relu")
    with pytest.raises(ValueError, match="method must be one of"):
        output_bounds(net, Box(jnp.zeros(2), jnp.ones(2)), "beta-crown")
    with pytest.raises(ValueError, match="offline reference"):
        CrownBounder(net, jnp.zeros(1), method="milp")


@pytest.mark.slow  # tests/test_refinement.py runs tight bounders jitted in the loop by default
def test_bounder_with_a_tight_method_jits_vmaps_and_nests_in_crown():
    net = _mlp(jax.random.PRNGKey(6), [12, 16, 8, 2], "relu")  # bab on TinyTaxiNet's shape: the convergence test
    crown = CrownBounder(net, jnp.array([0.5, 1.0]))
    tight = crown.with_method("bab", rounds=2, batch=4)
    assert tight.method == "bab" and dict(tight.budget) == {"rounds": 2, "batch": 4}
    observations = jax.random.uniform(jax.random.PRNGKey(7), (3, 12))
    wide = jax.vmap(lambda y: crown.bounds(y, 0.02))(observations)
    narrow = jax.jit(jax.vmap(lambda y: tight.bounds(y, 0.02)))(observations)
    for i in range(3):
        assert _inside(Box(narrow.lower[i], narrow.upper[i]), Box(wide.lower[i], wide.upper[i]), 10.0)
    assert np.all(np.asarray(narrow.width) >= 1.0 - 1e-6)  # the estimator error is added once, to the tight box
