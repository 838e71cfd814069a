"""The project's own network format: one `.npz` with the layer arrays and a JSON header.

The header (array `__header__`, UTF-8 bytes) is
`{"format": "guardian-network", "version": 1, "input_shape": [...], "layers": [{"type": ..., static fields}], "metadata": {...}}`,
plus `"inputs": [[node, ...], ...]` for a network that is not a chain (see `Network.inputs`);
layer k's arrays are stored as `layer{k}.{field}` (float32). `metadata` is any JSON-serializable
dict (numpy/JAX arrays are written as nested lists), e.g. a calibrated estimator error and
the training config.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np

from guardian.files import write_atomic
from guardian.nn.network import Network, as_numpy_config, from_numpy_config

FORMAT, VERSION = "guardian-network", 1


def _to_json(value):
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"metadata value of type {type(value).__name__} is not JSON-serializable")


def save(net: Network, path: str | Path, metadata: dict | None = None) -> Path:
    """Returns the path written: `net` and `metadata` as a `.npz` in the project's format."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"save: the project's network format uses the .npz suffix, got {path.name!r}")
    configs, arrays = [], {}
    for k, layer in enumerate(net.layers):
        config, layer_arrays = as_numpy_config(layer)
        configs.append(config)
        arrays.update({f"layer{k}.{name}": value for name, value in layer_arrays.items()})
    header = {"format": FORMAT, "version": VERSION, "input_shape": list(net.input_shape),
              "layers": configs, "metadata": metadata or {}}
    if not net.is_chain:
        header["inputs"] = [list(sources) for sources in net.inputs]
    text = json.dumps(header, default=_to_json)
    buffer = io.BytesIO()
    np.savez(buffer, __header__=np.frombuffer(text.encode("utf-8"), dtype=np.uint8), **arrays)
    return write_atomic(path, buffer.getvalue())


def load_native(path: str | Path) -> tuple[Network, dict]:
    """Returns (network, metadata) from a file written by `save`; raises ValueError if it is corrupt or truncated."""
    try:
        with np.load(path, allow_pickle=False) as data:
            header = json.loads(bytes(data["__header__"]).decode("utf-8"))
            if header.get("format") != FORMAT or header.get("version") != VERSION:
                raise ValueError(f"format {header.get('format')!r} version {header.get('version')!r}, expected {FORMAT!r} {VERSION}")
            layers = []
            for k, config in enumerate(header["layers"]):
                prefix = f"layer{k}."
                arrays = {name[len(prefix):]: data[name] for name in data.files if name.startswith(prefix)}
                layers.append(from_numpy_config(config, arrays))
            inputs = header.get("inputs")
            net = Network(tuple(layers), tuple(header["input_shape"]), None if inputs is None else tuple(map(tuple, inputs)))
    except FileNotFoundError:
        raise
    except (OSError, EOFError, KeyError, TypeError, ValueError, zipfile.BadZipFile, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a valid GUARDIAN network file ({type(err).__name__}: {err})") from err
    return net, header["metadata"]
