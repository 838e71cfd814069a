"""The verifier's rules per operator kind, each owning its interval, linear-relaxation, backward and MILP rules.

The layers of `guardian.nn` own their forward pass; `rule(layer)` gives the object that owns the rest,
the way auto_LiRPA's Bound* operators do:
- `LinearRule` (Dense, Conv2d, Add, Concat, pooling by averages, ...): interval arithmetic in
  center/radius form, coefficients mapped back through the transposed linear map, and MILP rows
  out - Σ J_j in_j = offset with J_j the layer's (exact, dense) Jacobian in input j;
- `ActivationRule` (ReLU, LeakyReLU, Sigmoid, Tanh, Clip, Softplus, Elu; elementwise, monotone):
  [f(l), f(u)], the relaxation of `relaxations.RELAXATIONS` with optional slopes α for the unstable
  ReLU-type neurons (any α in [negative slope, 1] gives a valid lower line) and, for ReLU-type layers,
  the big-M MILP encoding;
- `MaxPoolRule`: [f(l), f(u)], the DeepPoly/CROWN relaxation of max by the window input with the
  largest lower bound (`relaxations.max_pool_relaxation`), and the standard MILP encoding of max.

A backward pass carries linear lower bounds of objective rows, coefficients (r, *node shape); the
relaxation's lower line serves where a coefficient is positive and its upper line where negative.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from guardian.nn.network import Activation, Dense, LeakyReLU, LinearLayer, MaxPool2d, ReLU
from guardian.verify.linear_bounds import transpose_inputs, transpose_linear
from guardian.verify.relaxations import RELAXATIONS, max_pool_relaxation

RELU_TYPES = (ReLU, LeakyReLU)


class Relaxation(NamedTuple):
    """Lines lower_slope x + lower_intercept <= f(x) <= upper_slope x + upper_intercept on the input bounds.

    Each array has the layer's input shape (activations) or output shape (max pooling), with a leading
    row axis (r, ...) when the slopes are per objective row; `choice` (max pooling) is the one-hot
    window input (*output shape, window) that x stands for.
    """

    lower_slope: jax.Array
    lower_intercept: jax.Array
    upper_slope: jax.Array
    upper_intercept: jax.Array
    choice: jax.Array | None = None

    def halves(self) -> tuple:
        """Returns (slope mean, slope half-gap, intercept mean, intercept half-gap): a linear bound with coefficient C
        takes the lower line where C > 0 and the upper one where C < 0, C s_sel = C s_mean + |C| s_gap."""
        return (0.5 * (self.lower_slope + self.upper_slope), 0.5 * (self.lower_slope - self.upper_slope),
                0.5 * (self.lower_intercept + self.upper_intercept), 0.5 * (self.lower_intercept - self.upper_intercept))


def negative_slope(layer) -> float:
    """Returns the slope of a ReLU-type activation below 0 (0 for ReLU)."""
    return layer.negative_slope if isinstance(layer, LeakyReLU) else 0.0


def _trailing_sum(array, ndim: int):
    """Returns the sum of `array` (*lead, *shape) over its trailing `ndim` axes: (*lead,)."""
    return jnp.sum(array, axis=tuple(range(array.ndim - ndim, array.ndim))) if ndim else array


def _contract(coeffs, values, ndim: int):
    """Returns Σ over the trailing `ndim` axes of coeffs (r, *shape) * values ((*shape) or (r, *shape)): (r,)."""
    if jnp.ndim(values) <= ndim:  # one value per entry: a matrix-vector product
        return jnp.tensordot(coeffs, jnp.broadcast_to(values, coeffs.shape[coeffs.ndim - ndim:]), axes=ndim)
    return _trailing_sum(coeffs * values, ndim)


def _through_lines(relaxation: Relaxation, coeffs, ndim: int):
    """Returns (coefficients, constant): the lower bound of coeffs (r, *shape) · f(x) as coefficients of x plus a constant (r,).

    The lower line serves where a coefficient is positive and the upper one where negative; in mean/half-gap form
    (`Relaxation.halves`) no array of selected lines per row is formed.
    """
    magnitude = jnp.abs(coeffs)
    slope_mean, slope_gap, intercept_mean, intercept_gap = relaxation.halves()
    const = _contract(coeffs, intercept_mean, ndim) + _contract(magnitude, intercept_gap, ndim)
    return coeffs * slope_mean + magnitude * slope_gap, const


def _map_rows(fn, *forms):
    """Returns fn applied to every row of the forms (n + 1, *shape_j): a form (n + 1, *out_shape)."""
    return jax.vmap(fn)(*forms)


def _scale(slope, lower_form, upper_form):
    """Returns slope⁺ L + slope⁻ U: a lower form of slope * z for L <= z <= U elementwise (an upper one with L, U swapped)."""
    return jnp.maximum(slope, 0.0) * lower_form + jnp.minimum(slope, 0.0) * upper_form


def _through_relaxation(relaxation: Relaxation, lower_form, upper_form):
    """Returns the (lower, upper) forms of f(z) from forms L <= z <= U and f's relaxation."""
    lower = _scale(relaxation.lower_slope, lower_form, upper_form).at[-1].add(relaxation.lower_intercept)
    upper = _scale(relaxation.upper_slope, upper_form, lower_form).at[-1].add(relaxation.upper_intercept)
    return lower, upper


@jax.jit
def _linear_jacobians(layer: LinearLayer, zeros: list) -> tuple:
    """Returns the Jacobians of `layer`'s linear part at `zeros` (its inputs), one program per layer structure."""
    return jax.jacfwd(layer.linear, argnums=tuple(range(len(zeros))))(*zeros)


def _jacobians(layer: LinearLayer, in_shapes) -> list[np.ndarray]:
    """Returns the Jacobian of `layer`'s linear part in each input, (out size, in size) float64."""
    zeros = [jnp.zeros(shape, jnp.float32) for shape in in_shapes]
    jacobians = _linear_jacobians(layer, zeros)
    out_size = math.prod(jax.eval_shape(layer.linear, *zeros).shape)
    return [np.asarray(j, np.float64).reshape(out_size, -1) for j in jacobians]


class Rows(NamedTuple):
    """MILP rows: entries (row, column, value) and each row's bounds; `binaries` new 0/1 columns they use."""

    rows: np.ndarray
    cols: np.ndarray
    values: np.ndarray
    row_lower: np.ndarray
    row_upper: np.ndarray
    binaries: int = 0


def _rows(entries, row_lower, row_upper, binaries=0) -> Rows:
    rows, cols, values = (np.concatenate([np.asarray(e[k], dtype) for e in entries]) if entries else np.zeros(0, dtype)
                          for k, dtype in ((0, int), (1, int), (2, float)))
    return Rows(rows, cols, values, np.asarray(row_lower, float), np.asarray(row_upper, float), binaries)


class LinearRule:
    """Affine layers of any number of inputs."""

    @staticmethod
    def interval(layer, bounds):
        """Returns (lower, upper) of the output over the product of the input boxes [(lower, upper), ...]."""
        centers = [0.5 * (upper + lower) for lower, upper in bounds]
        radii = [0.5 * (upper - lower) for lower, upper in bounds]
        if isinstance(layer, Dense):
            mid, dev = centers[0] @ layer.weight.T + layer.bias, radii[0] @ jnp.abs(layer.weight).T  # batch-major
        else:
            mid, dev = layer(*centers), layer.abs_linear(*radii)
        return mid - dev, mid + dev

    @staticmethod
    def backward(layer, coeffs, in_shapes, out_ndim: int):
        """Returns (coefficients per input (r, *in_shape_j), constant (r,)) of coeffs (r, *out_shape) · output."""
        return transpose_inputs(layer, in_shapes, out_ndim, coeffs), _contract(coeffs, layer.offset(), out_ndim)

    @staticmethod
    def forms(layer, forms, bounds):
        """Returns the (lower, upper) forward forms (n + 1, *out_shape) of the output from the inputs' [(L, U), ...]."""
        means = [0.5 * (lower + upper) for lower, upper in forms]
        gaps = [0.5 * (upper - lower) for lower, upper in forms]
        mean = _map_rows(layer.linear, *means)
        gap = _map_rows(layer.abs_linear, *gaps)
        mean = mean.at[-1].add(jnp.broadcast_to(layer.offset(), mean.shape[1:]).astype(mean.dtype))
        return mean - gap, mean + gap

    @staticmethod
    def encode(layer, out_column: int, in_columns, in_shapes, **_) -> Rows:
        """Returns the rows out - Σ_j J_j in_j = offset (equalities; `*_columns` are each node's first column)."""
        jacobians = _jacobians(layer, in_shapes)
        offset = np.broadcast_to(np.asarray(layer.offset(), np.float64),
                                 jax.eval_shape(layer, *(jax.ShapeDtypeStruct(s, jnp.float32) for s in in_shapes)).shape)
        size = jacobians[0].shape[0]
        entries = [(np.arange(size), out_column + np.arange(size), np.ones(size))]
        for jacobian, column in zip(jacobians, in_columns):
            row, col = np.nonzero(jacobian)
            entries.append((row, column + col, -jacobian[row, col]))
        return _rows(entries, offset.reshape(-1), offset.reshape(-1))


class ActivationRule:
    """Elementwise monotone activations; ReLU-type ones take optimizable slopes, splits and a MILP encoding."""

    @staticmethod
    def interval(layer, bounds):
        (lower, upper), = bounds
        return layer(lower), layer(upper)

    @staticmethod
    def relax(layer, lower, upper, slopes=None) -> Relaxation:
        """Returns the relaxation on [lower, upper]; `slopes` (α, (..., *shape)) replace the lower slope of the
        unstable neurons of a ReLU-type layer, clipped to [negative slope, 1]."""
        lower_slope, lower_intercept, upper_slope, upper_intercept = RELAXATIONS[type(layer)](layer, lower, upper)
        if slopes is not None and isinstance(layer, RELU_TYPES):
            unstable = (lower < 0) & (upper > 0)
            lower_slope = jnp.where(unstable, jnp.clip(slopes, negative_slope(layer), 1.0), lower_slope)
        return Relaxation(lower_slope, lower_intercept, upper_slope, upper_intercept)

    @staticmethod
    def backward(layer, coeffs, relaxation: Relaxation, in_shapes, out_ndim: int):
        coeffs, const = _through_lines(relaxation, coeffs, out_ndim)
        return [coeffs], const

    @classmethod
    def forms(cls, layer, forms, bounds):
        """Returns the forward forms of the output: the relaxation's lines on the input bounds composed with its forms."""
        return _through_relaxation(cls.relax(layer, *bounds[0]), *forms[0])

    @staticmethod
    def encode(layer, out_column: int, in_columns, in_shapes, lower, upper, first_binary: int) -> Rows:
        """Returns the rows of h = max(z, a z) on z ∈ [lower, upper] (flat float64), exact with one binary δ per
        unstable neuron (first column `first_binary`): h >= z, h >= a z, h - z - (1 - a) l δ <= -(1 - a) l,
        h - a z - (1 - a) u δ <= 0; a stable neuron is h = z (l >= 0) or h = a z (u <= 0)."""
        if not isinstance(layer, RELU_TYPES):
            raise ValueError(f"milp: exact bounds need piecewise-linear ReLU-type activations, got {type(layer).__name__}")
        slope, gap = negative_slope(layer), 1.0 - negative_slope(layer)
        z, h = in_columns[0], out_column
        unstable = (lower < 0) & (upper > 0)
        stable, open_ = np.flatnonzero(~unstable), np.flatnonzero(unstable)
        stable_slope = np.where(lower[stable] >= 0, 1.0, slope)
        n, k = stable.size, open_.size
        delta = first_binary + np.arange(k)
        block = np.arange(k)
        entries = [(np.arange(n), h + stable, np.ones(n)), (np.arange(n), z + stable, -stable_slope)]
        for r, (z_scale, delta_value) in enumerate(((1.0, None), (slope, None), (1.0, -gap * lower[open_]),
                                                    (slope, -gap * upper[open_]))):
            rows = n + r * k + block
            entries += [(rows, h + open_, np.ones(k)), (rows, z + open_, -z_scale * np.ones(k))]
            if delta_value is not None:
                entries.append((rows, delta, delta_value))
        inf = np.full(k, np.inf)
        row_lower = np.concatenate([np.zeros(n), np.zeros(k), np.zeros(k), -inf, -inf])
        row_upper = np.concatenate([np.zeros(n), inf, inf, -gap * lower[open_], np.zeros(k)])
        return _rows(entries, row_lower, row_upper, k)


class MaxPoolRule:
    """Max pooling: relaxed by one window input per output, encoded exactly with one binary per candidate input."""

    interval = ActivationRule.interval

    @staticmethod
    def relax(layer, lower, upper, slopes=None) -> Relaxation:
        choice, lines = max_pool_relaxation(layer, lower, upper)
        return Relaxation(*lines, choice=choice)

    @staticmethod
    def backward(layer, coeffs, relaxation: Relaxation, in_shapes, out_ndim: int):
        """The lines bound the output by the chosen input, `choice` · patches(x), linear in x: the coefficients go
        back through the transpose of the window extraction (a transposed convolution)."""
        coeffs, const = _through_lines(relaxation, coeffs, out_ndim)
        slotted = coeffs[..., None] * relaxation.choice
        return transpose_linear(layer.patches, in_shapes, out_ndim + 1, slotted), const

    @classmethod
    def forms(cls, layer, forms, bounds):
        """Returns the forward forms of the output: those of the chosen window input through the relaxation."""
        relaxation = cls.relax(layer, *bounds[0])
        chosen = [jnp.sum(_map_rows(layer.patches, form) * relaxation.choice, axis=-1) for form in forms[0]]
        return _through_relaxation(relaxation, *chosen)

    @staticmethod
    def encode(layer, out_column: int, in_columns, in_shapes, lower, upper, first_binary: int) -> Rows:
        """Returns the rows of y = max over each window of x ∈ [lower, upper] (flat float64): y >= x_w for every w,
        and for a window not decided by its bounds, with U its largest upper bound, one binary δ_w per input that
        can be the maximum (u_w >= the largest lower bound): y - x_w + (U - l_w) δ_w <= U - l_w and Σ δ_w = 1."""
        shape = in_shapes[0]
        index = np.asarray(layer.patches(jnp.arange(1, math.prod(shape) + 1, dtype=jnp.float32).reshape(shape)))
        windows = np.rint(index).astype(int).reshape(-1, index.shape[-1]) - 1  # -1: padding
        entries, row_lower, row_upper, row, binaries = [], [], [], 0, 0
        for out, window in enumerate(windows):
            window = window[window >= 0]
            best_lower, top = lower[window].max(), upper[window].max()
            for w in window:
                entries += [([row], [out_column + out], [1.0]), ([row], [in_columns[0] + w], [-1.0])]
                row_lower.append(0.0)
                row_upper.append(np.inf)
                row += 1
            candidates = window[upper[window] >= best_lower]
            if candidates.size == 1:  # decided: y = x_c
                entries += [([row], [out_column + out], [1.0]), ([row], [in_columns[0] + candidates[0]], [-1.0])]
                row_lower.append(-np.inf)
                row_upper.append(0.0)
                row += 1
                continue
            columns = first_binary + binaries + np.arange(candidates.size)
            for w, column in zip(candidates, columns):
                entries += [([row], [out_column + out], [1.0]), ([row], [in_columns[0] + w], [-1.0]),
                            ([row], [column], [top - lower[w]])]
                row_lower.append(-np.inf)
                row_upper.append(top - lower[w])
                row += 1
            entries.append((np.full(candidates.size, row), columns, np.ones(candidates.size)))
            row_lower.append(1.0)
            row_upper.append(1.0)
            row += 1
            binaries += candidates.size
        return _rows(entries, row_lower, row_upper, binaries)


def rule(layer):
    """Returns the rule object of `layer`'s kind."""
    if isinstance(layer, LinearLayer):
        return LinearRule
    if isinstance(layer, MaxPool2d):
        return MaxPoolRule
    if isinstance(layer, Activation):
        return ActivationRule
    raise TypeError(f"no verification rule for {type(layer).__name__}")
