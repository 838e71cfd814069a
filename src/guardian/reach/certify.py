"""Certified invariance: Theorem 1's premise that {V >= c} is robustly control invariant, checked.

The DP (`guardian.reach.solver`) makes V consistent at the grid's nodes; the filter evaluates V's
multilinear interpolant everywhere. `certify` checks soundly, for the filter's own discrete-time f,
disturbance box D and interpolation, that every state of {V >= c} has a control of the lattice
under which every successor stays in {V >= c}:

* A grid cell meets {V >= c} iff its largest node value is >= c: on a cell the interpolant is a
  convex combination of the cell's nodes.
* A box (a cell, or a part of one) is certified at level c when some control u of the lattice has
  b = min of V over `system.enclose(box, u)` >= c: the enclosure holds f(s, u, d) for every s in
  the box and d in D, and the minimum is the interpolant's exact one (`ValueFunction.min_over_box`,
  or `min_over_small_box` on a block of nodes the enclosure fits in; -inf where it leaves the grid).
* A box that is not certified is bisected along every dimension, up to `max_splits` times, and is
  certified when each of its parts is. A part that misses {V >= c} needs nothing: a part lies in one
  grid cell, where the interpolant is multilinear in the part's own coordinates too (an affine
  change of variables per dimension), so its maximum m over the part is at one of the part's
  corners. Corner values are interpolated in float32 and raised by the rounding allowance
  VALUE_TOLERANCE · (1 + max |V|) before they are compared.

b and m do not depend on c, so one pass decides every level: a box fails at level c iff b < c <= m
and, where it was split, some part fails at c. The levels where some cell fails form a finite union
of intervals (lo, hi]; the smallest c >= 0 outside it is 0 or just above some hi (a value m). The
certificate reports 0 or hi + the rounding allowance (so that V - c, computed in float32, still has
{V >= c} as its 0-superlevel set) and computes the verdict at that c again directly.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from guardian.reach.solver import control_lattice, fitting_window, successor_boxes
from guardian.reach.value_function import ValueFunction, _corner_bits
from guardian.sets import Box
from guardian.systems.base import ControlAffineSystem

VALUE_TOLERANCE = 1e-6  # float32 rounding allowance on interpolated corner values, relative to 1 + max |V|
MAX_REPORTED = 20  # uncertified cells listed in a Certificate
CHUNK = 512  # boxes scored per compiled call


@dataclass(frozen=True)
class Certificate:
    """What `certify` found for {V >= 0} (cells, certified fraction) and the smallest level c >= 0
    at which {V >= c} certifies (None: no nonempty superlevel set does); `seconds` of wall time.

    `witness_lower`, `witness_upper` (W, n) and `witness_controls` (W, m) are the boxes and the control
    that certify them at level 0: together they cover the certified cells' part of {V >= 0}.
    """

    cells_checked: int  # grid cells that meet {V >= 0}
    cells_certified: int
    uncertified_cells: tuple  # up to MAX_REPORTED (lower, upper) pairs of uncertified cells
    level: float | None
    max_value: float  # the largest node value of V: {V >= c} is empty above it
    seconds: float
    num_controls: int
    max_splits: int
    witness_lower: np.ndarray = field(repr=False, compare=False)
    witness_upper: np.ndarray = field(repr=False, compare=False)
    witness_controls: np.ndarray = field(repr=False, compare=False)

    @property
    def cells_uncertified(self) -> int:
        """Returns the number of cells meeting {V >= 0} that no control certifies."""
        return self.cells_checked - self.cells_certified

    @property
    def certified_fraction(self) -> float:
        """Returns certified / checked cells (1.0 when {V >= 0} is empty)."""
        return self.cells_certified / self.cells_checked if self.cells_checked else 1.0

    @property
    def certified(self) -> bool:
        """Returns True where {V >= 0} itself is certified robustly control invariant."""
        return self.cells_uncertified == 0

    def summary(self) -> dict:
        """Returns the certificate's numbers as a JSON-able dict (no witness arrays)."""
        return {"certified": self.certified, "cells_checked": self.cells_checked,
                "cells_certified": self.cells_certified, "cells_uncertified": self.cells_uncertified,
                "certified_fraction": self.certified_fraction, "level": self.level,
                "max_value": self.max_value, "uncertified_cells": [list(map(list, c)) for c in self.uncertified_cells],
                "witness_boxes": int(self.witness_controls.shape[0]), "num_controls": self.num_controls,
                "max_splits": self.max_splits, "seconds": self.seconds}


@dataclass(frozen=True)
class _Layer:
    """The boxes of one bisection depth: bounds (N, n), best successor minimum b, its control,
    largest value m, and which boxes were split (their parts form the next layer, 2^n each, in order)."""

    lower: np.ndarray
    upper: np.ndarray
    best: np.ndarray
    control: np.ndarray
    top: np.ndarray
    split: np.ndarray


def _scorer(system: ControlAffineSystem, controls: jax.Array, window: int | None):
    """Returns (value_fn, lower, upper) ↦ (b, argmax control, corner maximum, every minimum exact) for
    boxes (B, n): the successor minima from `ValueFunction.min_over_small_box` with `window` cells per
    dimension (exact where the successor box fits; the last output says whether all did), or from
    `min_over_box` for window None."""
    def box_min(value_fn, box):
        if window is None:
            return value_fn.min_over_box(box), jnp.asarray(True)
        return value_fn.min_over_small_box(box, window)

    @jax.jit
    def score(value_fn, lower, upper):
        successors = successor_boxes(system, Box.tree_unflatten(None, (lower, upper)), controls)
        minima, fits = jax.vmap(jax.vmap(lambda lo, hi: box_min(value_fn, Box.tree_unflatten(None, (lo, hi)))))(
            successors.lower, successors.upper)
        corners = jax.vmap(lambda lo, hi: Box.tree_unflatten(None, (lo, hi)).vertices())(lower, upper)
        top = jnp.max(jax.vmap(jax.vmap(value_fn._interpolate_inside))(corners), axis=1)
        return jnp.max(minima, axis=1), controls[jnp.argmax(minima, axis=1)], top, jnp.all(fits)
    return score


def _score_all(scores, value_fn, lower, upper):
    """Returns (b, control, corner maximum) of every box as numpy arrays, in chunks of CHUNK (padded):
    `scores` = (windowed scorer, exact scorer), the exact one for a chunk where a successor box does
    not fit the window."""
    windowed, exact = scores
    chunk = np.zeros((CHUNK, lower.shape[1]), np.float32)
    shapes = jax.eval_shape(exact, value_fn, chunk, chunk)[:3]
    parts = [[np.zeros((0,) + r.shape[1:], r.dtype) for r in shapes]]  # so that no boxes give empty arrays
    for start in range(0, lower.shape[0], CHUNK):
        lo, hi = lower[start:start + CHUNK], upper[start:start + CHUNK]
        pad = CHUNK - lo.shape[0]
        lo, hi = (np.concatenate([a, np.repeat(a[:1], pad, axis=0)]) for a in (lo, hi))
        *result, fits = windowed(value_fn, lo, hi)
        if not bool(fits):
            *result, _ = exact(value_fn, lo, hi)
        parts.append([np.asarray(r)[:CHUNK - pad] for r in result])
    return [np.concatenate(p) for p in zip(*parts)]


def _window(system: ControlAffineSystem, value_fn: ValueFunction, controls, lower, upper) -> int | None:
    """Returns the cells per dimension that the successor boxes of the boxes (N, n) span (their
    `fitting_window`), or None where reading that block would cost more than `min_over_box`."""
    if lower.shape[0] == 0:
        return None
    boxes = successor_boxes(system, Box.tree_unflatten(None, (jnp.asarray(lower), jnp.asarray(upper))), controls)
    window = fitting_window(value_fn.grid, value_fn.values, boxes)
    return window if window + 2 < min(value_fn.grid.shape) else None


def _cells(value_fn: ValueFunction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Returns every grid cell's bounds (C, n) and largest node value (C,), float32."""
    grid = value_fn.grid
    values = np.asarray(value_fn.values, np.float32)
    cells = np.array(grid.shape) - 1
    top = np.full(tuple(cells), -np.inf, np.float32)
    for corner in _corner_bits(grid.ndim):
        top = np.maximum(top, values[tuple(slice(int(b), int(b + c)) for b, c in zip(corner, cells))])
    axes = [np.asarray(grid.coordinates(d), np.float32) for d in range(grid.ndim)]
    index = np.stack(np.meshgrid(*[np.arange(c) for c in cells], indexing="ij"), -1).reshape(-1, grid.ndim)
    lower = np.stack([axes[d][index[:, d]] for d in range(grid.ndim)], -1)
    upper = np.stack([axes[d][index[:, d] + 1] for d in range(grid.ndim)], -1)
    return lower, upper, top.ravel()


def _halves(lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Returns the 2^n parts of each box bisected along every dimension, (N · 2^n, n), parent-major."""
    middle = (0.5 * (lower + upper)).astype(np.float32)
    bits = _corner_bits(lower.shape[1]).astype(bool)[None]
    part_lower = np.where(bits, middle[:, None], lower[:, None])
    part_upper = np.where(bits, upper[:, None], middle[:, None])
    return part_lower.reshape(-1, lower.shape[1]), part_upper.reshape(-1, lower.shape[1])


def _tolerance(value_fn: ValueFunction) -> float:
    """Returns the rounding allowance VALUE_TOLERANCE · (1 + max |V|) in V's units."""
    return VALUE_TOLERANCE * (1.0 + float(np.max(np.abs(np.asarray(value_fn.values)))))


def _build_layers(score, value_fn, lower, upper, top, max_splits: int) -> list[_Layer]:
    """Returns the bisection tree of the cells, splitting every box that fails at some c >= 0."""
    tolerance = _tolerance(value_fn)
    best, control, _ = _score_all(score, value_fn, lower, upper)
    layers = []
    for depth in range(max_splits + 1):
        split = (top >= 0) & (best < top) if depth < max_splits else np.zeros(top.shape, bool)
        layers.append(_Layer(lower, upper, best, control, top, split))
        if not split.any():
            break
        lower, upper = _halves(lower[split], upper[split])
        best, control, corner_top = _score_all(score, value_fn, lower, upper)
        top = corner_top + np.float32(tolerance)
    return layers


def _fails(layers: list[_Layer], level: float) -> np.ndarray:
    """Returns, per cell, whether it fails at `level`: b < c <= m and (unsplit or a part fails)."""
    parts_fail = None
    for layer in reversed(layers):
        fails = (layer.best < level) & (level <= layer.top)
        if parts_fail is not None:
            some_part = np.zeros(layer.top.shape, bool)
            some_part[layer.split] = parts_fail.reshape(int(layer.split.sum()), -1).any(axis=1)
            fails &= ~layer.split | some_part
        parts_fail = fails
    return parts_fail


def _merge(intervals: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Returns the union of half-open intervals (lo, hi] as sorted disjoint ones."""
    merged = []
    for lo, hi in sorted(intervals):
        if merged and lo <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], hi))
        else:
            merged.append((lo, hi))
    return merged


def _failing_levels(layers: list[_Layer]) -> list[tuple[float, float]]:
    """Returns the levels c >= 0 at which some cell fails, as disjoint intervals (lo, hi]."""
    below = []  # failing levels of each box of the layer below, as lists of intervals
    for layer in reversed(layers):
        current, parts, width = [], iter(below), 2 ** layer.lower.shape[1]
        for b, m, split in zip(layer.best.tolist(), layer.top.tolist(), layer.split.tolist()):
            own = [(b, m)] if b < m and m >= 0 else []
            if split:
                children = [iv for _ in range(width) for iv in next(parts)]
                own = [(max(b, lo), min(m, hi)) for lo, hi in _merge(children) if max(b, lo) < min(m, hi)]
            current.append(own)
        below = current
    return _merge([iv for cell in below for iv in cell if iv[1] >= 0])


def _smallest_level(failing: list[tuple[float, float]], step: float) -> float:
    """Returns the smallest c >= 0 outside every failing interval (lo, hi], where c is 0 or an
    interval's hi + `step` (sorted disjoint intervals)."""
    level = 0.0
    for lo, hi in failing:
        if lo < level <= hi:
            level = float(np.float32(hi + step))
    return level


def _witness(layers: list[_Layer], certified: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Returns the boxes (W, n) × 2 and controls (W, m) that certify the `certified` cells at level 0."""
    lowers, uppers, controls = [], [], []
    reached = certified
    for depth, layer in enumerate(layers):
        direct = reached & (layer.best >= 0)
        lowers.append(layer.lower[direct])
        uppers.append(layer.upper[direct])
        controls.append(layer.control[direct])
        if depth + 1 < len(layers):
            through = reached & ~direct & (layer.top >= 0)  # certified by its parts
            reached = np.repeat(through[layer.split], 2 ** layer.lower.shape[1])
    return np.concatenate(lowers), np.concatenate(uppers), np.concatenate(controls)


def certify(value_fn: ValueFunction, system: ControlAffineSystem, num_controls: int = 21,
            max_splits: int = 3) -> Certificate:
    """Returns the Certificate of {V >= 0}'s robust control invariance under `system` (controls:
    the lattice of `num_controls` from u_lo to u_hi), and the smallest certified level c >= 0."""
    if value_fn.grid.ndim != system.state_dim:
        raise ValueError(f"certify: grid has {value_fn.grid.ndim} dimensions, system has {system.state_dim}")
    if max_splits < 0:
        raise ValueError(f"certify: max_splits must be >= 0, got {max_splits}")
    start = time.perf_counter()
    lower, upper, top = _cells(value_fn)
    meets = top >= 0
    controls = control_lattice(system, num_controls)
    window = _window(system, value_fn, controls, lower[meets], upper[meets])
    exact = _scorer(system, controls, None)
    scores = (exact if window is None else _scorer(system, controls, window), exact)
    layers = _build_layers(scores, value_fn, lower[meets], upper[meets], top[meets], max_splits)
    failing_at_zero = _fails(layers, 0.0)
    max_value = float(np.max(np.asarray(value_fn.values)))
    level = _smallest_level(_failing_levels(layers), _tolerance(value_fn))
    if level > max_value:
        level = None  # only the empty set is left
    elif _fails(layers, level).any():
        raise RuntimeError(f"certify: level {level} was found failure-free but a cell fails there")
    witness = _witness(layers, ~failing_at_zero)
    uncertified = [(tuple(map(float, lo)), tuple(map(float, hi)))
                   for lo, hi in zip(layers[0].lower[failing_at_zero][:MAX_REPORTED],
                                     layers[0].upper[failing_at_zero][:MAX_REPORTED])]
    return Certificate(int(meets.sum()), int((~failing_at_zero).sum()), tuple(uncertified), level, max_value,
                       time.perf_counter() - start, num_controls, max_splits, *witness)


def with_certificate(value_fn: ValueFunction, system: ControlAffineSystem, num_controls: int = 21,
                     max_splits: int = 3) -> ValueFunction:
    """Returns `value_fn` with the summary of its `certify` Certificate in metadata["certificate"]."""
    certificate = certify(value_fn, system, num_controls, max_splits)
    return ValueFunction(value_fn.grid, value_fn.values, value_fn.config,
                         {**value_fn.metadata, "certificate": certificate.summary()})


def certificate_record(value_fn: ValueFunction) -> dict:
    """Returns what V's certificate (metadata["certificate"]) says, for metrics.json: certified (None
    without a certificate), certified fraction, cells checked and certified, level c."""
    summary = value_fn.metadata.get("certificate")
    if summary is None:
        return {"certified": None, "certified_fraction": None, "cells_checked": None, "cells_certified": None,
                "level": None}
    return {key: summary[key] for key in ("certified", "certified_fraction", "cells_checked", "cells_certified",
                                          "level")}


def uncertified_message(value_fn: ValueFunction) -> str | None:
    """Returns why Theorem 1's premise that {V >= 0} is robustly control invariant is not checked for
    V (no certificate, or one that does not certify), or None where V's certificate certifies it."""
    record = certificate_record(value_fn)
    if record["certified"] is None:
        return "V carries no invariance certificate (guardian.reach.with_certificate checks {V >= 0})"
    if record["certified"]:
        return None
    level = "no level c certifies" if record["level"] is None else f"{{V >= {record['level']:.4g}}} certifies"
    return (f"{{V >= 0}} is NOT certified robustly control invariant: {record['cells_certified']} of "
            f"{record['cells_checked']} cells meeting it certified (fraction {record['certified_fraction']:.4f}); "
            f"{level}")
