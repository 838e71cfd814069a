"""`guardian reproduce`: every experiment of the paper, and a report of its claims against this run.

Writes DIR/report.md and DIR/report.html (every figure, one claim table per experiment with the
paper's claim, this run's number and whether it holds, the machine, versions and wall times).
`quick` uses smaller grids, fewer trajectories and rollouts so the whole run takes minutes.
The experiments are independent units (`ExperimentUnit`) run by an executor (local, or Ray tasks:
`--executor ray`); each writes into DIR/NAME, so on a cluster DIR must be on a filesystem that every
node sees.
"""

from __future__ import annotations

import dataclasses
import html
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from guardian.executor import ExecutorConfig, UnitFailures, map_units
from guardian.scenarios.common import environment, write_json

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Claim:
    """One claim of the paper: `check(metrics) -> (this run's number as text, holds)`."""

    text: str
    check: Callable[[dict], tuple[str, bool]]


@dataclass(frozen=True)
class Experiment:
    """One run of a scenario: its module, config changes, and the claims it tests."""

    name: str
    title: str
    module: str
    config: Callable[[object, bool], object]
    claims: tuple[Claim, ...]


def _filters(metrics, name):
    return metrics["filters"][name]


def _scalar_claims(eps: float) -> tuple[Claim, ...]:
    return (
        Claim(f"ε = {eps}: GUARDIAN keeps the true state in the safe set |x| <= 1",
              lambda m: (f"{_filters(m, 'guardian')['violations']} violating steps, min margin "
                         f"{_filters(m, 'guardian')['min_margin']:.4f}", _filters(m, "guardian")["violations"] == 0)),
        Claim(f"ε = {eps}: without a filter the attack drives the state out of the safe set",
              lambda m: (f"{_filters(m, 'none')['violations']} violating steps",
                         _filters(m, "none")["violations"] > 0)),
        Claim(f"ε = {eps}: the standard HJ filter on the estimate does not prevent it",
              lambda m: (f"{_filters(m, 'hj')['violations']} violating steps", _filters(m, "hj")["violations"] > 0)),
        Claim("Ω̄* = [-0.9899, 0.9899]",
              lambda m: (str([round(v, 4) for v in m["value_function"]["one_step_invariant_set"]]),
                         all(abs(abs(v) - 0.9899) <= 2e-4 for v in m["value_function"]["one_step_invariant_set"]))),
        Claim("filter step well under 0.1 ms (the authors' code: about 1.1 ms)",
              lambda m: (f"{_filters(m, 'guardian')['step_time_ms']:.4f} ms median",
                         _filters(m, "guardian")["step_time_ms"] < 0.1)),
    )


def _scalar_config(eps):
    def make(module, quick):
        return dataclasses.replace(module.ScalarConfig(), eps=eps)
    return make


def _taxinet_claims(camera: str) -> tuple[Claim, ...]:
    def mc(m):
        return _filters(m, "guardian")["monte_carlo"]
    return (
        Claim(f"{camera} camera: unfiltered under PGD (ε = 0.021) the aircraft leaves the runway",
              lambda m: (f"min margin {_filters(m, 'none')['min_margin_m']:.2f} m; {_edge_reach(m)}",
                         _filters(m, "none")["left_runway"])),
        Claim(f"{camera} camera: with GUARDIAN it stays on the runway",
              lambda m: (f"min margin {_filters(m, 'guardian')['min_margin_m']:.2f} m, "
                         f"{_filters(m, 'guardian')['interventions']} interventions",
                         not _filters(m, "guardian")["left_runway"])),
        Claim(f"{camera} camera: 0 sampled rollouts consistent with the observations leave the runway"
              + (" (the shipped estimator; retrained ones: docs/taxinet.md)" if camera == "render" else ""),
              lambda m: (f"{mc(m)['departures']} of {mc(m)['num_rollouts'] - mc(m)['rejected_starts']}",
                         mc(m)["departures"] == 0)),
        Claim(f"{camera} camera: filter step (CROWN + Φ + u*) under 1 ms (paper: 32 ms)",
              lambda m: (f"{_filters(m, 'guardian')['step_time_ms']['control_step']['median_ms']:.3f} ms",
                         _filters(m, "guardian")["step_time_ms"]["control_step"]["median_ms"] < 1.0)),
        Claim(f"{camera} camera: the Monte Carlo rollouts take under a minute",
              lambda m: (f"{mc(m)['wall_time_s']:.1f} s for {mc(m)['num_rollouts']:,}", mc(m)["wall_time_s"] < 60)),
    )


def _edge_reach(metrics) -> str:
    """Returns, at p_y = -10 m, the nominal operating point r and its largest attacked shift
    (PGD found, CROWN bound): the unfiltered loop can hold the edge only if r + shift >= 0."""
    edge = [r for r in metrics["attack_reach"]["rows"] if r["cross_track_m"] == -10.0]
    r = max(edge, key=lambda row: row["operating_point_m"] + row["crown_shift_bound_m"])
    return (f"at the edge r = {r['operating_point_m']:.1f} m, an ε-attack moves it by "
            f"{max(e['pgd_shift_m'] for e in edge):.1f} m (PGD) and at most {r['crown_shift_bound_m']:.1f} m "
            f"(CROWN); holding the aircraft there needs {-r['operating_point_m']:.1f} m")


def _camera_model_claims() -> tuple[Claim, ...]:
    def widths(m):
        width = _filters(m, "guardian")["state_set_width"]
        return width["cross_track_m"]["median"], width["heading_deg"]["median"]
    return _taxinet_claims("gan (camera model)") + (
        Claim("camera model: the true state lies in X̄ at every step (no calibrated error, no δ)",
              lambda m: (f"{_filters(m, 'guardian')['true_state_outside_state_set_steps']} steps with x ∉ X̄",
                         _filters(m, "guardian")["true_state_outside_state_set_steps"] == 0)),
        Claim("camera model: X̄'s median width at most 2 m and 6°",
              lambda m: (f"{float(widths(m)[0]):.2f} m, {float(widths(m)[1]):.2f}°",
                         float(widths(m)[0]) <= 2.0 and float(widths(m)[1]) <= 6.0)),
    )


def _taxinet_config(camera: str, error_model: str | None = None):
    def make(module, quick):
        config = dataclasses.replace(module.TaxinetConfig(), camera=camera)
        if error_model is not None:
            config = dataclasses.replace(config, error_model=error_model)
        if quick:
            config = dataclasses.replace(config, num_rollouts=10_000, grid_cross_track_nodes=57,
                                         grid_heading_nodes=31, solver_max_iterations=300)  # the camera model's
            # table keeps its size: a coarser one is too loose for X̄ (9.7 m × 34° at 0.5 m × 1° cells, 256 pieces)
        return config
    return make


CBF_CLAIMS = {  # key in scalar_cbf.paper_claims -> the ε at which the paper states it
    "guardian_safe": (0.1, 0.2),
    "guardian_less_conservative_than_mrcbf": (0.1,),
    "guardian_less_conservative_than_rcbf": (0.1,),
    "rcbfqp_violates_lower_bound": (0.1, 0.2),
    "mrcbf_failed_solves": (0.2,),
    "rcbf_violates": (0.2,),
}


def _cbf_claim(key: str, eps: float) -> Claim:
    def check(m):
        claim = m["by_eps"][str(eps)]["paper_claims"][key]
        return f"ε = {eps}: " + ", ".join(f"{k} {v}" for k, v in _flatten(claim["numbers"]).items()), claim["reproduced"]
    texts = {"guardian_safe": "GUARDIAN has no violation",
             "guardian_less_conservative_than_mrcbf": "GUARDIAN is less conservative than MR-CBF",
             "guardian_less_conservative_than_rcbf": "GUARDIAN is less conservative than R-CBF",
             "rcbfqp_violates_lower_bound": "R-CBF-QP violates the lower bound",
             "mrcbf_failed_solves": "MR-CBF has failed optimizations",
             "rcbf_violates": "R-CBF violates (invariant only for an inflated set)"}
    return Claim(f"ε = {eps}: {texts[key]}", check)


def _flatten(numbers: dict, prefix: str = "") -> dict:
    flat = {}
    for k, v in numbers.items():
        if isinstance(v, dict):
            flat.update(_flatten(v, f"{prefix}{k}."))
        else:
            flat[f"{prefix}{k}"] = round(v, 4) if isinstance(v, float) else v
    return flat


def _cbf_config(module, quick):
    return dataclasses.replace(module.ScalarCBFConfig(), eps_values=(0.1, 0.2))


def _sweep_config(module, quick):
    return dataclasses.replace(module.ScalarCBFConfig(), sweep_eps="0.1:0.3:0.1" if quick else "0.02:0.4:0.02")


def _sweep_claims() -> tuple[Claim, ...]:
    def thresholds(m):
        return m["sweep"]["paper_thresholds"]
    return (Claim("GUARDIAN tolerates a larger ε than every CBF baseline (ε_M, ε_R, ε_Q)",
                  lambda m: (str(thresholds(m)), all((thresholds(m)["guardian"] or 0) > (v or 0)
                                                     for k, v in thresholds(m).items() if k != "guardian"))),)


def _landmark_claims() -> tuple[Claim, ...]:
    def panel(m, name):
        return m["panels"][name]
    claims = []
    for layout in ("square", "triangle"):
        claims.append(Claim(f"{layout}: GUARDIAN keeps every trajectory (starting in Ω*) in the square",
                            lambda m, l=layout: (_departures(panel(m, l + "/guardian")),
                                                 panel(m, l + "/guardian")["trajectories_leaving_square"] == 0)))
        claims.append(Claim(f"{layout}: under the standard HJ filter some trajectories leave",
                            lambda m, l=layout: (_departures(panel(m, l + "/hj")) + "; " + _attack_scale(m, l),
                                                 panel(m, l + "/hj")["trajectories_leaving_square"] > 0)))
    claims += [
        Claim("triangle: larger estimation error near the diagonal x + y = 10",
              lambda m: (f"near {panel(m, 'triangle/hj')['position_error_mean_near_diagonal']:.3f} m, elsewhere "
                         f"{panel(m, 'triangle/hj')['position_error_mean_off_diagonal']:.3f} m",
                         panel(m, "triangle/hj")["position_error_mean_near_diagonal"]
                         > panel(m, "triangle/hj")["position_error_mean_off_diagonal"])),
        Claim("near the diagonal the triangular layout gives more error than the square one",
              lambda m: (f"triangle {panel(m, 'triangle/hj')['position_error_mean_near_diagonal']:.3f} m, square "
                         f"{panel(m, 'square/hj')['position_error_mean_near_diagonal']:.3f} m (standard HJ panels)",
                         panel(m, "triangle/hj")["position_error_mean_near_diagonal"]
                         > panel(m, "square/hj")["position_error_mean_near_diagonal"])),
        Claim("triangle: vol(X̄) from NNV is larger where κ(x) is large (positive correlation)",
              lambda m: (f"corr(log κ, log vol) = {m['layouts']['triangle']['correlation_log_kappa_log_volume']:.2f}",
                         m["layouts"]["triangle"]["correlation_log_kappa_log_volume"] > 0)),
        Claim("filter step (both subsystems, CROWN included) under 0.5 ms (paper: 4.2 ms)",
              lambda m: (f"{panel(m, 'triangle/guardian')['step_time_ms']:.3f} ms median",
                         panel(m, "triangle/guardian")["step_time_ms"] < 0.5)),
    ]
    return tuple(claims)


def _departures(panel: dict) -> str:
    """Returns a panel's departures among the trajectories starting in Ω*, and its closest approach."""
    inside = panel["trajectories"] - panel["trajectories_starting_outside_omega_star"]
    outside = f" ({panel['trajectories_starting_outside_omega_star']} started outside Ω*)" if inside < panel["trajectories"] else ""
    return (f"{panel['trajectories_leaving_square']} of {inside} leave{outside}, closest approach "
            f"{panel['min_margin']:+.3f} m, {panel['interventions']} interventions")


def _attack_scale(m, layout: str) -> str:
    scale, shift = m["layouts"][layout]["attack_scale"], m["panels"][layout + "/hj"]["attack_shift"]
    return (f"the attack pulls the estimate up to {shift['toward_centre_max_m']:.3f} m toward the centre "
            f"(mean {shift['toward_centre_mean_m']:.3f} m) and the path's circle runs "
            f"{scale['circle_distance_to_edge_m']:.2f} m from the edge")


def _landmarks_config(module, quick):
    config = module.LandmarksConfig()
    return module.quick(config) if quick else config


EXPERIMENTS: list[Experiment] = [
    Experiment("scalar-0.1", "Scalar system, ε = 0.1", "guardian.scenarios.scalar", _scalar_config(0.1),
               _scalar_claims(0.1)),
    Experiment("scalar-0.2", "Scalar system, ε = 0.2", "guardian.scenarios.scalar", _scalar_config(0.2),
               _scalar_claims(0.2)),
    Experiment("scalar-cbf", "Comparison with MR-CBF, R-CBF and R-CBF-QP", "guardian.scenarios.scalar_cbf",
               _cbf_config, tuple(_cbf_claim(k, e) for k, eps in CBF_CLAIMS.items() for e in eps)),
    Experiment("scalar-cbf-sweep", "CBF comparison: largest ε without violation", "guardian.scenarios.scalar_cbf",
               _sweep_config, _sweep_claims()),
    Experiment("landmarks", "Landmark navigation: state-dependent vulnerability", "guardian.scenarios.landmarks",
               _landmarks_config, _landmark_claims()),
    Experiment("taxinet-render", "Runway taxiing, procedural camera", "guardian.scenarios.taxinet",
               _taxinet_config("render"), _taxinet_claims("render")),
    Experiment("taxinet-gan", "Runway taxiing, the published generator and TinyTaxiNet", "guardian.scenarios.taxinet",
               _taxinet_config("gan"), _taxinet_claims("gan")),
    Experiment("taxinet-camera-model", "Runway taxiing, the published pair, X̄ from the camera model",
               "guardian.scenarios.taxinet", _taxinet_config("gan", "camera-model"), _camera_model_claims()),
]


@dataclass(frozen=True)
class ExperimentUnit:
    """One experiment of a reproduction as plain values: its name in EXPERIMENTS, the report's
    directory, quick or full size, the artefact cache directory."""

    name: str
    out: str
    quick: bool
    cache_dir: str | None


def run_experiment(unit: ExperimentUnit) -> dict:
    """Returns the experiment's result: its claims against this run, figures, wall time, error."""
    experiment = next(e for e in EXPERIMENTS if e.name == unit.name)
    return _run_experiment(experiment, Path(unit.out), unit.quick, unit.cache_dir)


def _run_experiment(experiment: Experiment, out: Path, quick: bool, cache_dir) -> dict:
    import importlib
    module = importlib.import_module(experiment.module)
    config = experiment.config(module, quick)
    start = time.perf_counter()
    try:
        metrics = module.run(config, out / experiment.name, cache_dir=cache_dir)
        error = None
    except Exception as exc:  # a failing experiment is reported, not hidden, and the rest still run
        log.exception("experiment %s failed", experiment.name)
        metrics, error = {}, f"{type(exc).__name__}: {exc}"
    seconds = time.perf_counter() - start
    claims = []
    for claim in experiment.claims:
        try:
            value, holds = claim.check(metrics) if error is None else ("not run", False)
        except (KeyError, TypeError, IndexError) as exc:
            value, holds = f"missing from metrics ({exc})", False
        claims.append({"claim": claim.text, "this_run": value, "holds": bool(holds)})
    figures = sorted(p.relative_to(out).as_posix() for p in (out / experiment.name).glob("*.png"))
    return {"name": experiment.name, "title": experiment.title, "seconds": seconds, "error": error,
            "claims": claims, "figures": figures}


def _lost(experiment: Experiment, trace: str) -> dict:
    """Returns the result of an experiment whose unit failed after its retries (a lost worker)."""
    error = trace.strip().splitlines()[-1] if trace.strip() else "unit failed"
    return {"name": experiment.name, "title": experiment.title, "seconds": 0.0, "error": f"unit failed: {error}",
            "claims": [{"claim": c.text, "this_run": "not run", "holds": False} for c in experiment.claims],
            "figures": []}


def _markdown(results: list[dict], env: dict, total: float, quick: bool) -> str:
    lines = ["# GUARDIAN: reproduction report", "",
             f"{'Quick' if quick else 'Full'} run on {env['processor']} ({env['cpu_count']} cores), "
             f"guardian {env['guardian']}, JAX {env['jax']} ({env['backend']}), Python {env['python']}; "
             f"{total:.0f} s in all.", ""]
    held = sum(c["holds"] for r in results for c in r["claims"])
    count = sum(len(r["claims"]) for r in results)
    lines += [f"**{held} of {count} claims hold.**", ""]
    for r in results:
        lines += [f"## {r['title']}", "", f"Wall time {r['seconds']:.1f} s." + (f" **Failed: {r['error']}**" if r["error"] else ""), "",
                  "| the paper's claim | this run | holds |", "| --- | --- | --- |"]
        for c in r["claims"]:
            lines.append(f"| {c['claim']} | {c['this_run']} | {'yes' if c['holds'] else '**no**'} |")
        lines.append("")
        lines += [f"![{fig}]({fig})" for fig in r["figures"]] + [""]
    return "\n".join(lines)


def _html(results: list[dict], env: dict, total: float, quick: bool) -> str:
    esc = html.escape
    held = sum(c["holds"] for r in results for c in r["claims"])
    count = sum(len(r["claims"]) for r in results)
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>GUARDIAN reproduction</title>",
             "<style>body{font-family:sans-serif;max-width:1000px;margin:auto}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:4px 8px}.no{color:#b00;font-weight:bold}img{max-width:100%}</style>",
             "</head><body><h1>GUARDIAN: reproduction report</h1>",
             f"<p>{'Quick' if quick else 'Full'} run on {esc(str(env['processor']))} ({env['cpu_count']} cores), "
             f"guardian {esc(env['guardian'])}, JAX {esc(env['jax'])} ({esc(env['backend'])}), "
             f"Python {esc(env['python'])}; {total:.0f} s in all.</p>",
             f"<p><b>{held} of {count} claims hold.</b></p>"]
    for r in results:
        parts.append(f"<h2>{esc(r['title'])}</h2><p>Wall time {r['seconds']:.1f} s."
                     + (f" <span class='no'>Failed: {esc(r['error'])}</span>" if r["error"] else "") + "</p>")
        parts.append("<table><tr><th>the paper's claim</th><th>this run</th><th>holds</th></tr>")
        for c in r["claims"]:
            mark = "yes" if c["holds"] else "<span class='no'>no</span>"
            parts.append(f"<tr><td>{esc(c['claim'])}</td><td>{esc(c['this_run'])}</td><td>{mark}</td></tr>")
        parts.append("</table>")
        parts += [f"<p><img src='{esc(fig)}' alt='{esc(fig)}'></p>" for fig in r["figures"]]
    # lets a headless browser report how many figures loaded: <body data-images-loaded="k/n">
    parts.append("<script>window.addEventListener('load', () => { const imgs = [...document.images]; "
                 "document.body.dataset.imagesLoaded = imgs.filter(i => i.complete && i.naturalWidth > 0)"
                 ".length + '/' + imgs.length; });</script>")
    parts.append("</body></html>")
    return "\n".join(parts)


def run(out: Path, quick: bool = False, cache_dir=None, only: list[str] | None = None,
        executor: ExecutorConfig | None = None) -> dict:
    """Runs every experiment (or those named in `only`) as units of `executor` (default local);
    writes the reports into `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    chosen = [e for e in EXPERIMENTS if not only or e.name in only]
    units = [ExperimentUnit(e.name, str(out), quick, None if cache_dir is None else str(cache_dir)) for e in chosen]
    try:
        results = map_units(run_experiment, units, executor, "experiments")
    except UnitFailures as failures:
        lost = {index: trace for index, _, trace in failures.failures}
        results = [_lost(e, lost[i]) if i in lost else r for i, (e, r) in enumerate(zip(chosen, failures.results))]
    total = time.perf_counter() - start
    env = environment()
    (out / "report.md").write_text(_markdown(results, env, total, quick))
    (out / "report.html").write_text(_html(results, env, total, quick))
    summary = {"quick": quick, "seconds": total, "environment": env, "experiments": results}
    write_json(out / "report.json", summary)
    return summary
