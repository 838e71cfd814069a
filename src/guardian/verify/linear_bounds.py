"""The algebra of linear bounds in a backward pass: coefficients mapped back through linear layers, and when
interval arithmetic is already exact."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from guardian.nn.network import Dense, Flatten, LinearLayer, Normalization, Pad, Reshape, Transpose


def transpose_inputs(layer, in_shapes, out_ndim: int, coeffs) -> list:
    """Returns coeffs (*lead, *out_shape) mapped back through the linear part of `layer`, one (*lead, *in_shape)
    per input of shape in_shapes[j]."""
    if isinstance(layer, Dense):
        return [coeffs @ layer.weight]
    return transpose_linear(layer.linear, in_shapes, out_ndim, coeffs)


def transpose_linear(fn, in_shapes, out_ndim: int, coeffs) -> list:
    """Returns coeffs (*lead, *out_shape) mapped back through the linear function `fn` of inputs of shapes in_shapes."""
    lead = coeffs.shape[: coeffs.ndim - out_ndim]
    back = jax.linear_transpose(fn, *(jax.ShapeDtypeStruct(shape, coeffs.dtype) for shape in in_shapes))
    flat = coeffs.reshape((-1,) + coeffs.shape[len(lead):])
    parts = jax.vmap(back)(flat)
    return [part.reshape(lead + tuple(shape)) for part, shape in zip(parts, in_shapes)]


def interval_exact(layers) -> bool:
    """Returns whether interval arithmetic gives the exact bounds of `layers`' output over a box.

    True for linear layers of which at most one mixes coordinates (Dense, Conv2d, pooling, ...): before it
    the set is still a box, after it each coordinate is mapped on its own. CROWN's backward
    pass through such a chain gives the same bounds.
    """
    return all(isinstance(layer, LinearLayer) for layer in layers) and sum(
        not isinstance(layer, (Normalization, Flatten, Reshape, Pad, Transpose)) for layer in layers) <= 1
