"""Fills the generated blocks of README.md and docs/*.md from the artefacts that measured them.

A generated block is the text between `<!-- generated: NAME -->` and `<!-- end: NAME -->`; its
content is whatever BLOCKS[NAME] renders from its JSON artefacts under docs/ (or, for the CLI
reference, from the argparse parsers). Numbers typed by hand drift; numbers rendered from the file
that measured them do not.

    python docs/generate.py            # rewrite every block
    python docs/generate.py --check    # exit 1 if a block differs from what its artefacts give

To change a number, rerun the command that made its artefact (listed in ARTEFACTS and in each
block), commit the new JSON, and run this script.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
BLOCK = re.compile(r"(<!-- generated: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- end: (?P=name) -->)", re.S)

# artefact (relative to docs/) -> the command that wrote it (the runs this page set wrote carry it too)
ARTEFACTS = {
    "runs/scalar_eps0.1.json": "guardian run scalar --eps 0.1 --out out/scalar",
    "runs/scalar_eps0.2.json": "guardian run scalar --eps 0.2 --out out/scalar-0.2",
    "runs/scalar_cbf.json": "guardian run scalar-cbf --eps 0.1 0.2 --out out/scalar-cbf",
    "runs/scalar_cbf_sweep.json": "guardian run scalar-cbf --sweep-eps 0.02:0.4:0.02 --out out/scalar-cbf-sweep",
    "runs/landmarks.json": "guardian run landmarks --layout both --filter both --trajectories 20 --out out/landmarks",
    "runs/taxinet_camera_model_default.json":
        "guardian run taxinet --camera gan --error-model camera-model --out out/taxinet-camera-model",
    "audits/taxinet_default_10000x30.json": "guardian audit taxinet --trials 10000 --horizon 30 --out out/audit",
    "audits/taxinet_alpha_crown_refine_10000x30.json":
        "guardian audit taxinet --trials 10000 --horizon 30 --refine alpha-crown --out out/audit",
    "audits/taxinet_authors_1000x30.json":
        "guardian audit taxinet --trials 1000 --horizon 30 --config configs/taxinet_authors.toml --out out/audit",
    "audits/taxinet_camera_model_1000x30.json":
        "guardian audit taxinet --trials 1000 --horizon 30 --config configs/taxinet_camera_model.toml --out out/audit",
    "audits/taxinet_camera_model_10000x30.json":
        "guardian audit taxinet --trials 10000 --horizon 30 --config configs/taxinet_camera_model.toml --out out/audit",
    "audits/taxinet_camera_model_1000x150.json":
        "guardian audit taxinet --trials 1000 --config configs/taxinet_camera_model.toml --out out/audit",
    "bench.json": "guardian bench --out out/bench",
    "eager_calls.json": "guardian bench --only eager-calls --quick --out out/bench",
}

Load = Callable[[str], dict]


@dataclass(frozen=True)
class Block:
    """A generated block: the artefacts it reads (relative to docs/) and its renderer."""

    artefacts: tuple[str, ...]
    render: Callable[[Load], str]
    optional: tuple[str, ...] = ()  # read when present (a line says how to make them when not)


def command_of(path: str, data: dict | None = None) -> str:
    """Returns the command that wrote artefact `path` (ARTEFACTS; `data` is unused, kept for the call sites)."""
    return ARTEFACTS[path]


def machine(data: dict) -> str:
    """Returns 'N-core MACHINE (BACKEND), load L' from an artefact's environment record."""
    env = data.get("environment") or data.get("machine") or {}
    if not env:
        return "machine not recorded"
    text = f"{env.get('cpu_count', '?')}-core {env.get('machine', '?')} ({env.get('backend', 'cpu')})"
    load = env.get("load_average_1_5_15")
    return text + (f", load {load[0]:.1f}" if load else "")


def ms(value: float) -> str:
    """Returns a latency in ms with three significant decimals."""
    return f"{value:.3f}" if value < 10 else f"{value:.1f}"


def count(value: int) -> str:
    """Returns an integer with thousands separators."""
    return f"{value:,}"


def interval(values) -> str:
    """Returns [a, b] to four decimals."""
    return "[" + ", ".join(f"{v:.4f}" for v in values) + "]"


# ---------------------------------------------------------------- the CLI reference


def _capture(argv: list[str]) -> str:
    """Returns what `guardian ARGV` prints (a --help call), with a fixed line width."""
    from guardian import cli
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        try:
            cli.main(argv)
        except SystemExit:
            pass
    return buffer.getvalue().rstrip()


def render_cli(load: Load) -> str:
    """Returns the CLI reference: every command's and every scenario's --help, from the parsers."""
    import argparse as ap

    from guardian import cli
    from guardian.scenarios.registry import SCENARIOS, scenario_summary

    os.environ["COLUMNS"] = "100"  # argparse wraps to the terminal: fix it so the text is reproducible
    parser = cli.build_parser()
    commands = next(a for a in parser._actions if isinstance(a, ap._SubParsersAction))
    block = lambda argv: ["```text", _capture(argv), "```", ""]
    helps = {a.dest: a.help for a in commands._choices_actions}
    lines = ["## `guardian`", "", *block(["--help"])]
    for name in commands.choices:
        lines += [f"## `guardian {name}`", "", helps[name][0].upper() + helps[name][1:] + ".", ""]
        if name == "run":
            lines += block(["run", "--help"])
            for scenario in SCENARIOS:
                lines += [f"### `guardian run {scenario}`", "", scenario_summary(scenario), "",
                          *block(["run", scenario, "--help"])]
        elif name in ("audit", "sweep"):  # their parsers take the scenario first
            lines += block([name, "scalar", "--help"])
            if name == "sweep":
                lines += ["It also takes the scenario's own options (`guardian run SCENARIO --help`).", ""]
        else:
            lines += block([name, "--help"])
    return "\n".join(lines).rstrip() + "\n"


# ---------------------------------------------------------------- scalar and the CBF comparison

SCALAR = ("runs/scalar_eps0.1.json", "runs/scalar_eps0.2.json")
FILTER_NAMES = {"none": "no filter", "hj": "standard HJ filter", "guardian": "GUARDIAN"}


def render_scalar_metrics(load: Load) -> str:
    """Returns the README's excerpt of the scalar run's metrics.json (GUARDIAN's entry)."""
    data = load(SCALAR[0])
    guardian = data["filters"]["guardian"]
    keys = ("violations", "min_margin", "interventions", "faults", "step_time_ms", "assumption_2",
            "true_state_outside_state_set_steps")
    excerpt = {"eps": data["eps"], "filters": {"guardian": {k: guardian[k] for k in keys}, "...": "..."},
               "value_function": {k: data["value_function"][k] for k in ("safe_set", "one_step_invariant_set")},
               "guarantee": {"statement": data["guarantee"]["statement"]}}
    text = json.dumps(rounded(excerpt), indent=2, ensure_ascii=False)
    text = re.sub(r"\[\s+(\S+),\s+(\S+)\s+\]", r"[\1, \2]", text)  # intervals on one line
    cache = " (V from the cache)" if data["value_function"].get("cached") else ""
    return (f"```json\n{text}\n```\n\n`{command_of(SCALAR[0], data)}`: {data['wall_time_s']:.0f} s{cache} on a "
            f"{machine(data)}; the artefact is [docs/{SCALAR[0]}](docs/{SCALAR[0]}).\n")


def rounded(value, digits: int = 5):
    """Returns `value` with every float rounded to `digits` significant digits (for excerpts)."""
    if isinstance(value, float):
        return float(f"{value:.{digits}g}")
    if isinstance(value, dict):
        return {k: rounded(v, digits) for k, v in value.items()}
    if isinstance(value, list):
        return [rounded(v, digits) for v in value]
    return value


def render_scalar(load: Load) -> str:
    """Returns docs/scalar.md's table: per ε and filter, violations, margin, interventions, latency."""
    lines = ["| ε | filter | violating steps | min margin 1 − \\|x\\| | interventions (Assumption 2 held) | "
             "x ∉ X̄ steps | step, median ms (p99) |", "| --- | --- | --- | --- | --- | --- | --- |"]
    notes = []
    for path in SCALAR:
        data = load(path)
        for name, label in FILTER_NAMES.items():
            f = data["filters"][name]
            held = f" ({f['assumption_2']['held']} of {f['assumption_2']['interventions_checked']})" \
                if f["assumption_2"]["interventions_checked"] else ""
            outside = f.get("true_state_outside_state_set_steps", "—")
            lines.append(f"| {data['eps']} | {label} | {f['violations']} | {f['min_margin']:+.4f} | "
                         f"{f['interventions']}{held} | {outside} | {ms(f['step_time_ms'])} ({ms(f['step_time_p99_ms'])}) |")
        vf = data["value_function"]
        notes.append(f"- `{command_of(path, data)}` ([{Path(path).name}]({path}), {data['wall_time_s']:.0f} s, "
                     f"{machine(data)}): Ω* = {interval(vf['safe_set'])}, Ω̄* = {interval(vf['one_step_invariant_set'])}, "
                     f"V certified: {vf['certificate']['certified']}; guarantee: {data['guarantee']['statement']}")
    return "\n".join(lines + [""] + notes) + "\n"


CBF, CBF_SWEEP = "runs/scalar_cbf.json", "runs/scalar_cbf_sweep.json"
CBF_LABELS = {"guardian": "GUARDIAN", "mrcbf": "MR-CBF", "rcbf": "R-CBF", "rcbfqp": "R-CBF-QP", "none": "no filter"}


def render_cbf(load: Load) -> str:
    """Returns docs/cbf_comparison.md's panel table and its claims, per ε and method."""
    data = load(CBF)
    lines = ["| ε | method | violating steps (below −1 / above +1) | min state | failed solves | "
             "steady-state \\|x − 0.95\\| | mean 1 − \\|x\\| before the switch | step, median ms |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    claims = ["", "| ε | the paper's claim | reproduced |", "| --- | --- | --- |"]
    for eps, result in data["by_eps"].items():
        for name, label in CBF_LABELS.items():
            m = result["methods"][name]
            lines.append(f"| {eps} | {label} | {m['violations']} ({m['violations_lower']} / {m['violations_upper']}) | "
                         f"{m['min_state']:+.4f} | {m['failed_solves']} | {m['steady_state_distance']:.4f} | "
                         f"{m['lower_phase_margin']:.4f} | {ms(m['step_time_ms'])} |")
        for claim in result["paper_claims"].values():
            if claim["stated_at_this_eps"]:
                claims.append(f"| {eps} | {claim['claim']} | {'yes' if claim['reproduced'] else '**no**'} |")
    source = (f"`{command_of(CBF, data)}` ([{Path(CBF).name}]({CBF}), {data['wall_time_s']:.0f} s, {machine(data)}).")
    return "\n".join(lines + claims + ["", source]) + "\n"


def cbf_claims_held(data: dict) -> tuple[int, int]:
    """Returns (reproduced, stated) over the paper's claims at the ε where it states them."""
    stated = [c for r in data["by_eps"].values() for c in r["paper_claims"].values() if c["stated_at_this_eps"]]
    return sum(c["reproduced"] for c in stated), len(stated)


def thresholds(data: dict) -> str:
    """Returns 'GUARDIAN a, MR-CBF b, ...' from a sweep's paper thresholds (None: 'none')."""
    paper = data["sweep"]["paper_thresholds"]
    names = {"guardian": "GUARDIAN", "eps_M": "MR-CBF", "eps_R": "R-CBF", "eps_Q": "R-CBF-QP"}
    return ", ".join(f"{label} {'none' if paper[k] is None else f'{paper[k]:g}'}" for k, label in names.items())


def initial_limit(data: dict) -> str:
    """Returns ' (GUARDIAN's: where the initial state itself becomes unsafe)' when the sweep says so."""
    limited = data["sweep"]["limited_by_initial_state"]
    return "; GUARDIAN's is where the initial state itself becomes unsafe" if "guardian" in limited else ""


def render_cbf_sweep(load: Load) -> str:
    """Returns docs/cbf_comparison.md's sweep thresholds and where the initial state becomes unsafe."""
    data = load(CBF_SWEEP)
    sweep = data["sweep"]
    eps = sweep["eps"]
    lines = ["| method | largest ε without violation | without failed solve | without either |",
             "| --- | --- | --- | --- |"]
    fmt = lambda v: "none" if v is None else f"{v:g}"
    for name, label in CBF_LABELS.items():
        t = sweep["thresholds"][name]
        lines.append(f"| {label} | {fmt(t['largest_eps_without_violation'])} | "
                     f"{fmt(t['largest_eps_without_failed_solve'])} | "
                     f"{fmt(t['largest_eps_without_violation_or_failed_solve'])} |")
    limited = ", ".join(CBF_LABELS.get(k, k) for k in sweep["limited_by_initial_state"]) or "none"
    lines += ["", f"ε swept from {eps[0]:g} to {eps[-1]:g} in {len(eps)} steps. The paper's thresholds: "
              f"{thresholds(data)}. Past ε = {fmt(sweep['initial_state_safe_up_to_eps'])} the initial state "
              f"(x̂₀ = 0 under the +ε bias) is itself outside |x| ≤ 1, so no filter avoids a violation there; "
              f"limited by that: {limited}.", "",
              f"`{command_of(CBF_SWEEP, data)}` ([{Path(CBF_SWEEP).name}]({CBF_SWEEP}), "
              f"{data['wall_time_s']:.0f} s, {machine(data)})."]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- the README's results table

LANDMARKS = "runs/landmarks.json"
RUNWAY = "runs/taxinet_camera_model_default.json"
RUNWAY_AUDIT = "audits/taxinet_camera_model_10000x30.json"
DEFAULT_AUDIT = "audits/taxinet_default_10000x30.json"


def _landmarks_row(load: Load, present: bool) -> str:
    if not present:
        return (f"| [Landmark navigation](docs/landmarks.md) | GUARDIAN keeps the attacked trajectories in the "
                f"square where the standard HJ filter lets them leave (numbers on the page) | "
                f"`{ARTEFACTS[LANDMARKS]}` | not committed yet |")
    data = load(LANDMARKS)
    panels = data["panels"]
    def leave(key):  # of the trajectories that start in Ω* (the theorem's premise), as `guardian reproduce` counts
        panel = panels[key]
        inside = panel["trajectories"] - panel.get("trajectories_starting_outside_omega_star", 0)
        return f"{panel['trajectories_leaving_square']} of {inside}"

    return (f"| [Landmark navigation](docs/landmarks.md) | leave the square: GUARDIAN {leave('square/guardian')} "
            f"(square), {leave('triangle/guardian')} (triangle); standard HJ {leave('square/hj')}, "
            f"{leave('triangle/hj')}; step {ms(panels['triangle/guardian']['step_time_ms'])} ms | "
            f"`{command_of(LANDMARKS, data)}` | [{Path(LANDMARKS).name}](docs/{LANDMARKS}) |")


def render_results(load: Load, landmarks_present: bool | None = None) -> str:
    """Returns the README's results table: one line per experiment, each from its artefact."""
    if landmarks_present is None:
        landmarks_present = getattr(load, "exists", lambda p: False)(LANDMARKS)
    s1, s2, cbf, sweep = load(SCALAR[0]), load(SCALAR[1]), load(CBF), load(CBF_SWEEP)
    run, audit, default = load(RUNWAY), load(RUNWAY_AUDIT), load(DEFAULT_AUDIT)
    g = run["filters"]["guardian"]
    mc, width = g["monte_carlo"], g["state_set_width"]
    none = run["filters"]["none"]
    unfiltered = f"{'leaves' if none['left_runway'] else 'stays'} (margin {none['min_margin_m']:.1f} m)"
    held, stated = cbf_claims_held(cbf)
    rows = [
        "| experiment | result | command | artefact |", "| --- | --- | --- | --- |",
        f"| [Scalar system](docs/scalar.md) | violating steps at ε = {s1['eps']} / {s2['eps']}: GUARDIAN "
        f"{s1['filters']['guardian']['violations']} / {s2['filters']['guardian']['violations']}, standard HJ "
        f"{s1['filters']['hj']['violations']} / {s2['filters']['hj']['violations']}, no filter "
        f"{s1['filters']['none']['violations']} / {s2['filters']['none']['violations']}; "
        f"Ω̄* = {interval(s1['value_function']['one_step_invariant_set'])} | `{command_of(SCALAR[0], s1)}` | "
        f"[{Path(SCALAR[0]).name}](docs/{SCALAR[0]}), [{Path(SCALAR[1]).name}](docs/{SCALAR[1]}) |",
        f"| [CBF comparison](docs/cbf_comparison.md) | {held} of {stated} of the paper's claims reproduced; "
        f"largest safe ε (MR-CBF: also without a failed solve): {thresholds(sweep)}{initial_limit(sweep)} | "
        f"`{command_of(CBF, cbf)}` | "
        f"[{Path(CBF).name}](docs/{CBF}), [{Path(CBF_SWEEP).name}](docs/{CBF_SWEEP}) |",
        _landmarks_row(load, landmarks_present),
        f"| [Runway taxiing, camera-model X̄](docs/taxinet.md) | GUARDIAN {'leaves' if g['left_runway'] else 'stays'} "
        f"(margin {g['min_margin_m']:.1f} m), unfiltered {unfiltered}, under PGD at ε = {run['eps']}; "
        f"x ∉ X̄ at {g['true_state_outside_state_set_steps']} steps; X̄ {width['cross_track_m']['median']:.2f} m × "
        f"{width['heading_deg']['median']:.2f}° (median); {count(mc['departures'])} of {count(mc['num_rollouts'])} "
        f"Monte Carlo rollouts leave; audit: {audit['violations']} violations in {count(audit['attempts'])} × "
        f"{audit['horizon']} | `{command_of(RUNWAY, run)}` | [{Path(RUNWAY).name}](docs/{RUNWAY}), "
        f"[{Path(RUNWAY_AUDIT).name}](docs/{RUNWAY_AUDIT}) |",
        f"| [Runway taxiing, default](docs/taxinet.md) (calibrated e, a δ) | audit: {default['violations']} violations in "
        f"{count(default['attempts'])} × {default['horizon']}, {default['guarantee_failures']} at the "
        f"{count(default['guarantee_steps'])} steps where the premises held | `{command_of(DEFAULT_AUDIT, default)}` | "
        f"[{Path(DEFAULT_AUDIT).name}](docs/{DEFAULT_AUDIT}) |",
    ]
    return "\n".join(rows) + "\n"


# ---------------------------------------------------------------- latency (docs/bench.json)


def render_latency(load: Load) -> str:
    """Returns the filter step's latency per scenario from docs/bench.json (`guardian bench`)."""
    data = load("bench.json")
    lines = ["| scenario | variant | step, median ms (p99) | bounds ms | Φ ms | u* ms | steps/s at batch 10,000 |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for scenario, variants in data["latency"].items():
        for variant, row in variants.items():
            part = lambda key: ms(row[key]["median_ms"]) if key in row else "—"
            batched = row["batched"]["10000"]["steps_per_s"]
            lines.append(f"| {scenario} | {variant} | {ms(row['step']['median_ms'])} ({ms(row['step']['p99_ms'])}) | "
                         f"{part('bounds')} | {part('phi')} | {part('safe_control')} | {batched:,.0f} |")
    lines += ["", f"`{command_of('bench.json')}` ([bench.json](bench.json), {machine(data)}; "
              f"{'quick' if data.get('quick') else 'full'} suite). An intervening step: bounds, Φ and the u* search."]
    return "\n".join(lines) + "\n"


def render_eager_calls(load: Load) -> str:
    """Returns the entry points' direct-call times from docs/eager_calls.json (`guardian bench --only eager-calls`)."""
    data = load("eager_calls.json")
    lines = ["| entry point | first call ms | second call ms | jitted ms | second / jitted |",
             "| --- | --- | --- | --- | --- |"]
    lines += [f"| {r['entry_point']} | {r['first_call_ms']:.0f} | {ms(r['second_call_ms'])} | {ms(r['jitted_ms'])} | "
              f"{r['second_over_jitted']:.2f} |" for r in data["eager_calls"]]
    lines += ["", f"`{command_of('eager_calls.json')}` ([eager_calls.json](eager_calls.json), {machine(data)})."]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- audits (docs/audits/*.json)

AUDITS = ("audits/taxinet_default_10000x30.json", "audits/taxinet_alpha_crown_refine_10000x30.json",
          "audits/taxinet_authors_1000x30.json", "audits/taxinet_camera_model_1000x30.json",
          "audits/taxinet_camera_model_10000x30.json", "audits/taxinet_camera_model_1000x150.json")


def render_audits(load: Load) -> str:
    """Returns the runway audits: violations, guarantee failures at the steps under the premises, and
    how often x ∉ X̄ (the calibrated error missed) against the error model's δ where it records one."""
    lines = ["| command | attempts × steps | violations | steps under the premises | guarantee failures | "
             "steps with x ∉ X̄ | clean estimate off by more than e (δ) |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for path in AUDITS:
        a = load(path)
        model = a.get("error_model") or {}
        if "miss_probability" not in model:
            rate = "—"
        elif model["miss_probability"] == 0.0:
            rate = "— (no e: X̄ from the camera model)"
        else:
            delta = "hand-set e, no δ" if model["miss_probability"] >= 1.0 else f"{100 * model['miss_probability']:.3f} %"
            rate = f"{100 * model['clean_estimate_miss_rate']:.2f} % ({delta})"
        lines.append(f"| `{command_of(path, a)}` | {count(a['attempts'])} × {a['horizon']} | {count(a['violations'])} | "
                     f"{count(a['guarantee_steps'])} | {count(a['guarantee_failures'])} | {count(a['calibration_misses'])} | "
                     f"{rate} |")
    lines += ["", "Artefacts: " + ", ".join(f"[{Path(p).name}]({p})" for p in AUDITS) + "."]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- the guarantee: premises and faults

PREMISE_RUNS = (SCALAR[0],)
STATUS = {True: "held", False: "**failed**", None: "assumed"}


def render_premises(load: Load) -> str:
    """Returns the guarantee records of a scalar and a runway run: each premise's status, and the statement."""
    lines = []
    for path in PREMISE_RUNS:
        data = load(path)
        record = data["guarantee"]
        lines += [f"`{command_of(path, data)}` ([{Path(path).name}]({path})):", "",
                  "| premise | status | detail |", "| --- | --- | --- |"]
        for premise in record["premises"]:
            lines.append(f"| {premise['name']} | {STATUS[premise['held']]} | {premise.get('detail', '')} |")
        lines += ["", f"δ per step: {record['miss_probability_per_step']:g}; statement: {record['statement']}", ""]
    return "\n".join(lines).rstrip() + "\n"


FAULT_MEANING = {  # what the filter did, by the name in guardian.filters.base.FAULT_NAMES
    "invalid_state_set": "X̄ had NaN bounds or lower > upper: the whole grid was used as X̄",
    "off_grid": "the filter intervened on an X̄ whose successors leave V's grid (Φ = −inf there): u* chosen for the safe hull",
    "invalid_nominal": "the nominal control was NaN or infinite: it was not passed",
    "cbf_infeasible": "a CBF program had no feasible control: its max-slack control was applied (CBF baselines only)",
    "inconsistent_state_set": "the verified bounds missed the prediction of the last X̄ (recursive X̄): an assumption, "
                              "usually the error bound, failed; the bounds alone were used",
    "invalid_observation": "the observation had NaN/Inf or the wrong shape (`Guardian.step`): X̄ = the whole grid",
    "bounder_error": "the estimator or verifier raised (`Guardian.step`): X̄ = the whole grid",
}


def render_faults(load: Load) -> str:
    """Returns the fault codes of a Decision, from guardian.filters.base (a code without a meaning here fails)."""
    from guardian.filters.base import FAULT_NAMES
    lines = ["| bit | name | what happened |", "| --- | --- | --- |"]
    lines += [f"| {bit} | `{name}` | {FAULT_MEANING[name]} |" for bit, name in sorted(FAULT_NAMES.items())]
    return "\n".join(lines) + "\n"


BLOCKS: dict[str, Block] = {
    "cli": Block((), render_cli),
    "results": Block((*SCALAR, CBF, CBF_SWEEP, RUNWAY, RUNWAY_AUDIT, DEFAULT_AUDIT), render_results, (LANDMARKS,)),
    "scalar-metrics": Block((SCALAR[0],), render_scalar_metrics),
    "scalar": Block(SCALAR, render_scalar),
    "cbf": Block((CBF,), render_cbf),
    "cbf-sweep": Block((CBF_SWEEP,), render_cbf_sweep),
    "latency": Block(("bench.json",), render_latency),
    "eager-calls": Block(("eager_calls.json",), render_eager_calls),
    "audits": Block(AUDITS, render_audits),
    "premises": Block(PREMISE_RUNS, render_premises),
    "faults": Block((), render_faults),
}


class Loader:
    """Reads artefacts (JSON) relative to a docs folder; `exists` says whether one is there."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def __call__(self, path: str) -> dict:
        return json.loads((self.root / path).read_text())

    def exists(self, path: str) -> bool:
        return (self.root / path).exists()


def render(name: str, root: Path = DOCS) -> str:
    """Returns block `name` rendered from the artefacts under `root` (a docs folder)."""
    if name not in BLOCKS:
        raise SystemExit(f"unknown generated block {name!r}; known: {', '.join(BLOCKS)}")
    return BLOCKS[name].render(Loader(root))


def pages(root: Path = ROOT) -> list[Path]:
    """Returns the pages that may hold generated blocks: README.md and docs/*.md."""
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def blocks_in(text: str) -> dict[str, str]:
    """Returns the checked-in body of every generated block of `text`, by name."""
    return {m["name"]: m["body"] for m in BLOCK.finditer(text)}


def fill(text: str, rendered: dict[str, str]) -> str:
    """Returns `text` with every generated block's body replaced by its rendering."""
    def replace(match):
        if match["name"] not in BLOCKS:
            raise SystemExit(f"unknown generated block {match['name']!r}; known: {', '.join(BLOCKS)}")
        return match.group(1) + rendered[match["name"]] + match.group(4)
    return BLOCK.sub(replace, text)


def drift(rendered: dict[str, str], root: Path = ROOT) -> list[str]:
    """Returns 'PAGE: BLOCK, ...' for every page whose generated blocks differ from `rendered`."""
    found = []
    for page in pages(root):
        stale = [name for name, body in blocks_in(page.read_text()).items() if body != rendered[name]]
        if stale:
            found.append(page.relative_to(root).as_posix() + ": " + ", ".join(stale))
    return found


def main(argv: list[str] | None = None) -> int:
    """Rewrites (or, with --check, checks) every generated block; returns 1 on drift under --check."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if a block differs; write nothing")
    parser.add_argument("--docs", default=str(DOCS), help="the folder the artefacts are read from (default: docs/)")
    args = parser.parse_args(argv)
    names = sorted({name for page in pages() for name in blocks_in(page.read_text())})
    rendered = {name: render(name, Path(args.docs)) for name in names}
    stale = drift(rendered)
    if not args.check:
        for page in pages():
            text = page.read_text()
            if fill(text, rendered) != text:
                page.write_text(fill(text, rendered))
    missing = set(BLOCKS) - set(names)
    if missing:
        print(f"note: blocks on no page: {', '.join(sorted(missing))}", file=sys.stderr)
    if stale:
        print(("drift (run python docs/generate.py): " if args.check else "rewrote ") + "; ".join(stale))
        return 1 if args.check else 0
    print(f"{len(names)} generated blocks are up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
