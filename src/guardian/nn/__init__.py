"""Neural networks: the layer-graph type, its forward pass, loaders/savers, training and error calibration."""

from pathlib import Path

from guardian.nn.network import (
    Activation, Add, AveragePool2d, Clip, Concat, Conv2d, Dense, Elu, Flatten, GlobalAveragePool, LeakyReLU, LinearLayer,
    MatMul, MaxPool2d, Network, Normalization, Pad, ReLU, Reshape, Sigmoid, Softplus, Sub, Tanh, Transpose, forward,
    forward_flat,
)
from guardian.nn.native import load_native, save
from guardian.nn.nnet_loader import load_nnet
from guardian.nn.onnx_loader import load_onnx
from guardian.nn.calibrate import ErrorCalibration, calibrate_error
from guardian.nn.train import init_mlp, train_regression

_LOADERS = {".onnx": load_onnx, ".nnet": load_nnet, ".npz": lambda path: load_native(path)[0]}


def load(path: str | Path) -> Network:
    """Returns the network at `path`, read by suffix: .onnx (ONNX), .nnet (NNet text), .npz (the project's format)."""
    suffix = Path(path).suffix.lower()
    if suffix not in _LOADERS:
        raise ValueError(f"load: unknown network file suffix {suffix!r} (expected one of {sorted(_LOADERS)})")
    return _LOADERS[suffix](path)


__all__ = [
    "Activation", "Add", "AveragePool2d", "Clip", "Concat", "Conv2d", "Dense", "Elu", "ErrorCalibration", "Flatten",
    "GlobalAveragePool", "LeakyReLU", "LinearLayer", "MatMul", "MaxPool2d", "Network", "Normalization", "Pad", "ReLU",
    "Reshape", "Sigmoid", "Softplus", "Sub", "Tanh", "Transpose", "calibrate_error", "forward", "forward_flat",
    "init_mlp", "load", "load_native", "load_nnet", "load_onnx", "save", "train_regression",
]
