"""The camera-model state bounder: per-cell ranges hold sampled observations and estimates, X̄ holds the
true state under random and PGD attacks on any camera network of the right shape, and an observation that
no cell explains (or NaN) is a fault."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from guardian import draws, nn
from guardian.filters import GuardianFilter
from guardian.filters.base import FAULT_INVALID_STATE_SET
from guardian.nn import Clip, Dense, Network, ReLU, forward_flat
from guardian.sensors.cell_bounder import CellBounder
from guardian.sensors.cell_table import build_cell_table, cached_cell_table
from guardian.sensors.sensor_model import SensorModel

NOISE, STATE = (-1.0, 1.0), ((-2.0, 2.0), (-3.0, 3.0))
PIXELS = 12
SETTINGS = {"noise_splits": 4, "rounds": 4, "batch": 2}  # one compiled chunk program for every table here


def _dense(key, fan_in, fan_out, scale=1.0):
    k1, k2 = jax.random.split(key)
    return Dense(scale * draws.normal(k1, (fan_out, fan_in)) / np.sqrt(fan_in), 0.3 * draws.normal(k2, (fan_out,)))


def _camera(seed: int) -> SensorModel:
    """Returns a random camera model: [z (2), s (2)] -> 12 pixels in [0, 1], clamping s to its domain."""
    keys = jax.random.split(jax.random.PRNGKey(seed), 3)
    lower = jnp.array([NOISE[0], NOISE[0], STATE[0][0], STATE[1][0]])
    upper = jnp.array([NOISE[1], NOISE[1], STATE[0][1], STATE[1][1]])
    out = _dense(keys[2], 16, PIXELS, 0.5)
    layers = (Clip(lower, upper), _dense(keys[0], 4, 16, 2.0), ReLU(), _dense(keys[1], 16, 16, 1.5), ReLU(),
              Dense(out.weight, out.bias + 0.5))
    noise = (0.5 * NOISE[0], 0.5 * NOISE[1])
    return SensorModel(Network(layers, (4,)), (noise[0],) * 2, (noise[1],) * 2, (STATE[0][0], STATE[1][0]),
                       (STATE[0][1], STATE[1][1]), 0.0, 1.0)


def _estimator(seed: int) -> Network:
    keys = jax.random.split(jax.random.PRNGKey(seed + 7), 2)
    return Network((_dense(keys[0], PIXELS, 16), ReLU(), _dense(keys[1], 16, 2)), (PIXELS,))


def _sample_cells(table, sensor, key, num):
    """Returns (cell index, state, noise) of `num` points drawn uniformly in random cells (finite boxes)."""
    lower, upper = table.cell_boxes()
    lower = np.maximum(lower, np.asarray(sensor.state_lower))
    upper = np.minimum(upper, np.asarray(sensor.state_upper))
    k1, k2, k3 = jax.random.split(key, 3)
    cells = jax.random.randint(k1, (num,), 0, table.num_cells)
    states = jnp.asarray(lower)[cells] + draws.uniform(k2, (num, 2)) * jnp.asarray(upper - lower)[cells]
    noise = draws.uniform(k3, (num, sensor.noise_dim), minval=jnp.asarray(sensor.noise_lower),
                               maxval=jnp.asarray(sensor.noise_upper))
    return np.asarray(cells), states, noise


def _assert_cells_hold(table, sensor, estimator, cells, states, noise):
    observations = jax.vmap(sensor.observe)(states, noise)
    y = np.asarray(observations)
    assert np.all(y >= table.observation_lower[cells]) and np.all(y <= table.observation_upper[cells])
    estimates = np.asarray(forward_flat(estimator, observations))
    assert np.all(estimates >= table.estimate_lower[cells] - 1e-4 * (1 + np.abs(estimates)))
    assert np.all(estimates <= table.estimate_upper[cells] + 1e-4 * (1 + np.abs(estimates)))


def test_cell_ranges_hold_sampled_observations_and_estimates():
    sensor, estimator = _camera(0), _estimator(0)
    table = build_cell_table(sensor, (8, 12), **SETTINGS, estimator=estimator)
    assert sensor.clips_state and table.clips_state
    cells, states, noise = _sample_cells(table, sensor, jax.random.PRNGKey(1), 200_000)
    _assert_cells_hold(table, sensor, estimator, cells, states, noise)
    lower, upper = table.cell_boxes()
    assert np.isneginf(lower[0]).all() and np.isposinf(upper[-1]).all()  # the boundary cells reach beyond it


def _pgd(estimator, y, eps, target, steps=20):
    """Returns ỹ in the ε-ball of y (clipped to [0, 1]) pushing the estimate toward `target`."""
    loss = lambda v: jnp.sum((forward_flat(estimator, v) - target) ** 2)
    def body(_, v):
        v = v - 0.25 * eps * jnp.sign(jax.grad(loss)(v))
        return jnp.clip(jnp.clip(v, y - eps, y + eps), 0.0, 1.0)
    return jax.lax.fori_loop(0, steps, body, y)


@settings(max_examples=4, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**16), eps=st.sampled_from([0.0, 0.01, 0.05]))
def test_the_state_set_holds_the_true_state_under_random_and_pgd_attacks(seed, eps):
    sensor, estimator = _camera(seed), _estimator(seed)
    table = build_cell_table(sensor, (8, 8), **SETTINGS, estimator=estimator)
    bounder = CellBounder(table, estimator, block=2, max_blocks=8)
    key = jax.random.PRNGKey(seed)
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    num = 64
    states = draws.uniform(k1, (num, 2), minval=-1.3, maxval=1.3) * jnp.array([2.0, 3.0])  # some beyond the domain
    noise = draws.uniform(k2, (num, 2), minval=-0.5, maxval=0.5)
    clean = jax.vmap(sensor.observe)(states, noise)
    signs = jnp.sign(draws.normal(k3, clean.shape))
    random_attack = jnp.clip(clean + eps * signs, 0.0, 1.0)
    targets = 5.0 * draws.normal(k4, (num, 2))
    pgd_attack = jax.vmap(lambda y, t: _pgd(estimator, y, eps, t))(clean, targets)
    bounds = jax.jit(jax.vmap(bounder.bounds, in_axes=(0, None)))
    for attacked in (random_attack, pgd_attack):
        assert float(jnp.max(jnp.abs(attacked - clean))) <= eps + 1e-6
        state_sets = bounds(attacked, eps)
        lower, upper = np.asarray(state_sets.lower), np.asarray(state_sets.upper)
        assert not np.isnan(lower).any(), "a consistent observation must never be a fault"
        s = np.asarray(states)
        assert np.all((lower <= s) & (s <= upper)), (s[~((lower <= s) & (s <= upper)).all(1)])


def _flat_hull(table, estimator, y, eps, rounding, estimate_box):
    """Returns the hull of every cell passing both tests, computed directly in numpy (the reference)."""
    lo, hi = table.observation_lower, table.observation_upper
    ok = np.maximum((lo - y - eps).max(1), (y - hi - eps).max(1)) <= rounding
    elo, ehi = table.estimate_lower, table.estimate_upper
    ok &= np.all((elo <= estimate_box[1]) & (ehi >= estimate_box[0]), axis=1)
    lower, upper = table.cell_boxes()
    return ok, lower[ok].min(0), upper[ok].max(0)


def test_the_two_level_test_gives_the_flat_hull_and_a_coarser_one_on_overflow():
    from guardian.verify import output_bounds
    from guardian.sets import Box

    sensor, estimator = _camera(3), _estimator(3)
    table = build_cell_table(sensor, (10, 10), **SETTINGS, estimator=estimator)
    wide = CellBounder(table, estimator, block=3, max_blocks=16)  # 16 blocks: never overflows
    narrow = CellBounder(table, estimator, block=3, max_blocks=1)
    y = sensor.observe(jnp.array([0.3, -0.7]), jnp.array([0.1, -0.2]))
    for eps in (0.0, 0.02, 0.2):
        ball = Box(y - eps - wide.rounding, y + eps + wide.rounding)
        box = output_bounds(estimator, ball, "crown").inflate(wide.estimate_rounding)
        ok, lower, upper = _flat_hull(table, estimator, np.asarray(y), eps, wide.rounding,
                                      (np.asarray(box.lower), np.asarray(box.upper)))
        fine = wide.bounds(y, eps)
        np.testing.assert_array_equal(np.asarray(fine.lower), lower)
        np.testing.assert_array_equal(np.asarray(fine.upper), upper)
        coarse = narrow.bounds(y, eps)
        assert np.all(np.asarray(coarse.lower) <= lower) and np.all(np.asarray(coarse.upper) >= upper)


def test_an_observation_no_cell_explains_or_nan_is_a_fault():
    sensor, estimator = _camera(5), _estimator(5)
    table = build_cell_table(sensor, (6, 6), **SETTINGS, estimator=estimator)
    bounder = CellBounder(table, estimator, block=2, max_blocks=4)
    impossible = jnp.full((PIXELS,), 5.0)  # outside every cell's pixel range
    nan = jnp.full((PIXELS,), jnp.nan)
    bounds = jax.jit(bounder.bounds)
    for y in (impossible, nan):
        box = bounds(y, 0.01)
        assert np.isnan(np.asarray(box.lower)).all() and np.isnan(np.asarray(box.upper)).all()
    from guardian.reach import Grid
    from guardian.reach.value_function import ValueFunction
    from guardian.systems.taxi import taxi_system

    system = taxi_system()
    grid = Grid((-14.0, -1.5), (14.0, 1.5), (5, 5))
    value_fn = ValueFunction(grid, jnp.ones((5, 5)))
    guardian = GuardianFilter(system, value_fn, 5, 3)
    decision = jax.jit(guardian.step)(jax.jit(bounder.bounds)(impossible, 0.01), jnp.zeros(1))
    assert int(decision.fault) & FAULT_INVALID_STATE_SET


def test_the_table_is_cached_by_its_networks_and_settings(tmp_path):
    sensor, estimator = _camera(1), _estimator(1)
    first, cached = cached_cell_table("test", sensor, estimator, tmp_path, counts=(4, 4), **SETTINGS)
    again, cached_again = cached_cell_table("test", sensor, estimator, tmp_path, counts=(4, 4), **SETTINGS)
    other, cached_other = cached_cell_table("test", sensor, estimator, tmp_path, counts=(4, 5), **SETTINGS)
    assert (cached, cached_again, cached_other) == (False, True, False)
    assert other.num_cells == 20
    np.testing.assert_array_equal(first.observation_lower, again.observation_lower)
    np.testing.assert_array_equal(first.estimate_upper, again.estimate_upper)
    assert again.metadata["build_seconds"] > 0


@pytest.mark.slow  # full size; test_cell_ranges_hold_sampled_observations_and_estimates runs by default
def test_published_generator_cells_hold_a_million_sampled_images(shared_dir):
    generator = nn.load(shared_dir / "models" / "taxinet_gan_generator.nnet")
    estimator = nn.load(shared_dir / "models" / "TinyTaxiNet.nnet")
    sensor = SensorModel(generator, (-0.8, -0.8), (0.8, 0.8), (-4.5, 11.0), (-3.5, 13.0), 0.0, 1.0)
    table = build_cell_table(sensor, (4, 4), noise_splits=4, rounds=8, estimator=estimator)
    for seed in range(4):  # 4 x 250,000 (cell, z) points
        cells, states, noise = _sample_cells(table, sensor, jax.random.PRNGKey(seed), 250_000)
        _assert_cells_hold(table, sensor, estimator, cells, states, noise)
