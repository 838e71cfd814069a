"""Value functions on grids: multilinear interpolation, exact box minimum, save/load with a hash."""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from guardian.files import write_atomic
from guardian.reach.grid import Grid
from guardian.sets import Box

FORMAT_VERSION = 1
OFF_GRID_VALUE = -jnp.inf  # the value of any point or box that is not inside the grid


def content_hash(values: np.ndarray, grid: Grid, config: dict) -> str:
    """Returns the SHA-256 of the values, grid and config (hex)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(values, dtype=np.float32).tobytes())
    h.update(json.dumps({"grid": grid.as_dict(), "config": config}, sort_keys=True).encode())
    return h.hexdigest()


TABLE_LIMIT = 2**25  # most entries of a range-minimum table; above it, the interior minimum is dense
_NODE_TOLERANCE = 1e-6  # grid cells: nodes this close outside a box count as inside (conservative)


def range_min_table(values):
    """Returns the n-D sparse table of block minima, shape (K_1, ..., K_n) + values.shape.

    T[k_1, ..., k_n][i_1, ..., i_n] = min of values over the block i_d ≤ j_d < i_d + 2^k_d (clamped at
    the grid's end), K_d = floor(log2 N_d) + 1; any range of nodes is the union of 2^n such blocks.
    Built with numpy for concrete values, with jax.numpy for traced ones.
    """
    xp = jnp if isinstance(values, jax.core.Tracer) else np
    table = values
    for d, size in enumerate(values.shape):
        axis = 2 * d  # d level axes come first, then the data axes
        levels = [table]
        for k in range(1, int(np.log2(size)) + 1):
            shifted = xp.take(levels[-1], xp.minimum(xp.arange(size) + 2 ** (k - 1), size - 1), axis=axis)
            levels.append(xp.minimum(levels[-1], shifted))
        table = xp.stack(levels, axis=d)
    return table


@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True)
class ValueFunction:
    """V on a grid: `values` has shape grid.shape; `config` records what made it (JSON-able).

    `metadata` (JSON-able) records how the making went (the solver's report, the invariance
    certificate): saved and loaded with V, but not part of its identity (hash, equality, cache key).

    `values` must have shape grid.shape and hold no NaN (checked when concrete; ValueError).
    The interpolant is multilinear between nodes. Outside the grid V is OFF_GRID_VALUE (-inf):
    a state without a value is unsafe. `range_minima` is `range_min_table(values)`, built once
    when the values are concrete and the table has at most TABLE_LIMIT entries (else None).
    """

    grid: Grid
    values: jax.Array
    config: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict, compare=False)
    range_minima: jax.Array | None = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        values = self.values
        if isinstance(values, (np.ndarray, jax.Array)) and not isinstance(values, jax.core.Tracer):
            if tuple(values.shape) != self.grid.shape:
                raise ValueError(f"ValueFunction: values must have the grid's shape {self.grid.shape}, "
                                 f"got {tuple(values.shape)}")
            if np.isnan(np.asarray(values)).any():
                raise ValueError("ValueFunction: values contain NaN")
            if self.range_minima is None and self._table_size() <= TABLE_LIMIT:
                object.__setattr__(self, "range_minima", range_min_table(np.asarray(values, np.float32)))

    def _table_size(self) -> int:
        shape = np.array(self.grid.shape)
        return int(np.prod(np.floor(np.log2(shape)) + 1) * np.prod(shape))

    def tree_flatten(self):
        return (self.values, self.range_minima), (self.grid, json.dumps(self.config, sort_keys=True),
                                                  json.dumps(self.metadata, sort_keys=True))

    @classmethod
    def tree_unflatten(cls, aux, children):  # no validation: leaves may be tracers or placeholders
        grid, config, metadata = aux
        value_fn = object.__new__(cls)
        for name, value in zip(("grid", "values", "config", "metadata", "range_minima"),
                               (grid, children[0], json.loads(config), json.loads(metadata), children[1])):
            object.__setattr__(value_fn, name, value)
        return value_fn

    def __hash__(self):  # used only as a jit static argument fallback
        return hash((self.grid, self.hash))

    @property
    def hash(self) -> str:
        """Returns the content hash of values, grid and config."""
        return content_hash(np.asarray(self.values), self.grid, self.config)

    def shifted(self, offset: float) -> "ValueFunction":
        """Returns V + offset on the same grid, its config recording the total offset: for
        offset = -c its 0-superlevel set is {V >= c} (up to float32 rounding of the values)."""
        total = float(self.config.get("shifted_by", 0.0)) + float(offset)
        values = jnp.asarray(self.values) + jnp.asarray(offset, self.values.dtype)
        return ValueFunction(self.grid, values, {**self.config, "shifted_by": total}, self.metadata)

    # ----- evaluation ---------------------------------------------------------------------
    def _interpolate_inside(self, x: jax.Array) -> jax.Array:
        """Returns the multilinear interpolant at x (shape (n,)), x clipped into the grid."""
        lower = jnp.asarray(self.grid.lower, dtype=self.values.dtype)
        spacing = jnp.asarray(self.grid.spacing, dtype=self.values.dtype)
        shape = np.array(self.grid.shape)
        position = (x - lower) / spacing
        index = jnp.clip(jnp.floor(position), 0, shape - 2).astype(jnp.int32)
        frac = jnp.clip(position - index, 0.0, 1.0)
        corners = _corner_bits(self.grid.ndim)
        node_values = self.values[tuple((index[None, :] + corners).T)]
        weights = jnp.prod(jnp.where(corners == 1, frac, 1.0 - frac), axis=1)
        return jnp.sum(weights * node_values)

    def interpolate(self, x: jax.Array) -> jax.Array:
        """Returns V(x) for x of shape (n,): multilinear inside the grid, -inf outside or at NaN."""
        x = jnp.asarray(x, dtype=self.values.dtype)
        inside = self.grid.box.contains(x)
        return jnp.where(inside, self._interpolate_inside(jnp.nan_to_num(x)), OFF_GRID_VALUE)

    def _clamped(self, box: Box):
        """Returns (inside, lower, upper): the box's bounds, the grid's first node where the box is
        not a valid box inside the grid (its minimum is then discarded)."""
        dtype = self.values.dtype
        g0 = jnp.asarray(self.grid.lower, dtype)
        inside = self.grid.box.contains_box(box) & box.is_valid()
        lower = jnp.where(inside, jnp.asarray(box.lower, dtype), g0)
        upper = jnp.where(inside, jnp.asarray(box.upper, dtype), g0)
        return inside, lower, upper

    def min_over_box(self, box: Box) -> jax.Array:
        """Returns min over x in `box` of the interpolant, exactly; -inf if the box leaves the grid.

        The interpolant is multilinear on each cell, so its minimum over the box is attained at a
        node inside the box or on the box's boundary. The nodes inside come from the range-minimum
        table (2^n lookups); on each of the 2n faces the interpolant is the multilinear interpolant
        of the (n−1)-D slab interpolated between the two node layers around the face, minimized
        densely over that slab (`_tensor_min`). Cost: O(sum of the faces' slab sizes), any box width.
        """
        inside, lower, upper = self._clamped(box)
        faces = []
        for d in range(self.grid.ndim):
            others = np.array([j for j in range(self.grid.ndim) if j != d], dtype=int)

            def face(bound, d=d, others=others):  # the two faces normal to d, vmapped: one program for both
                slab = self._layer(self.values, d, bound, self.grid.lower[d], self.grid.spacing[d])
                return _tensor_min(slab, np.array(self.grid.lower)[others], lower[others], upper[others],
                                   np.array(self.grid.spacing)[others])
            faces.append(jnp.min(jax.vmap(face)(jnp.stack([lower[d], upper[d]]))))
        value = jnp.minimum(jnp.min(jnp.stack(faces)), self._interior_min(lower, upper))
        return jnp.where(inside, value, OFF_GRID_VALUE)

    def min_over_boxes(self, boxes: Box) -> jax.Array:
        """Returns `min_over_box` for a batch of boxes (leaves (B, n)), shape (B,)."""
        return jax.vmap(self.min_over_box)(boxes)

    def min_over_small_box(self, box: Box, window: int) -> tuple[jax.Array, jax.Array]:
        """Returns (exact box minimum, True) when the box spans at most `window` cells per
        dimension, else (a value, False); -inf off the grid (and counts as fitting).

        Reads only a block of window + 2 nodes per dimension, (window + 4)^n values: the dynamic
        program uses it for the successor boxes of single nodes, which it knows fit.
        """
        inside, lower, upper = self._clamped(box)
        g0 = np.array(self.grid.lower)
        h = np.array(self.grid.spacing)
        shape = np.array(self.grid.shape)
        size = np.minimum(shape, window + 2)
        start = jnp.clip(jnp.floor((lower - g0) / h).astype(jnp.int32), 0, shape - size)
        block_lo = g0 + start * h
        fits = jnp.all(upper <= g0 + (start + size - 1) * h + 1e-6 * h)
        block = jax.lax.dynamic_slice(self.values, tuple(start), tuple(int(n) for n in size))
        value = _tensor_min(block, block_lo, lower, upper, h)
        return jnp.where(inside, value, OFF_GRID_VALUE), fits | ~inside

    def safe_hull(self, box: Box) -> Box:
        """Returns a box holding every state of `box` in Ω* = {V >= 0} (sound, grid-aligned).

        A grid cell whose nodes all have V < 0 has V < 0 throughout (the interpolant is a convex
        combination of its nodes), and off the grid V = -inf, so box ∩ Ω* lies in the bounding box
        of the cells that meet `box` and have a node with V >= 0; the result is that bounding box
        intersected with `box` (padded outward by 1e-6 cells). Where no such cell exists (also for
        a box off the grid or invalid), `box` is returned unchanged. Cost: one masked pass over the
        grid's cells.
        """
        dtype = self.values.dtype
        g0 = jnp.asarray(self.grid.lower, dtype)
        h = jnp.asarray(self.grid.spacing, dtype)
        cells = np.array(self.grid.shape) - 1
        safe = jnp.zeros(tuple(int(c) for c in cells), bool)
        for corner in _corner_bits(self.grid.ndim):  # a cell is safe if any of its nodes is
            safe = safe | (self.values[tuple(slice(int(b), int(b + c)) for b, c in zip(corner, cells))] >= 0)
        lower, upper = jnp.asarray(box.lower, dtype), jnp.asarray(box.upper, dtype)
        first = jnp.clip(jnp.floor((lower - g0) / h), 0, cells - 1).astype(jnp.int32)
        last = jnp.clip(jnp.ceil((upper - g0) / h) - 1, 0, cells - 1).astype(jnp.int32)
        last = jnp.maximum(last, first)
        meets = _outer_and([(jnp.arange(n) >= first[d]) & (jnp.arange(n) <= last[d]) for d, n in enumerate(cells)])
        keep = meets & safe
        hull_lo, hull_hi = [], []
        for d, n in enumerate(cells):
            along = jnp.any(keep, axis=tuple(j for j in range(self.grid.ndim) if j != d))
            i_min = jnp.argmax(along)
            i_max = n - 1 - jnp.argmax(along[::-1])
            hull_lo.append(g0[d] + (i_min - _NODE_TOLERANCE) * h[d])
            hull_hi.append(g0[d] + (i_max + 1 + _NODE_TOLERANCE) * h[d])
        overlaps = jnp.all((lower <= g0 + cells * h) & (upper >= g0)) & box.is_valid()
        found = jnp.any(keep) & overlaps
        new_lower = jnp.where(found, jnp.maximum(lower, jnp.stack(hull_lo)), lower)
        new_upper = jnp.where(found, jnp.minimum(upper, jnp.stack(hull_hi)), upper)
        return Box.tree_unflatten(None, (new_lower, new_upper))

    @staticmethod
    def _layer(array, axis: int, coordinate, origin: float, spacing: float):
        """Returns `array` interpolated along `axis` at `coordinate` (one dimension fewer)."""
        position = (coordinate - origin) / spacing
        index = jnp.clip(jnp.floor(position), 0, array.shape[axis] - 2).astype(jnp.int32)
        frac = jnp.clip(position - index, 0.0, 1.0).astype(array.dtype)
        pair = jax.lax.dynamic_slice_in_dim(array, index, 2, axis=axis)
        below, above = (jnp.squeeze(p, axis) for p in jnp.split(pair, 2, axis=axis))
        return (1 - frac) * below + frac * above

    def _interior_min(self, lower, upper) -> jax.Array:
        """Returns the minimum of the node values inside [lower, upper] (+inf if there are none)."""
        g0 = np.array(self.grid.lower)
        h = np.array(self.grid.spacing)
        shape = np.array(self.grid.shape)
        first = jnp.clip(jnp.ceil((lower - g0) / h - _NODE_TOLERANCE), 0, shape - 1).astype(jnp.int32)
        last = jnp.clip(jnp.floor((upper - g0) / h + _NODE_TOLERANCE), 0, shape - 1).astype(jnp.int32)
        empty = jnp.any(first > last)
        if self._table_size() > TABLE_LIMIT:  # no table: the dense masked minimum over the grid
            keep = _outer_and([(jnp.arange(n) >= first[d]) & (jnp.arange(n) <= last[d]) for d, n in enumerate(shape)])
            return jnp.min(jnp.where(keep, self.values, jnp.inf))
        table = jnp.asarray(self.range_minima if self.range_minima is not None else range_min_table(self.values))
        length = jnp.maximum(last - first + 1, 1)
        level = 31 - jax.lax.clz(length)  # floor(log2 length): the largest block that fits, < K_d
        starts = jnp.stack([first, jnp.maximum(last - jnp.left_shift(1, level) + 1, first)])  # (2, n)
        picks = jnp.where(_corner_bits(len(shape)).astype(bool), starts[1], starts[0])  # (2^n, n)
        strides = np.cumprod((table.shape + (1,))[:0:-1])[::-1]  # of the flattened table, (2n,)
        index = level @ strides[:len(shape)] + picks @ strides[len(shape):]  # (2^n,), in bounds
        values = table.reshape(-1).at[index].get(mode="promise_in_bounds")
        return jnp.where(empty, jnp.inf, jnp.min(values))

    # ----- persistence --------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Writes values, grid, config and hash to `path` (.npz, atomically); returns the path."""
        header = {
            "format": "guardian.ValueFunction",
            "format_version": FORMAT_VERSION,
            "grid": self.grid.as_dict(),
            "config": self.config,
            "metadata": self.metadata,
            "hash": self.hash,
        }
        buffer = io.BytesIO()
        np.savez(buffer, values=np.asarray(self.values, dtype=np.float32), header=json.dumps(header))
        return write_atomic(path, buffer.getvalue())

    @classmethod
    def load(cls, path: str | Path, expected_config: dict | None = None) -> "ValueFunction":
        """Returns the value function stored at `path`; raises ValueError if the file is corrupt,
        of another format version, fails its hash, or (given `expected_config`) was made by
        another config."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                header = json.loads(str(data["header"]))
                values = np.asarray(data["values"])
        except Exception as error:  # zipfile, KeyError, JSON errors alike: one clear message
            raise ValueError(f"{path}: not a readable value-function file ({error})") from error
        if header.get("format") != "guardian.ValueFunction":
            raise ValueError(f"{path}: not a value-function file")
        if header.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{path}: format version {header.get('format_version')} is not "
                             f"supported (expected {FORMAT_VERSION}); rebuild it")
        grid = Grid(**header["grid"])
        if values.shape != grid.shape:
            raise ValueError(f"{path}: values of shape {values.shape} do not match grid {grid.shape}")
        if content_hash(values, grid, header["config"]) != header["hash"]:
            raise ValueError(f"{path}: content hash mismatch (file corrupted or edited)")
        if expected_config is not None and _canonical(expected_config) != _canonical(header["config"]):
            raise ValueError(f"{path}: made for another system or config:\n  file: "
                             f"{header['config']}\n  expected: {expected_config}")
        return cls(grid, jnp.asarray(values), header["config"], header.get("metadata", {}))


def _canonical(config: dict) -> str:
    return json.dumps(config, sort_keys=True, default=str)


def _tensor_min(block, block_lo, lower, upper, spacing) -> jax.Array:
    """Returns the min over [lower, upper] of the multilinear interpolant of the node array `block`
    (first node at block_lo, node spacing `spacing`; every shape (m,) for an m-D block).

    Per dimension the candidates are the box's two bounds and the block's nodes inside the box;
    processing one dimension at a time (multilinear interpolation is separable), each bound's
    values come from the two node layers around it and the nodes' values are the layers
    themselves, so the tensor product of candidates is built densely, without gathers, and the
    nodes outside the box are masked out at the end. Exact when the block holds the box.
    """
    result, masks = block, []
    for d in range(block.ndim):
        layer = lambda b, d=d, result=result: ValueFunction._layer(result, d, b, block_lo[d], spacing[d])
        bounds = jnp.moveaxis(jax.vmap(layer)(jnp.stack([lower[d], upper[d]])), 0, d)  # both bounds' layers
        nodes = block_lo[d] + jnp.arange(block.shape[d], dtype=block.dtype) * spacing[d]
        masks.append(jnp.concatenate([jnp.ones(2, bool), (nodes >= lower[d]) & (nodes <= upper[d])]))
        result = jnp.concatenate([bounds, result], axis=d)
    return jnp.min(jnp.where(_outer_and(masks), result, jnp.inf))


def _outer_and(masks: list) -> jax.Array:
    """Returns the n-D mask that is True where every 1-D mask (one per dimension) is True."""
    keep = jnp.ones((), bool)
    for d, mask in enumerate(masks):
        keep = keep & mask.reshape([-1 if j == d else 1 for j in range(len(masks))])
    return keep


def _corner_bits(n: int) -> np.ndarray:
    """Returns the 2^n corners of the unit n-cube as rows of 0/1 offsets, shape (2^n, n)."""
    return (np.arange(2**n)[:, None] >> np.arange(n)[None, :]) & 1
