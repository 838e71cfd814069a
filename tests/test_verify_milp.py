"""The MILP output range: it holds attained outputs, lies inside CROWN and IBP, equals the range over linear regions."""

import itertools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

import guardian.nn
from guardian.attacks import PGD
from guardian.nn import Dense, LeakyReLU, Network, ReLU, Sigmoid, forward_flat
from guardian.sets import Box
from guardian.verify import crown_bounds, ibp_bounds
from guardian.verify.milp import PAD, milp_bounds

TINY_TAXINET = Path(__file__).parents[1] / ".." / "shared" / "models" / "TinyTaxiNet.nnet"
TOL = 1e-5  # relative, for comparisons with float32 forward passes and float32 CROWN/IBP bounds
# beyond PAD against the float64 region enumeration: HiGHS's gap and its integrality tolerance (1e-6) times the
# big-M coefficients, a few units at wide boxes (seed 865, eps 0.44, LeakyReLU: 5.2e-6 relative)
EXACT_TOL = 1e-5
MAX_UNSTABLE = 8


def _mlp(seed, sizes, activation):
    """Returns a random Dense network with `activation` (a layer factory) between the layers."""
    rng = np.random.default_rng(seed)
    layers = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        layers += [Dense(rng.normal(size=(fan_out, fan_in)) * 1.5 / np.sqrt(fan_in), 0.5 * rng.normal(size=fan_out)),
                   activation()]
    return Network(tuple(layers[:-1]), (sizes[0],))


@jax.jit
def _pgd_points(net, lower, upper, starts):
    """Returns (2 m r, n) points of the box pushed by PGD toward each output's min and max from `starts` (r, n)."""
    center, radius = 0.5 * (lower + upper), 0.5 * (upper - lower)
    directions = jnp.concatenate([jnp.eye(net.output_size), -jnp.eye(net.output_size)])

    def attack(direction, start):
        pgd = PGD(lambda y: forward_flat(net, y), lambda t: 1e3 * direction, radius, 0.1 * radius, iterations=30,
                  weights=jnp.abs(direction), observation_lower=lower, observation_upper=upper)
        return pgd.perturb(center, start - center, 0)[0]

    points = jax.vmap(lambda direction: jax.vmap(lambda start: attack(direction, start))(starts))(directions)
    return points.reshape(-1, lower.shape[0])


def _attained_outputs(net, box, seed):
    """Returns the outputs (p, m) at random points, PGD points and (n <= 6) the vertices of the box."""
    key_sample, key_start = jax.random.split(jax.random.PRNGKey(seed))
    points = [box.sample(key_sample, 256), _pgd_points(net, box.lower, box.upper, box.sample(key_start, 3))]
    if box.dim <= 6:
        points.append(box.vertices())
    return np.asarray(forward_flat(net, jnp.concatenate(points)))


def _assert_inside(inner: Box, outer: Box, tol=TOL):
    lower, upper = np.asarray(outer.lower), np.asarray(outer.upper)
    assert (np.asarray(inner.lower) >= lower - tol * (1 + np.abs(lower))).all(), (inner, outer)
    assert (np.asarray(inner.upper) <= upper + tol * (1 + np.abs(upper))).all(), (inner, outer)


def _assert_holds(box: Box, outputs):
    scale = TOL * (1 + np.abs(outputs))
    assert (outputs >= np.asarray(box.lower) - scale).all() and (outputs <= np.asarray(box.upper) + scale).all()


def _check_against_attained_and_relaxations(net, box, seed, **milp_options):
    exact = milp_bounds(net, box, **milp_options)
    _assert_holds(exact, _attained_outputs(net, box, seed))
    _assert_inside(exact, jax.jit(crown_bounds)(net, box))  # one program per structure, not op by op
    _assert_inside(exact, jax.jit(ibp_bounds)(net, box))
    return exact


@pytest.mark.parametrize("sizes, activation, eps, seed", [
    ((2, 5, 3), ReLU, 0.8, 0),
    ((3, 8, 2), lambda: LeakyReLU(0.1), 0.5, 1),
    ((2, 4, 6, 1), ReLU, 0.6, 2),
    ((3, 6, 4, 2), lambda: LeakyReLU(0.3), 0.4, 3),
    ((128, 16, 8, 8, 2), ReLU, 0.01, 4),
])
def test_holds_attained_outputs_inside_crown_and_ibp(sizes, activation, eps, seed):
    net = _mlp(seed, sizes, activation)
    center = np.random.default_rng(seed).uniform(0.0, 1.0, sizes[0])
    _check_against_attained_and_relaxations(net, Box.from_center(center, eps), seed)


def test_time_limit_keeps_a_sound_bound():
    """At 0.05 s a MILP here (about 0.1-0.3 s to solve) stops with a dual bound and an incumbent, or with neither."""
    net = _mlp(5, (128, 16, 8, 8, 2), ReLU)
    center = np.random.default_rng(5).uniform(0.0, 1.0, 128)
    _check_against_attained_and_relaxations(net, Box.from_center(center, 0.05), 5, time_limit=0.05)


def _dense_chain(net):
    """Returns [(W, b, a)] in float64 for each Dense of a Dense/ReLU/LeakyReLU chain, a the slope below 0 after it."""
    layers = net.layers + (None,)
    return [(np.asarray(layer.weight, np.float64), np.asarray(layer.bias, np.float64),
             getattr(layers[j + 1], "negative_slope", 0.0))
            for j, layer in enumerate(net.layers) if isinstance(layer, Dense)]


def _ibp_masks(denses, lower, upper):
    """Returns per hidden block the masks (active, unstable) of its pre-activation by float64 interval arithmetic."""
    masks = []
    for weight, bias, slope in denses[:-1]:
        center, spread = weight @ (0.5 * (upper + lower)) + bias, np.abs(weight) @ (0.5 * (upper - lower))
        z_lower, z_upper = center - spread, center + spread
        masks.append((z_lower >= 0, (z_lower < 0) & (z_upper > 0)))
        lower, upper = np.maximum(z_lower, slope * z_lower), np.maximum(z_upper, slope * z_upper)
    return masks


def _num_unstable(net, lower, upper) -> int:
    """Returns the number of neurons that float64 interval arithmetic over [lower, upper] leaves unstable."""
    return sum(int(unstable.sum()) for _, unstable in _ibp_masks(_dense_chain(net), lower, upper))


def _region_range(net, lower, upper):
    """Returns (min (m,), max (m,)) of `net` over [lower, upper]: LPs over every activation pattern of the
    neurons that interval arithmetic leaves unstable, the network being affine on each pattern's region."""
    denses, num_unstable = _dense_chain(net), _num_unstable(net, lower, upper)
    masks = _ibp_masks(denses, lower, upper)
    assert num_unstable <= MAX_UNSTABLE
    low, high = np.full(net.output_size, np.inf), np.full(net.output_size, -np.inf)
    for pattern in itertools.product((False, True), repeat=num_unstable):
        signs, rows, offsets = iter(pattern), [], []
        coeffs, const = np.eye(lower.size), np.zeros(lower.size)
        for (weight, bias, slope), mask in zip(denses, masks + [None]):
            coeffs, const = weight @ coeffs, weight @ const + bias
            if mask is None:
                break
            active, unstable = mask
            on = active.copy()
            on[unstable] = [next(signs) for _ in range(int(unstable.sum()))]
            sign = np.where(on, -1.0, 1.0)[unstable]  # on: -z <= 0, off: z <= 0
            rows.append(sign[:, None] * coeffs[unstable])
            offsets.append(-sign * const[unstable])
            gain = np.where(on, 1.0, slope)
            coeffs, const = gain[:, None] * coeffs, gain * const
        a_ub, b_ub = np.concatenate(rows), np.concatenate(offsets)
        for j, direction in itertools.product(range(net.output_size), (1.0, -1.0)):
            result = linprog(direction * coeffs[j], A_ub=a_ub, b_ub=b_ub, bounds=list(zip(lower, upper)))
            if result.status == 2:
                break
            assert result.status == 0, result.message
            value = direction * result.fun + const[j]
            low[j], high[j] = min(low[j], value), max(high[j], value)
    return low, high


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), eps=st.floats(0.05, 1.0), leaky=st.booleans())
@example(seed=865, eps=0.4375, leaky=True)  # found by hypothesis: the solver's tolerance, not an error
def test_equals_the_range_over_enumerated_linear_regions(seed, eps, leaky):
    rng = np.random.default_rng(seed)
    sizes = (int(rng.integers(2, 4)),) + tuple(int(w) for w in rng.integers(3, 7, rng.integers(1, 3))) \
        + (int(rng.integers(1, 3)),)
    net = _mlp(seed, sizes, (lambda: LeakyReLU(0.2)) if leaky else ReLU)
    center = rng.uniform(-1.0, 1.0, sizes[0])

    def corners(eps):  # the float32 box, in float64
        return tuple(bound.astype(np.float32).astype(np.float64) for bound in (center - eps, center + eps))

    while _num_unstable(net, *corners(eps)) > MAX_UNSTABLE:
        eps /= 2
    lower, upper = corners(eps)
    low, high = _region_range(net, lower, upper)
    exact = milp_bounds(net, Box(jnp.asarray(lower, jnp.float32), jnp.asarray(upper, jnp.float32)))
    milp_low, milp_high = np.asarray(exact.lower, np.float64), np.asarray(exact.upper, np.float64)
    assert (milp_low <= low).all() and (milp_high >= high).all(), (milp_low, low, milp_high, high)
    assert (low - milp_low <= (PAD + EXACT_TOL) * (1 + np.abs(low))).all(), (milp_low, low)
    assert (milp_high - high <= (PAD + EXACT_TOL) * (1 + np.abs(high))).all(), (milp_high, high)


def test_tiny_taxinet_inside_crown_holds_attacked_outputs():
    if not TINY_TAXINET.is_file():
        pytest.skip(f"{TINY_TAXINET} is not present")
    net = guardian.nn.load(TINY_TAXINET)
    rng = np.random.default_rng(0)
    for seed in range(3):
        _check_against_attained_and_relaxations(net, Box.from_center(rng.uniform(0.0, 1.0, 128), 0.021), seed)


def test_refuses_sigmoid():
    net = _mlp(0, (2, 3, 1), Sigmoid)
    with pytest.raises(ValueError, match="ReLU-type activations and max pooling\\), got Sigmoid"):
        milp_bounds(net, Box.from_center(np.zeros(2), 0.1))
