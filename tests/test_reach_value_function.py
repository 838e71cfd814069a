import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from guardian.reach import Grid, ValueFunction
from guardian.reach.value_function import range_min_table
from guardian.sets import Box

GRID = Grid((-1.0, -2.0), (1.0, 2.0), (11, 21))


def random_values(seed=0):
    return jnp.asarray(np.random.default_rng(seed).normal(size=GRID.shape), dtype=jnp.float32)


def test_interpolation_is_exact_at_nodes_and_linear_along_edges():
    vf = ValueFunction(GRID, random_values())
    nodes = np.asarray(GRID.nodes())
    for i, j in [(0, 0), (3, 7), (10, 20), (5, 0)]:
        assert np.isclose(vf.interpolate(nodes[i, j]), vf.values[i, j], atol=1e-6)
    a, b = nodes[3, 7], nodes[4, 7]
    mid = vf.interpolate(0.25 * a + 0.75 * b)
    assert np.isclose(mid, 0.25 * vf.values[3, 7] + 0.75 * vf.values[4, 7], atol=1e-5)


def test_off_grid_and_nan_are_minus_infinity_never_nan():
    vf = ValueFunction(GRID, random_values())
    for x in ([1.01, 0.0], [0.0, -2.5], [np.nan, 0.0], [np.inf, 0.0]):
        v = vf.interpolate(jnp.array(x))
        assert np.isneginf(v), x
    assert np.isneginf(vf.min_over_box(Box(np.array([0.0, 0.0]), np.array([1.5, 0.5]))))
    nan_box = Box.tree_unflatten(None, (jnp.array([jnp.nan, 0.0]), jnp.array([0.5, 0.5])))
    assert np.isneginf(vf.min_over_box(nan_box))


box_min = jax.jit(lambda vf, box: vf.min_over_box(box))
small_box_min = jax.jit(lambda vf, box: vf.min_over_small_box(box, 4))
lattice_min = jax.jit(lambda vf, points: jnp.min(jax.vmap(vf.interpolate)(points)))

GRIDS = {1: Grid((-1.0,), (1.0,), (11,)), 2: GRID, 3: Grid((-1.0, -2.0, 0.0), (1.0, 2.0, 1.0), (5, 6, 7))}


def brute_force_min(vf, box):
    """Returns the min of the interpolant on a lattice holding the box's bounds and every node inside."""
    axes = [np.sort(np.concatenate([np.linspace(box.lower[i], box.upper[i], 41 if vf.grid.ndim < 3 else 9),
                                      np.clip(vf.grid.coordinates(i), box.lower[i], box.upper[i])]))
            for i in range(vf.grid.ndim)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, vf.grid.ndim)
    return float(lattice_min(vf, jnp.asarray(points, jnp.float32)))


@st.composite
def grid_and_box(draw):
    grid = GRIDS[draw(st.sampled_from([1, 2, 3]))]
    bounds = [sorted(draw(st.tuples(st.floats(lo, hi), st.floats(lo, hi))))
              for lo, hi in zip(grid.lower, grid.upper)]
    return grid, Box(np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds]))


@settings(max_examples=80, deadline=None)
@given(grid_and_box(), st.integers(0, 1000))
def test_box_minimum_is_exact_for_any_box(grid_box, seed):
    grid, box = grid_box
    values = np.random.default_rng(seed).normal(size=grid.shape).astype(np.float32)
    vf = ValueFunction(grid, jnp.asarray(values))
    brute = brute_force_min(vf, box)
    assert abs(float(box_min(vf, box)) - brute) < 1e-5
    exact, fits = small_box_min(vf, box)
    if np.all(np.asarray(box.width) <= 3 * np.asarray(grid.spacing)):
        assert bool(fits)  # a box of at most 3 cells always fits a 4-cell window
    if bool(fits):
        assert abs(float(exact) - brute) < 1e-5


def test_box_minimum_without_range_table_is_the_same(monkeypatch):
    """Grids too large for the range-minimum table take the dense interior minimum: same result."""
    vf = ValueFunction(GRID, random_values(3))
    boxes = [Box(np.array([-0.93, -1.7]), np.array([0.41, 1.2])), Box(np.array([0.1, 0.1]), np.array([0.12, 0.15]))]
    with_table = [float(vf.min_over_box(b)) for b in boxes]
    import guardian.reach.value_function as module
    monkeypatch.setattr(module, "TABLE_LIMIT", 0)
    no_table = ValueFunction(GRID, vf.values)
    assert no_table.range_minima is None
    assert [float(no_table.min_over_box(b)) for b in boxes] == with_table


def test_range_min_table_matches_brute_force():
    values = np.random.default_rng(1).normal(size=(11, 21)).astype(np.float32)
    table = range_min_table(values)
    assert table.shape == (4, 5, 11, 21)
    for k0, k1, i, j in [(0, 0, 3, 4), (2, 3, 1, 5), (3, 4, 2, 0), (1, 2, 9, 18)]:
        assert table[k0, k1, i, j] == values[i:i + 2**k0, j:j + 2**k1].min()


def test_save_load_roundtrip_and_integrity(tmp_path):
    vf = ValueFunction(GRID, random_values(), {"system": "test", "a": 1})
    path = vf.save(tmp_path / "v.npz")
    loaded = ValueFunction.load(path, expected_config={"system": "test", "a": 1})
    np.testing.assert_array_equal(np.asarray(loaded.values), np.asarray(vf.values))
    assert loaded.hash == vf.hash
    with pytest.raises(ValueError, match="another system or config"):
        ValueFunction.load(path, expected_config={"system": "other"})
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(ValueError, match="not a readable"):
        ValueFunction.load(corrupt)
    # flip bytes inside the stored values: the hash check must refuse it
    data = dict(np.load(path))
    data["values"] = data["values"] + 1.0
    np.savez(tmp_path / "edited.npz", **data)
    with pytest.raises(ValueError, match="hash"):
        ValueFunction.load(tmp_path / "edited.npz")


def test_grid_validation():
    with pytest.raises(ValueError):
        Grid((0.0,), (0.0,), (5,))
    with pytest.raises(ValueError):
        Grid((0.0,), (1.0,), (1,))
    with pytest.raises(ValueError):
        Grid((0.0, 1.0), (1.0,), (5,))


hull_of = jax.jit(lambda vf, box: vf.safe_hull(box))


@settings(max_examples=25, deadline=None)  # each random grid compiles anew
@given(grid_and_box(), st.integers(0, 1000), st.floats(-1.5, 1.5))
def test_safe_hull_holds_every_state_of_the_box_in_omega(grid_box, seed, offset):
    """Every sampled state of the box with V >= 0 lies in the hull, and the hull lies in the box."""
    grid, box = grid_box
    values = np.random.default_rng(seed).normal(size=grid.shape).astype(np.float32) + offset
    vf = ValueFunction(grid, jnp.asarray(values))
    hull = hull_of(vf, box)
    lower, upper = (np.asarray(b, np.float32) for b in (box.lower, box.upper))  # V's precision
    tiny = 1e-37  # XLA on CPU flushes float32 denormals to zero
    assert np.all(np.asarray(hull.lower) >= lower - tiny) and np.all(np.asarray(hull.upper) <= upper + tiny)
    points = np.concatenate([np.asarray(box.sample(jax.random.PRNGKey(seed), 2000)),
                             np.asarray(box.lower)[None], np.asarray(box.upper)[None]])
    safe = np.asarray(jax.vmap(vf.interpolate)(jnp.asarray(points))) >= 0
    assert np.all(np.asarray(jax.vmap(hull.contains)(jnp.asarray(points)))[safe])  # all points: one shape per grid


def test_safe_hull_drops_the_unsafe_part_and_keeps_a_box_without_safe_cells():
    grid = Grid((0.0,), (10.0,), (11,))
    vf = ValueFunction(grid, jnp.asarray(np.array([-1.0] * 5 + [1.0] * 6, np.float32)))  # V >= 0 from x = 5
    hull = vf.safe_hull(Box(np.array([1.0]), np.array([7.5])))
    assert float(hull.lower[0]) == pytest.approx(4.0, abs=1e-5)  # cell [3, 4] is all negative; [4, 5] is not
    assert float(hull.upper[0]) == pytest.approx(7.5)
    for unchanged in (Box(np.array([0.5]), np.array([2.5])), Box(np.array([12.0]), np.array([15.0]))):  # V < 0; off grid
        hull = vf.safe_hull(unchanged)
        assert float(hull.lower[0]) == unchanged.lower[0] and float(hull.upper[0]) == unchanged.upper[0]
    partly_off = vf.safe_hull(Box(np.array([6.0]), np.array([14.0])))
    assert float(partly_off.lower[0]) == 6.0 and float(partly_off.upper[0]) == pytest.approx(10.0, abs=1e-5)
