"""One converter per supported ONNX operator: appends the operator's layer(s) to the `GraphBuilder`.

Each converter takes (builder, node, attributes, args, where), args holding a `Tensor` for each
computed input, a numpy array for each constant and None for an absent optional input, and
returns the `Tensor` of the node's output. `where` names the node in error messages.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from guardian.nn.network import (Add, AveragePool2d, Clip, Concat, Conv2d, Dense, Elu, Flatten, GlobalAveragePool,
                                 LeakyReLU, MatMul, MaxPool2d, Normalization, Pad, ReLU, Reshape, Sigmoid, Softplus, Sub,
                                 Tanh, Transpose)


class Tensor(NamedTuple):
    """A computed tensor: the index of its node in the network graph (0 the input)."""

    node: int


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _computed_first(args, where: str, what: str):
    """Returns args[0]; ValueError unless it is the only computed input."""
    if not isinstance(args[0], Tensor) or any(isinstance(arg, Tensor) for arg in args[1:]):
        raise ValueError(f"{where}: only {what} is supported")
    return args[0]


def _activation(make):
    return lambda build, node, attrs, args, where: build.add(make(attrs), args[0], name=node.output[0])


def _right_product(build, x: Tensor, weight, bias, name):
    """Returns x @ weight + bias: a Dense layer for a vector example, else a MatMul (and a Normalization for the bias)."""
    if len(build.shape(x)) == 1:
        return build.add(Dense(weight.T, np.zeros(weight.shape[1]) if bias is None else bias), x, name=name)
    product = build.add(MatMul(weight, weight_first=False), x, name=name if bias is None else None)
    return product if bias is None else build.add(Normalization(1.0, bias), product, name=name)


def _left_product(build, x: Tensor, weight, bias, name, where):
    """Returns weight @ x + bias; ValueError where x's rows are the batch axis."""
    if len(build.shape(x)) == 1 and build.batched:
        raise ValueError(f"{where}: W @ x with x a batch of row vectors multiplies across the batch axis "
                         f"(export x @ W^T, or a column-vector input (n, 1))")
    if len(build.shape(x)) == 1:
        return build.add(Dense(weight, np.zeros(weight.shape[0]) if bias is None else bias), x, name=name)
    product = build.add(MatMul(weight, weight_first=True), x, name=name if bias is None else None)
    return product if bias is None else build.add(Normalization(1.0, bias), product, name=name)


def _transposed(build, x: Tensor, where):
    """Returns x^T for a matrix example; ValueError where that would move the batch axis."""
    if len(build.shape(x)) != 2:
        raise ValueError(f"{where}: transposing a computed operand moves the batch axis")
    return build.add(Transpose((1, 0)), x)


def _matrix(const, where):
    weight = np.asarray(const, np.float64)
    if weight.ndim != 2:
        raise ValueError(f"{where}: only a constant 2-D weight is supported, got shape {weight.shape}")
    return weight


def _matmul(build, node, attrs, args, where):
    a, b = args
    if isinstance(a, Tensor) and not isinstance(b, Tensor):
        return _right_product(build, a, _matrix(b, where), None, node.output[0])
    if isinstance(b, Tensor) and not isinstance(a, Tensor):
        return _left_product(build, b, _matrix(a, where), None, node.output[0], where)
    raise ValueError(f"{where}: only MatMul of a computed tensor and a constant is supported")


def _gemm(build, node, attrs, args, where):
    """Y = alpha A' B' + beta C (' a transpose where transA/transB), one of A, B computed and C constant."""
    a, b, c = (list(args) + [None])[:3]
    if isinstance(c, Tensor) or isinstance(a, Tensor) == isinstance(b, Tensor):
        raise ValueError(f"{where}: only Gemm of a computed tensor and a constant, with a constant C, is supported")
    alpha, beta = attrs.get("alpha", 1.0), attrs.get("beta", 1.0)
    trans_a, trans_b = attrs.get("transA", 0), attrs.get("transB", 0)
    if isinstance(a, Tensor):
        weight = alpha * (_matrix(b, where).T if trans_b else _matrix(b, where))
        x = _transposed(build, a, where) if trans_a else a
        out_shape = build.shape(x)[:-1] + (weight.shape[1],)
    else:
        weight = alpha * (_matrix(a, where).T if trans_a else _matrix(a, where))
        x = _transposed(build, b, where) if trans_b else b
        out_shape = (weight.shape[0],) + build.shape(x)[1:]
    bias = None
    if c is not None:
        bias = beta * np.asarray(c, np.float64)
        bias = np.broadcast_to(bias[0] if build.batched and bias.ndim == 2 and bias.shape[0] == 1 else bias,
                               out_shape).copy()
    if isinstance(a, Tensor):
        return _right_product(build, x, weight, bias, node.output[0])
    return _left_product(build, x, weight, bias, node.output[0], where)


def _conv(build, node, attrs, args, where):
    x = _computed_first(args, where, "Conv of a computed tensor with constant weights")
    weight = np.asarray(args[1])
    if attrs.get("group", 1) != 1 or weight.ndim != 4 or _text(attrs.get("auto_pad", "NOTSET")) != "NOTSET":
        raise ValueError(f"{where}: only 2-D Conv with group=1 and explicit pads is supported")
    pads = attrs.get("pads", [0, 0, 0, 0])
    bias = args[2] if len(args) > 2 and args[2] is not None else np.zeros(weight.shape[0])
    return build.add(Conv2d(weight, bias, tuple(attrs.get("strides", (1, 1))), ((pads[0], pads[2]), (pads[1], pads[3])),
                            tuple(attrs.get("dilations", (1, 1)))), x, name=node.output[0])


def _elementwise(build, node, attrs, args, where):
    """Add/Sub of two computed tensors (a join), or Add/Sub/Mul/Div by a constant (an elementwise affine map)."""
    op, (a, b) = node.op_type, args
    if isinstance(a, Tensor) and isinstance(b, Tensor):
        if op in ("Mul", "Div"):
            raise ValueError(f"{where}: {op} of two computed tensors is not supported (not linear)")
        if build.shape(a) != build.shape(b):
            raise ValueError(f"{where}: {op} of computed tensors of shapes {build.shape(a)} and {build.shape(b)} "
                             f"(broadcasting between computed tensors is not supported)")
        return build.add(Add() if op == "Add" else Sub(), a, b, name=node.output[0])
    first = isinstance(a, Tensor)  # x op c, else c op x
    x, x_name = (a, node.input[0]) if first else (b, node.input[1])
    value = build.per_example(b if first else a, x, where)
    one, zero = np.ones(()), np.zeros(())
    if op == "Add":
        scale, shift = one, value
    elif op == "Sub":
        scale, shift = (one, -value) if first else (-one, value)
    elif op == "Mul":
        scale, shift = value, zero
    elif first:
        scale, shift = 1.0 / value, zero
    else:
        raise ValueError(f"{where}: only division by a constant is supported")
    return build.affine(x, x_name, scale, shift, node.output[0])


def _batch_norm(build, node, attrs, args, where):
    x = _computed_first(args, where, "BatchNormalization of a computed tensor with constant statistics")
    if not build.batched:
        raise ValueError(f"{where}: BatchNormalization needs a batch axis (channels on axis 1)")
    gamma, beta, mean, var = (np.asarray(c, np.float64) for c in args[1:5])
    scale = gamma / np.sqrt(var + attrs.get("epsilon", 1e-5))
    return build.channel_affine(x, node.input[0], scale, beta - mean * scale, node.output[0])


def _clip(build, node, attrs, args, where):
    x = _computed_first(args, where, "Clip of a computed tensor with constant limits")
    args = list(args) + [None, None]
    low = args[1] if args[1] is not None else attrs.get("min", -np.inf)
    high = args[2] if args[2] is not None else attrs.get("max", np.inf)
    shape = build.shape(x)
    return build.add(Clip(np.broadcast_to(low, shape), np.broadcast_to(high, shape)), x, name=node.output[0])


def _flatten(build, node, attrs, args, where):
    x = args[0]
    axis = attrs.get("axis", 1)
    if build.batched:
        if axis != 1:
            raise ValueError(f"{where}: only Flatten with axis=1 is supported")
        return build.add(Flatten(), x, name=node.output[0])
    shape = build.shape(x)
    return build.add(Reshape((math.prod(shape[:axis]), math.prod(shape[axis:]))), x, name=node.output[0])


def _reshape(build, node, attrs, args, where):
    x = _computed_first(args, where, "Reshape of a computed tensor to a constant shape")
    target = [int(d) for d in np.asarray(args[1]).reshape(-1)][build.batched:]
    target = [build.shape(x)[j] if d == 0 else d for j, d in enumerate(target)]
    return build.add(Flatten() if target in ([-1], [math.prod(build.shape(x))]) else Reshape(tuple(target)), x,
                     name=node.output[0])


def _transpose(build, node, attrs, args, where):
    x, rank = args[0], build.onnx_rank(args[0])
    perm = list(attrs.get("perm", range(rank - 1, -1, -1)))
    if build.batched and perm[0] != 0:
        raise ValueError(f"{where}: the permutation {perm} moves the batch axis")
    return build.add(Transpose(tuple(p - build.batched for p in perm[build.batched:])), x, name=node.output[0])


def _pad(build, node, attrs, args, where):
    x = _computed_first(args, where, "Pad of a computed tensor with constant pads and value")
    if _text(attrs.get("mode", "constant")) != "constant":
        raise ValueError(f"{where}: only constant padding is supported, got mode {_text(attrs['mode'])!r}")
    args = list(args) + [None, None, None]
    pads = [int(p) for p in np.asarray(args[1] if args[1] is not None else attrs["pads"]).reshape(-1)]
    value = float(np.asarray(args[2]).reshape(-1)[0]) if args[2] is not None else float(attrs.get("value", 0.0))
    rank = build.onnx_rank(x)
    axes = list(range(rank)) if args[3] is None else [int(a) % rank for a in np.asarray(args[3]).reshape(-1)]
    pairs = [(0, 0)] * rank
    for k, axis in enumerate(axes):
        pairs[axis] = (pads[k], pads[k + len(axes)])
    if any(p < 0 for pair in pairs for p in pair) or (build.batched and pairs[0] != (0, 0)):
        raise ValueError(f"{where}: pads {pads} must be >= 0 and leave the batch axis alone")
    return build.add(Pad(tuple(pairs[build.batched:]), value, build.shape(x)), x, name=node.output[0])


def _pool_geometry(build, x, attrs, where) -> dict:
    """Returns the Pool2d keyword arguments from ONNX pooling attributes; ValueError for what is not supported."""
    kernel = tuple(attrs.get("kernel_shape", ()))
    if len(kernel) != 2 or len(build.shape(x)) != 3 or not build.batched:
        raise ValueError(f"{where}: only 2-D pooling of (batch, C, H, W) tensors is supported")
    if attrs.get("ceil_mode", 0) or _text(attrs.get("auto_pad", "NOTSET")) != "NOTSET" or attrs.get("storage_order", 0):
        raise ValueError(f"{where}: ceil_mode, auto_pad and storage_order are not supported (explicit pads only)")
    pads = attrs.get("pads", [0, 0, 0, 0])
    return {"kernel": kernel, "stride": tuple(attrs.get("strides", (1, 1))),
            "padding": ((pads[0], pads[2]), (pads[1], pads[3])), "dilation": tuple(attrs.get("dilations", (1, 1)))}


def _average_pool(build, node, attrs, args, where):
    geometry = _pool_geometry(build, args[0], attrs, where)
    return build.add(AveragePool2d(**geometry, count_include_pad=attrs.get("count_include_pad", 0)), args[0],
                     name=node.output[0])


def _max_pool(build, node, attrs, args, where):
    if len(node.output) > 1 and node.output[1]:
        raise ValueError(f"{where}: MaxPool's Indices output is not supported")
    return build.add(MaxPool2d(**_pool_geometry(build, args[0], attrs, where)), args[0], name=node.output[0])


def _global_average_pool(build, node, attrs, args, where):
    if len(build.shape(args[0])) < 2 or not build.batched:
        raise ValueError(f"{where}: GlobalAveragePool needs a (batch, C, ...) tensor")
    return build.add(GlobalAveragePool(), args[0], name=node.output[0])


def _concat(build, node, attrs, args, where):
    if not all(isinstance(arg, Tensor) for arg in args):
        raise ValueError(f"{where}: only Concat of computed tensors is supported")
    return build.add(Concat(build.example_axis(attrs["axis"], args[0], where), len(args)), *args, name=node.output[0])


CONVERTERS = {
    "Relu": _activation(lambda attrs: ReLU()), "Sigmoid": _activation(lambda attrs: Sigmoid()),
    "Tanh": _activation(lambda attrs: Tanh()), "Softplus": _activation(lambda attrs: Softplus()),
    "LeakyRelu": _activation(lambda attrs: LeakyReLU(attrs.get("alpha", 0.01))),
    "Elu": _activation(lambda attrs: Elu(attrs.get("alpha", 1.0))),
    "Identity": lambda build, node, attrs, args, where: args[0], "Dropout": lambda build, node, attrs, args, where: args[0],
    "Gemm": _gemm, "MatMul": _matmul, "Conv": _conv, "Add": _elementwise, "Sub": _elementwise, "Mul": _elementwise,
    "Div": _elementwise, "BatchNormalization": _batch_norm, "Clip": _clip, "Flatten": _flatten, "Reshape": _reshape,
    "Transpose": _transpose, "Pad": _pad, "AveragePool": _average_pool, "MaxPool": _max_pool,
    "GlobalAveragePool": _global_average_pool, "Concat": _concat,
}
SUPPORTED = sorted([*CONVERTERS, "Constant"])
