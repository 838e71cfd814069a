"""Floating-point soundness: every method's box (through `output_bounds`) holds the network's own float32 output."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import expit

from guardian import draws, nn
from guardian.bounds import MonotoneBounder
from guardian.nn import Dense, Elu, LeakyReLU, Network, Normalization, ReLU, Sigmoid, Softplus, Tanh, forward_flat
from guardian.sets import Box
from guardian.verify import METHODS, crown_bounds, output_bounds
from guardian.verify.graph import prepare, relax
from guardian.verify.milp import PAD, _minimum, _program, milp_bounds
from guardian.verify.rounding import ELEMENTARY_ERROR, UNIT_ROUNDOFF, rounding_error

MODELS = Path(__file__).parents[1] / ".." / "shared" / "models"
SMALL_BUDGETS = {"alpha-crown": {"iterations": 5}, "forward": {"splits": 2},
                 "bab": {"rounds": 2, "batch": 2, "iterations": 3, "root_iterations": 3}}
CANCELLING = Network((Dense([[1.0], [0.0]], [1000.0, 1000.0]), ReLU(), Dense([[1.0, -1.0]], [0.0])), (1,))


def _points(box: Box, key, count: int = 16) -> jax.Array:
    """Returns (p, n) float32 points of the box: its centre, random points and (n <= 4) its corners."""
    points = [0.5 * (box.lower + box.upper)[None], box.sample(key, count)]
    if box.dim <= 4:
        points.append(box.vertices())
    return jnp.clip(jnp.concatenate(points).astype(jnp.float32), box.lower, box.upper)


def _assert_holds(bounds: Box, outputs, label):
    outputs = np.asarray(outputs, np.float32)
    lower, upper = np.asarray(bounds.lower), np.asarray(bounds.upper)
    below, above = lower - outputs, outputs - upper
    assert (below <= 0).all() and (above <= 0).all(), (label, lower, upper, float(below.max()), float(above.max()))


def _is_relu_type(net: Network) -> bool:
    return all(isinstance(layer, (Dense, ReLU, LeakyReLU, Normalization)) for layer in net.layers)


def _method_bounds(method: str):
    """Returns bounds(net, box) of `method` with its small budget, jitted with the network as an argument (one
    compile per network structure); the MILP runs as it is."""
    call = lambda net, box: output_bounds(net, box, method, **SMALL_BUDGETS.get(method, {}))
    return call if method == "milp" else jax.jit(call)


METHOD_BOUNDS = {method: _method_bounds(method) for method in METHODS}


def _check_every_method(net: Network, box: Box, points):
    outputs = forward_flat(net, points)
    single = [forward_flat(net, point) for point in points[:3]]  # one example at a time: another XLA program
    for method, bounds_of in METHOD_BOUNDS.items():
        if method == "milp" and not _is_relu_type(net):
            continue
        bounds = bounds_of(net, box)
        _assert_holds(bounds, outputs, method)
        for value in single:
            _assert_holds(bounds, value[None], method)


def test_elementary_functions_err_by_less_than_the_allowance():
    """XLA's float32 sigmoid, tanh, softplus and ELU against float64: within ELEMENTARY_ERROR relative (5 u measured)."""
    x = np.concatenate([np.linspace(-100, 100, 2_000_001), np.geomspace(1e-30, 100, 200_001),
                        -np.geomspace(1e-30, 100, 200_001)]).astype(np.float32)
    wide = x.astype(np.float64)
    references = {Sigmoid(): expit(wide), Tanh(): np.tanh(wide), Softplus(): np.logaddexp(wide, 0.0),
                  Elu(): np.where(wide > 0, wide, np.expm1(np.minimum(wide, 0.0)))}
    for layer, reference in references.items():
        value = np.asarray(jax.jit(layer)(jnp.asarray(x)), np.float64)
        error = np.abs(value - reference)
        normal = np.abs(reference) > 2.0 ** -100
        assert (error[normal] <= ELEMENTARY_ERROR * np.abs(reference[normal])).all(), type(layer).__name__
        assert (error[~normal] <= 2.0 ** -120).all(), type(layer).__name__


def test_the_cancelling_example_holds_its_float32_output():
    """x = (x + 1000) - 1000 in real arithmetic; float32 gives 0 on [1e-5, 2e-5], which every box holds."""
    box = Box(jnp.array([1e-5]), jnp.array([2e-5]))
    points = jnp.linspace(1e-5, 2e-5, 11)[:, None]
    assert not np.asarray(forward_flat(CANCELLING, points)).any()
    _check_every_method(CANCELLING, box, points)
    for method in ("alpha-crown", "milp"):  # unpadded, these boxes (right in real arithmetic) miss it
        assert float(METHODS[method](CANCELLING, box).lower[0]) > 0, method


ACTIVATIONS = {"relu": ReLU, "leaky": lambda: LeakyReLU(0.1), "tanh": Tanh, "sigmoid": Sigmoid}


def _cancelling_network(structure, rng) -> tuple[Network, Box]:
    """Returns a network of `structure` (inputs, hidden widths, outputs, activation, leading and trailing
    Normalization) with offsets up to 10^4 that its last Dense cancels at the box's centre, and a box from a point
    to 0.2 wide."""
    n, hidden, outputs, activation, leading, trailing = structure
    widths = [n, *hidden, outputs]
    offset, weight_scale = 10.0 ** rng.uniform(0.0, 4.0), 10.0 ** rng.uniform(-1.0, 1.0)
    layers = [Normalization(rng.uniform(0.5, 20.0, n), offset * rng.uniform(-1.0, 1.0, n))] if leading else []
    for k, (fan_in, fan_out) in enumerate(zip(widths[:-1], widths[1:])):
        weight = weight_scale * rng.normal(size=(fan_out, fan_in))
        if k == len(widths) - 2:
            layers.append(Dense(weight, np.zeros(fan_out)))
        else:
            layers += [Dense(weight, offset * rng.uniform(0.5, 1.5, fan_out) * rng.choice([1, 1, 1, -1], fan_out)),
                       ACTIVATIONS[activation]()]
    center = rng.uniform(-2.0, 2.0, n).astype(np.float32)
    cancel = -np.asarray(forward_flat(Network(tuple(layers), (n,)), jnp.asarray(center)))
    layers[-1] = Dense(layers[-1].weight, cancel)  # the output is about 0 at the centre: the offsets cancel
    if trailing:
        layers.append(Normalization(rng.uniform(0.5, 20.0, outputs), offset * rng.uniform(-1.0, 1.0, outputs)))
    radius = rng.choice([0.0, 1e-7, 1e-5, 1e-3, 0.1])
    return Network(tuple(layers), (n,)), Box.tree_unflatten(None, (jnp.asarray(center - radius),
                                                                    jnp.asarray(center + radius)))


DEPTHS = st.integers(0, 3).flatmap(lambda depth: st.lists(st.integers(1, 6), min_size=depth, max_size=depth))
STRUCTURES = st.tuples(st.integers(1, 3), DEPTHS.map(tuple), st.integers(1, 2),
                       st.sampled_from(sorted(ACTIVATIONS)), st.booleans(), st.booleans())


@settings(max_examples=3, deadline=None)  # 60 under -m slow
@given(STRUCTURES, st.integers(0, 2**31 - 1))
def test_every_method_holds_the_float32_output_of_cancelling_networks(structure, seed):
    """Eight networks per structure (depths 0-3, widths 1-6; one compile per method): every method's box holds
    net(x) at the box's centre, corners and 16 random points."""
    rng = np.random.default_rng(seed)
    for k in range(8):
        net, box = _cancelling_network(structure, rng)
        _check_every_method(net, box, _points(box, jax.random.PRNGKey(seed + k)))


@pytest.mark.slow
@settings(max_examples=60, deadline=None)
@given(STRUCTURES, st.integers(0, 2**31 - 1))
def test_every_method_holds_the_float32_output_of_many_cancelling_networks(structure, seed):
    test_every_method_holds_the_float32_output_of_cancelling_networks.hypothesis.inner_test(structure, seed)


def _holds_at_point_boxes(net: Network, inputs, methods=("crown", "alpha-crown")) -> None:
    """Asserts that each method's ε = 0 box at every input (b, n) holds the float32 output there."""
    outputs = forward_flat(net, inputs)
    for method in methods:
        bounds = jax.jit(jax.vmap(lambda y, m=method: output_bounds(net, Box.tree_unflatten(None, (y, y)), m)))(inputs)
        _assert_holds(bounds, outputs, method)
        for i in range(0, inputs.shape[0], 40):  # one example at a time, as a filter step evaluates it
            _assert_holds(Box.tree_unflatten(None, (bounds.lower[i], bounds.upper[i])), forward_flat(net, inputs[i]),
                          method)


def _runway_observations(num: int):
    from guardian.scenarios import taxinet_errors
    from guardian.scenarios.taxinet_train import sample_states
    from guardian.sensors.runway_camera import observe_batch
    net, camera = taxinet_errors.load_estimator("estimator_certified.npz")
    k_state, k_noise = jax.random.split(jax.random.PRNGKey(0))
    states = sample_states(k_state, num, taxinet_errors.region_config())
    return net, observe_batch(jnp.asarray(states), jax.random.split(k_noise, num), camera)


def _landmark_observations(layout: str, num: int):
    from guardian.range_sensor import landmarks, stationary_observation
    from guardian.scenarios.landmarks_train import model_path
    if not model_path(layout).exists():
        pytest.skip("committed weights are absent")
    net, _ = nn.load_native(model_path(layout))
    positions = draws.uniform(jax.random.PRNGKey(1), (num, 2), minval=0.5, maxval=9.5)
    return net, jax.vmap(lambda p: stationary_observation(p, jnp.asarray(landmarks(layout))))(positions)


def _tiny_taxinet_images(num: int):
    if not (MODELS / "TinyTaxiNet.nnet").is_file():
        pytest.skip(f"{MODELS / 'TinyTaxiNet.nnet'} is not present")
    net = nn.load(MODELS / "TinyTaxiNet.nnet")
    return net, draws.uniform(jax.random.PRNGKey(2), (num, 128))


def test_the_runway_estimator_holds_its_output_at_point_boxes():
    net, observations = _runway_observations(200)
    _holds_at_point_boxes(net, observations)


@pytest.mark.parametrize("layout", ["square", "triangle"])
def test_the_landmark_estimators_hold_their_output_at_point_boxes(layout):
    net, observations = _landmark_observations(layout, 200)
    _holds_at_point_boxes(net, observations)


def test_tiny_taxinet_holds_its_output_at_point_boxes():
    net, images = _tiny_taxinet_images(200)
    _holds_at_point_boxes(net, images)


@pytest.mark.parametrize("estimator, eps, most", [("runway", 0.021, 0.05), ("square", 0.05, 0.15),
                                                  ("tiny", 0.021, 0.05)])
def test_the_padding_is_a_small_part_of_crowns_width_at_the_scenario_eps(estimator, eps, most):
    """docs/soundness.md's table: the padding against CROWN's width per output, at 200 inputs."""
    net, inputs = {"runway": lambda: _runway_observations(200), "square": lambda: _landmark_observations("square", 200),
                   "tiny": lambda: _tiny_taxinet_images(200)}[estimator]()
    boxes = Box.tree_unflatten(None, (inputs - eps, inputs + eps))
    pads = jax.jit(jax.vmap(lambda b: rounding_error(net, b)))(boxes)
    widths = jax.jit(jax.vmap(lambda b: crown_bounds(net, b).width))(boxes)
    assert float(jnp.max(pads / widths)) < most


def test_the_padding_jits_and_vmaps_to_the_same_box():
    box = Box(jnp.array([1e-5]), jnp.array([2e-5]))
    boxes = Box.tree_unflatten(None, (jnp.tile(box.lower, (3, 1)), jnp.tile(box.upper, (3, 1))))
    eager = output_bounds(CANCELLING, box, "crown")
    batched = jax.jit(jax.vmap(lambda b: output_bounds(CANCELLING, b, "crown")))(boxes)
    assert np.array_equal(np.asarray(batched.lower[1]), np.asarray(eager.lower))
    assert np.array_equal(np.asarray(batched.upper[1]), np.asarray(eager.upper))


def test_bab_gives_the_exact_range_of_an_affine_network():
    weight, bias = np.array([[1.0, 2.0], [3.0, -1.0]]), np.array([0.5, -0.5])
    net = Network((Normalization(jnp.array([2.0, 0.5]), jnp.array([1.0, 0.0])), Dense(weight, bias)), (2,))
    box = Box(jnp.array([0.0, -1.0]), jnp.array([1.0, 1.0]))
    composed = weight * np.array([2.0, 0.5])  # W diag(s), offset W t + b
    center, radius = np.array([0.5, 0.0]), np.array([0.5, 1.0])
    exact_lower = composed @ center + weight @ np.array([1.0, 0.0]) + bias - np.abs(composed) @ radius
    exact_upper = exact_lower + 2 * np.abs(composed) @ radius
    bounds = output_bounds(net, box, "bab")
    pad = np.asarray(rounding_error(net, box), np.float64)
    lower, upper = np.asarray(bounds.lower, np.float64), np.asarray(bounds.upper, np.float64)
    assert (lower <= exact_lower).all() and (upper >= exact_upper).all()
    assert (exact_lower - lower <= 1.01 * pad + 1e-6).all() and (upper - exact_upper <= 1.01 * pad + 1e-6).all()
    jitted = jax.jit(lambda b: output_bounds(net, b, "bab"))(box)
    assert np.allclose(np.asarray(jitted.lower), lower) and np.allclose(np.asarray(jitted.upper), upper)
    _assert_holds(bounds, forward_flat(net, _points(box, jax.random.PRNGKey(0))), "bab")


def _small_relu_network():
    rng = np.random.default_rng(5)
    sizes, layers = (16, 12, 8, 2), []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        layers += [Dense(rng.normal(size=(fan_out, fan_in)) * 1.5 / np.sqrt(fan_in), 0.5 * rng.normal(size=fan_out)),
                   ReLU()]
    return Network(tuple(layers[:-1]), (sizes[0],)), Box.from_center(rng.uniform(0.0, 1.0, sizes[0]), 0.1)


def test_milp_stopped_before_any_bound_gives_crowns_box():
    """A time limit of 0 s stops HiGHS before it proves anything: the box is CROWN's, padded as the MILP pads."""
    net, box = _small_relu_network()
    crown = jax.jit(crown_bounds)(net, box)  # one program, not op by op
    bounds = milp_bounds(net, box, time_limit=0.0)
    lower, upper = np.asarray(crown.lower, np.float64), np.asarray(crown.upper, np.float64)
    assert np.allclose(np.asarray(bounds.lower), lower - PAD * (1 + np.abs(lower)), rtol=0, atol=1e-6)
    assert np.allclose(np.asarray(bounds.upper), upper + PAD * (1 + np.abs(upper)), rtol=0, atol=1e-6)
    _assert_holds(output_bounds(net, box, "milp", time_limit=0.0), forward_flat(net, _points(box, jax.random.PRNGKey(1))),
                  "milp")


def test_milp_raises_on_an_infeasible_encoding():
    """Intermediate bounds that exclude every value (a bug, never a property of the box) make the MILP infeasible."""
    net, box = _small_relu_network()
    graph = prepare(net, box)
    bounds = relax(graph).bounds
    wrong = {i: (jnp.abs(upper) + 100.0, jnp.abs(upper) + 200.0) for i, (_, upper) in bounds.items()}
    program = _program(graph, wrong, {i: np.zeros(upper.size) for i, (_, upper) in bounds.items()})
    with pytest.raises(RuntimeError, match="infeasible"):
        _minimum(np.ones(net.output_size), program, -np.inf, {})


def test_monotone_bounder_pads_a_network_estimator_by_its_rounding():
    """The scalar bounder with a cancelling network: X̄ holds the float32 output at every point of the ball."""
    bounder = MonotoneBounder(CANCELLING)
    y, eps = jnp.array([1.5e-5], jnp.float32), jnp.float32(0.5e-5)
    box = bounder.bounds(y, eps)
    _assert_holds(box, forward_flat(CANCELLING, jnp.linspace(y - eps, y + eps, 11)), "monotone")
    assert float(box.lower[0]) < 0 < float(box.upper[0])
    assert float(box.width[0]) < 100 * float(rounding_error(CANCELLING, Box(y - eps, y + eps))[0])


def test_the_padding_is_the_rounding_bound_and_scales_with_the_cancelling_terms():
    """The padding grows with the offsets that cancel, not with |bound|: the outputs are 0 in both cases."""
    small = Network((Dense([[1.0], [0.0]], [10.0, 10.0]), ReLU(), Dense([[1.0, -1.0]], [0.0])), (1,))
    box = Box(jnp.array([1e-5]), jnp.array([2e-5]))
    ratio = float(rounding_error(CANCELLING, box)[0] / rounding_error(small, box)[0])
    assert 50 < ratio < 150
    assert float(rounding_error(CANCELLING, box)[0]) < 1e4 * 2000 * UNIT_ROUNDOFF


def padding_table(num: int = 200) -> list[dict]:
    """Returns, per shipped estimator, the padding against CROWN's width at the scenario ε over `num` inputs, and
    CROWN's ε = 0 boxes without and with it against the float32 output (docs/soundness.md)."""
    from guardian.verify.rounding import node_rounding_errors
    estimators = [("runway (estimator_certified.npz)", lambda: _runway_observations(num), 0.021),
                  ("landmarks square", lambda: _landmark_observations("square", num), 0.05),
                  ("landmarks triangle", lambda: _landmark_observations("triangle", num), 0.05),
                  ("TinyTaxiNet", lambda: _tiny_taxinet_images(num), 0.021)]
    rows = []
    for name, load, eps in estimators:
        try:
            net, inputs = load()
        except pytest.skip.Exception:
            continue
        boxes = Box.tree_unflatten(None, (inputs - eps, inputs + eps))
        parts = jax.jit(jax.vmap(lambda b: node_rounding_errors(net, b)[-1]))(boxes)
        widths = jax.jit(jax.vmap(lambda b: crown_bounds(net, b).width))(boxes)
        pad = parts[0] + parts[1]
        points = Box.tree_unflatten(None, (inputs, inputs))
        plain = jax.jit(jax.vmap(lambda b: crown_bounds(net, b)))(points)
        padded = jax.jit(jax.vmap(lambda b: output_bounds(net, b, "crown")))(points)
        outputs = forward_flat(net, inputs)
        miss = jnp.maximum(plain.lower - outputs, outputs - plain.upper)
        padded_miss = jnp.maximum(padded.lower - outputs, outputs - padded.upper)
        point_pad = jax.jit(jax.vmap(lambda b: rounding_error(net, b)))(points)
        stat = lambda f, a, digits=3: [float(f"{v:.{digits}g}") for v in f(np.asarray(a, np.float64), 0)]
        rows.append({"estimator": name, "eps": eps, "crown_width_median": stat(np.median, widths),
                     "pad_median": stat(np.median, pad), "pad_max": stat(np.max, pad),
                     "forward_share_median": float(f"{np.median(np.asarray(parts[0] / pad, np.float64)):.2g}"),
                     "pad_over_width_median": stat(np.median, pad / widths, 2),
                     "pad_over_width_max": stat(np.max, pad / widths, 2),
                     "pad_at_eps0_median": stat(np.median, point_pad),
                     "crown_eps0_misses": f"{int((miss > 0).sum())} of {miss.size}, by up to {float(miss.max()):.2g}",
                     "padded_eps0_misses": int((padded_miss > 0).sum())})
    return rows


if __name__ == "__main__":
    import json
    for row in padding_table():
        print(json.dumps(row))


def test_the_padded_bounds_are_differentiable_and_step_outward_exactly():
    """Attacks differentiate through X̄: the outward float32 step has the identity's gradient and moves by one ulp."""
    import jax
    import jax.numpy as jnp

    from guardian.nn.layers import Dense, ReLU
    from guardian.nn.network import Network
    from guardian.verify import CrownBounder
    from guardian.verify.rounding import step_outward

    x = jnp.array([1.0, -3.5, 2.0 ** -20, jnp.inf], jnp.float32)  # (a subnormal step from 0 is flushed on CPU)
    assert np.array_equal(np.asarray(step_outward(x, jnp.inf)), np.nextafter(np.asarray(x), np.float32(np.inf)))
    assert np.array_equal(np.asarray(step_outward(x, -jnp.inf))[:3], np.nextafter(np.asarray(x), np.float32(-np.inf))[:3])
    assert np.asarray(step_outward(x, -jnp.inf))[3] == np.inf  # an infinite bound stays infinite, not NaN
    rng = np.random.default_rng(0)
    net = Network((Dense(rng.normal(size=(8, 3)), rng.normal(size=8)), ReLU(), Dense(rng.normal(size=(2, 8)), np.zeros(2))), (3,))
    bounder = CrownBounder(net, jnp.zeros(2))
    grad = jax.grad(lambda y: bounder.bounds(y, 0.1).upper.sum())(jnp.array([0.2, -0.1, 0.3]))
    assert np.all(np.isfinite(np.asarray(grad))) and np.any(np.asarray(grad) != 0)
