"""The network type: a graph of layers (a chain in the common case) and its JAX forward pass.

A network's nodes are its input (node 0) and the output of each layer (layer i gives node i + 1);
`inputs[i]` names the nodes layer i reads, earlier nodes only, so the layers are in topological
order, and the last node is the output. `inputs=None` is the chain ((0,), (1,), ...). Layer
types live in `guardian.nn.layers` and `guardian.nn.operators` (re-exported here).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from guardian.compiled import compiled_function
from guardian.nn.layers import (Activation, Clip, Conv2d, Dense, Elu, Flatten, Layer, LeakyReLU, LinearLayer,
                                Normalization, ReLU, Reshape, Sigmoid, Softplus, Tanh)
from guardian.nn.operators import (Add, AveragePool2d, Concat, GlobalAveragePool, MatMul, MaxPool2d, Pad, Sub,
                                   Transpose)

LAYER_TYPES = {cls.__name__: cls for cls in (
    Dense, Conv2d, Normalization, Flatten, Reshape, ReLU, LeakyReLU, Sigmoid, Tanh, Clip, Softplus, Elu, MatMul, Transpose,
    Pad, AveragePool2d, GlobalAveragePool, MaxPool2d, Add, Sub, Concat)}
LAYER_KINDS = (LinearLayer, Activation, MaxPool2d)


def apply_layers(layers: Sequence[Layer], x: jax.Array) -> jax.Array:
    """Returns the output of the chain `layers` for one example x."""
    for layer in layers:
        x = layer(x)
    return x


def layer_shapes(layers: Sequence[Layer], input_shape: tuple[int, ...]) -> tuple[tuple[int, ...], ...]:
    """Returns the activation shapes of the chain `layers`: input_shape, then the output shape of each layer."""
    return graph_shapes(layers, chain_inputs(len(layers)), input_shape)


def chain_inputs(num_layers: int) -> tuple[tuple[int, ...], ...]:
    """Returns the `inputs` of a chain of `num_layers` layers: ((0,), (1,), ...)."""
    return tuple((i,) for i in range(num_layers))


def graph_shapes(layers, inputs, input_shape) -> tuple[tuple[int, ...], ...]:
    """Returns the shape of every node: input_shape, then the output shape of each layer reading `inputs`."""
    shapes = [tuple(input_shape)]
    for layer, sources in zip(layers, inputs):
        structs = [jax.ShapeDtypeStruct(shapes[j], jnp.float32) for j in sources]
        shapes.append(tuple(jax.eval_shape(layer, *structs).shape))
    return tuple(shapes)


def apply_graph(layers, inputs, x: jax.Array) -> jax.Array:
    """Returns the last node's value of the graph (`layers` reading `inputs`) for one example x."""
    values = [x]
    for layer, sources in zip(layers, inputs):
        values.append(layer(*(values[j] for j in sources)))
    return values[-1]


def _check_inputs(layers, inputs) -> tuple[tuple[int, ...], ...]:
    """Returns `inputs` as tuples of ints; raises ValueError unless layer i reads num_inputs earlier nodes (< i + 1)."""
    if len(inputs) != len(layers):
        raise ValueError(f"Network: {len(inputs)} input lists for {len(layers)} layers")
    inputs = tuple(tuple(int(j) for j in sources) for sources in inputs)
    for i, (layer, sources) in enumerate(zip(layers, inputs)):
        arity = getattr(layer, "num_inputs", 1)
        if len(sources) != arity or any(not 0 <= j <= i for j in sources):
            raise ValueError(f"Network: layer {i} ({type(layer).__name__}) must read {arity} of the nodes 0..{i} "
                             f"(the input and earlier layers), got {sources}")
    return inputs


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass(frozen=True)
class Network:
    """A graph of layers taking one example of shape `input_shape` (no batch axis); a chain when `inputs` is None.

    inputs[i] are the nodes layer i reads: 0 the network input, j + 1 the output of layer j < i.
    """

    layers: tuple[Layer, ...]
    input_shape: tuple[int, ...]
    inputs: tuple[tuple[int, ...], ...] | None = None

    def __post_init__(self):
        object.__setattr__(self, "layers", tuple(self.layers))
        object.__setattr__(self, "input_shape", tuple(int(s) for s in self.input_shape))
        for layer in self.layers:
            if not isinstance(layer, LAYER_KINDS):
                raise TypeError(f"Network: {layer!r} is not a guardian.nn layer")
        inputs = chain_inputs(len(self.layers)) if self.inputs is None else self.inputs
        object.__setattr__(self, "inputs", _check_inputs(self.layers, inputs))
        try:
            graph_shapes(self.layers, self.inputs, self.input_shape)
        except (TypeError, ValueError) as err:
            raise ValueError(f"Network: layer shapes do not chain from input {self.input_shape}: {err}") from err

    def tree_flatten(self):
        return self.layers, (self.input_shape, self.inputs)

    @classmethod
    def tree_unflatten(cls, aux, children):
        net = object.__new__(cls)
        object.__setattr__(net, "layers", tuple(children))
        object.__setattr__(net, "input_shape", aux[0])
        object.__setattr__(net, "inputs", aux[1])
        return net

    @property
    def is_chain(self) -> bool:
        """Returns whether every layer reads the previous node only."""
        return self.inputs == chain_inputs(len(self.layers))

    @property
    def node_shapes(self) -> tuple[tuple[int, ...], ...]:
        """Returns the shape of every node (input, then each layer's output)."""
        return graph_shapes(self.layers, self.inputs, self.input_shape)

    @property
    def output_shape(self) -> tuple[int, ...]:
        """Returns the output shape of one example."""
        return self.node_shapes[-1]

    @property
    def input_size(self) -> int:
        """Returns the number of input entries, prod(input_shape)."""
        return math.prod(self.input_shape)

    @property
    def output_size(self) -> int:
        """Returns the number of output entries, prod(output_shape)."""
        return math.prod(self.output_shape)

    def __call__(self, x: jax.Array) -> jax.Array:
        return forward(self, x)


def _apply(net: Network, x: jax.Array) -> jax.Array:
    return apply_layers(net.layers, x) if net.is_chain else apply_graph(net.layers, net.inputs, x)


@compiled_function
def forward(net: Network, x: jax.Array) -> jax.Array:
    """Returns the output, shape output_shape for x of shape input_shape, (b, *output_shape) for a batch (b, *input_shape).
    Called eagerly, it runs one program per network, compiled on first use (`guardian.compiled`)."""
    x = jnp.asarray(x, dtype=jnp.float32)
    if x.shape == net.input_shape:
        return _apply(net, x)
    if x.shape[1:] == net.input_shape:
        return jax.vmap(lambda xi: _apply(net, xi))(x)
    raise ValueError(f"forward: input shape {x.shape} is neither {net.input_shape} nor (batch, *{net.input_shape})")


@compiled_function
def forward_flat(net: Network, x: jax.Array) -> jax.Array:
    """Returns the flattened output (m,) for a flattened input (n,), or (b, m) for (b, n); compiled as `forward`."""
    x = jnp.asarray(x, dtype=jnp.float32)
    if x.shape[-1:] != (net.input_size,) or x.ndim > 2:
        raise ValueError(f"forward_flat: input must have shape ({net.input_size},) or (b, {net.input_size}), got {x.shape}")
    batch = x.shape[:-1]
    y = forward(net, x.reshape(batch + net.input_shape))
    return y.reshape(batch + (net.output_size,))


def as_numpy_config(layer: Layer) -> tuple[dict, dict[str, np.ndarray]]:
    """Returns (JSON-able config with the type name and static fields, dict of float32 numpy arrays)."""
    config = {"type": type(layer).__name__}
    for name in layer.static_fields:
        value = getattr(layer, name)
        config[name] = np.asarray(value).tolist() if isinstance(value, tuple) else value
    arrays = {name: np.asarray(getattr(layer, name), dtype=np.float32) for name in layer.array_fields}
    return config, arrays


def from_numpy_config(config: dict, arrays: dict[str, np.ndarray]) -> Layer:
    """Returns the layer described by `as_numpy_config`'s output; raises ValueError if malformed."""
    cls = LAYER_TYPES.get(config.get("type"))
    if cls is None:
        raise ValueError(f"unknown layer type {config.get('type')!r}")
    static = {name: config[name] for name in cls.static_fields if name in config}
    return cls(**{name: arrays[name] for name in cls.array_fields}, **static)


def compose(*networks: Network) -> Network:
    """Returns the network x -> networks[-1](... networks[0](x)): one graph, each network's output
    reshaped to the next one's input shape where they differ (sizes must match)."""
    layers, inputs, shape = [], [], networks[0].input_shape
    for net in networks:
        if shape != net.input_shape:
            if math.prod(shape) != net.input_size:
                raise ValueError(f"compose: an output of shape {shape} cannot feed an input of shape {net.input_shape}")
            layers.append(Reshape(net.input_shape))
            inputs.append((len(layers) - 1,))
        start = len(layers)  # this network's node 0 is node `start` of the composed graph
        layers.extend(net.layers)
        inputs.extend(tuple(start + j for j in sources) for sources in net.inputs)
        shape = net.output_shape
    chain = tuple(inputs) == chain_inputs(len(layers))
    return Network(tuple(layers), networks[0].input_shape, None if chain else tuple(inputs))
