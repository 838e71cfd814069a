"""The closed loop's estimate smoothing (the authors' x̂_t = (1 − w) L(ỹ_t) + w f(x̂_{t−1}, u_{t−1}))."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from guardian.scenarios.scalar import ScalarConfig, build_value_function, make_filters, make_loop, make_system

CONFIG = ScalarConfig(grid_nodes=201, duration=0.5)


def test_smoothing_mixes_the_prediction_into_the_nominal_estimate_from_the_second_step():
    value_fn, _ = build_value_function(CONFIG)
    system = make_system(CONFIG)
    plain = make_loop(CONFIG, make_filters(CONFIG, value_fn)["none"])
    w = 0.5
    smoothed = dataclasses.replace(plain, smoothing=w, nominal=lambda x_hat, t: -0.3 + 0.0 * x_hat[0],
                                   predict_estimate=lambda x_hat, u: system.step(x_hat, u, jnp.zeros(1)))
    trajectory = jax.jit(smoothed.rollout, static_argnums=2)(jnp.array([0.1]), jax.random.PRNGKey(0), 20)
    raw = np.asarray(jax.vmap(plain.bounder.estimate)(trajectory.perturbed_observations))[:, 0]
    estimates = np.asarray(trajectory.estimates)[:, 0]
    controls = np.asarray(trajectory.decisions.applied_control)
    assert np.isclose(estimates[0], raw[0])  # no prior at the first step
    predicted = np.asarray(jax.vmap(lambda x, u: system.step(x, u, jnp.zeros(1)))(
        trajectory.estimates[:-1], trajectory.decisions.applied_control[:-1]))[:, 0]
    np.testing.assert_allclose(estimates[1:], (1 - w) * raw[1:] + w * predicted, atol=1e-6)
    assert np.allclose(controls, -0.3)
    # w = 0 is the plain loop, bit for bit
    again = jax.jit(dataclasses.replace(smoothed, smoothing=0.0).rollout, static_argnums=2)(
        jnp.array([0.1]), jax.random.PRNGKey(0), 20)
    np.testing.assert_array_equal(np.asarray(again.estimates)[:, 0], raw)
