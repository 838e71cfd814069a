"""Agreement with auto_LiRPA 0.7.1 on the reference networks in ../shared/reference/nnv."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import guardian.nn as gnn
from guardian import draws
from guardian.sets import Box
from guardian.verify import crown_bounds, ibp_bounds

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared"
REFERENCE = SHARED / "reference" / "nnv"
EXACT_CASES = {"relu_mlp_2x16_0", "relu_mlp_4x32_0", "relu_mlp_12x256_0", "relu_mlp_8x64x3_0", "cnn_1x8x16_0",
               "tiny_taxinet"}
SMOOTH_CASES = {"tanh_mlp_4x32_0", "sigmoid_mlp_3x16_0", "scalar_sigmoid_estimator"}
TOLERANCE = 1e-5  # relative to the output scale


def _cases():
    path = REFERENCE / "reference_bounds.json"
    if not path.exists():
        return []
    return json.loads(path.read_text())["cases"]


CASES = _cases()
pytestmark = pytest.mark.skipif(not CASES, reason=f"reference bounds not found under {REFERENCE}")


def _scale(case):
    return float(np.abs(np.asarray(case["sample_outputs"])).max())


def _bounds(case):
    net = gnn.load(REFERENCE / case["onnx"])
    x = jnp.asarray(case["x"], jnp.float32)
    for sub in case["cases"]:
        box = Box(x - sub["eps"], x + sub["eps"])
        yield sub, jax.jit(crown_bounds)(net, box), jax.jit(ibp_bounds)(net, box)


def test_every_reference_network_is_covered():
    assert {case["name"] for case in CASES} == EXACT_CASES | SMOOTH_CASES


@pytest.mark.parametrize("case", CASES, ids=lambda case: case["name"])
def test_forward_matches_sample_outputs(case):
    net = gnn.load(REFERENCE / case["onnx"])
    inputs = np.asarray(case["sample_inputs"]).reshape((-1, *case["input_shape"]))
    outputs = np.asarray(gnn.forward(net, inputs)).reshape(len(inputs), -1)
    expected = np.asarray(case["sample_outputs"]).reshape(len(inputs), -1)
    np.testing.assert_allclose(outputs, expected, rtol=0, atol=TOLERANCE * _scale(case))


@pytest.mark.parametrize("case", [c for c in CASES if c["name"] in EXACT_CASES], ids=lambda case: case["name"])
def test_crown_and_ibp_equal_auto_lirpa(case):
    atol = TOLERANCE * _scale(case)
    for sub, crown, ibp in _bounds(case):
        np.testing.assert_allclose(crown.lower, sub["crown_lower"], rtol=0, atol=atol)
        np.testing.assert_allclose(crown.upper, sub["crown_upper"], rtol=0, atol=atol)
        np.testing.assert_allclose(ibp.lower, sub["ibp_lower"], rtol=0, atol=atol)
        np.testing.assert_allclose(ibp.upper, sub["ibp_upper"], rtol=0, atol=atol)


@pytest.mark.parametrize("case", [c for c in CASES if c["name"] in SMOOTH_CASES], ids=lambda case: case["name"])
def test_sigmoid_tanh_sound_and_at_most_5_percent_wider(case):
    atol = TOLERANCE * _scale(case)
    net = gnn.load(REFERENCE / case["onnx"])
    for sub, crown, ibp in _bounds(case):
        np.testing.assert_allclose(ibp.lower, sub["ibp_lower"], rtol=0, atol=atol)
        np.testing.assert_allclose(ibp.upper, sub["ibp_upper"], rtol=0, atol=atol)
        # Sound: every sampled output of the eps-ball lies inside our bounds.
        x = np.asarray(case["x"], np.float32)
        points = x + sub["eps"] * draws.uniform(jax.random.PRNGKey(0), (4096, x.size), minval=-1, maxval=1)
        outputs = gnn.forward_flat(net, points)
        assert np.all(outputs >= crown.lower - atol) and np.all(outputs <= crown.upper + atol)
        ratio = np.mean((crown.upper - crown.lower) / (np.asarray(sub["crown_upper"]) - np.asarray(sub["crown_lower"])))
        assert ratio <= 1.05, f"eps={sub['eps']}: CROWN {ratio:.4f} x auto_LiRPA's width"


@pytest.mark.parametrize("case", [c for c in CASES if c["name"] in {"relu_mlp_12x256_0", "cnn_1x8x16_0"}],
                         ids=lambda case: case["name"])
def test_vmap_over_boxes_matches_single_calls(case):
    net = gnn.load(REFERENCE / case["onnx"])
    centers = jnp.asarray(case["sample_inputs"][:8], jnp.float32)
    boxes = Box.tree_unflatten(None, (centers - 0.02, centers + 0.02))
    batched = jax.jit(jax.vmap(crown_bounds, in_axes=(None, 0)))(net, boxes)
    single_fn = jax.jit(crown_bounds)
    for k in range(len(centers)):
        single = single_fn(net, Box(centers[k] - 0.02, centers[k] + 0.02))
        np.testing.assert_allclose(batched.lower[k], single.lower, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(batched.upper[k], single.upper, rtol=1e-5, atol=1e-5)


def test_per_input_eps_vector():
    case = next(c for c in CASES if c["name"] == "relu_mlp_4x32_0")
    net = gnn.load(REFERENCE / case["onnx"])
    x = jnp.asarray(case["x"], jnp.float32)
    eps = jnp.array([0.0, 0.1, 0.01, 0.05])
    box = jax.jit(crown_bounds)(net, Box(x - eps, x + eps))
    wide = jax.jit(crown_bounds)(net, Box(x - 0.1, x + 0.1))
    assert np.all(box.lower >= wide.lower - 1e-6) and np.all(box.upper <= wide.upper + 1e-6)
    assert np.all(box.contains(gnn.forward_flat(net, x)))
