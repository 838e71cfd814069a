"""Compares `bench_verify.py` reports: `python benchmarks/compare_verify.py BEFORE[,BEFORE...] AFTER[,AFTER...] [out.md]`.

For every network and method in both sides, prints the largest difference of the bounds on the same boxes
(absolute, and relative to 1 + the largest |bound|), and the single-call median latency and the batched
throughput before and after, each side's best over its reports (the least latency, the most throughput: runs
on a shared machine differ by more than the versions do), as a Markdown table (also written to out.md).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def best(reports: list[dict]) -> dict:
    """Returns the first report's results with each latency the least and each throughput the most over `reports`."""
    results = {name: dict(result) for name, result in reports[0]["results"].items()}
    for name, result in results.items():
        runs = [r["results"][name] for r in reports if name in r["results"]]
        result["single_call_median_us"] = min(run["single_call_median_us"] for run in runs)
        result["batch_boxes_per_s"] = max(run["batch_boxes_per_s"] for run in runs)
    return {"results": results}


def compare(before: dict, after: dict) -> list[dict]:
    """Returns one row per result name present in both reports."""
    rows = []
    for name in before["results"]:
        if name not in after["results"]:
            continue
        old, new = before["results"][name], after["results"][name]
        bounds_old = np.array([old["bounds_lower"], old["bounds_upper"]])
        bounds_new = np.array([new["bounds_lower"], new["bounds_upper"]])
        difference = float(np.abs(bounds_new - bounds_old).max())
        rows.append({"name": name, "method": new["method"], "max_difference": difference,
                     "relative_difference": difference / (1.0 + float(np.abs(bounds_old).max())),
                     "single_before_us": old["single_call_median_us"], "single_after_us": new["single_call_median_us"],
                     "throughput_before": old["batch_boxes_per_s"], "throughput_after": new["batch_boxes_per_s"]})
    return rows


def table(rows: list[dict]) -> str:
    """Returns the rows as a Markdown table."""
    lines = ["| network | method | max bound difference (relative) | single call before → after (µs) | "
             "batch boxes/s before → after |", "| --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['name']} | {r['method']} | {r['max_difference']:.1e} ({r['relative_difference']:.1e}) | "
                     f"{r['single_before_us']:.0f} → {r['single_after_us']:.0f} | "
                     f"{r['throughput_before']:.0f} → {r['throughput_after']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str]) -> None:
    before, after = (best([json.loads(Path(p).read_text()) for p in side.split(",")]) for side in argv[1:3])
    text = table(compare(before, after))
    print(text)
    if len(argv) > 3:
        Path(argv[3]).write_text(text + "\n")


if __name__ == "__main__":
    main(sys.argv)
