"""How the runway result depends on the trained estimator:
`python benchmarks/taxinet_estimators.py [--weights 0 0.05] [--seeds 0 1 2 3] [--rollouts 10000] [--out DIR]
[--executor ray --address auto]`.

For every (IBP penalty weight, seed) it trains the procedural camera's estimator with
`guardian.scenarios.taxinet_train.train` (weight 0: plain regression), runs the runway scenario
with it (no filter and GUARDIAN under PGD, `--rollouts` Monte Carlo rollouts) and records the
calibrated error e, the CROWN width at ε, how far PGD and CROWN move the nominal controller's
operating point at the runway edge (and how far it must move for the unfiltered aircraft to
leave), whether either run left the runway, GUARDIAN's Monte Carlo departures and Assumption 2.
Writes DIR/estimators.json and DIR/estimators.md (default benchmarks/out/); the trained
networks are kept in DIR/networks/. About 75 s per row on 2 cores. The rows are independent units
of an executor (`guardian.executor`: a local loop, or Ray tasks with `--executor ray`; on a cluster
DIR must be on a filesystem every node sees); the table is in (weight, seed) order wherever they ran.

`--gan-errors` instead measures the published TinyTaxiNet's error on generator images by heading
range (`gan_error_by_heading`; needs ../shared/models) and writes DIR/gan_errors.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from guardian import nn
from guardian.executor import add_executor_arguments, executor_from_args, map_units
from guardian.scenarios import taxinet, taxinet_camera, taxinet_train

COLUMNS = ("weight", "seed", "e_m_deg", "crown_p50_m", "edge_needed_m", "edge_pgd_m", "edge_crown_m",
           "unfiltered_left", "guardian_left", "guardian_interventions", "assumption_2_held",
           "monte_carlo_departures", "state_set_width_median_m")


def study_row(unit: tuple[float, int, int, str]) -> dict:
    """Returns one row of the study, unit (weight, seed, rollouts, out directory): trains (or
    reloads) the estimator, runs the scenario."""
    weight, seed, rollouts, out = unit
    out = Path(out)
    path = out / "networks" / f"estimator_w{weight}_s{seed}.npz"
    if not path.exists():
        net, metadata = taxinet_train.train(taxinet_train.TrainingConfig(penalty_weight=weight, seed=seed))
        nn.save(net, path, metadata=metadata)
    _, metadata = nn.load_native(path)
    config = taxinet.TaxinetConfig(estimator=str(path), num_rollouts=rollouts)
    metrics = taxinet.run(config, out / "runs" / path.stem)
    edge = [row for row in metrics["attack_reach"]["rows"] if row["cross_track_m"] == -10.0]
    guardian = metrics["filters"]["guardian"]
    return {
        "weight": weight, "seed": seed,
        "e_m_deg": [round(v, 2) for v in metadata["calibration"]["error"]],
        "crown_p50_m": round(metadata["crown_width_at_eps"]["cross_track_m"]["p50"], 1),
        "edge_needed_m": round(min(-row["operating_point_m"] for row in edge), 1),
        "edge_pgd_m": round(max(row["pgd_shift_m"] for row in edge), 1),
        "edge_crown_m": round(max(row["crown_shift_bound_m"] for row in edge), 1),
        "unfiltered_left": metrics["filters"]["none"]["left_runway"],
        "guardian_left": guardian["left_runway"],
        "guardian_interventions": guardian["interventions"],
        "assumption_2_held": guardian["assumption_2"]["held"],
        "monte_carlo_departures": f"{guardian['monte_carlo']['departures']} / {guardian['monte_carlo']['num_rollouts']}",
        "state_set_width_median_m": round(guardian["state_set_width"]["cross_track_m"]["median"], 1),
    }


def gan_error_by_heading(samples: int = 40_000, limits=(5.0, 10.0, 15.0, 20.0, 30.0), seed: int = 5) -> list[dict]:
    """Returns, per |θ| limit (deg), TinyTaxiNet's max and 99.9th-percentile error [m, deg] on
    `taxinet_camera.gan_samples` over |θ| <= 30°."""
    import jax

    config = taxinet.TaxinetConfig(camera="gan")
    folder = taxinet_camera.models_dir(config)
    generator, estimator = nn.load(folder / taxinet_camera.GENERATOR_FILE), nn.load(folder / taxinet_camera.TINY_TAXINET_FILE)
    true, estimates = taxinet_camera.gan_samples(config, generator, estimator, jax.random.PRNGKey(seed), samples, 30.0)
    errors = np.abs(estimates - true)
    rows = []
    for limit in limits:
        inside = np.abs(true[:, 1]) <= limit
        rows.append({"heading_limit_deg": limit, "samples": int(inside.sum()),
                     "max_m_deg": [round(float(v), 2) for v in errors[inside].max(0)],
                     "p99.9_m_deg": [round(float(v), 2) for v in np.quantile(errors[inside], 0.999, axis=0)]})
    return rows


def main(argv: list[str] | None = None) -> None:
    """Runs the study and writes estimators.json and estimators.md."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--weights", type=float, nargs="+", default=[0.0, 0.05])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--rollouts", type=int, default=10_000)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "out"))
    parser.add_argument("--gan-errors", action="store_true", help="only the published pair's error table")
    add_executor_arguments(parser)
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.gan_errors:
        rows = gan_error_by_heading()
        (out / "gan_errors.json").write_text(json.dumps(rows, indent=2))
        print("\n".join(json.dumps(row) for row in rows))
        return
    units = [(weight, seed, args.rollouts, str(out)) for weight in args.weights for seed in args.seeds]
    rows = map_units(study_row, units, executor_from_args(args), "estimator study rows")
    print("\n".join(json.dumps(row) for row in rows), flush=True)
    (out / "estimators.json").write_text(json.dumps(rows, indent=2))
    table = ["| " + " | ".join(COLUMNS) + " |", "|" + " --- |" * len(COLUMNS)]
    table += ["| " + " | ".join(str(row[c]) for c in COLUMNS) + " |" for row in rows]
    (out / "estimators.md").write_text("\n".join(table) + "\n")
    print(f"wrote {out / 'estimators.json'} and {out / 'estimators.md'}")


if __name__ == "__main__":
    main()
