"""Gymnasium integration: filter an agent's actions through GUARDIAN (optional extra `[gym]`).

`SafetyFilterWrapper(env, guardian)` passes each action as u_nominal to `guardian.step` with the
observation the agent last saw (the verified estimator's input) and steps the environment with
the filtered control; `info["guardian"]` holds the Decision's fields. `ScalarSystemEnv` is the
paper's scalar example as an environment, with an optional constant observation bias (the attack).
"""

from __future__ import annotations

import gymnasium
import jax.numpy as jnp
import numpy as np

from guardian.runtime import Guardian
from guardian.scenarios.scalar import observe
from guardian.systems.scalar import scalar_system


class SafetyFilterWrapper(gymnasium.ActionWrapper):
    """Replaces each action (a control of m elements, in the action space's shape) by GUARDIAN's
    filtered control; `info["guardian"]`'s controls are lists of m floats."""

    def __init__(self, env: gymnasium.Env, guardian: Guardian):
        super().__init__(env)
        self.guardian = guardian
        self._observation = None
        self._decision = None

    def reset(self, **kwargs):
        observation, info = self.env.reset(**kwargs)
        self._observation = observation
        return observation, info

    def action(self, action):
        """Returns the filtered control for the agent's action, in the action's shape."""
        action = np.asarray(action, dtype=np.float32)
        self._decision = self.guardian.step(self._observation, action.ravel())
        return np.asarray(self._decision.applied_control, dtype=np.float32).reshape(action.shape)

    def step(self, action):
        observation, reward, terminated, truncated, info = super().step(action)
        self._observation = observation
        decision = self._decision
        info = {**info, "guardian": {"applied_control": np.ravel(decision.applied_control).tolist(),
                                     "nominal_control": np.ravel(decision.nominal_control).tolist(),
                                     "intervened": bool(decision.intervened),
                                     "fault": int(decision.fault)}}
        return observation, reward, terminated, truncated, info


class ScalarSystemEnv(gymnasium.Env):
    """x⁺ = x + Ts (u + d); observation y = -¼·log(4/(x+3) - 1) + bias; reward -|x - target|.

    The episode terminates when |x| > 1 (the safe set is left) and is truncated after
    `max_steps` steps.
    """

    metadata = {"render_modes": []}

    def __init__(self, bias: float = 0.0, target: float = -0.95, max_steps: int = 600, seed: int = 0):
        self.system = scalar_system()
        self.bias, self.target, self.max_steps = float(bias), float(target), int(max_steps)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (1,), np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._rng = np.random.default_rng(seed)
        self.state = np.zeros(1)
        self._steps = 0

    def _observation(self):
        return np.asarray(observe(jnp.asarray(self.state)), dtype=np.float32) + self.bias

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.state = np.array([self._rng.uniform(-0.5, 0.5)])
        self._steps = 0
        return self._observation(), {"state": self.state.copy()}

    def step(self, action):
        u = float(np.clip(np.asarray(action).reshape(()), -1.0, 1.0))
        d = self._rng.uniform(self.system.disturbance.lower, self.system.disturbance.upper)
        self.state = np.asarray(self.system.step(jnp.asarray(self.state), u, jnp.asarray(d)), dtype=float)
        self._steps += 1
        terminated = bool(abs(self.state[0]) > 1.0)
        truncated = self._steps >= self.max_steps
        reward = -abs(float(self.state[0]) - self.target)
        return self._observation(), reward, terminated, truncated, {"state": self.state.copy()}
