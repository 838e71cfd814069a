"""ONNX -> `Network`: a graph of supported operators, with constants folded into layers.

Nodes are read in the file's (topological) order; each computed tensor becomes a node of the
`Network` graph, constants (initializers, `Constant` nodes) become layer parameters. The
operators are converted by `guardian.nn.onnx_ops` (its `SUPPORTED` list); anything else is refused
with a ValueError naming the node and operator. An elementwise affine map by constants, or a
BatchNormalization, right after a Dense/Conv is folded into it when nothing else reads that
layer's output (else it is a layer of its own).

The batch axis: the first input axis is the batch axis and is dropped (the network maps one
example), except for inputs of rank 1, and for a column vector (n, 1) that is the right operand of
a MatMul or Gemm (`W @ x`), which are taken whole. An operator that would mix the batch axis
into the example (a transpose moving it, `W @ x` on rows) is refused.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import onnx
from onnx import numpy_helper

from guardian.nn.network import Conv2d, Dense, Network, Normalization
from guardian.nn.onnx_ops import CONVERTERS, SUPPORTED, Tensor


class GraphBuilder:
    """Accumulates layers and their inputs while walking the graph; knows each node's per-example shape.

    `batched`: whether the ONNX tensors carry a leading batch axis that the network drops.
    """

    def __init__(self, input_shape, batched: bool, uses: dict):
        self.layers, self.inputs, self.shapes = [], [], [tuple(input_shape)]
        self.batched, self.uses = batched, uses
        self.producer = {}  # node -> the ONNX tensor name its layer produced

    @property
    def input_shape(self):
        return self.shapes[0]

    def add(self, layer, *sources: Tensor, name: str | None = None) -> Tensor:
        """Returns the node of `layer` reading `sources`, appended to the graph."""
        structs = [jax.ShapeDtypeStruct(self.shapes[s.node], jnp.float32) for s in sources]
        self.layers.append(layer)
        self.inputs.append(tuple(s.node for s in sources))
        self.shapes.append(tuple(jax.eval_shape(layer, *structs).shape))
        node = len(self.layers)
        self.producer[node] = name
        return Tensor(node)

    def shape(self, tensor: Tensor) -> tuple[int, ...]:
        """Returns the per-example shape of `tensor`."""
        return self.shapes[tensor.node]

    def onnx_rank(self, tensor: Tensor) -> int:
        """Returns the rank of the ONNX tensor (batch axis included where there is one)."""
        return len(self.shape(tensor)) + self.batched

    def example_axis(self, axis: int, tensor: Tensor, where: str) -> int:
        """Returns the per-example axis of the ONNX `axis` of `tensor`; ValueError for the batch axis."""
        axis = axis + self.onnx_rank(tensor) if axis < 0 else axis
        if self.batched and axis == 0:
            raise ValueError(f"{where}: the operation acts on the batch axis (axis 0)")
        return axis - self.batched

    def per_example(self, const, tensor: Tensor, where: str) -> np.ndarray:
        """Returns `const` without a leading batch axis, checked to broadcast to the shape of `tensor`."""
        const, shape = np.asarray(const, dtype=np.float64), self.shape(tensor)
        if self.batched and const.ndim == len(shape) + 1 and const.shape[0] == 1:
            const = const[0]
        if np.broadcast_shapes(const.shape, shape) != shape:
            raise ValueError(f"{where}: constant of shape {const.shape} does not broadcast to the activation {shape}")
        return const

    def _foldable(self, tensor: Tensor, name: str, kinds) -> bool:
        """Returns whether `tensor`'s layer is one of `kinds`, produced as `name`, and read only once."""
        node = tensor.node
        return node > 0 and isinstance(self.layers[node - 1], kinds) and self.producer[node] == name \
            and self.uses.get(name, 0) == 1

    def _replace(self, tensor: Tensor, layer, name: str) -> Tensor:
        self.layers[tensor.node - 1] = layer
        self.producer[tensor.node] = name
        return tensor

    def affine(self, tensor: Tensor, input_name: str, scale, shift, name: str) -> Tensor:
        """Returns y = scale * x + shift, merged into the Dense/Conv bias or Normalization before it where exact."""
        if np.all(scale == 1.0) and self._foldable(tensor, input_name, (Dense, Conv2d)):
            last = self.layers[tensor.node - 1]
            try:
                bias_shift = np.broadcast_to(shift, np.shape(last.offset())).reshape(-1)
            except ValueError:  # not constant per output channel
                bias_shift = None
            if bias_shift is not None:
                return self._replace(tensor, type(last)(**{**_fields(last), "bias": np.asarray(last.bias) + bias_shift}),
                                     name)
        if self._foldable(tensor, input_name, Normalization):
            last = self.layers[tensor.node - 1]
            return self._replace(tensor, Normalization(np.asarray(last.scale) * scale,
                                                       np.asarray(last.shift) * scale + shift), name)
        return self.add(Normalization(scale, shift), tensor, name=name)

    def channel_affine(self, tensor: Tensor, input_name: str, scale, shift, name: str) -> Tensor:
        """Returns a per-channel (axis 0) affine map of `tensor`, folded into the Dense/Conv before it where possible."""
        if self._foldable(tensor, input_name, (Dense, Conv2d)):
            last = self.layers[tensor.node - 1]
            weight = np.asarray(last.weight) * scale.reshape((-1,) + (1,) * (last.weight.ndim - 1))
            return self._replace(tensor, type(last)(**{**_fields(last), "weight": weight,
                                                      "bias": np.asarray(last.bias) * scale + shift}), name)
        per_channel = (-1,) + (1,) * (len(self.shape(tensor)) - 1)
        return self.affine(tensor, input_name, scale.reshape(per_channel), shift.reshape(per_channel), name)


def _fields(layer):
    return {name: getattr(layer, name) for name in layer.array_fields + layer.static_fields}


def _attributes(node):
    return {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}


def _input(graph, constants):
    """Returns (name, ONNX dims) of the one non-constant graph input; ValueError unless its dims are static."""
    inputs = [i for i in graph.input if i.name not in constants]
    if len(inputs) != 1:
        raise ValueError(f"ONNX graph must have exactly one (non-constant) input, got {[i.name for i in inputs]}")
    dims = [d.dim_value for d in inputs[0].type.tensor_type.shape.dim]
    if not dims or any(d <= 0 for d in dims[1:]) or (len(dims) == 1 and dims[0] <= 0):
        raise ValueError(f"ONNX input {inputs[0].name!r} needs static dimensions after the batch axis, got {dims}")
    return inputs[0].name, dims


def _is_column_operand(graph, name, dims) -> bool:
    """Returns whether the input (n, 1) is the right operand of a MatMul/Gemm (a column vector, no batch axis)."""
    return len(dims) == 2 and dims[1] == 1 and any(
        node.op_type in ("MatMul", "Gemm") and len(node.input) > 1 and node.input[1] == name for node in graph.node)


def _uses(graph) -> dict:
    """Returns how many times each tensor name is read (by nodes or as a graph output)."""
    uses = {}
    for name in [n for node in graph.node for n in node.input if n] + [o.name for o in graph.output]:
        uses[name] = uses.get(name, 0) + 1
    return uses


def load_onnx(path: str | Path) -> Network:
    """Returns the `Network` equivalent to the ONNX model at `path`; ValueError for a malformed file or an
    unsupported node (named with its operator)."""
    try:
        model = onnx.load(str(path))
    except FileNotFoundError:
        raise
    except Exception as err:  # protobuf raises its own DecodeError
        raise ValueError(f"{path}: not a valid ONNX file ({type(err).__name__}: {err})") from err
    graph = model.graph
    constants = {init.name: numpy_helper.to_array(init) for init in graph.initializer}
    input_name, dims = _input(graph, constants)
    batched = len(dims) > 1 and not _is_column_operand(graph, input_name, dims)
    build = GraphBuilder(dims[1:] if batched else dims, batched, _uses(graph))
    tensors = {input_name: Tensor(0)}
    for node in graph.node:
        where = f"ONNX node {node.name or node.output[0]!r} ({node.op_type})"
        attrs, op = _attributes(node), node.op_type
        if op == "Constant":
            constants[node.output[0]] = numpy_helper.to_array(attrs["value"])
            continue
        if op not in SUPPORTED:
            raise ValueError(f"{where}: unsupported operator {op!r}; supported: {', '.join(SUPPORTED)}")
        args = [None if not name else tensors[name] if name in tensors else constants.get(name) for name in node.input]
        missing = [name for name, arg in zip(node.input, args) if name and arg is None]
        if missing:
            raise ValueError(f"{where}: inputs {missing} are neither computed before this node nor constants")
        if op in ("Identity", "Dropout") and not isinstance(args[0], Tensor):
            constants[node.output[0]] = args[0]
            continue
        if not any(isinstance(arg, Tensor) for arg in args):
            raise ValueError(f"{where}: an operator on constants only is not supported (fold it before export)")
        try:
            tensors[node.output[0]] = CONVERTERS[op](build, node, attrs, args, where)
        except (TypeError, ValueError) as err:  # a layer refusing its parameters, or shapes that do not fit
            raise ValueError(str(err) if str(err).startswith(where) else f"{where}: {err}") from err
    outputs = [o.name for o in graph.output]
    if len(outputs) != 1 or outputs[0] not in tensors or tensors[outputs[0]].node != len(build.layers):
        raise ValueError(f"ONNX graph outputs {outputs} must be one tensor, computed by the graph's last layer")
    return Network(tuple(build.layers), build.input_shape, tuple(build.inputs))
