import jax.numpy as jnp
import numpy as np
from hypothesis import assume, given, settings, strategies as st

from guardian.attacks import PGD, ConstantBias, NoAttack, UniformNoise, fgsm
from guardian.scenarios.scalar import observe, perfect_estimator


def run(attack, y, t=0.0):
    return attack.perturb(y, attack.init(y.shape[0]), t)


@settings(max_examples=20, deadline=None)
@given(st.floats(-0.9, 0.9), st.floats(0.01, 0.3), st.floats(-0.9, 0.9))
def test_targeted_attacks_stay_within_eps_and_pull_toward_the_target(x, eps, target):
    assume(abs(x - target) > 0.07)  # more than one PGD step can move the estimate (|L'| <= 4)
    y = observe(jnp.array([x]))
    goal = lambda t: jnp.array([target])
    estimate = float(perfect_estimator(y)[0])
    pgd = PGD(perfect_estimator, goal, eps, step_size=eps / 20, iterations=40)
    y_pgd, _ = run(pgd, y)
    y_fgsm, _ = run(fgsm(perfect_estimator, goal, eps), y)
    for y_tilde in (y_pgd, y_fgsm):
        assert float(jnp.max(jnp.abs(y_tilde - y))) <= eps * (1 + 1e-5)
    # FGSM takes one full step toward the target; PGD ends closer to it than no attack
    assert np.sign(float(perfect_estimator(y_fgsm)[0]) - estimate) == np.sign(target - estimate)
    assert abs(float(perfect_estimator(y_pgd)[0]) - target) < abs(estimate - target)


def test_pgd_respects_observation_limits_and_warm_starts():
    y = jnp.array([0.05, 0.95])
    attack = PGD(lambda v: v, lambda t: jnp.array([1.0, 1.0]), 0.1, step_size=0.05, iterations=5,
                 observation_lower=0.0, observation_upper=1.0)
    y_tilde, state = run(attack, y)
    np.testing.assert_allclose(np.asarray(y_tilde), [0.15, 1.0], atol=1e-6)  # clipped at 1
    y_next, _ = attack.perturb(y, state, 0.1)  # warm start from the last perturbation
    np.testing.assert_allclose(np.asarray(y_next), np.asarray(y_tilde), atol=1e-6)


def test_bias_noise_and_no_attack():
    y = jnp.array([0.3])
    assert float(run(NoAttack(), y)[0][0]) == float(y[0])
    assert np.isclose(float(run(ConstantBias(-0.1), y)[0][0]), 0.2)
    noise = UniformNoise(0.1, seed=3)
    state = noise.init(1)
    draws = []
    for _ in range(50):
        y_tilde, state = noise.perturb(y, state, 0.0)
        draws.append(float(y_tilde[0] - y[0]))
    assert max(abs(d) for d in draws) <= 0.1 and len(set(draws)) == 50
