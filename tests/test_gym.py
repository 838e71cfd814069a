import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from guardian.bounds import MonotoneBounder  # noqa: E402
from guardian.filters import GuardianFilter  # noqa: E402
from guardian.gym import SafetyFilterWrapper, ScalarSystemEnv  # noqa: E402
from guardian.reach import Grid, SolverConfig, solve_discrete  # noqa: E402
from guardian.runtime import Guardian  # noqa: E402
from guardian.scenarios.scalar import perfect_estimator  # noqa: E402


def test_wrapped_environment_stays_safe_where_the_bare_one_does_not():
    eps = 0.1
    bare = ScalarSystemEnv(bias=eps, max_steps=400)
    bare.reset(seed=1)
    left = False
    for _ in range(400):  # an agent that drives at the lower wall
        _, _, terminated, truncated, _ = bare.step(np.array([-1.0]))
        if terminated:
            left = True
            break
    assert left

    env = ScalarSystemEnv(bias=eps, max_steps=400)
    value_fn, _ = solve_discrete(env.system, Grid((-1.5,), (1.5,), (301,)), SolverConfig())
    guardian = Guardian(GuardianFilter(env.system, value_fn), MonotoneBounder(perfect_estimator), eps, 1)
    wrapped = SafetyFilterWrapper(env, guardian)
    wrapped.reset(seed=1)
    interventions = 0
    for _ in range(400):
        _, _, terminated, truncated, info = wrapped.step(np.array([-1.0]))
        assert not terminated, f"left the safe set at x = {info['state']}"
        interventions += info["guardian"]["intervened"]
        if truncated:
            break
    assert interventions > 0


class PlanarEnv(gymnasium.Env):
    """x⁺ = x + B u + Ts d on the plane (two inputs that mix the axes), observed with a bias; the
    episode terminates when x leaves the square |x_i| <= 1."""

    def __init__(self, system, bias):
        self.system, self.bias = system, np.asarray(bias, np.float32)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._rng = np.random.default_rng(0)
        self.state = np.zeros(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._rng = np.random.default_rng(seed)
        self.state = np.zeros(2)
        return (self.state + self.bias).astype(np.float32), {}

    def step(self, action):
        d = self._rng.uniform(-0.1, 0.1, 2)
        self.state = np.asarray(self.system.step(self.state, np.clip(action, -1.0, 1.0), d), dtype=float)
        terminated = bool(np.any(np.abs(self.state) > 1.0))
        return (self.state + self.bias).astype(np.float32), 0.0, terminated, False, {"state": self.state.copy()}


def test_the_wrapper_filters_vector_actions():
    import jax.numpy as jnp

    from guardian.nn.network import Dense, Network
    from guardian.sets import Box
    from guardian.systems import LinearSystem
    from guardian.verify import CrownBounder

    system = LinearSystem(sampling_time=0.1, control_lower=-np.ones(2), control_upper=np.ones(2),
                          disturbance=Box(np.full(2, -0.1), np.full(2, 0.1)), A=np.eye(2),
                          B=0.1 * np.array([[1.0, 0.5], [-0.5, 1.0]]), E=0.1 * np.eye(2), offset=np.zeros(2),
                          safe_box=Box(-np.ones(2), np.ones(2)))
    value_fn, _ = solve_discrete(system, Grid((-1.3, -1.3), (1.3, 1.3), (27, 27)), SolverConfig(num_controls=5))
    eps = 0.05
    bounder = CrownBounder(Network((Dense(jnp.eye(2), jnp.zeros(2)),), (2,)), jnp.zeros(2))
    guardian = Guardian(GuardianFilter(system, value_fn, num_controls=9, num_refine=5), bounder, eps, 2)
    wrapped = SafetyFilterWrapper(PlanarEnv(system, [-eps, -eps]), guardian)
    wrapped.reset(seed=2)
    interventions = 0
    for _ in range(80):  # an agent that drives into the corner (1, 1)
        action = np.array([1.0, 1.0], np.float32)
        assert wrapped.action(action).shape == (2,)
        _, _, terminated, _, info = wrapped.step(action)
        assert not terminated, f"left the safe set at x = {info['state']}"
        assert len(info["guardian"]["applied_control"]) == 2
        interventions += info["guardian"]["intervened"]
    assert interventions > 0
