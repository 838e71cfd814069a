"""Loaders and savers: ONNX (checked against onnx's reference evaluator), NNet, the project's .npz."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper
from onnx.reference import ReferenceEvaluator

import guardian.nn as gnn
from guardian import draws
from guardian.nn import Conv2d, Dense, Normalization

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
MODELS = SHARED / "models"
REFERENCE = SHARED / "reference" / "nnv"
RNG = np.random.default_rng(0)


def _const(name, array):
    return numpy_helper.from_array(np.asarray(array, dtype=np.float32), name)


def _model(nodes, initializers, input_shape, output_shape):
    graph = helper.make_graph(
        nodes, "test", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, *input_shape])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, *output_shape])], initializer=initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    return model


def _check_against_onnx(tmp_path, model, input_shape, rtol=1e-5):
    path = tmp_path / "model.onnx"
    onnx.save(model, path)
    net = gnn.load(path)
    x = RNG.normal(size=(1, *input_shape)).astype(np.float32)
    expected = ReferenceEvaluator(model).run(None, {"x": x})[0]
    np.testing.assert_allclose(gnn.forward(net, x[0]), expected[0], rtol=rtol, atol=1e-5)
    return net


def test_matmul_add_and_normalization_ops(tmp_path):
    nodes = [
        helper.make_node("Sub", ["x", "mean"], ["a"], name="sub"),
        helper.make_node("Div", ["a", "std"], ["b"], name="div"),
        helper.make_node("MatMul", ["b", "w"], ["c"], name="matmul"),
        helper.make_node("Add", ["c", "bias"], ["d"], name="add"),
        helper.make_node("LeakyRelu", ["d"], ["e"], alpha=0.2, name="leaky"),
        helper.make_node("Gemm", ["e", "w2", "b2"], ["f"], transB=1, alpha=0.5, beta=2.0, name="gemm"),
        helper.make_node("Sigmoid", ["f"], ["g"], name="sigmoid"),
        helper.make_node("Mul", ["g", "scale"], ["h"], name="mul"),
        helper.make_node("Add", ["h", "offset"], ["y"], name="add2"),
    ]
    inits = [_const("mean", RNG.normal(size=3)), _const("std", RNG.uniform(0.5, 2, size=3)),
             _const("w", RNG.normal(size=(3, 5))), _const("bias", RNG.normal(size=5)),
             _const("w2", RNG.normal(size=(2, 5))), _const("b2", RNG.normal(size=2)),
             _const("scale", [3.0, -1.0]), _const("offset", [0.5, 0.25])]
    net = _check_against_onnx(tmp_path, _model(nodes, inits, [3], [2]), [3])
    kinds = [type(layer).__name__ for layer in net.layers]
    assert kinds == ["Normalization", "Dense", "LeakyReLU", "Dense", "Sigmoid", "Normalization"]  # Sub/Div and Mul/Add merged


def test_conv_batchnorm_flatten_reshape(tmp_path):
    nodes = [
        helper.make_node("Conv", ["x", "cw", "cb"], ["a"], strides=[2, 1], pads=[1, 0, 0, 1], name="conv"),
        helper.make_node("BatchNormalization", ["a", "g", "beta", "m", "v"], ["b"], epsilon=1e-3, name="bn"),
        helper.make_node("Relu", ["b"], ["c"], name="relu"),
        helper.make_node("Reshape", ["c", "shape"], ["d"], name="reshape"),
        helper.make_node("Gemm", ["d", "w", "wb"], ["e"], transB=1, name="gemm"),
        helper.make_node("BatchNormalization", ["e", "g2", "beta2", "m2", "v2"], ["f"], name="bn2"),
        helper.make_node("Tanh", ["f"], ["g_"], name="tanh"),
        helper.make_node("Flatten", ["g_"], ["y"], axis=1, name="flatten"),
    ]
    conv_out = 3 * 3 * 5  # (1, 6, 5) -> stride (2, 1), pads top 1 bottom 0, left 0 right 1, kernel 2x2
    inits = [_const("cw", RNG.normal(size=(3, 1, 2, 2))), _const("cb", RNG.normal(size=3)),
             _const("g", RNG.uniform(0.5, 2, 3)), _const("beta", RNG.normal(size=3)), _const("m", RNG.normal(size=3)),
             _const("v", RNG.uniform(0.5, 2, 3)),
             numpy_helper.from_array(np.array([1, -1], dtype=np.int64), "shape"),
             _const("w", RNG.normal(size=(4, conv_out)) / 5), _const("wb", RNG.normal(size=4)),
             _const("g2", RNG.uniform(0.5, 2, 4)), _const("beta2", RNG.normal(size=4)), _const("m2", RNG.normal(size=4)),
             _const("v2", RNG.uniform(0.5, 2, 4))]
    net = _check_against_onnx(tmp_path, _model(nodes, inits, [1, 6, 5], [4]), [1, 6, 5])
    kinds = [type(layer).__name__ for layer in net.layers]
    assert kinds == ["Conv2d", "ReLU", "Flatten", "Dense", "Tanh", "Flatten"]  # both BatchNorms folded


def test_unsupported_operator_names_operator_and_node(tmp_path):
    nodes = [helper.make_node("Softmax", ["x"], ["y"], name="my_softmax")]
    path = tmp_path / "bad.onnx"
    onnx.save(_model(nodes, [], [3], [3]), path)
    with pytest.raises(ValueError, match="my_softmax.*unsupported operator 'Softmax'"):
        gnn.load(path)


def _write_nnet(path, weights, biases, mins, maxs, means, ranges):
    sizes = [weights[0].shape[1]] + [w.shape[0] for w in weights]
    lines = ["// test network", f"{len(weights)},{sizes[0]},{sizes[-1]},{max(sizes)},", ",".join(map(str, sizes)) + ",",
             "0,"] + [",".join(repr(float(v)) for v in row) + "," for row in (mins, maxs, means, ranges)]
    for w, b in zip(weights, biases):
        lines += [",".join(repr(float(v)) for v in row) + "," for row in w] + [f"{float(v)!r}," for v in b]
    path.write_text("\n".join(lines) + "\n")


def test_nnet_clipping_normalization_and_denormalization(tmp_path):
    weights = [RNG.normal(size=(5, 3)), RNG.normal(size=(4, 5)), RNG.normal(size=(2, 4))]
    biases = [RNG.normal(size=5), RNG.normal(size=4), RNG.normal(size=2)]
    mins, maxs = np.array([-1.0, 0.0, -2.0]), np.array([1.0, 2.0, 0.5])
    means, ranges = np.array([0.1, 1.0, -0.5, 3.0]), np.array([2.0, 2.0, 2.5, 10.0])
    path = tmp_path / "net.nnet"
    _write_nnet(path, weights, biases, mins, maxs, means, ranges)
    net = gnn.load(path)
    x = RNG.normal(size=(50, 3)) * 2
    h = (np.clip(x, mins, maxs) - means[:-1]) / ranges[:-1]
    for k, (w, b) in enumerate(zip(weights, biases)):
        h = h @ w.T + b
        h = np.maximum(h, 0) if k < 2 else h
    np.testing.assert_allclose(gnn.forward(net, x), h * ranges[-1] + means[-1], rtol=1e-5, atol=1e-5)
    path.write_text(path.read_text()[:-40])
    with pytest.raises(ValueError, match="not a valid NNet file"):
        gnn.load(path)


@pytest.mark.skipif(not (MODELS / "TinyTaxiNet.nnet").exists(), reason="../shared/models not found")
def test_public_taxinet_models_load():
    taxinet = gnn.load(MODELS / "TinyTaxiNet.nnet")
    assert taxinet.input_shape == (128,) and taxinet.output_shape == (2,)
    if not (REFERENCE / "tiny_taxinet.onnx").exists():
        pytest.skip("../shared/reference/nnv not found")
    reference = gnn.load(REFERENCE / "tiny_taxinet.onnx")
    images = draws.uniform(jax.random.PRNGKey(0), (256, 128))
    np.testing.assert_allclose(gnn.forward(taxinet, images), gnn.forward(reference, images), rtol=1e-5, atol=1e-5)
    generator = gnn.load(MODELS / "taxinet_gan_generator.nnet")
    assert generator.input_shape == (4,) and generator.output_shape == (128,)
    latent = jnp.array([[0.1, -0.3, 2.0, 10.0], [0.0, 0.0, -5.0, -20.0]])
    assert gnn.forward(generator, latent).shape == (2, 128)


def test_native_roundtrip_with_metadata(tmp_path):
    net = gnn.Network((Normalization(jnp.array([1.0, 2.0]), 0.5), Dense(RNG.normal(size=(3, 2)), RNG.normal(size=3)),
                       gnn.LeakyReLU(0.05), gnn.Reshape((1, 3, 1)),
                       Conv2d(RNG.normal(size=(2, 1, 2, 1)), RNG.normal(size=2), (1, 1), ((1, 0), (0, 0))),
                       gnn.Flatten(), gnn.Clip(-1.0, 1.0)), (2,))
    metadata = {"estimator_error": np.array([0.5, 1.0]), "training": {"steps": 10, "seed": 0}}
    path = gnn.save(net, tmp_path / "est.npz", metadata=metadata)
    loaded, meta = gnn.load_native(path)
    assert meta == {"estimator_error": [0.5, 1.0], "training": {"steps": 10, "seed": 0}}
    x = jnp.array([[0.3, -0.7], [1.0, 2.0]])
    np.testing.assert_array_equal(gnn.forward(gnn.load(path), x), gnn.forward(net, x))
    assert [type(a) for a in loaded.layers] == [type(a) for a in net.layers] and loaded.layers[4].padding == ((1, 0), (0, 0))


def test_native_corrupt_or_truncated_file_is_a_value_error(tmp_path):
    path = gnn.save(gnn.Network((Dense(np.eye(2), np.zeros(2)),), (2,)), tmp_path / "net.npz")
    data = path.read_bytes()
    (tmp_path / "truncated.npz").write_bytes(data[: len(data) // 2])
    (tmp_path / "garbage.npz").write_bytes(b"not a zip file at all")
    np.savez(tmp_path / "foreign.npz", weights=np.ones(3))
    for name in ("truncated.npz", "garbage.npz", "foreign.npz"):
        with pytest.raises(ValueError, match="not a valid GUARDIAN network file"):
            gnn.load(tmp_path / name)
    with pytest.raises(ValueError, match="suffix"):
        gnn.load(tmp_path / "net.h5")
