"""The `guardian` command: run and certify the paper's scenarios, inspect configs, manage the cache.

Each scenario is a module of `guardian.scenarios` with a config dataclass and the functions
`add_arguments(parser)`, `config_from_args(args, base)` and `run(config, out, cache_dir)`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

from guardian.executor import add_executor_arguments, executor_from_args
from guardian.runtime import use_synchronous_dispatch
from guardian.scenarios.certification import CERTIFIED_SCENARIOS
from guardian.scenarios.registry import SCENARIOS, load_config, scenario_module, scenario_summary

log = logging.getLogger("guardian")


def _run_help() -> str:
    """Returns `guardian run --help`: the usage and every scenario with its one-line summary."""
    lines = ["usage: guardian run SCENARIO [--out DIR] [--config FILE] [--cache-dir DIR] [scenario options]", "",
             "scenarios (`guardian run SCENARIO --help` lists a scenario's options):"]
    return "\n".join(lines + [f"  {name:<12} {scenario_summary(name)}" for name in SCENARIOS])


def _run(args) -> int:
    if args.help or args.scenario is None:
        print(_run_help())
        return 0 if args.help else 2
    module = scenario_module(args.scenario)
    parser = argparse.ArgumentParser(prog=f"guardian run {args.scenario}")
    parser.add_argument("--out", default=f"out/{args.scenario}", help="output directory")
    parser.add_argument("--config", default=None, help="a TOML/JSON/YAML config file")
    parser.add_argument("--cache-dir", default=None, help="artefact cache (default $GUARDIAN_CACHE_DIR)")
    module.add_arguments(parser)
    scenario_args = parser.parse_args(args.rest)
    base = load_config(module, scenario_args.config)
    if scenario_args.config is not None:
        # options given on the command line override the file; defaults do not
        defaults = parser.parse_args([])
        for key, value in vars(scenario_args).items():
            if value == getattr(defaults, key) and hasattr(base, key):
                setattr(scenario_args, key, getattr(base, key))
    config = module.config_from_args(scenario_args, base)
    log.info("running %s -> %s", args.scenario, scenario_args.out)
    metrics = module.run(config, Path(scenario_args.out), cache_dir=scenario_args.cache_dir)
    summary = metrics.get("summary", metrics.get("filters", {}))
    print(json.dumps(_jsonable(summary), indent=2))
    print(f"wrote {scenario_args.out}/metrics.json")
    return 0


def _jsonable(value):
    from guardian.scenarios.common import to_jsonable
    return to_jsonable(value)


def _config(args) -> int:
    module = scenario_module(args.scenario)
    config = dataclasses.asdict(load_config(module, None))
    if args.format == "toml":
        import tomli_w
        print(tomli_w.dumps({k: v for k, v in config.items() if v is not None}))
    else:
        print(json.dumps(config, indent=2))
    return 0


def _cache(args) -> int:
    from guardian import cache
    if args.action == "list":
        entries = cache.list_entries(args.cache_dir)
        for path in entries:
            print(f"{path.stat().st_size:>10d}  {path}")
        print(f"{len(entries)} entries in {cache.cache_dir(args.cache_dir)}")
    else:
        print(f"removed {cache.clear(args.cache_dir)} entries")
    return 0


def _bench(args) -> int:
    from guardian import bench
    results = bench.run(Path(args.out), quick=args.quick, only=args.only)
    if args.only:
        name = args.only.replace("-", "_")
        print(f"wrote {args.out}/{name}.json and {args.out}/{name}.md")
        return 0
    print(f"wrote {args.out}/bench.json and {args.out}/performance.md "
          f"(sound Φ {results['sampled_phi']['sound_speedup']['intervening_step']:.0f}x faster than the "
          f"sampled Φ on an intervening step)")
    return 0


def _reproduce(args) -> int:
    from guardian import reproduce
    summary = reproduce.run(Path(args.out), quick=args.quick, cache_dir=args.cache_dir, only=args.only,
                            executor=executor_from_args(args))
    claims = [c for e in summary["experiments"] for c in e["claims"]]
    print(f"{sum(c['holds'] for c in claims)} of {len(claims)} claims hold; wrote {args.out}/report.html")
    return 0


def _certify(args) -> int:
    from guardian.scenarios.certification import certify_scenario
    from guardian.scenarios.common import write_json
    results = certify_scenario(args.scenario, args.cache_dir, args.max_splits)
    keys = ("certified", "certified_fraction", "cells_uncertified", "cells_checked", "level", "seconds")
    print(json.dumps(_jsonable({name: {**{k: r[k] for k in keys}, "solve_report": r["solve_report"]}
                                for name, r in results.items()}), indent=2))
    path = write_json(Path(args.out) / "certificate.json", {"scenario": args.scenario, "subsystems": results})
    print(f"wrote {path}")
    return 0 if all(r["certified"] for r in results.values()) else 1


def _models(args) -> int:
    from guardian.nn import published
    folder = Path(args.models_dir) if args.models_dir else published.models_folder(args.cache_dir)
    if args.check:
        absent = published.missing(folder)
        print(f"{folder}: " + ("complete" if not absent else f"missing or altered: {', '.join(absent)}"))
        return 1 if absent else 0
    for path in published.fetch(folder, args.source or published.SOURCE):
        print(f"wrote {path} (SHA-256 checked)")
    return 0


def _audit(args) -> int:
    from guardian import audit
    return audit.main([args.scenario, *args.rest])


def _sweep(args) -> int:
    from guardian import sweep
    return sweep.main([args.scenario, *args.rest])


def build_parser() -> argparse.ArgumentParser:
    """Returns the top-level argument parser."""
    parser = argparse.ArgumentParser(prog="guardian", description=__doc__.splitlines()[0])
    parser.add_argument("--quiet", action="store_true", help="only warnings and errors")
    parser.add_argument("--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a scenario of the paper", add_help=False)
    run.add_argument("-h", "--help", action="store_true", help="list the scenarios")
    run.add_argument("scenario", nargs="?", help=f"one of: {', '.join(SCENARIOS)}")
    run.add_argument("rest", nargs=argparse.REMAINDER)
    run.set_defaults(handler=_run)
    config = sub.add_parser("config", help="show a scenario's default config")
    config.add_argument("action", choices=["show"])
    config.add_argument("scenario")
    config.add_argument("--format", choices=["toml", "json"], default="toml")
    config.set_defaults(handler=_config)
    repro = sub.add_parser("reproduce", help="run every experiment of the paper and write a report")
    repro.add_argument("--out", default="out/reproduce")
    repro.add_argument("--quick", action="store_true", help="smaller grids, fewer rollouts (minutes)")
    repro.add_argument("--cache-dir", default=None)
    repro.add_argument("--only", nargs="+", default=None, help="run only these experiments")
    add_executor_arguments(repro)
    repro.set_defaults(handler=_reproduce)
    audit = sub.add_parser("audit", help="an adversarial soundness campaign against GUARDIAN",
                           add_help=False)
    audit.add_argument("scenario", help="scalar, taxinet or landmarks")
    audit.add_argument("rest", nargs=argparse.REMAINDER)
    audit.set_defaults(handler=_audit)
    sweep = sub.add_parser("sweep", help="run a scenario at every attack budget ε of a list (and every variant)",
                           add_help=False)
    sweep.add_argument("scenario")
    sweep.add_argument("rest", nargs=argparse.REMAINDER)
    sweep.set_defaults(handler=_sweep)
    certify = sub.add_parser("certify", help="check that {V >= 0} of a scenario's value function is robustly "
                                             "control invariant (exit status 1 where it is not certified)")
    certify.add_argument("scenario", choices=CERTIFIED_SCENARIOS)
    certify.add_argument("--max-splits", type=int, default=3, help="bisections of an uncertified cell")
    certify.add_argument("--out", default="out/certify", help="writes OUT/certificate.json")
    certify.add_argument("--cache-dir", default=None)
    certify.set_defaults(handler=_certify)
    bench = sub.add_parser("bench", help="run the benchmark suite")
    bench.add_argument("--out", default="out/bench")
    bench.add_argument("--quick", action="store_true", help="fewer repeats, smaller grids")
    bench.add_argument("--only", choices=["verification-methods", "control-inputs", "eager-calls", "landmarks-joint",
                                                "camera-model"],
                       default=None,
                       help="run one table alone: the verification methods' tightness and speed on the runway "
                            "networks, the filter step's latency for m = 1, 2, 3 control inputs, the entry points called "
                            "outside jax.jit (output_bounds, GuardianFilter.step), or the landmark "
                            "scenario with one joint V vs a V per axis (both layouts, HJ and GUARDIAN), or the runway's "
                            "step with X̄ from the camera model vs CROWN's (not in the whole suite)")
    bench.set_defaults(handler=_bench)
    models = sub.add_parser("models", help="fetch the published TinyTaxiNet and GAN generator (for --camera gan) "
                                           "into the cache, checking their SHA-256")
    models.add_argument("--source", default=None,
                        help="a local folder holding the two NNet files, or a URL base (default: sisl/VerifyGAN "
                             "on GitHub at a pinned commit)")
    models.add_argument("--models-dir", default=None, help="write there instead of the cache's models/ folder")
    models.add_argument("--check", action="store_true", help="only report whether the files are present and intact")
    models.add_argument("--cache-dir", default=None)
    models.set_defaults(handler=_models)
    cache_parser = sub.add_parser("cache", help="list or clear the artefact cache")
    cache_parser.add_argument("action", choices=["list", "clear"])
    cache_parser.add_argument("--cache-dir", default=None)
    cache_parser.set_defaults(handler=_cache)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Runs the command line; returns the exit status."""
    args = build_parser().parse_args(argv)
    use_synchronous_dispatch()  # per-step latency is the compute, not a thread hand-off
    level = logging.WARNING if args.quiet else logging.DEBUG if args.verbose else logging.INFO
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.handler(args)
    except ValueError as error:
        print(f"guardian: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
