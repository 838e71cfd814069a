"""The layer types of a network (frozen dataclass pytrees), each mapping one example (no batch axis).

Layers are of three kinds, and verification (`guardian.verify`) relies on exactly this split:
`LinearLayer` (an affine map of its `num_inputs` inputs: `linear` part plus `offset`),
`Activation` (an elementwise, monotone non-decreasing function of one input) and `MaxPool2d`
(`guardian.nn.operators`, a maximum over windows). Pooling, padding, transposes and the joins of
two computed tensors (Add, Sub, Concat) live in `guardian.nn.operators`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


def _pytree_layer(*array_fields: str):
    """Returns a decorator making a frozen dataclass a pytree with `array_fields` as leaves."""

    def wrap(cls):
        cls = dataclasses.dataclass(frozen=True, repr=False)(cls)
        static = tuple(f.name for f in dataclasses.fields(cls) if f.name not in array_fields)
        cls.array_fields, cls.static_fields = tuple(array_fields), static

        def flatten(layer):
            return (
                tuple(getattr(layer, name) for name in array_fields),
                tuple(getattr(layer, name) for name in static),
            )

        def unflatten(aux, children):
            # No validation here: leaves may be tracers or placeholders.
            layer = object.__new__(cls)
            for name, value in zip(array_fields + static, tuple(children) + aux):
                object.__setattr__(layer, name, value)
            return layer

        jax.tree_util.register_pytree_node(cls, flatten, unflatten)
        return cls

    return wrap


def _float_array(value) -> jax.Array:
    return jnp.asarray(value, dtype=jnp.float32)


class Layer:
    """Base class; `layer(x)` returns the output for one example x."""

    def __post_init__(self):
        for name in self.array_fields:
            object.__setattr__(self, name, _float_array(getattr(self, name)))

    def __repr__(self):
        arrays = [f"{name}=f32{list(getattr(self, name).shape)}" for name in self.array_fields]
        static = [f"{name}={getattr(self, name)!r}" for name in self.static_fields]
        return f"{type(self).__name__}({', '.join(arrays + static)})"


class LinearLayer(Layer):
    """An affine layer of `num_inputs` inputs: (x, ...) -> linear(x, ...) + offset()."""

    num_inputs = 1

    def __call__(self, *xs: jax.Array) -> jax.Array:
        return self.linear(*xs) + self.offset()

    def abs_linear(self, *xs: jax.Array) -> jax.Array:
        """Returns the linear part with every weight replaced by its absolute value, applied to the inputs."""
        return self.linear(*xs)

    def offset(self):
        """Returns the constant term, broadcastable to the output shape."""
        return jnp.zeros((), jnp.float32)


class Activation(Layer):
    """An elementwise, monotone non-decreasing function."""


@_pytree_layer("weight", "bias")
class Dense(LinearLayer):
    """y = weight @ x + bias; weight (out, in), bias (out,)."""

    weight: jax.Array
    bias: jax.Array

    def __post_init__(self):
        super().__post_init__()
        if self.weight.ndim != 2 or self.bias.shape != self.weight.shape[:1]:
            raise ValueError(f"Dense: weight (out, in) and bias (out,), got {self.weight.shape}, {self.bias.shape}")

    def linear(self, x):
        return self.weight @ x

    def abs_linear(self, x):
        return jnp.abs(self.weight) @ x

    def offset(self):
        return self.bias


@_pytree_layer("weight", "bias")
class Conv2d(LinearLayer):
    """2-D cross-correlation on (C, H, W); weight (O, C, kh, kw), bias (O,), padding ((top, bottom), (left, right))."""

    weight: jax.Array
    bias: jax.Array
    stride: tuple[int, int] = (1, 1)
    padding: tuple[tuple[int, int], tuple[int, int]] = ((0, 0), (0, 0))
    dilation: tuple[int, int] = (1, 1)

    def __post_init__(self):
        super().__post_init__()
        if self.weight.ndim != 4 or self.bias.shape != self.weight.shape[:1]:
            raise ValueError(f"Conv2d: weight (O, C, kh, kw) and bias (O,), got {self.weight.shape}, {self.bias.shape}")
        object.__setattr__(self, "stride", tuple(int(s) for s in self.stride))
        object.__setattr__(self, "padding", tuple(tuple(int(p) for p in pair) for pair in self.padding))
        object.__setattr__(self, "dilation", tuple(int(d) for d in self.dilation))

    def _conv(self, x, weight):
        return jax.lax.conv_general_dilated(
            x[None], weight, self.stride, self.padding, rhs_dilation=self.dilation,
            dimension_numbers=("NCHW", "OIHW", "NCHW"),
        )[0]

    def linear(self, x):
        return self._conv(x, self.weight)

    def abs_linear(self, x):
        return self._conv(x, jnp.abs(self.weight))

    def offset(self):
        return self.bias[:, None, None]


@_pytree_layer("scale", "shift")
class Normalization(LinearLayer):
    """y = scale * x + shift, elementwise (scale, shift broadcast to the activation shape)."""

    scale: jax.Array
    shift: jax.Array

    def linear(self, x):
        return self.scale * x

    def abs_linear(self, x):
        return jnp.abs(self.scale) * x

    def offset(self):
        return self.shift


@_pytree_layer()
class Flatten(LinearLayer):
    """Reshapes one example to a vector (row-major, as ONNX Flatten and PyTorch do)."""

    def linear(self, x):
        return x.reshape(-1)


@_pytree_layer()
class Reshape(LinearLayer):
    """Reshapes one example to `shape` (row-major)."""

    shape: tuple[int, ...]

    def __post_init__(self):
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))

    def linear(self, x):
        return x.reshape(self.shape)


@_pytree_layer()
class ReLU(Activation):
    """y = max(x, 0)."""

    def __call__(self, x):
        return jnp.maximum(x, 0.0)


@_pytree_layer()
class LeakyReLU(Activation):
    """y = x for x >= 0, negative_slope * x otherwise; 0 <= negative_slope <= 1."""

    negative_slope: float = 0.01

    def __post_init__(self):
        object.__setattr__(self, "negative_slope", float(self.negative_slope))
        if not 0.0 <= self.negative_slope <= 1.0:
            raise ValueError(f"LeakyReLU: negative_slope must be in [0, 1], got {self.negative_slope}")

    def __call__(self, x):
        return jnp.where(x >= 0, x, self.negative_slope * x)


@_pytree_layer()
class Sigmoid(Activation):
    """y = 1 / (1 + exp(-x))."""

    def __call__(self, x):
        return jax.nn.sigmoid(x)


@_pytree_layer()
class Tanh(Activation):
    """y = tanh(x)."""

    def __call__(self, x):
        return jnp.tanh(x)


@_pytree_layer("lower", "upper")
class Clip(Activation):
    """y = min(max(x, lower), upper), elementwise; used for NNet input clipping."""

    lower: jax.Array
    upper: jax.Array

    def __call__(self, x):
        return jnp.minimum(jnp.maximum(x, self.lower), self.upper)




@_pytree_layer()
class Softplus(Activation):
    """y = log(1 + exp(x)) (convex)."""

    def __call__(self, x):
        return jax.nn.softplus(x)


@_pytree_layer()
class Elu(Activation):
    """y = x for x > 0, alpha * (exp(x) - 1) otherwise; 0 < alpha <= 1 (then convex)."""

    alpha: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "alpha", float(self.alpha))
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"Elu: alpha must be in (0, 1] (a convex function), got {self.alpha}")

    def __call__(self, x):
        return jnp.where(x > 0, x, self.alpha * jnp.expm1(jnp.minimum(x, 0.0)))
