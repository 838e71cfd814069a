"""Fuzzing the public API: random and adversarial inputs give a correct result or a clear ValueError,
never a crash, a hang, or a wrong-but-silent answer (above all: never an unchecked u_nominal)."""

import functools
import io
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from guardian.bounds import MonotoneBounder, check_observation
from guardian.filters import GuardianFilter
from guardian.nn import Dense, Network, ReLU
from guardian.reach import Grid, ValueFunction
from guardian.reach.value_function import range_min_table
from guardian.runtime import Guardian
from guardian.scenarios.scalar import observe, perfect_estimator
from guardian.sets import Box
from guardian.systems import scalar_system
from guardian.verify import CrownBounder

SYSTEM = scalar_system()
FUZZ = settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FUZZ_COMPILING = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# floats as an adversary would send them: ordinary, tiny, huge, infinite and NaN
wild = st.one_of(st.floats(-2.0, 2.0), st.floats(allow_nan=True, allow_infinity=True),
                 st.sampled_from([0.0, -0.0, 1e-30, -1e-30, 1e30, -1e30, math.inf, -math.inf, math.nan]))


def raw_box(lower, upper):
    """Returns a Box without validation, as one arrives from a bounder inside jit."""
    return Box.tree_unflatten(None, (jnp.asarray(lower, jnp.float32), jnp.asarray(upper, jnp.float32)))


@pytest.fixture(scope="module")
def filter_step(scalar_value_fn):
    """Returns the jitted GuardianFilter step on the scalar system's V."""
    return jax.jit(GuardianFilter(SYSTEM, scalar_value_fn).step)


@pytest.fixture(scope="module")
def runtime(scalar_value_fn):
    """Returns the runtime Guardian of the scalar system around the perfect estimator, ε = 0.1."""
    return Guardian(GuardianFilter(SYSTEM, scalar_value_fn), MonotoneBounder(perfect_estimator), eps=0.1,
                    observation_dim=1)


def assert_safe_decision(decision, value_fn, state_set=None):
    """Asserts the filter's contract: a finite control in U, and u_nominal passed only when
    Φ(X̄, u_nominal) >= 0 was computed, with no fault, and (for a valid X̄ on V's grid) soundly."""
    applied = float(decision.applied_control)
    assert np.isfinite(applied) and SYSTEM.control_lower <= applied <= SYSTEM.control_upper
    if not bool(decision.intervened):
        assert float(decision.phi_nominal) >= 0 and int(decision.fault) == 0
        if state_set is not None:  # soundness: every successor of X̄ under the passed control has V >= Φ
            states = np.linspace(np.asarray(state_set.lower), np.asarray(state_set.upper), 9)
            for d in (SYSTEM.disturbance.lower, SYSTEM.disturbance.upper):
                successors = jax.vmap(lambda s: SYSTEM.step(s, decision.applied_control, d))(jnp.asarray(states))
                values = np.asarray(jax.vmap(value_fn.interpolate)(successors))
                assert np.all(values >= float(decision.phi_nominal) - 1e-5)


# ----- Box -----------------------------------------------------------------------------------
@FUZZ
@given(st.lists(wild, min_size=1, max_size=3), st.lists(wild, min_size=1, max_size=3))
@example([math.nan], [0.0])
@example([1.0], [0.0])
@example([0.0, 0.0], [1.0])
def test_box_is_valid_or_refused(lower, upper):
    try:
        box = Box(np.array(lower), np.array(upper))
    except ValueError as error:
        assert "Box" in str(error)
        return
    assert bool(box.is_valid())
    lo, hi = np.asarray(box.lower), np.asarray(box.upper)
    assert not np.isnan(lo).any() and np.all(lo <= hi)
    assert bool(box.contains(np.where(np.isfinite(lo), lo, hi))) or not np.isfinite(lo).all()
    assert not bool(box.contains(np.full(lo.shape, np.nan)))


@FUZZ
@given(wild, wild, wild)
def test_traced_boxes_with_nan_are_never_valid_or_containing(lower, upper, point):
    box = raw_box([lower], [upper])
    valid = bool(jax.jit(lambda b: b.is_valid())(box))
    lo, hi = (np.where(np.abs(v) < np.finfo(np.float32).tiny, 0, v)[0]  # float32, subnormals flushed
              for v in (np.asarray(box.lower), np.asarray(box.upper)))
    assert valid == (not (np.isnan(lo) or np.isnan(hi)) and lo <= hi)
    inside = bool(jax.jit(lambda b, x: b.contains(x))(box, jnp.array([point], jnp.float32)))
    if math.isnan(point) or not valid:
        assert not inside


# ----- Grid and ValueFunction ---------------------------------------------------------------
grids = st.integers(1, 2).flatmap(lambda n: st.tuples(
    st.lists(st.floats(-5, 5), min_size=n, max_size=n), st.lists(st.floats(0.01, 5), min_size=n, max_size=n),
    st.lists(st.integers(2, 5), min_size=n, max_size=n), st.integers(0, 2**31 - 1)))


def make_value_fn(spec):
    lower, widths, shape, seed = spec
    grid = Grid(tuple(lower), tuple(l + w for l, w in zip(lower, widths)), tuple(shape))
    values = np.random.default_rng(seed).normal(size=grid.shape).astype(np.float32)
    return ValueFunction(grid, jnp.asarray(values))


@FUZZ_COMPILING
@given(grids, st.lists(wild, min_size=2, max_size=2))
@example((([0.0], [1.0], [2], 0)), [0.5, 0.5])  # one cell
@example((([0.0, 0.0], [1.0, 1.0], [2, 2], 1)), [math.nan, 0.5])
def test_interpolate_is_in_the_node_range_or_minus_infinity(spec, point):
    value_fn = make_value_fn(spec)
    x = jnp.asarray(point[: value_fn.grid.ndim], jnp.float32)
    value = float(jax.jit(value_fn.interpolate)(x))
    values = np.asarray(value_fn.values)
    if bool(value_fn.grid.box.contains(x)):
        assert values.min() - 1e-5 <= value <= values.max() + 1e-5
    else:
        assert value == -math.inf


@FUZZ_COMPILING
@given(grids, st.lists(st.tuples(wild, st.floats(0, 10)), min_size=2, max_size=2), st.integers(0, 1000))
@example((([0.0], [1.0], [2], 0)), [(0.2, 0.0), (0.0, 0.0)], 0)  # zero-width box in one cell
@example((([0.0], [1.0], [2], 0)), [(-1e30, 2e30), (0.0, 0.0)], 0)  # huge box
def test_min_over_box_is_exact_or_minus_infinity(spec, corners, seed):
    value_fn = make_value_fn(spec)
    n = value_fn.grid.ndim
    lower = np.array([c[0] for c in corners[:n]], np.float32)
    upper = (lower + np.array([c[1] for c in corners[:n]], np.float32)).astype(np.float32)
    box = raw_box(lower, upper)
    minimum = float(jax.jit(value_fn.min_over_box)(box))
    assert not math.isnan(minimum)
    if not bool(value_fn.grid.box.contains_box(box) & box.is_valid()):
        assert minimum == -math.inf
        return
    samples = np.random.default_rng(seed).uniform(lower, upper, (200, n)).astype(np.float32)
    points = np.concatenate([samples, [lower, upper]])
    sampled = np.asarray(jax.vmap(value_fn.interpolate)(jnp.asarray(points)))
    assert minimum <= sampled.min() + 1e-5  # a lower bound ...
    brute = [np.linspace(lower[d], upper[d], 1) if lower[d] == upper[d] else
             np.unique(np.concatenate([[lower[d], upper[d]], np.clip(value_fn.grid.coordinates(d), lower[d], upper[d])]))
             for d in range(n)]
    lattice = np.stack(np.meshgrid(*brute, indexing="ij"), -1).reshape(-1, n)
    exact = np.asarray(jax.vmap(value_fn.interpolate)(jnp.asarray(lattice, jnp.float32))).min()
    assert minimum == pytest.approx(exact, abs=1e-4)  # ... and the exact one


def test_bad_grids_and_values_are_refused():
    for args in [((0.0,), (0.0,), (3,)), ((0.0,), (1.0,), (1,)), ((math.nan,), (1.0,), (3,)),
                 ((0.0,), (math.inf,), (3,)), ((0.0, 0.0), (1.0,), (3,))]:
        with pytest.raises(ValueError, match="Grid"):
            Grid(*args)
    grid = Grid((0.0,), (1.0,), (5,))
    with pytest.raises(ValueError, match="shape"):  # fuzz finding: a mismatch interpolated silently
        ValueFunction(grid, jnp.zeros(4))
    with pytest.raises(ValueError, match="NaN"):  # fuzz finding: NaN values were accepted
        ValueFunction(grid, jnp.array([0.0, 1.0, np.nan, 1.0, 0.0]))


@pytest.fixture(scope="module")
def saved_value_fn(scalar_value_fn, tmp_path_factory):
    path = tmp_path_factory.mktemp("vf") / "v.npz"
    return scalar_value_fn.save(path), path.read_bytes()


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_corrupted_value_function_files_are_refused_or_identical(scalar_value_fn, saved_value_fn, tmp_path_factory,
                                                                 data):
    path, original = saved_value_fn
    blob = bytearray(original)
    kind = data.draw(st.sampled_from(["flip", "truncate", "garbage"]))
    if kind == "flip":
        for _ in range(data.draw(st.integers(1, 4))):
            blob[data.draw(st.integers(0, len(blob) - 1))] ^= data.draw(st.integers(1, 255))
    elif kind == "truncate":
        blob = blob[: data.draw(st.integers(0, len(blob) - 1))]
    else:
        blob = bytearray(data.draw(st.binary(max_size=256)))
    target = tmp_path_factory.mktemp("bad") / "v.npz"
    target.write_bytes(bytes(blob))
    try:
        loaded = ValueFunction.load(target, expected_config=scalar_value_fn.config)
    except ValueError as error:
        assert str(target) in str(error)
        return
    assert loaded.grid == scalar_value_fn.grid
    assert np.array_equal(np.asarray(loaded.values), np.asarray(scalar_value_fn.values))


def test_value_function_files_from_another_version_or_config_are_refused(scalar_value_fn, tmp_path):
    with np.load(scalar_value_fn.save(tmp_path / "v.npz")) as data:
        header, values = json.loads(str(data["header"])), np.asarray(data["values"])
    for change, message in [({"format_version": 99}, "version"), ({"format": "other"}, "not a value-function"),
                            ({"config": {"system": "taxi"}}, "hash")]:
        buffer = io.BytesIO()
        np.savez(buffer, values=values, header=json.dumps({**header, **change}))
        (tmp_path / "bad.npz").write_bytes(buffer.getvalue())
        with pytest.raises(ValueError, match=message):
            ValueFunction.load(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="another system or config"):
        ValueFunction.load(tmp_path / "v.npz", expected_config={"system": "taxi"})


# ----- GuardianFilter.step -------------------------------------------------------------------
@FUZZ
@given(wild, st.one_of(st.floats(0, 0.5), wild), wild)
@example(0.0, 0.0, 1.0)  # zero-width box
@example(-1e30, 2e30, 0.0)  # huge box
@example(math.nan, 0.1, 0.0)
@example(0.2, -0.1, math.nan)  # crossed bounds, NaN nominal
def test_filter_step_never_passes_an_unchecked_nominal(scalar_value_fn, filter_step, lower, width, u_nominal):
    state_set = raw_box([lower], [lower + width])
    decision = filter_step(state_set, jnp.float32(u_nominal))
    valid = bool(state_set.is_valid() & scalar_value_fn.grid.box.contains_box(state_set))
    assert_safe_decision(decision, scalar_value_fn, state_set if valid else None)
    if not valid:
        assert bool(decision.intervened) and int(decision.fault) != 0


CORRUPTED_STEP = jax.jit(lambda value_fn, state_set, u: GuardianFilter(SYSTEM, value_fn).step(state_set, u))


@FUZZ
@given(st.integers(0, 2**31 - 1), st.floats(0.0, 0.9), st.floats(-1.4, 1.3), st.floats(0, 0.2), st.floats(-1, 1))
def test_nan_in_the_value_function_never_passes_the_nominal_where_it_is_read(scalar_value_fn, seed, fraction, lower,
                                                                            width, u):
    values = np.array(scalar_value_fn.values)
    values[np.random.default_rng(seed).uniform(size=values.shape) < fraction] = np.nan
    # a value function corrupted in memory (construction refuses NaN): built without validation
    corrupted = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(scalar_value_fn),
                                             [jnp.asarray(values), jnp.asarray(range_min_table(values))])
    state_set = raw_box([lower], [lower + width])
    decision = CORRUPTED_STEP(corrupted, state_set, jnp.float32(u))
    applied = float(decision.applied_control)
    assert np.isfinite(applied) and SYSTEM.control_lower <= applied <= SYSTEM.control_upper
    if not bool(decision.intervened):  # Φ >= 0 was read from nodes that are all numbers
        successor = SYSTEM.enclose(state_set, decision.applied_control)
        coords = scalar_value_fn.grid.coordinates(0)
        touched = (coords >= float(successor.lower[0]) - scalar_value_fn.grid.spacing[0]) & \
                  (coords <= float(successor.upper[0]) + scalar_value_fn.grid.spacing[0])
        assert not np.isnan(values[touched]).any()
        assert float(decision.phi_nominal) >= 0


def test_filter_step_refuses_wrong_shapes_clearly(scalar_value_fn):
    safety_filter = GuardianFilter(SYSTEM, scalar_value_fn)
    with pytest.raises(ValueError, match="state_set must have"):  # fuzz finding: was a TypeError
        safety_filter.step(Box(jnp.zeros(2), jnp.ones(2)), 0.0)
    with pytest.raises(ValueError, match="u_nominal"):
        safety_filter.step(Box.point(0.0), jnp.zeros(2))


# ----- the runtime Guardian -------------------------------------------------------------------
@FUZZ
@given(st.lists(wild, min_size=0, max_size=3), wild)
@example([], 0.0)
@example([1e30], 1.0)
@example([-1e30], 1.0)
@example([math.inf], 0.0)
def test_runtime_step_never_crashes_nor_passes_unchecked(scalar_value_fn, runtime, observation, u_nominal):
    decision = runtime.step(np.array(observation), u_nominal)
    assert_safe_decision(decision, scalar_value_fn)
    bad = len(observation) != 1 or not np.isfinite(observation).all()
    if bad:
        assert bool(decision.intervened) and int(decision.fault) & 64


@FUZZ
@given(st.floats(-1.2, 0.99), st.floats(-0.1, 0.1), st.floats(-1, 1))
@example(-0.9, 0.1, -1.0)
@example(0.9, -0.1, 1.0)
def test_runtime_passes_the_nominal_only_when_safe_for_the_true_state(scalar_value_fn, runtime, x, bias, u_nominal):
    y = np.asarray(observe(jnp.array([x]))) + bias  # |bias| <= ε = 0.1
    decision = runtime.step(y, u_nominal)
    assert_safe_decision(decision, scalar_value_fn)
    if not bool(decision.intervened):  # X̄ holds x, so Φ >= 0 bounds V at the true successors
        for d in (-0.01, 0.01):
            successor = SYSTEM.step(jnp.array([x]), decision.applied_control, jnp.array([d]))
            assert float(scalar_value_fn.interpolate(successor)) >= -1e-6


# ----- state bounders -------------------------------------------------------------------------
def small_network(seed, nan_weight=False, scale=1.0):
    rng = np.random.default_rng(seed)
    w1, w2 = rng.normal(size=(4, 3)) * scale, rng.normal(size=(2, 4)) * scale
    if nan_weight:
        w1[rng.integers(4), rng.integers(3)] = np.nan
    layers = (Dense(jnp.asarray(w1, jnp.float32), jnp.asarray(rng.normal(size=4), jnp.float32)), ReLU(),
              Dense(jnp.asarray(w2, jnp.float32), jnp.asarray(rng.normal(size=2), jnp.float32)))
    return Network(layers, input_shape=(3,))


CROWN = jax.jit(lambda bounder, observation, eps: bounder.bounds(observation, eps))


@FUZZ
@given(st.integers(0, 2**31 - 1), st.lists(wild, min_size=3, max_size=3), wild, st.sampled_from([1e-3, 1.0, 1e3]))
@example(0, [0.0, 0.0, 0.0], 0.0, 1.0)  # zero eps: a point
@example(0, [0.0, 0.0, 0.0], 1e30, 1.0)  # huge eps
@example(0, [0.0, 0.0, 1.7e38], 0.0, 1e-3)  # a huge observation (1.7e38): finite bounds here, NaN for large weights
@example(0, [0.0, 0.0, 0.0], -3.2470318121067063e-41, 1e-3)  # a negative denormal: XLA reads it as -0
def test_crown_bounds_are_sound_or_unusable(seed, observation, eps, scale):
    bounder = CrownBounder(small_network(seed, scale=scale), jnp.zeros(2))
    y, eps = np.array(observation, np.float32), np.float32(eps)  # as the bounder sees them:
    eps = np.float32(0.0) if abs(eps) < np.finfo(np.float32).tiny else eps  # XLA on CPU flushes denormals
    box = CROWN(bounder, jnp.asarray(y), eps)
    lower, upper = np.asarray(box.lower), np.asarray(box.upper)
    if not (np.isfinite(lower).all() and np.isfinite(upper).all()):
        # unusable: the filter replaces a NaN box by the grid and an infinite one is off the grid
        assert not (np.isfinite(y).all() and np.isfinite(eps) and eps >= 0) or \
            np.abs(y).max() > 1e30 or abs(eps) > 1e30 or scale > 1
        return
    assert np.isfinite(y).all() and eps >= 0
    samples = y + np.random.default_rng(seed).uniform(-1, 1, (64, 3)).astype(np.float32) * eps
    outputs = np.asarray(jax.vmap(bounder.estimate)(jnp.asarray(samples, jnp.float32)))
    slack = 1e-4 * (1 + np.abs(outputs))
    assert np.all(outputs >= lower - slack) and np.all(outputs <= upper + slack)


def test_crown_bounder_refuses_bad_input_outside_jit():
    bounder = CrownBounder(small_network(0), jnp.zeros(2))
    for observation, eps in [([np.nan, 0, 0], 0.1), ([0, 0, 0], -0.1), ([0, 0], 0.1), ([0, 0, 0], np.nan)]:
        with pytest.raises(ValueError, match="CrownBounder"):
            bounder.bounds(np.array(observation, np.float32), eps)
    with pytest.raises(ValueError, match="estimator_error"):
        CrownBounder(small_network(0), jnp.array([np.nan, 0.0]))
    steep = CrownBounder(small_network(0, scale=1e3), jnp.zeros(2))  # large weights: CROWN overflows to NaN
    with pytest.raises(ValueError, match="CrownBounder.bounds: the crown bounds are NaN"):
        steep.bounds(np.array([0.0, 0.0, 1.7e38], np.float32), 0.0)
    with pytest.raises(ValueError, match="a NaN weight in the network"):
        CrownBounder(small_network(0, nan_weight=True), jnp.zeros(2)).bounds(np.zeros(3, np.float32), 0.1)


@pytest.mark.parametrize("seed", [0, 1])
@settings(max_examples=20, deadline=None)
@given(observation=st.floats(-1, 1), u_nominal=st.floats(-1, 1))
def test_nan_weights_never_let_the_nominal_pass(seed, observation, u_nominal):
    guardian = nan_weight_guardian(seed)
    decision = guardian.step(np.full(3, observation), u_nominal)
    assert bool(decision.intervened) and int(decision.fault) != 0
    assert np.isfinite(float(decision.applied_control))


@functools.lru_cache(maxsize=None)
def nan_weight_guardian(seed):
    """Returns the runtime Guardian around CROWN on a network with one NaN weight."""
    bounder = CrownBounder(small_network(seed, nan_weight=True), jnp.zeros(2))
    return Guardian(scalar_like_2d_filter(), bounder, eps=0.01, observation_dim=3)


def scalar_like_2d_filter():
    """Returns a GUARDIAN filter on a 2-D linear system (box safe set) with a one-cell-per-dim grid."""
    from guardian.systems.base import LinearSystem
    system = LinearSystem(sampling_time=0.1, control_lower=-1.0, control_upper=1.0,
                          disturbance=Box(-0.01 * jnp.ones(2), 0.01 * jnp.ones(2)),
                          A=np.eye(2), B=np.array([0.1, 0.1]), E=0.1 * np.eye(2), offset=np.zeros(2),
                          safe_box=Box(-jnp.ones(2), jnp.ones(2)))
    grid = Grid((-1.5, -1.5), (1.5, 1.5), (2, 2))
    return GuardianFilter(system, ValueFunction(grid, jnp.array([[-1.0, 0.5], [0.5, 1.0]])))


@FUZZ
@given(st.lists(wild, min_size=1, max_size=2), wild)
@example([0.5], -1.0)
@example([0.5], math.inf)
@example([3.4028235677973366e+38], 3.4028235677973366e+38)  # overflowed float32: now refused
def test_monotone_bounder_is_sound_and_the_boundary_check_is_clear(observation, eps):
    try:
        y, e = check_observation(observation, eps, observation_dim=1)
    except ValueError as error:
        assert "observation" in str(error) or "eps" in str(error)
        return
    box = MonotoneBounder(perfect_estimator).bounds(jnp.asarray(y, jnp.float32), jnp.float32(e))
    if not math.isfinite(e):
        return
    for offset in np.linspace(-1, 1, 11):  # every observation within ε maps into X̄
        x = perfect_estimator(jnp.asarray(y, jnp.float32) + jnp.float32(offset * e))
        assert bool(box.contains(x))
