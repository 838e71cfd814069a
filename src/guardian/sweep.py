"""`guardian sweep SCENARIO --eps LIST`: a scenario run at every attack budget ε (and every variant), one table and figure.

Each point is one unit — a pure function of (scenario, config, output folder) returning a plain
row — so the points run locally or as Ray tasks (`guardian.executor`) and the merged table does
not depend on where they ran. A scenario module may define `sweep_point(config, out) -> dict`
(the runway's reports departures from several starts); otherwise a point is `run(config, out)`'s
"summary" (else its "filters"), flattened to scalar columns. `--vary FIELD=V1,V2` repeats the sweep for each value of a config field (the
product over several), e.g. `--vary camera=render,gan --vary attack=state-target,rudder-target`.

Writes sweep.json (the rows and settings), sweep.md (the table) and sweep.png (per metric, a line
per variant over ε, the paper's ε = 0.021 marked), and every point's own run files under eps_*/.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
from pathlib import Path

from guardian.executor import add_executor_arguments, executor_from_args, map_units
from guardian.scenarios.common import to_jsonable

PAPER_EPS = 0.021  # the runway experiment's attack budget in the paper


def flatten(summary: dict, prefix: str = "") -> dict:
    """Returns the nested dict's scalar leaves keyed "outer.inner"."""
    row = {}
    for key, value in summary.items():
        if isinstance(value, dict):
            row.update(flatten(value, f"{prefix}{key}."))
        elif isinstance(value, (bool, int, float, str)) or value is None:
            row[f"{prefix}{key}"] = value
    return row


def sweep_unit(unit: tuple) -> dict:
    """Runs one point: unit = (scenario, config, out folder, variant label); returns its row."""
    from guardian.scenarios.registry import scenario_module

    scenario, config, out, variant = unit
    module = scenario_module(scenario)
    if hasattr(module, "sweep_point"):
        row = module.sweep_point(config, Path(out))
    else:
        metrics = module.run(config, Path(out))
        row = flatten(metrics.get("summary") or metrics.get("filters", {}))
    row = {"variant": variant, "eps": float(config.eps), **row}
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / "row.json").write_text(json.dumps(to_jsonable(row), indent=2))  # kept if the sweep is cut short
    return row


def parse_value(text: str, default):
    """Returns `text` as the type of a config field's default (None: float if it parses, else str)."""
    if text.lower() in ("none", "null"):
        return None
    if isinstance(default, bool):
        return text.lower() in ("1", "true", "yes", "on")
    if isinstance(default, int):
        return int(text)
    if isinstance(default, float) or default is None:
        try:
            return float(text)
        except ValueError:
            if default is not None:
                raise
    return text


def variants(base, vary: list[str]) -> list[tuple[str, object]]:
    """Returns (label, config) for every combination of `FIELD=V1,V2` settings over `base`."""
    fields = {f.name for f in dataclasses.fields(base)}
    axes = []
    for item in vary:
        name, _, values = item.partition("=")
        if name not in fields or not values:
            raise SystemExit(f"--vary {item!r}: expected FIELD=V1,V2 with FIELD one of {sorted(fields)}")
        axes.append([(name, parse_value(v, getattr(base, name))) for v in values.split(",")])
    combos = list(itertools.product(*axes)) if axes else [()]
    return [(", ".join(f"{k}={v}" for k, v in combo) or "base", dataclasses.replace(base, **dict(combo)))
            for combo in combos]


def run_sweep(scenario: str, base, eps_values: list[float], out, vary: list[str] | None = None,
              executor=None) -> dict:
    """Runs every (variant, ε) point, writes sweep.json, sweep.md and sweep.png under `out`, returns the record."""
    out = Path(out)
    units = []
    for v, (label, config) in enumerate(variants(base, vary or [])):
        for eps in eps_values:
            folder = out / (f"v{v}_eps_{eps:g}" if vary else f"eps_{eps:g}")
            units.append((scenario, dataclasses.replace(config, eps=eps), str(folder), label))
    rows = map_units(sweep_unit, units, executor, description=f"sweep {scenario}")
    record = {"scenario": scenario, "eps": list(eps_values), "vary": vary or [], "paper_eps": PAPER_EPS,
              "base_config": dataclasses.asdict(base), "rows": rows}
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps(to_jsonable(record), indent=2))
    (out / "sweep.md").write_text(table(rows))
    plot(rows, out / "sweep.png")
    return record


def _format(value) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}" if math.isfinite(value) else str(value)
    return "" if value is None else str(value)


def table(rows: list[dict]) -> str:
    """Returns the rows as a Markdown table (columns in first-seen order)."""
    columns = list(dict.fromkeys(k for row in rows for k in row))
    lines = ["| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)]
    lines += ["| " + " | ".join(_format(row.get(c)) for c in columns) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: Path) -> None:
    """Writes one panel per numeric column, a line per variant over ε, the paper's ε dashed."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = [c for c in dict.fromkeys(k for row in rows for k in row)
               if c not in ("variant", "eps") and all(isinstance(r.get(c), (int, float, bool)) for r in rows)]
    if not columns:
        return
    cols = min(3, len(columns))
    fig, axes = plt.subplots(math.ceil(len(columns) / cols), cols, figsize=(4.2 * cols, 3.0 * math.ceil(len(columns) / cols)),
                             squeeze=False)
    labels = list(dict.fromkeys(r["variant"] for r in rows))
    for ax, column in zip(axes.flat, columns):
        for label in labels:
            points = sorted((r["eps"], float(r[column])) for r in rows if r["variant"] == label)
            ax.plot(*zip(*points), marker="o", ms=3, label=label)
        ax.axvline(PAPER_EPS, color="grey", ls="--", lw=1)
        ax.set_title(column, fontsize=8)
        ax.set_xlabel("ε", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(columns):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    """`guardian sweep SCENARIO --eps LIST --out DIR [--vary FIELD=V1,V2]... [scenario options]`."""
    from guardian.scenarios.registry import load_config, scenario_module

    parser = argparse.ArgumentParser(prog="guardian sweep", description=__doc__.splitlines()[0])
    parser.add_argument("scenario")
    parser.add_argument("--eps", required=True, help="comma-separated attack budgets")
    parser.add_argument("--out", required=True)
    parser.add_argument("--vary", action="append", default=[], help="FIELD=V1,V2: repeat the sweep per value")
    parser.add_argument("--config", default=None, help="a TOML/JSON/YAML config file for the base")
    add_executor_arguments(parser)
    args, rest = parser.parse_known_args(argv)
    module = scenario_module(args.scenario)
    scenario_parser = argparse.ArgumentParser(prog=f"guardian sweep {args.scenario}")
    module.add_arguments(scenario_parser)
    base = module.config_from_args(scenario_parser.parse_args(rest), load_config(module, args.config))
    eps_values = [float(e) for e in args.eps.split(",")]
    record = run_sweep(args.scenario, base, eps_values, args.out, args.vary, executor_from_args(args))
    print(table(record["rows"]))
    print(f"wrote {args.out}/sweep.json, sweep.md, sweep.png")
    return 0
