"""Small ONNX models built with onnx.helper, one per group of supported operators (shared by the graph tests).

Each builder takes a seed (the weights) and returns (model, per-example input shape); the batch
axis is symbolic ("N") except for the column-vector models, whose input is taken whole.
"""

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def _const(name, array):
    return numpy_helper.from_array(np.asarray(array, dtype=np.float32), name)


def _model(nodes, initializers, input_dims, output_dims):
    graph = helper.make_graph(
        nodes, "test", [helper.make_tensor_value_info("x", TensorProto.FLOAT, input_dims)],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, output_dims)], initializer=initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def _batch_norm(rng, name, channels):
    return [_const(f"{name}_g", rng.uniform(0.5, 2, channels)), _const(f"{name}_b", rng.normal(size=channels)),
            _const(f"{name}_m", rng.normal(size=channels) * 0.3), _const(f"{name}_v", rng.uniform(0.5, 2, channels))]


def _bn_node(name, source, target):
    return helper.make_node("BatchNormalization", [source, f"{name}_g", f"{name}_b", f"{name}_m", f"{name}_v"], [target],
                            name=name)


def pad_average_pool_cnn(seed):
    """Pad (constant 0.5) -> Conv -> Relu -> AveragePool (padded, count_include_pad 0) -> Flatten -> Gemm."""
    rng = np.random.default_rng(seed)
    nodes = [helper.make_node("Pad", ["x", "pads", "value"], ["p"], mode="constant", name="pad"),
             helper.make_node("Conv", ["p", "w", "b"], ["c"], strides=[1, 1], name="conv"),
             helper.make_node("Relu", ["c"], ["r"], name="relu"),
             helper.make_node("AveragePool", ["r"], ["a"], kernel_shape=[3, 3], strides=[2, 2], pads=[1, 1, 1, 1],
                              name="avgpool"),
             helper.make_node("Flatten", ["a"], ["f"], axis=1, name="flatten"),
             helper.make_node("Gemm", ["f", "w2", "b2"], ["y"], transB=1, name="gemm")]
    inits = [numpy_helper.from_array(np.array([0, 0, 1, 0, 0, 0, 1, 1], np.int64), "pads"), _const("value", [0.5]),
             _const("w", rng.normal(size=(3, 1, 3, 3)) * 0.5), _const("b", rng.normal(size=3) * 0.1),
             _const("w2", rng.normal(size=(2, 3 * 3 * 2)) * 0.3), _const("b2", rng.normal(size=2))]
    return _model(nodes, inits, ["N", 1, 6, 5], ["N", 2]), (1, 6, 5)


def max_pool_cnn(seed):
    """Conv -> BatchNormalization (folded) -> Relu -> MaxPool (3x3, stride 2, padded) -> Flatten -> Gemm -> Tanh."""
    rng = np.random.default_rng(seed)
    nodes = [helper.make_node("Conv", ["x", "w", "b"], ["c"], pads=[1, 1, 1, 1], name="conv"),
             _bn_node("bn", "c", "n"), helper.make_node("Relu", ["n"], ["r"], name="relu"),
             helper.make_node("MaxPool", ["r"], ["m"], kernel_shape=[3, 3], strides=[2, 2], pads=[1, 1, 1, 1],
                              name="maxpool"),
             helper.make_node("Flatten", ["m"], ["f"], axis=1, name="flatten"),
             helper.make_node("Gemm", ["f", "w2", "b2"], ["g"], transB=1, name="gemm"),
             helper.make_node("Tanh", ["g"], ["y"], name="tanh")]
    inits = [_const("w", rng.normal(size=(2, 2, 3, 3)) * 0.5), _const("b", rng.normal(size=2) * 0.1),
             *_batch_norm(rng, "bn", 2), _const("w2", rng.normal(size=(3, 2 * 3 * 3)) * 0.3),
             _const("b2", rng.normal(size=3))]
    return _model(nodes, inits, ["N", 2, 6, 6], ["N", 3]), (2, 6, 6)


def residual_cnn(seed):
    """Conv -> Relu -> [Conv -> BN -> Relu -> Conv -> BN] + skip -> Relu -> GlobalAveragePool -> Flatten -> Gemm."""
    rng = np.random.default_rng(seed)
    nodes = [helper.make_node("Conv", ["x", "w0", "b0"], ["c0"], pads=[1, 1, 1, 1], name="stem"),
             helper.make_node("Relu", ["c0"], ["h"], name="stem_relu"),
             helper.make_node("Conv", ["h", "w1", "b1"], ["c1"], pads=[1, 1, 1, 1], name="conv1"),
             _bn_node("bn1", "c1", "n1"), helper.make_node("Relu", ["n1"], ["r1"], name="relu1"),
             helper.make_node("Conv", ["r1", "w2", "b2"], ["c2"], pads=[1, 1, 1, 1], name="conv2"),
             _bn_node("bn2", "c2", "n2"), helper.make_node("Add", ["n2", "h"], ["s"], name="skip"),
             helper.make_node("Relu", ["s"], ["r2"], name="relu2"),
             helper.make_node("GlobalAveragePool", ["r2"], ["gap"], name="gap"),
             helper.make_node("Flatten", ["gap"], ["f"], axis=1, name="flatten"),
             helper.make_node("Gemm", ["f", "w3", "b3"], ["y"], transB=1, name="head")]
    inits = [_const("w0", rng.normal(size=(3, 1, 3, 3)) * 0.5), _const("b0", rng.normal(size=3) * 0.1),
             _const("w1", rng.normal(size=(3, 3, 3, 3)) * 0.3), _const("b1", rng.normal(size=3) * 0.1),
             *_batch_norm(rng, "bn1", 3), _const("w2", rng.normal(size=(3, 3, 3, 3)) * 0.3),
             _const("b2", rng.normal(size=3) * 0.1), *_batch_norm(rng, "bn2", 3),
             _const("w3", rng.normal(size=(2, 3))), _const("b3", rng.normal(size=2))]
    return _model(nodes, inits, ["N", 1, 5, 5], ["N", 2]), (1, 5, 5)


def shared_batch_norm(seed):
    """Mul, Div, Sub by constants, BatchNormalization standalone and after a Conv whose output is read twice (not folded)."""
    rng = np.random.default_rng(seed)
    nodes = [helper.make_node("Mul", ["x", "scale"], ["x1"], name="mul"), helper.make_node("Div", ["x1", "std"], ["x2"], name="div"),
             helper.make_node("Sub", ["shift", "x2"], ["x3"], name="sub_from_constant"),
             _bn_node("bn0", "x3", "n0"), helper.make_node("Conv", ["n0", "w", "b"], ["c"], name="conv"),
             _bn_node("bn1", "c", "n1"), helper.make_node("Sub", ["c", "n1"], ["d"], name="sub"),
             helper.make_node("Flatten", ["d"], ["f"], axis=1, name="flatten"),
             helper.make_node("Gemm", ["f", "w2", "b2"], ["y"], transB=1, name="gemm")]
    inits = [_const("scale", rng.uniform(0.5, 2, (2, 1, 1))), _const("std", rng.uniform(0.5, 2, (1, 2, 1, 1))),
             _const("shift", rng.normal(size=(2, 4, 4))), *_batch_norm(rng, "bn0", 2), _const("w", rng.normal(size=(2, 2, 2, 2))), _const("b", rng.normal(size=2)),
             *_batch_norm(rng, "bn1", 2), _const("w2", rng.normal(size=(2, 2 * 3 * 3)) * 0.3),
             _const("b2", rng.normal(size=2))]
    return _model(nodes, inits, ["N", 2, 4, 4], ["N", 2]), (2, 4, 4)


def branches_and_joins(seed):
    """Two branches (LeakyRelu, Elu, Softplus) joined by Concat and Sub, Dropout, MatMul + a Constant, Sigmoid, Identity."""
    rng = np.random.default_rng(seed)
    nodes = [helper.make_node("Gemm", ["x", "wa", "ba"], ["ga"], transB=1, name="gemm_a"),
             helper.make_node("LeakyRelu", ["ga"], ["a"], alpha=0.1, name="leaky"),
             helper.make_node("Gemm", ["x", "wb", "bb"], ["gb"], name="gemm_b"),
             helper.make_node("Elu", ["gb"], ["b"], alpha=0.7, name="elu"),
             helper.make_node("Softplus", ["a"], ["sa"], name="softplus"),
             helper.make_node("Sub", ["sa", "b"], ["d"], name="sub"),
             helper.make_node("Concat", ["a", "d", "b"], ["c0"], axis=1, name="concat"),
             helper.make_node("Dropout", ["c0"], ["c"], name="dropout"),
             helper.make_node("MatMul", ["c", "w"], ["m"], name="matmul"),
             helper.make_node("Constant", [], ["bias"], value=numpy_helper.from_array(
                 rng.normal(size=2).astype(np.float32), "bias_value"), name="constant"),
             helper.make_node("Add", ["m", "bias"], ["o"], name="add"),
             helper.make_node("Sigmoid", ["o"], ["s"], name="sigmoid"),
             helper.make_node("Identity", ["s"], ["y"], name="identity")]
    inits = [_const("wa", rng.normal(size=(4, 3))), _const("ba", rng.normal(size=4)),
             _const("wb", rng.normal(size=(3, 4))), _const("bb", rng.normal(size=4)),
             _const("w", rng.normal(size=(12, 2)) * 0.5)]
    return _model(nodes, inits, ["N", 3], ["N", 2]), (3,)


def weight_first_matmul(seed):
    """MatMul(W, x) over an image's rows, Transpose, Reshape, MatMul(x, W) and Clip."""
    rng = np.random.default_rng(seed)
    nodes = [helper.make_node("MatMul", ["w1", "x"], ["a"], name="matmul_left"),
             helper.make_node("Relu", ["a"], ["r"], name="relu"),
             helper.make_node("Transpose", ["r"], ["t"], perm=[0, 1, 3, 2], name="transpose"),
             helper.make_node("Reshape", ["t", "shape"], ["f"], name="reshape"),
             helper.make_node("MatMul", ["f", "w2"], ["m"], name="matmul_right"),
             helper.make_node("Clip", ["m", "low", "high"], ["y"], name="clip")]
    inits = [_const("w1", rng.normal(size=(5, 4))), numpy_helper.from_array(np.array([-1, 2 * 3 * 5], np.int64), "shape"),
             _const("w2", rng.normal(size=(30, 3)) * 0.3), _const("low", -1.0), _const("high", 1.5)]
    return _model(nodes, inits, ["N", 2, 4, 3], ["N", 3]), (2, 4, 3)


def column_vector(seed):
    """An input column (4, 1): MatMul(W, x) + b -> Relu -> Gemm(W2, h) -> Gemm(h^T, W3, transA) (no batch axis)."""
    rng = np.random.default_rng(seed)
    nodes = [helper.make_node("MatMul", ["w1", "x"], ["a"], name="matmul_left"),
             helper.make_node("Add", ["a", "b1"], ["z"], name="bias"),
             helper.make_node("Relu", ["z"], ["h"], name="relu"),
             helper.make_node("Gemm", ["w2", "h", "b2"], ["g"], alpha=0.5, name="gemm_left"),
             helper.make_node("Tanh", ["g"], ["t"], name="tanh"),
             helper.make_node("Gemm", ["t", "w3", "b3"], ["y"], transA=1, transB=1, name="gemm_transposed")]
    inits = [_const("w1", rng.normal(size=(6, 4))), _const("b1", rng.normal(size=(6, 1))),
             _const("w2", rng.normal(size=(5, 6))), _const("b2", rng.normal(size=(5, 1))),
             _const("w3", rng.normal(size=(2, 5))), _const("b3", rng.normal(size=(1, 2)))]
    return _model(nodes, inits, [4, 1], [1, 2]), (4, 1)


MODELS = {builder.__name__: builder for builder in (
    pad_average_pool_cnn, max_pool_cnn, residual_cnn, shared_batch_norm, branches_and_joins, weight_first_matmul,
    column_vector)}
