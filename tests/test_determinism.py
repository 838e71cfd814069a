"""Same config and seed give bit-identical trajectories and metrics on the same machine."""

import jax
import numpy as np
import pytest

from guardian import audit
from guardian.scenarios import scalar

CONFIG = scalar.ScalarConfig(grid_nodes=301, duration=3.0, switch_time=1.5)


def leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
                                      for x, y in zip(la, lb))


def scalar_run(config):
    value_fn, _ = scalar.build_value_function(config)
    loop = scalar.make_loop(config, scalar.make_filters(config, value_fn)["guardian"])
    trajectory = scalar.simulate(config, loop)
    metrics = scalar.trajectory_metrics(config, loop, trajectory)
    return value_fn, trajectory, {k: v for k, v in metrics.items() if not k.startswith("step_time")}


def test_scalar_scenario_is_bit_identical_across_runs():
    first, second = scalar_run(CONFIG), scalar_run(CONFIG)
    assert np.array_equal(np.asarray(first[0].values), np.asarray(second[0].values))
    assert first[0].hash == second[0].hash
    assert leaves_equal(first[1], second[1])
    assert first[2] == second[2]


def test_batched_random_disturbances_repeat_per_seed_and_differ_across_seeds():
    value_fn, _ = scalar.build_value_function(CONFIG)
    loop = scalar.make_loop(CONFIG, scalar.make_filters(CONFIG, value_fn)["guardian"])
    run = jax.jit(loop.batch_rollout, static_argnums=2)
    x0s = np.linspace(-0.8, 0.8, 8)[:, None].astype(np.float32)
    keys = lambda seed: jax.random.split(jax.random.PRNGKey(seed), 8)
    assert leaves_equal(run(x0s, keys(1), 50), run(x0s, keys(1), 50))
    assert not np.array_equal(np.asarray(run(x0s, keys(1), 50).disturbances),
                              np.asarray(run(x0s, keys(2), 50).disturbances))


@pytest.mark.slow  # a 30 s campaign twice; the scenario and rollout determinism tests stay in the default run
def test_audit_campaign_is_deterministic():
    problem = audit.scalar_problem(CONFIG)
    adversary = audit.AdversaryConfig(pgd_iterations=3)
    results = [audit.campaign(problem, trials=40, horizon=20, seed=5, batch_size=40, adversary=adversary)
               for _ in range(2)]
    drop = lambda r: {k: v for k, v in r.items() if "seconds" not in k}
    assert drop(results[0]) == drop(results[1])
    other = audit.campaign(problem, trials=40, horizon=20, seed=6, batch_size=40, adversary=adversary)
    assert drop(other) != drop(results[0])
