"""Tensor operators beyond dense and conv layers: matrix products, transposes, padding, pooling, joins.

All act on one example (no batch axis). Every one is a `LinearLayer` (so interval arithmetic and
CROWN's backward pass treat it like any affine map) except `MaxPool2d`, which verification
relaxes by selecting, per window, the input with the largest lower bound (`patches`).
Pooling follows ONNX: windows over the last two axes of (C, H, W), `padding` ((top, bottom),
(left, right)), no ceil mode.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from guardian.nn.layers import Layer, LinearLayer, _pytree_layer


def _pairs(padding) -> tuple[tuple[int, int], ...]:
    return tuple(tuple(int(p) for p in pair) for pair in padding)


@_pytree_layer("weight")
class MatMul(LinearLayer):
    """y = weight @ x (weight_first) or x @ weight, a matrix product over the last two axes of x (ndim >= 2).

    The vector case x @ W is `Dense(W.T, 0)`; this layer is for matrices and column vectors.
    """

    weight: jax.Array
    weight_first: bool = True

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "weight_first", bool(self.weight_first))
        if self.weight.ndim != 2:
            raise ValueError(f"MatMul: weight must be 2-D, got shape {self.weight.shape}")

    def _product(self, x, weight):
        if x.ndim < 2:
            raise ValueError(f"MatMul: input must have at least 2 axes (use Dense for vectors), got shape {x.shape}")
        return weight @ x if self.weight_first else x @ weight

    def linear(self, x):
        return self._product(x, self.weight)

    def abs_linear(self, x):
        return self._product(x, jnp.abs(self.weight))


@_pytree_layer()
class Transpose(LinearLayer):
    """y = x with its axes permuted by `perm` (as numpy.transpose)."""

    perm: tuple[int, ...]

    def __post_init__(self):
        object.__setattr__(self, "perm", tuple(int(p) for p in self.perm))

    def linear(self, x):
        return jnp.transpose(x, self.perm)


@_pytree_layer()
class Pad(LinearLayer):
    """y = x padded by `padding` ((before, after) per axis, >= 0) with the constant `value`; input shape `shape`."""

    padding: tuple[tuple[int, int], ...]
    value: float = 0.0
    shape: tuple[int, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "padding", _pairs(self.padding))
        object.__setattr__(self, "value", float(self.value))
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))
        if len(self.padding) != len(self.shape) or any(p < 0 for pair in self.padding for p in pair):
            raise ValueError(f"Pad: one (before, after) >= 0 per axis of the input {self.shape}, got {self.padding}")

    def linear(self, x):
        return jnp.pad(x, self.padding)

    def offset(self):
        return jnp.pad(jnp.zeros(self.shape, jnp.float32), self.padding, constant_values=self.value)


class _Pool2d:
    """Window geometry shared by the 2-D poolings: kernel, stride, padding, dilation over (C, H, W)."""

    def _normalize(self):
        object.__setattr__(self, "kernel", tuple(int(k) for k in self.kernel))
        object.__setattr__(self, "stride", tuple(int(s) for s in self.stride))
        object.__setattr__(self, "padding", _pairs(self.padding))
        object.__setattr__(self, "dilation", tuple(int(d) for d in self.dilation))
        if any(p >= (k - 1) * d + 1 for pair, k, d in zip(self.padding, self.kernel, self.dilation) for p in pair):
            raise ValueError(f"{type(self).__name__}: padding {self.padding} must be smaller than the window {self.kernel}")

    def _reduce(self, x, init, op):
        return jax.lax.reduce_window(x, init, op, (1, *self.kernel), (1, *self.stride), ((0, 0), *self.padding),
                                     window_dilation=(1, *self.dilation))

    def patches(self, x) -> jax.Array:
        """Returns the windows of x (C, H, W) as (C, out_h, out_w, kh * kw), padding read as 0 (linear in x)."""
        windows = jax.lax.conv_general_dilated_patches(x[:, None], self.kernel, self.stride, self.padding,
                                                       rhs_dilation=self.dilation)  # (C, kh * kw, out_h, out_w)
        return jnp.moveaxis(windows, 1, -1)


@_pytree_layer()
class AveragePool2d(_Pool2d, LinearLayer):
    """Mean over each window; padding counts in the divisor iff `count_include_pad` (ONNX's default 0: it does not)."""

    kernel: tuple[int, int]
    stride: tuple[int, int] = (1, 1)
    padding: tuple[tuple[int, int], tuple[int, int]] = ((0, 0), (0, 0))
    dilation: tuple[int, int] = (1, 1)
    count_include_pad: bool = False

    def __post_init__(self):
        self._normalize()
        object.__setattr__(self, "count_include_pad", bool(self.count_include_pad))

    def linear(self, x):
        total = self._reduce(x, 0.0, jax.lax.add)
        if self.count_include_pad:
            return total / math.prod(self.kernel)
        return total / self._reduce(jnp.ones_like(x), 0.0, jax.lax.add)


@_pytree_layer()
class GlobalAveragePool(LinearLayer):
    """Mean over every axis but the first (channels): (C, H, W) -> (C, 1, 1)."""

    def linear(self, x):
        return jnp.mean(x, axis=tuple(range(1, x.ndim)), keepdims=True)


@_pytree_layer()
class MaxPool2d(_Pool2d, Layer):
    """Maximum over each window (padding never wins): (C, H, W) -> (C, out_h, out_w)."""

    kernel: tuple[int, int]
    stride: tuple[int, int] = (1, 1)
    padding: tuple[tuple[int, int], tuple[int, int]] = ((0, 0), (0, 0))
    dilation: tuple[int, int] = (1, 1)

    def __post_init__(self):
        self._normalize()

    def __call__(self, x):
        return self._reduce(x, -jnp.inf, jax.lax.max)


@_pytree_layer()
class Add(LinearLayer):
    """y = a + b, two computed tensors of one shape (a skip connection's join)."""

    num_inputs = 2

    def linear(self, a, b):
        return a + b


@_pytree_layer()
class Sub(LinearLayer):
    """y = a - b, two computed tensors of one shape."""

    num_inputs = 2

    def linear(self, a, b):
        return a - b

    def abs_linear(self, a, b):
        return a + b


@_pytree_layer()
class Concat(LinearLayer):
    """y = the `num_inputs` computed tensors concatenated along `axis`."""

    axis: int
    num_inputs: int = 2

    def __post_init__(self):
        object.__setattr__(self, "axis", int(self.axis))
        object.__setattr__(self, "num_inputs", int(self.num_inputs))

    def linear(self, *xs):
        return jnp.concatenate(xs, axis=self.axis)
