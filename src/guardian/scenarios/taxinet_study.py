"""The runway's error-model study and the shipped models: `python -m guardian.scenarios.taxinet_study`.

`python -m guardian.scenarios.taxinet_study --samples 400000 --seed 1` draws (and caches) one error
sample of the render camera (`guardian.scenarios.taxinet_errors.error_draw`); `--ship` then writes
the default models into the shipped file (`--ship --model cells --miss-probability 2e-4`: the cells
model, drawing its 16 × 10,000 images first); `--study FILE` compares the models by their miss rate
on a fresh draw. It sits above the scenario (`guardian.scenarios.taxinet`), whose camera and error
models it uses.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from guardian import cache
from guardian.scenarios import taxinet
from guardian.scenarios.taxinet_config import TaxinetConfig
from guardian.scenarios.taxinet_errors import (ERROR_REGIONS, SHIPPED, error_bands, error_draw, in_safe_set, miss_rate,
                                               model_key)


def study(config, fresh_seed: int = 2, fresh_samples: int = 100_000) -> list[dict]:
    """Returns, per error model ("held-out", "global", "bands") and region, the bounds, δ and the miss
    rate on a fresh draw (`fresh_seed`; restricted to Ω* for "safe-set") of the render camera."""
    _, estimator, calibration = taxinet.make_camera(config)
    value_fn = taxinet.build_value_function(config)[0]
    fresh_true, fresh_estimates = error_draw(fresh_samples, fresh_seed, config.estimator)
    rows = []
    for model, region in (("held-out", "runway"), ("global", "runway"), ("bands", "runway"),
                          ("global", "safe-set"), ("bands", "safe-set"), ("cells", "runway")):
        variant = dataclasses.replace(config, error_model=model, error_region=region)
        bands, source = taxinet.error_model(variant, estimator, calibration, value_fn)
        true, estimates = fresh_true, fresh_estimates
        if region == "safe-set":
            inside = in_safe_set(value_fn, true)
            true, estimates = true[inside], estimates[inside]
        rows.append({"model": model, "region": region, "source": source, "bands": bands.as_dict(),
                     "errors_m_deg": bands.errors.round(3).tolist(), "fresh_draw": miss_rate(bands, true, estimates)})
    return rows


def ship(config, models: tuple[str, ...] = ("global", "bands")) -> dict:
    """Writes the config's drawn error models (`models`, both regions; "cells": its one region) into the
    shipped file; returns them."""
    _, estimator, calibration = taxinet.make_camera(config)
    value_fn = taxinet.build_value_function(config)[0]
    shipped = json.loads(SHIPPED.read_text()) if SHIPPED.exists() else {}
    for model in models:
        for region in ERROR_REGIONS if model != "cells" else ("runway",):
            variant = dataclasses.replace(config, error_model=model, error_region=region)
            key = model_key(variant, value_fn.hash)
            shipped.pop(cache.config_key(key), None)  # never ship a stale copy of itself
            bands, _ = error_bands(variant, calibration, lambda n, s: error_draw(n, s, config.estimator), value_fn)
            shipped[cache.config_key(key)] = {"settings": key, "model": bands.as_dict()}
    SHIPPED.write_text(json.dumps(shipped, indent=1, sort_keys=True))
    return shipped


def main(argv: list[str] | None = None) -> None:
    """Draws (and caches) one error sample; with --ship writes the default models, with --study compares them."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--estimator", default="estimator_certified.npz")
    parser.add_argument("--ship", action="store_true", help="write the default drawn models into " + SHIPPED.name)
    parser.add_argument("--study", default=None, help="write the models' comparison (fresh-draw miss rates) here")
    parser.add_argument("--miss-probability", type=float, default=None)
    parser.add_argument("--model", action="append", choices=("held-out", "global", "bands", "cells"), default=None,
                        help="the models to ship with --ship (repeatable; default global and bands), or else "
                             "to measure on the draw")
    args = parser.parse_args(argv)
    config = TaxinetConfig(estimator=args.estimator)
    if args.miss_probability is not None:
        config = dataclasses.replace(config, miss_probability=args.miss_probability)
    if args.ship:
        if "held-out" in (args.model or ()):
            parser.error("--ship: the held-out model is the estimator's own calibration, not a drawn one")
        ship(config, tuple(args.model or ("global", "bands")))
        print(f"wrote {SHIPPED}")
        return
    if args.study:
        rows = study(config)
        with open(args.study, "w") as f:
            json.dump(rows, f, indent=1)
        for row in rows:
            print(row["model"], row["region"], row["errors_m_deg"], row["fresh_draw"])
        return
    start = time.perf_counter()
    true, estimates = error_draw(args.samples, args.seed, args.estimator)
    errors = np.abs(estimates - true)
    print({"samples": len(true), "max_error_m_deg": errors.max(0).tolist(),
           "seconds": round(time.perf_counter() - start, 1)})
    for model in args.model or ():  # each model's misses on this (uniform) draw
        variant = dataclasses.replace(config, error_model=model)
        _, estimator, calibration = taxinet.make_camera(variant)
        bands, source = taxinet.error_model(variant, estimator, calibration)
        print(model, source, json.dumps(miss_rate(bands, true, estimates)))


if __name__ == "__main__":
    main()
