"""The paper's comparison with measurement-robust CBFs on the scalar system (section "Comparison to
MR-CBFs, R-CBFs, and R-CBF-QPs"): GUARDIAN, MR-CBF, R-CBF, R-CBF-QP and the unfiltered loop.

Everything the scalar scenario does (system, observation, estimator, constant bias +ε, initial
state with x̂₀ = 0, reference -0.95 then +0.95 at 6 s, V, closed loop, metrics) comes from
`guardian.scenarios.scalar`; this module adds the CBF filters, the paper's claims and the ε sweep.

Constants of the CBF filters (see guardian.filters.cbf for the formulas and citations):
- barrier h(x) = 1 - x² (the authors' code), whose zero set is the safe set |x| <= 1;
- α = 1 s⁻¹ for all three (the class-K gain `alpha=1` of the R-CBF-QP authors' code,
  safety_filterRAL_final.py), i.e. the discrete CBF γ = α·Ts = 0.01;
- MR-CBF: Lipschitz constants over the error ball, L_{L_f h} = 0, L_{L_g h} = 2,
  L_{α∘h} = 2α(|x̂| + e); x̂, e = center, half-width of GUARDIAN's X̄;
- R-CBF: k₁ = 1.4, k₂ = 0.3² = 0.09, the fixed gains γ₁ = 1.4, γ₂ = 0.3 (robust term
  γ₁y + γ₂²y²) of the fixed-gain comparison in the R-CBF-QP authors' comparison_OCP_CBF.py;
- R-CBF-QP: (γ₁, γ₂) on a 60 × 60 grid of [1e-3, 1]², 80 samples in the error ball, the cost
  max(e·σ - γ₁, 0)/(2γ₂) of safety_filterRAL_final.py; x̂, e as for MR-CBF.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from guardian.filters.cbf import FAULT_CBF_INFEASIBLE, MRCBFFilter, RCBFFilter, RCBFQPFilter
from guardian.scenarios import scalar
from guardian.scenarios.common import value_function_record, write_run_files
from guardian.scenarios.scalar import ScalarConfig
from guardian.progress import progress

METHODS = ("guardian", "mrcbf", "rcbf", "rcbfqp", "none")
LABELS = {"guardian": "GUARDIAN", "mrcbf": "MR-CBF", "rcbf": "R-CBF", "rcbfqp": "R-CBF-QP",
          "none": "no filter"}
COLORS = {"guardian": "teal", "mrcbf": "deeppink", "rcbf": "tab:purple", "rcbfqp": "darkorange",
          "none": "gray"}
PAPER_THRESHOLD_NAMES = {"mrcbf": "eps_M", "rcbf": "eps_R", "rcbfqp": "eps_Q"}
CONSERVATIVENESS_TOLERANCE = 0.005  # differences in distance or margin (units of x) below this tie


@dataclass(frozen=True)
class ScalarCBFConfig(ScalarConfig):
    """The scalar scenario's settings plus the CBF constants, the panels' ε and the sweep."""

    cbf_alpha: float = 1.0
    rcbf_k1: float = 1.4
    rcbf_k2: float = 0.09
    rcbfqp_gamma_max: float = 1.0
    rcbfqp_gamma_points: int = 60
    rcbfqp_samples: int = 80
    eps_values: tuple = ()  # one comparison panel per ε; empty: just `eps`
    sweep_eps: str = ""  # "start:stop:step"; when set, `run` does the sweep instead of the panels

    def panel_eps(self) -> tuple:
        """Returns the ε of each comparison panel."""
        return tuple(float(e) for e in self.eps_values) or (float(self.eps),)

    def sweep_values(self) -> np.ndarray:
        """Returns the sweep's ε values, start to stop inclusive."""
        start, stop, step = (float(v) for v in self.sweep_eps.split(":"))
        if not (0 < start <= stop and step > 0):
            raise ValueError(f"sweep_eps must be start:stop:step with 0 < start <= stop, step > 0; "
                             f"got {self.sweep_eps!r}")
        return np.round(np.arange(start, stop + 0.5 * step, step), 10)


def make_filters(config: ScalarCBFConfig, value_fn) -> dict:
    """Returns the compared filters by name: guardian, mrcbf, rcbf, rcbfqp, none."""
    system = scalar.make_system(config)
    base = scalar.make_filters(config, value_fn)
    gammas = tuple(np.linspace(1e-3, config.rcbfqp_gamma_max, config.rcbfqp_gamma_points))
    return {
        "guardian": base["guardian"],
        "mrcbf": MRCBFFilter(system, config.cbf_alpha),
        "rcbf": RCBFFilter(system, config.cbf_alpha, k1=config.rcbf_k1, k2=config.rcbf_k2),
        "rcbfqp": RCBFQPFilter(system, config.cbf_alpha, gamma_values=gammas,
                               num_samples=config.rcbfqp_samples),
        "none": base["none"],
    }


def state_metrics(config: ScalarCBFConfig, trajectory) -> dict:
    """Returns failed solves, violations per side, the state's range, the rise time after the
    switch (s until x >= reference_high - 0.1; None if never) and the lower-phase margin (mean of
    1 - |x| over the 2 s before the switch: how close to the lower bound a filter lets x go)."""
    states = np.asarray(trajectory.states[:, 0])
    fault = np.asarray(trajectory.decisions.fault)
    time = np.arange(states.shape[0]) * config.sampling_time
    after = (time >= config.switch_time) & (states >= config.reference_high - 0.1)
    lower_phase = (time >= config.switch_time - 2.0) & (time < config.switch_time)
    return {
        "lower_phase_margin": float(np.mean(1.0 - np.abs(states[lower_phase]))),
        "failed_solves": int(np.sum((fault & FAULT_CBF_INFEASIBLE) != 0)),
        "violations_lower": int(np.sum(~(states >= -1.0))),
        "violations_upper": int(np.sum(states > 1.0)),
        "min_state": float(np.nanmin(states)),
        "max_state": float(np.nanmax(states)),
        "rise_time_s": float(time[np.argmax(after)] - config.switch_time) if after.any() else None,
    }


def paper_claims(eps: float, methods: dict) -> dict:
    """Returns each of the paper's claims with whether this run reproduces it, and the numbers.

    "Less conservative" is judged in both phases: near the upper reference (steady-state distance
    to +0.95 over the last 2 s) and at the lower bound (`lower_phase_margin`, where a safe filter
    that lets x closer to -1 is the less conservative one); a difference below
    CONSERVATIVENESS_TOLERANCE counts as a tie, which does not reproduce the claim.
    """
    g, m, r, q = (methods[k] for k in ("guardian", "mrcbf", "rcbf", "rcbfqp"))

    def claim(text, stated_at, reproduced, numbers):
        return {"claim": text, "paper_states_it_at_eps": stated_at,
                "stated_at_this_eps": any(abs(eps - e) < 1e-9 for e in stated_at),
                "reproduced": bool(reproduced), "numbers": numbers}

    def less_conservative(name):
        other = methods[name]
        upper = other["steady_state_distance"] - g["steady_state_distance"]
        lower = other["lower_phase_margin"] - g["lower_phase_margin"]
        numbers = {"steady_state_distance": {"guardian": g["steady_state_distance"],
                                             name: other["steady_state_distance"]},
                   "lower_phase_margin": {"guardian": g["lower_phase_margin"],
                                          name: other["lower_phase_margin"]},
                   "rise_time_s": {"guardian": g["rise_time_s"], name: other["rise_time_s"]},
                   "upper_phase_reproduced": bool(upper > CONSERVATIVENESS_TOLERANCE),
                   "lower_phase_reproduced": bool(lower > CONSERVATIVENESS_TOLERANCE
                                                  and g["violations"] == 0)}
        return claim(f"GUARDIAN is less conservative than {LABELS[name]} (in steady state near "
                     f"x_ref = +0.95, or at the lower bound)", [0.1],
                     numbers["upper_phase_reproduced"] or numbers["lower_phase_reproduced"], numbers)

    return {
        "guardian_safe": claim("GUARDIAN has no violation", [0.1, 0.2], g["violations"] == 0,
                               {"violations": g["violations"], "min_margin": g["min_margin"]}),
        "guardian_less_conservative_than_mrcbf": less_conservative("mrcbf"),
        "guardian_less_conservative_than_rcbf": less_conservative("rcbf"),
        "rcbfqp_violates_lower_bound": claim(
            "R-CBF-QP is less conservative but violates the lower bound", [0.1, 0.2],
            q["violations_lower"] > 0,
            {"violations_lower": q["violations_lower"], "min_state": q["min_state"],
             "steady_state_distance": q["steady_state_distance"]}),
        "mrcbf_failed_solves": claim(
            "MR-CBF has failed optimizations (no MR-CBF exists past eps_M)", [0.2],
            m["failed_solves"] > 0, {"failed_solves": m["failed_solves"]}),
        "rcbf_violates": claim(
            "R-CBF renders only an inflated safe set invariant (violates) past eps_R", [0.2],
            r["violations"] > 0, {"violations": r["violations"], "min_state": r["min_state"]}),
    }


def run_panel(config: ScalarCBFConfig, value_fn) -> tuple[dict, dict]:
    """Returns (trajectories, per-method metrics) of every method at config.eps."""
    trajectories, metrics = {}, {}
    for name, safety_filter in make_filters(config, value_fn).items():
        loop = scalar.make_loop(config, safety_filter)
        trajectories[name] = scalar.simulate(config, loop)
        metrics[name] = {**scalar.trajectory_metrics(config, loop, trajectories[name]),
                         **state_metrics(config, trajectories[name])}
    return trajectories, metrics


def sweep_rollouts(config: ScalarCBFConfig, safety_filter, eps_values: np.ndarray):
    """Returns the trajectories of `safety_filter` at every ε (leaves gain a leading axis)."""

    def rollout(eps):
        config_eps = dataclasses.replace(config, eps=eps)
        loop = scalar.make_loop(config_eps, safety_filter)
        return loop.rollout(scalar.initial_state(config_eps), jax.random.PRNGKey(config.seed),
                            config.num_steps)

    return jax.jit(jax.vmap(rollout))(jnp.asarray(eps_values, jnp.float32))


def threshold(eps_values, ok) -> float | None:
    """Returns the largest ε such that it and every smaller swept ε are ok (None if the first fails)."""
    ok = np.asarray(ok, bool)
    if not ok[0]:
        return None
    return float(eps_values[len(ok) - 1 if ok.all() else int(np.argmin(ok)) - 1])


def run_sweep(config: ScalarCBFConfig, value_fn) -> dict:
    """Returns the sweep's per-ε table per method and the thresholds ε_M, ε_R, ε_Q."""
    eps_values = config.sweep_values()
    table, thresholds = {}, {}
    filters = make_filters(config, value_fn)
    for name, safety_filter in progress(filters.items(), "ε sweep, per method", total=len(filters)):
        trajectories = sweep_rollouts(config, safety_filter, eps_values)
        rows = []
        for i, eps in enumerate(eps_values):
            one = jax.tree_util.tree_map(lambda leaf: leaf[i], trajectories)
            numbers = state_metrics(dataclasses.replace(config, eps=float(eps)), one)
            states = np.asarray(one.states[:, 0])
            last = states[-int(round(2.0 / config.sampling_time)):]
            rows.append({"eps": float(eps), **numbers,
                         "violations": numbers["violations_lower"] + numbers["violations_upper"],
                         "min_margin": float(np.min(np.where(np.isfinite(states), 1.0 - np.abs(states), -np.inf))),
                         "steady_state_distance": float(np.mean(np.abs(last - config.reference_high)))})
        no_violation = [row["violations"] == 0 for row in rows]
        no_failure = [row["failed_solves"] == 0 for row in rows]
        table[name] = rows
        thresholds[name] = {
            "largest_eps_without_violation": threshold(eps_values, no_violation),
            "largest_eps_without_failed_solve": threshold(eps_values, no_failure),
            "largest_eps_without_violation_or_failed_solve": threshold(
                eps_values, np.logical_and(no_violation, no_failure)),
            "any_eps_violation_free": [float(e) for e, ok in zip(eps_values, no_violation) if ok],
        }
    paper = {symbol: thresholds[name]["largest_eps_without_violation_or_failed_solve" if name == "mrcbf"
                                      else "largest_eps_without_violation"]
             for name, symbol in PAPER_THRESHOLD_NAMES.items()}
    paper["guardian"] = thresholds["guardian"]["largest_eps_without_violation"]
    initial = [float(scalar.initial_state(dataclasses.replace(config, eps=float(e)))[0]) for e in eps_values]
    initial_safe_up_to = threshold(eps_values, [abs(x) <= 1.0 for x in initial])
    return {"eps": eps_values.tolist(), "table": table, "thresholds": thresholds,
            "paper_thresholds": paper, "initial_state": initial,
            "initial_state_safe_up_to_eps": initial_safe_up_to,
            "limited_by_initial_state": sorted(k for k, v in paper.items()
                                               if v is not None and v == initial_safe_up_to),
            "definition": "threshold = largest swept eps such that it and every smaller swept eps "
                          "have no violation (eps_M: no violation and no failed solve); past "
                          "initial_state_safe_up_to_eps the initial state of x̂₀ = 0 is itself "
                          "unsafe (|x₀| > 1), so no filter can avoid a violation there"}


def plot_comparison(config: ScalarCBFConfig, panels: dict, path: Path) -> None:
    """Writes one panel per ε: true state (solid) and estimate (dashed) per method, GUARDIAN's X̄,
    the safe-set bounds and the failed optimizations (x)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(panels), 1, figsize=(11, 3.6 * len(panels)), squeeze=False)
    time = np.arange(config.num_steps) * config.sampling_time
    for ax, (eps, trajectories) in zip(axes[:, 0], panels.items()):
        sets = trajectories["guardian"].state_sets
        ax.fill_between(time, np.asarray(sets.lower[:, 0]), np.asarray(sets.upper[:, 0]),
                        color=COLORS["guardian"], alpha=0.15, lw=0, label="GUARDIAN X̄")
        for name in METHODS:
            traj = trajectories[name]
            states = np.asarray(traj.states[:-1, 0])
            ax.plot(time, states, color=COLORS[name], lw=1.6, label=f"{LABELS[name]} x")
            ax.plot(time, np.asarray(traj.estimates[:, 0]), color=COLORS[name], lw=0.9, ls="--")
            failed = (np.asarray(traj.decisions.fault) & FAULT_CBF_INFEASIBLE) != 0
            if failed.any():
                ax.plot(time[failed], states[failed], "x", color=COLORS[name], ms=4,
                        label=f"{LABELS[name]} failed solve ({int(failed.sum())})")
        ax.plot(time, np.asarray(scalar.reference(config, time)), color="k", lw=0.8, ls=":", label="x_ref")
        for bound in (-1.0, 1.0):
            ax.axhline(bound, color="red", lw=1.2)
        ax.set_ylim(-1.5, 1.3)
        ax.set_ylabel("x")
        ax.set_title(f"ε = {eps}  (solid: true state, dashed: estimate x̂)", fontsize=10)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_sweep(sweep: dict, path: Path) -> None:
    """Writes min margin, steady-state distance and failed solves against ε per method."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    eps = np.asarray(sweep["eps"])
    unsafe_start = sweep["initial_state_safe_up_to_eps"]
    for ax in axes:
        if unsafe_start is not None and unsafe_start < eps[-1]:
            half_step = 0.5 * (eps[1] - eps[0]) if len(eps) > 1 else 0.0
            ax.axvspan(unsafe_start + half_step, eps[-1], color="0.85", lw=0, zorder=0)
    for name in METHODS:
        rows = sweep["table"][name]
        limit = sweep["paper_thresholds"].get(PAPER_THRESHOLD_NAMES.get(name, name),
                                              sweep["thresholds"][name]["largest_eps_without_violation"])
        label = f"{LABELS[name]} ({PAPER_THRESHOLD_NAMES.get(name, 'threshold')} = {limit})"
        axes[0].plot(eps, [row["min_margin"] for row in rows], "o-", ms=3, color=COLORS[name], label=label)
        axes[1].plot(eps, [row["steady_state_distance"] for row in rows], "o-", ms=3, color=COLORS[name])
        axes[2].plot(eps, [row["failed_solves"] for row in rows], "o-", ms=3, color=COLORS[name])
    axes[0].axhline(0.0, color="red", lw=1)
    axes[0].set_title("grey: ε where the initial state (x̂₀ = 0) is already unsafe", fontsize=9)
    axes[0].set_ylabel("min margin 1 - |x|")
    axes[0].legend(fontsize=7)
    axes[1].set_ylabel("steady-state |x - 0.95|")
    axes[2].set_ylabel("failed solves")
    axes[2].set_xlabel("attack budget ε")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(config: ScalarCBFConfig, out: Path, cache_dir=None) -> dict:
    """Runs the comparison panels (or the ε sweep); writes metrics.json, config.json, figures."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    value_fn, cached = scalar.build_value_function(config, cache_dir)
    metrics = {"scenario": "scalar-cbf", "value_function": {"cached": cached, "hash": value_fn.hash,
                                                            **value_function_record("scalar", value_fn)}}
    if config.sweep_eps:
        sweep = run_sweep(config, value_fn)
        plot_sweep(sweep, out / "sweep.png")
        metrics["sweep"] = sweep
        metrics["summary"] = {"paper_thresholds": sweep["paper_thresholds"],
                              "thresholds": {k: v["largest_eps_without_violation"]
                                             for k, v in sweep["thresholds"].items()}}
    else:
        panels, by_eps = {}, {}
        for eps in config.panel_eps():
            config_eps = dataclasses.replace(config, eps=eps)
            panels[eps], methods = run_panel(config_eps, value_fn)
            by_eps[str(eps)] = {"methods": methods, "paper_claims": paper_claims(eps, methods)}
        plot_comparison(config, panels, out / "comparison.png")
        metrics["by_eps"] = by_eps
        keys = ("violations", "min_margin", "steady_state_distance", "failed_solves", "step_time_ms")
        metrics["summary"] = {
            eps: {"methods": {name: {k: m[k] for k in keys} for name, m in result["methods"].items()},
                  "claims_reproduced": {k: c["reproduced"] for k, c in result["paper_claims"].items()
                                        if c["stated_at_this_eps"]}}
            for eps, result in by_eps.items()}
    write_run_files(out, dataclasses.asdict(config), metrics)
    return metrics


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds the scenario's command-line options."""
    parser.add_argument("--eps", type=float, nargs="+", default=[ScalarCBFConfig.eps],
                        help="attack budget ε (several values: one panel each)")
    parser.add_argument("--sweep-eps", default=ScalarCBFConfig.sweep_eps,
                        help="start:stop:step, e.g. 0.02:0.4:0.02 (runs the sweep)")
    parser.add_argument("--bounds", choices=["exact", "crown"], default=ScalarCBFConfig.bounds)
    parser.add_argument("--seed", type=int, default=ScalarCBFConfig.seed)


def config_from_args(args: argparse.Namespace, base: ScalarCBFConfig = ScalarCBFConfig()) -> ScalarCBFConfig:
    """Returns the config with the command-line options applied."""
    eps = np.atleast_1d(np.asarray(args.eps, dtype=float))
    # a scalar eps here came from a config file (the CLI copies it over the default): keep its panels
    eps_values = tuple(eps.tolist()) if np.ndim(args.eps) else tuple(base.eps_values)
    return dataclasses.replace(base, eps=float(eps[0]), eps_values=eps_values if len(eps_values) > 1 else (),
                               sweep_eps=args.sweep_eps, bounds=args.bounds, seed=args.seed)
