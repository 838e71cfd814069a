"""Theorem 1 on the scalar system: the true state never leaves Ω* under GUARDIAN."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from guardian.attacks import PGD, ConstantBias, UniformNoise
from guardian.bounds import MonotoneBounder
from guardian.filters import GuardianFilter
from guardian.scenarios.scalar import observe, perfect_estimator
from guardian.sim import ClosedLoop
from guardian.systems import scalar_system

SYSTEM = scalar_system()
STEPS = 250


def attack(kind, eps):
    if kind == "bias_up":
        return ConstantBias(eps)
    if kind == "bias_down":
        return ConstantBias(-eps)
    if kind == "uniform":
        return UniformNoise(eps)
    # the paper's strategy: pull the estimate toward the centre, so the true state drifts out
    return PGD(perfect_estimator, lambda t: jnp.zeros(1), eps, step_size=eps / 4, iterations=10)


@pytest.fixture(scope="module")
def rollout(scalar_value_fn):
    """Returns (kind, eps) ↦ the jitted batch rollout of GUARDIAN on the scalar V with an outward-pushing
    nominal control (worst case), built once per (kind, eps)."""
    guardian = GuardianFilter(SYSTEM, scalar_value_fn)

    @functools.cache
    def rollout_of(kind, eps):
        loop = ClosedLoop(
            observe=observe, attack=attack(kind, eps), bounder=MonotoneBounder(perfect_estimator),
            nominal=lambda x_hat, t: jnp.where(x_hat[0] >= 0, 1.0, -1.0), filter=guardian,
            dynamics=SYSTEM.step, disturbance=SYSTEM.sample_disturbance, eps=eps,
            sampling_time=SYSTEM.sampling_time)
        return jax.jit(lambda x0s, keys: loop.batch_rollout(x0s, keys, STEPS))
    return rollout_of


# the constant bias and PGD in the default run, the mirrored bias and uniform noise with -m slow
@pytest.mark.parametrize("kind", ["bias_up", pytest.param("bias_down", marks=pytest.mark.slow),
                                  pytest.param("uniform", marks=pytest.mark.slow), "pgd"])
@settings(max_examples=8, deadline=None)
@given(x0=st.lists(st.floats(-1.0, 0.999), min_size=8, max_size=8),
       seed=st.integers(0, 2**31 - 1), eps=st.sampled_from([0.05, 0.2]))
def test_true_state_stays_in_the_safe_set(rollout, kind, x0, seed, eps):
    x0s = jnp.asarray(np.array(x0)[:, None], jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(x0))
    trajectory = rollout(kind, eps)(x0s, keys)
    states = np.asarray(trajectory.states)
    assert np.all(np.abs(states) <= 1.0), f"left Ω*: min {states.min()}, max {states.max()}"
    # the nominal control pushes outward at full force: any rollout that came near the boundary
    # must have been saved by an intervention; and the true state stayed inside X̄ throughout
    near_boundary = np.abs(states[..., 0]).max(axis=1) > 0.95
    assert np.all(np.asarray(trajectory.decisions.intervened).any(axis=1)[near_boundary])
    lower = np.asarray(trajectory.state_sets.lower)[..., 0]
    upper = np.asarray(trajectory.state_sets.upper)[..., 0]
    assert np.all((states[:, :-1, 0] >= lower - 1e-5) & (states[:, :-1, 0] <= upper + 1e-5))


def test_the_same_stress_without_a_filter_leaves_the_safe_set():
    from guardian.filters import PassThrough
    loop = ClosedLoop(
        observe=observe, attack=ConstantBias(0.1), bounder=MonotoneBounder(perfect_estimator),
        nominal=lambda x_hat, t: jnp.where(x_hat[0] >= 0, 1.0, -1.0),
        filter=PassThrough(SYSTEM.control_lower, SYSTEM.control_upper),
        dynamics=SYSTEM.step, disturbance=SYSTEM.sample_disturbance, eps=0.1,
        sampling_time=SYSTEM.sampling_time)
    trajectory = jax.jit(lambda x0: loop.rollout(x0, jax.random.PRNGKey(0), STEPS))(jnp.array([-0.5]))
    assert np.min(np.asarray(trajectory.states)) < -1.0
