"""The landmark estimators' calibration domain: where e_x̂ was calibrated, how V keeps the state there, the premise.

Each estimator's calibration records its state domain, the bounding box of its calibration states
(`guardian.scenarios.landmarks_train`): positions within 0.5 m of the square, speeds within about
3.0-3.3 m/s per axis. Ω* = {V >= 0} of the square alone reaches the grid's ±6 m/s, so a filter that
keeps the state in that Ω* can rely on states where e was never calibrated. Two modes
(`LandmarksConfig.calibration_domain`):

- "constrain" (default): the states outside the domain are unsafe. Each V is solved for the
  square ∩ `constraint_box` (the estimators' common domain, shrunk to multiples of DOMAIN_ROUNDING:
  |v_i| <= 3.0 m/s for the committed estimators). Ω* then lies in the box: V <= c at every node and
  c, a minimum of affine functions, is concave, so the multilinear interpolant of V is at most c
  (its weights are a distribution with mean x). `omega_star_coverage` confirms it on the V built.
- "report": V of the square alone; metrics.json records how much of its Ω* the domain covers, and
  the run's premise "states in the calibration domain" may fail.

`domain_premise` is that premise for a run: held when every visited state of the GUARDIAN run lay
in the domain (δ speaks of states drawn as in the calibration, so of states in its domain).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from guardian.guarantee import Premise
from guardian.nn.calibrate import domain_as_dict, omega_star_coverage
from guardian.scenarios.landmarks_joint import value_dims
from guardian.scenarios.landmarks_train import calibration, load_or_train
from guardian.sets import Box
from guardian.systems.base import LinearSystem

MODES = ("constrain", "report")
DOMAIN_ROUNDING = 0.1  # m and m/s: V's constraint box is the domain shrunk to multiples of this


def estimators_domain(config, cache_dir=None) -> Box | None:
    """Returns the plant-state box (4,) every estimator of the config's layouts was calibrated on:
    the intersection of their recorded domains (None where one is unknown or they do not meet)."""
    domains = [calibration(load_or_train(config.training_config(layout), cache_dir)[1]).domain
               for layout in config.layouts]
    if any(d is None for d in domains):
        return None
    lower = np.max([np.asarray(d.lower, float) for d in domains], axis=0)
    upper = np.min([np.asarray(d.upper, float) for d in domains], axis=0)
    return Box(lower, upper) if np.all(lower <= upper) else None


def constraint_box(config, cache_dir=None) -> Box | None:
    """Returns the plant-state box (4,) V's safe set is intersected with under "constrain" (None
    under "report"): the estimators' common domain with the axes' (p, v) ranges intersected (one V
    serves both axes), shrunk to multiples of DOMAIN_ROUNDING; ValueError where a domain is unknown."""
    if config.calibration_domain == "report":
        return None
    if config.calibration_domain != "constrain":
        raise ValueError(f"landmarks: calibration_domain must be one of {MODES}, got {config.calibration_domain!r}")
    domain = estimators_domain(config, cache_dir)
    if domain is None:
        raise ValueError("landmarks: calibration_domain = 'constrain' needs every estimator's recorded domain")
    lower, upper = np.asarray(domain.lower, float), np.asarray(domain.upper, float)
    position = (max(lower[0], lower[1]), min(upper[0], upper[1]))
    velocity = (max(lower[2], lower[3]), min(upper[2], upper[3]))
    step = DOMAIN_ROUNDING
    inward = lambda lo, hi: (round(math.ceil(lo / step - 1e-9) * step, 10), round(math.floor(hi / step + 1e-9) * step, 10))
    (p_lo, p_hi), (v_lo, v_hi) = inward(*position), inward(*velocity)
    return Box(np.array([p_lo, p_lo, v_lo, v_lo]), np.array([p_hi, p_hi, v_hi, v_hi]))


def constrained(system: LinearSystem, box: Box | None, dims) -> LinearSystem:
    """Returns `system` with its safe box intersected with `box` projected on `dims` (its state's
    plant-state indices); `system` itself for None."""
    if box is None:
        return system
    lower, upper = np.asarray(box.lower, float)[list(dims)], np.asarray(box.upper, float)[list(dims)]
    safe = system.safe_box
    return dataclasses.replace(system, safe_box=Box(np.maximum(np.asarray(safe.lower, float), lower),
                                                    np.minimum(np.asarray(safe.upper, float), upper)))


def cache_key(value_config: dict, box: Box | None) -> dict:
    """Returns a V's cache key with the constraint box added (unchanged for None)."""
    return value_config if box is None else {**value_config, "calibration_domain": domain_as_dict(box)}


def coverage(value_fns, domain: Box | None) -> list[dict]:
    """Returns, per V (an axis's or the joint one), `omega_star_coverage` of the domain projected on V's coordinates."""
    return [omega_star_coverage(None if domain is None else domain.project(dims), v)
            for v, dims in zip(value_fns, value_dims(value_fns))]


def domain_record(config, value_fns, domain: Box | None, constraint: Box | None) -> dict:
    """Returns metrics.json's "calibration_domain": the mode, the estimators' common domain, V's
    constraint box, and per V how much of Ω* the domain covers (`covers`: all of it)."""
    per_value = coverage(value_fns, domain)
    return {"mode": config.calibration_domain, "domain": domain_as_dict(domain),
            "value_constraint": domain_as_dict(constraint), "omega_star": per_value,
            "covers_omega_star": all(c["covers"] for c in per_value)}


def domain_fraction(states, domain: Box | None) -> float:
    """Returns the fraction of plant states (..., 4) inside the domain (0 where it is unknown)."""
    states = np.asarray(states, dtype=float)
    if domain is None:
        return 0.0
    inside = np.all((states >= np.asarray(domain.lower)) & (states <= np.asarray(domain.upper)), axis=-1)
    return float(inside.mean())


def domain_premise(states, domain: Box | None) -> Premise:
    """Returns the premise "states in the calibration domain" of a run's visited plant states (..., 4):
    held where every one lies in the domain, the fraction in its detail."""
    fraction = domain_fraction(states, domain)
    detail = "the calibration domain is unknown" if domain is None else f"{fraction:.4%} of visited states in it"
    return Premise("states in the estimator's calibration domain", domain is not None and fraction == 1.0, detail)
