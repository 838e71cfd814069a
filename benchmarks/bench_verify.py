"""Latency and throughput of jitted CROWN (and α-CROWN on the graphs): `python benchmarks/bench_verify.py [out.json]
[--async-dispatch] [--quick]`.

Measures the median latency of one jitted CROWN call (network weights closed over, as in
`CrownBounder`) for the 12-input 2x256 ReLU MLP and TinyTaxiNet (chains: CROWN's fast path),
and for two graphs built here on a 1x16x16 image (random weights, seed 0): a residual CNN (a
stride-2 conv stem, one residual block, global average pooling) and a pooling CNN (conv, max
pool, conv, average pool); and the throughput of a vmapped batch of boxes (1,000; 100 for the
CNNs, whose backward passes carry 256 x 1,024 coefficients per box); for the two graphs also α-CROWN
(graph CROWN's output pass with optimized ReLU slopes) and its mean width against CROWN's on the same
boxes; writes the numbers, the bounds of the first 16 boxes and machine info as JSON
(default benchmarks/out/verify.json). Two versions of the library compare with
`python benchmarks/compare_verify.py before.json after.json` (run this script with each on the path);
`--quick` makes a tenth of the single calls and a third of the batches, so that runs of the two can
alternate, and compare_verify takes the best of several runs per side (comma-separated files). JAX runs with synchronous CPU dispatch, as the `guardian`
command does (`guardian.runtime.use_synchronous_dispatch`); `--async-dispatch` keeps JAX's default.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import guardian.nn as gnn
from guardian.runtime import use_synchronous_dispatch
from guardian.scenarios.common import call_times, environment
from guardian.sets import Box
from guardian.verify import output_bounds

REFERENCE = Path(__file__).resolve().parents[1] / ".." / "shared" / "reference" / "nnv"
NETWORKS = {"relu_mlp_12x256": "relu_mlp_12x256_0.onnx", "tiny_taxinet": "tiny_taxinet.onnx"}
EPS, BATCH, CNN_BATCH, SINGLE_CALLS, BATCH_CALLS, BOUNDS_KEPT = 0.01, 1000, 100, 3000, 30, 16


def _conv(key, out_channels, in_channels, stride=1):
    weight = jax.random.normal(key, (out_channels, in_channels, 3, 3)) * np.sqrt(2.0 / (9 * in_channels))
    return gnn.Conv2d(weight, 0.1 * jax.random.normal(jax.random.fold_in(key, 1), (out_channels,)), (stride, stride),
                      ((1, 1), (1, 1)))


def residual_cnn(key) -> gnn.Network:
    """Returns stem conv (4 channels, stride 2) -> ReLU -> [conv -> ReLU -> conv] + skip -> ReLU -> global mean -> dense 2."""
    keys = jax.random.split(key, 4)
    layers = (_conv(keys[0], 4, 1, 2), gnn.ReLU(), _conv(keys[1], 4, 4), gnn.ReLU(), _conv(keys[2], 4, 4), gnn.Add(),
              gnn.ReLU(), gnn.GlobalAveragePool(), gnn.Flatten(), gnn.Dense(jax.random.normal(keys[3], (2, 4)), jnp.zeros(2)))
    inputs = ((0,), (1,), (2,), (3,), (4,), (5, 2), (6,), (7,), (8,), (9,))
    return gnn.Network(layers, (1, 16, 16), inputs)


def pooling_cnn(key) -> gnn.Network:
    """Returns conv (4 channels) -> ReLU -> max pool 2x2 -> conv -> ReLU -> average pool 2x2 -> dense 2."""
    keys = jax.random.split(key, 3)
    layers = (_conv(keys[0], 4, 1), gnn.ReLU(), gnn.MaxPool2d((2, 2), (2, 2)), _conv(keys[1], 4, 4), gnn.ReLU(),
              gnn.AveragePool2d((2, 2), (2, 2)), gnn.Flatten(),
              gnn.Dense(jax.random.normal(keys[2], (2, 64)) / 8.0, jnp.zeros(2)))
    return gnn.Network(layers, (1, 16, 16))


def bench_network(net: gnn.Network, batch: int = BATCH, method: str = "crown") -> dict:
    """Returns single-call latency (us), batched throughput (boxes/s), the mean output width over the
    batch's boxes of jitted `method` (`guardian.verify.output_bounds`) for `net`, and the bounds of the first
    BOUNDS_KEPT boxes (lists (k, m)), for comparing two versions of the library on the same boxes."""
    def bounds(lower, upper):
        box = output_bounds(net, Box.tree_unflatten(None, (lower, upper)), method)
        return box.lower, box.upper

    single, batched = jax.jit(bounds), jax.jit(jax.vmap(bounds))
    centers = jax.random.uniform(jax.random.PRNGKey(0), (batch, net.input_size), jnp.float32)
    times = call_times(single, centers[0] - EPS, centers[0] + EPS, repeats=SINGLE_CALLS, warmup=10)
    batch_times = call_times(batched, centers - EPS, centers + EPS, repeats=BATCH_CALLS, warmup=10)
    lower, upper = batched(centers - EPS, centers + EPS)
    return {
        "method": method,
        "mean_width": float(jnp.mean(upper - lower)),
        "single_call_median_us": float(np.median(times) * 1e6),
        "single_call_p10_us": float(np.percentile(times, 10) * 1e6),
        "single_call_p90_us": float(np.percentile(times, 90) * 1e6),
        "batch_size": batch,
        "batch_median_ms": float(np.median(batch_times) * 1e3),
        "batch_boxes_per_s": float(batch / np.median(batch_times)),
        "eps": EPS,
        "bounds_lower": np.asarray(lower[:BOUNDS_KEPT]).tolist(),
        "bounds_upper": np.asarray(upper[:BOUNDS_KEPT]).tolist(),
    }


def main(argv: list[str]) -> None:
    global SINGLE_CALLS, BATCH_CALLS
    asynchronous = "--async-dispatch" in argv
    if "--quick" in argv:  # a tenth of the calls: for interleaving runs of two versions
        SINGLE_CALLS, BATCH_CALLS = SINGLE_CALLS // 10, BATCH_CALLS // 3
    argv = [a for a in argv if a not in ("--async-dispatch", "--quick")]
    if not asynchronous:
        use_synchronous_dispatch()
    out = Path(argv[1]) if len(argv) > 1 else Path(__file__).resolve().parent / "out" / "verify.json"
    results = {name: bench_network(gnn.load(REFERENCE / file)) for name, file in NETWORKS.items()}
    for name, build in (("residual_cnn_16x16", residual_cnn), ("pooling_cnn_16x16", pooling_cnn)):
        results[name] = bench_network(build(jax.random.PRNGKey(0)), CNN_BATCH)
        tight = bench_network(build(jax.random.PRNGKey(0)), CNN_BATCH, "alpha-crown")
        results[f"{name}_alpha_crown"] = {**tight, "width_over_crown": tight["mean_width"] / results[name]["mean_width"]}
    report = {
        "machine": environment() | {"device": str(jax.devices()[0]),
                                    "dispatch": "asynchronous" if asynchronous else "synchronous"},
        "targets": {"single_call_us": 100, "relu_mlp_12x256_batch_boxes_per_s": 20000},
        "results": results,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main(sys.argv)
