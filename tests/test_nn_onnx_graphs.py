"""ONNX graphs: every supported operator's forward pass equals onnxruntime's; refusals name the node and reason."""

import numpy as np
import onnx
import pytest
from onnx import helper

import guardian.nn as gnn
from guardian.nn import Add, Concat, MaxPool2d, Pad, Sub
from onnx_models import MODELS, _const, _model

ort = pytest.importorskip("onnxruntime")


def _load(tmp_path, model):
    path = tmp_path / "model.onnx"
    onnx.save(model, path)
    return gnn.load(path)


def _onnxruntime(model, x):
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return session.run(None, {"x": x})[0]


@pytest.mark.parametrize("name", sorted(MODELS))
def test_forward_equals_onnxruntime(tmp_path, name):
    model, shape = MODELS[name](0)
    net = _load(tmp_path, model)
    assert net.input_shape == shape
    rng = np.random.default_rng(1)
    if name == "column_vector":  # no batch axis: one input at a time
        for _ in range(4):
            x = rng.normal(size=shape).astype(np.float32)
            np.testing.assert_allclose(gnn.forward(net, x), _onnxruntime(model, x), rtol=1e-5, atol=1e-5)
        return
    x = rng.normal(size=(8, *shape)).astype(np.float32)
    np.testing.assert_allclose(gnn.forward(net, x), _onnxruntime(model, x), rtol=1e-5, atol=1e-5)


def test_graph_structure_of_the_residual_and_pooling_models(tmp_path):
    residual = _load(tmp_path, MODELS["residual_cnn"](0)[0])
    kinds = [type(layer).__name__ for layer in residual.layers]
    assert kinds == ["Conv2d", "ReLU", "Conv2d", "ReLU", "Conv2d", "Add", "ReLU", "GlobalAveragePool", "Flatten", "Dense"]
    assert not residual.is_chain and residual.inputs[5] == (5, 2)  # the skip reads the stem's ReLU; both BNs folded
    pooling = _load(tmp_path, MODELS["max_pool_cnn"](0)[0])
    assert pooling.is_chain and isinstance(pooling.layers[2], MaxPool2d) and len(pooling.layers) == 6  # BN folded
    shared = _load(tmp_path, MODELS["shared_batch_norm"](0)[0])
    assert [type(layer).__name__ for layer in shared.layers][:4] == ["Normalization", "Conv2d", "Normalization", "Sub"]
    assert shared.inputs[3] == (2, 3)  # Sub(c, bn(c)): the conv's output is read twice, so bn1 is not folded
    padded = _load(tmp_path, MODELS["pad_average_pool_cnn"](0)[0])
    assert isinstance(padded.layers[0], Pad) and padded.layers[0].value == 0.5
    joins = _load(tmp_path, MODELS["branches_and_joins"](0)[0])
    assert {Sub, Concat} <= {type(layer) for layer in joins.layers}


def test_native_format_keeps_the_graph(tmp_path):
    net = _load(tmp_path, MODELS["residual_cnn"](3)[0])
    loaded, _ = gnn.load_native(gnn.save(net, tmp_path / "resnet.npz"))
    assert loaded.inputs == net.inputs and any(isinstance(layer, Add) for layer in loaded.layers)
    x = np.random.default_rng(2).normal(size=(3, *net.input_shape)).astype(np.float32)
    np.testing.assert_array_equal(gnn.forward(loaded, x), gnn.forward(net, x))


def _single(op, inputs, initializers, input_dims, output_dims, **attrs):
    return _model([helper.make_node(op, inputs, ["y"], name="the_node", **attrs)], initializers, input_dims, output_dims)


REFUSED = {
    "product of computed tensors": (lambda: _single("Mul", ["x", "x"], [], ["N", 3], ["N", 3]),
                                    r"the_node.*Mul of two computed tensors is not supported"),
    "transpose of the batch axis": (lambda: _single("Transpose", ["x"], [], ["N", 3], [3, "N"], perm=[1, 0]),
                                    r"the_node.*moves the batch axis"),
    "W @ x on row vectors": (lambda: _single("MatMul", ["w", "x"], [_const("w", np.ones((2, 2)))], [2, 3], [2, 3]),
                             r"the_node.*multiplies across the batch axis"),
    "reflect padding": (lambda: _single("Pad", ["x", "pads"], [onnx.numpy_helper.from_array(
        np.array([0, 1, 0, 1], np.int64), "pads")], ["N", 3], ["N", 5], mode="reflect"),
        r"the_node.*only constant padding"),
    "ceil mode pooling": (lambda: _single("MaxPool", ["x"], [], ["N", 1, 4, 4], ["N", 1, 2, 2], kernel_shape=[2, 2],
                                          strides=[2, 2], ceil_mode=1), r"the_node.*ceil_mode"),
    "elu with alpha above 1": (lambda: _single("Elu", ["x"], [], ["N", 3], ["N", 3], alpha=2.0), r"the_node' \(Elu\).*alpha must be in"),
    "unsupported operator": (lambda: _single("Softmax", ["x"], [], ["N", 3], ["N", 3]),
                             r"the_node.*unsupported operator 'Softmax'"),
}


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_unsupported_graphs_are_refused_naming_the_node(tmp_path, case):
    build, message = REFUSED[case]
    with pytest.raises(ValueError, match=message):
        _load(tmp_path, build())


def test_malformed_files_are_refused(tmp_path):
    (tmp_path / "garbage.onnx").write_bytes(b"\x08\x07 definitely not a protobuf \xff\xff\xff")
    with pytest.raises(ValueError, match="not a valid ONNX file"):
        gnn.load(tmp_path / "garbage.onnx")
    model, _ = MODELS["residual_cnn"](0)
    del model.graph.node[1]  # the stem's ReLU: the conv and the skip read a tensor nobody computes
    onnx.save(model, tmp_path / "cut.onnx")
    with pytest.raises(ValueError, match=r"conv1.*\['h'\] are neither computed before this node nor constants"):
        gnn.load(tmp_path / "cut.onnx")
    model, _ = MODELS["residual_cnn"](0)
    model.graph.output[0].name = "c0"
    onnx.save(model, tmp_path / "early_output.onnx")
    with pytest.raises(ValueError, match="computed by the graph's last layer"):
        gnn.load(tmp_path / "early_output.onnx")
