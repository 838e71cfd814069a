"""Monte Carlo replay: projection into X̄_t, departure counting, agreement with a plain loop."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from guardian.montecarlo import project, replay_rollouts
from guardian.sets import Box
from guardian.systems.scalar import scalar_system
from guardian.systems.taxi import taxi_system


def boxes(lower, upper):
    return Box.tree_unflatten(None, (jnp.asarray(lower, jnp.float32), jnp.asarray(upper, jnp.float32)))


def test_projection_clips_and_ignores_invalid_boxes():
    box = boxes([0.0, 0.0], [1.0, 1.0])
    np.testing.assert_allclose(project(jnp.array([2.0, -1.0]), box), [1.0, 0.0])
    crossed = boxes([1.0, 1.0], [0.0, 0.0])
    np.testing.assert_allclose(project(jnp.array([2.0, -1.0]), crossed), [2.0, -1.0])


def test_paths_stay_in_their_state_sets():
    system = taxi_system()
    T = 30
    lower = np.tile([-3.0, -0.1], (T, 1)) + np.linspace(0, 1, T)[:, None] * [0.5, 0.0]
    upper = lower + [2.0, 0.2]
    result = replay_rollouts(system, np.zeros(T), boxes(lower, upper), jax.random.PRNGKey(0), 2000, 50)
    paths = result.sample_paths[:, :T]  # x'_0 .. x'_{T-1} lie in X̄_0 .. X̄_{T-1}
    assert np.all(paths >= lower - 1e-5) and np.all(paths <= upper + 1e-5)
    assert result.departures == 0 and result.min_constraint.shape == (2000,)


def test_departures_are_counted():
    system = scalar_system(sampling_time=0.1, disturbance_bound=0.0)
    T = 20  # x⁺ = x + 0.1 u; u = 1 for 20 steps moves x by 2: from [0, 0.5] every rollout ends above 1
    lower, upper = np.zeros((T, 1)), np.full((T, 1), np.inf)
    upper[0] = 0.5
    result = replay_rollouts(system, np.ones(T), boxes(lower, upper), jax.random.PRNGKey(1), 1000)
    assert result.departures == 1000
    np.testing.assert_allclose(result.envelope_upper[-1], [2.5], atol=2e-3)
    half = replay_rollouts(system, np.r_[np.ones(8), np.zeros(T - 8)], boxes(lower, upper),
                           jax.random.PRNGKey(1), 4000)
    # x_T = x_0 + 0.8 > 1 exactly for x_0 > 0.2: 60% of uniform x_0 on [0, 0.5]
    assert abs(half.departures / 4000 - 0.6) < 0.04


@settings(max_examples=2, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_matches_a_plain_numpy_loop(seed):
    system = taxi_system()
    rng = np.random.default_rng(seed)
    T, N = 12, 64
    lower = np.c_[rng.uniform(-11, 9, T), rng.uniform(-0.5, 0.3, T)]
    upper = lower + np.c_[rng.uniform(0.1, 3, T), rng.uniform(0.01, 0.3, T)]
    controls = rng.uniform(system.control_lower, system.control_upper, T)
    key = jax.random.PRNGKey(seed)
    result = replay_rollouts(system, controls, boxes(lower, upper), key, N, N)
    # each sampled path obeys x'_{t+1} = clip(f(x'_t, u_t, d_t), X̄_{t+1}) for some d_t in D
    paths = result.sample_paths
    for t in range(T):
        prev, nxt = paths[:, t], paths[:, t + 1]
        reach_lo = prev[:, 0] + 0.1 * (5 * np.sin(prev[:, 1]) - 0.02)
        reach_hi = prev[:, 0] + 0.1 * (5 * np.sin(prev[:, 1]) + 0.02)
        if t + 1 < T:
            reach_lo, reach_hi = np.clip(reach_lo, lower[t + 1, 0], upper[t + 1, 0]), \
                np.clip(reach_hi, lower[t + 1, 0], upper[t + 1, 0])
        assert np.all(nxt[:, 0] >= reach_lo - 1e-4) and np.all(nxt[:, 0] <= reach_hi + 1e-4)
    worst = np.min(10.0 - np.abs(paths[:, :, 0]), axis=1)
    np.testing.assert_allclose(result.min_constraint, worst, atol=1e-5)
    assert result.departures == int(np.sum(worst < 0))


def test_starts_restricted_to_the_safe_set_of_v():
    from guardian.reach import Grid, ValueFunction
    system = scalar_system(sampling_time=0.1, disturbance_bound=0.0)
    grid = Grid((-2.0,), (2.0,), (5,))
    value_fn = ValueFunction(grid, 1.0 - jnp.abs(jnp.asarray(grid.coordinates(0), jnp.float32)))  # V >= 0 on [-1, 1]
    T = 5
    lower, upper = np.full((T, 1), -2.0), np.full((T, 1), 2.0)
    result = replay_rollouts(system, np.zeros(T), boxes(lower, upper), jax.random.PRNGKey(2), 1000, 10,
                             value_fn=value_fn)
    # half of X̄_0 = [-2, 2] lies in Ω* = [-1, 1]; 4000 candidates give >= 1000 accepted starts
    assert result.num_rollouts == 1000 and result.rejected_starts == 0 and result.departures == 0
    assert np.all(np.abs(result.sample_paths[:, 0]) <= 1.0)
    unrestricted = replay_rollouts(system, np.zeros(T), boxes(lower, upper), jax.random.PRNGKey(2), 1000)
    assert abs(unrestricted.departures / 1000 - 0.5) < 0.06


SHARDED_REPLAY = """
import json, jax, jax.numpy as jnp, numpy as np
from guardian.montecarlo import replay_rollouts
from guardian.reach import Grid, ValueFunction
from guardian.sets import Box
from guardian.systems.taxi import taxi_system
system, T = taxi_system(), 25
rng = np.random.default_rng(4)
lower = np.c_[rng.uniform(-11, 9, T), rng.uniform(-0.5, 0.3, T)]
upper = lower + np.c_[rng.uniform(0.1, 3, T), rng.uniform(0.01, 0.3, T)]
box = Box.tree_unflatten(None, (jnp.asarray(lower, jnp.float32), jnp.asarray(upper, jnp.float32)))
grid = Grid((-12.0, -1.0), (12.0, 1.0), (25, 9))
xs, ys = np.meshgrid(grid.coordinates(0), grid.coordinates(1), indexing="ij")
value_fn = ValueFunction(grid, jnp.asarray(8.0 - np.abs(xs) - 4 * np.abs(ys), jnp.float32))
controls = rng.uniform(system.control_lower, system.control_upper, T)
runs = [replay_rollouts(system, controls, box, jax.random.PRNGKey(7), 3001, 40, value_fn=value_fn, devices=devices)
        for devices in (jax.devices()[:1], None)]
fields = ("min_constraint", "envelope_lower", "envelope_upper", "sample_paths")
print(json.dumps({"devices": [r.num_devices for r in runs], "counts": [[r.num_rollouts, r.departures, r.rejected_starts] for r in runs],
                  "equal": {f: bool(np.array_equal(getattr(runs[0], f), getattr(runs[1], f))) for f in fields}}))
"""


def test_rollouts_sharded_across_two_host_devices_give_the_single_device_result():
    """In a process with 2 host devices the replay (3,001 rollouts: uneven shards; starts restricted
    to V >= 0) runs on both and returns the single-device result exactly."""
    import json
    import os
    import subprocess
    import sys

    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    run = subprocess.run([sys.executable, "-c", SHARDED_REPLAY], env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["devices"] == [1, 2]
    assert result["counts"][0] == result["counts"][1] and result["counts"][0][2] > 0  # some starts rejected
    assert all(result["equal"].values()), result["equal"]


def test_a_single_device_is_unsharded():
    from guardian.sharding import rollout_sharding

    assert rollout_sharding(jax.devices()[:1]) is None
