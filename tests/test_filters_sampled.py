"""The authors' sampled Φ against the sound Φ: sampling can only over-estimate the true minimum."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from guardian.filters import GuardianFilter, SampledGuardianFilter
from guardian.reach import Grid, SolverConfig, solve_discrete
from guardian.sets import Box
from guardian.systems.taxi import taxi_system

SYSTEM = taxi_system()


@pytest.fixture(scope="module")
def programs():
    """Returns the jitted (sound Φ, sampled Φ, sampled Φ one control at a time), u* and search score on V."""
    value_fn, _ = solve_discrete(SYSTEM, Grid((-14.0, -np.pi / 2), (14.0, np.pi / 2), (57, 31)),
                                 SolverConfig(num_controls=7, max_iterations=200))
    sound = GuardianFilter(SYSTEM, value_fn, num_controls=7)
    sampled = SampledGuardianFilter(SYSTEM, value_fn, num_controls=7, num_refine=0, num_states=5, num_disturbances=3)
    phis = jax.jit(lambda box, us: (sound.phis(box, us), sampled.phis(box, us),
                                    jax.vmap(lambda u: sampled.phi(box, u))(us)))
    return phis, jax.jit(sampled.safe_control), jax.jit(lambda box, us: sampled._search_score(box, us)[0])


@settings(max_examples=20, deadline=None)
@given(st.floats(-12.0, 11.0), st.floats(0.0, 3.0), st.floats(-1.0, 1.0), st.floats(0.0, 0.5))
def test_sound_phi_is_below_the_sampled_phi(programs, p_y, width, heading, heading_width):
    phis, sampled_u_star, sampled_score = programs
    box = Box(np.array([p_y, heading]), np.array([p_y + width, heading + heading_width]))
    controls = jnp.linspace(SYSTEM.control_lower, SYSTEM.control_upper, 5)
    sound, sampled, one_at_a_time = (np.asarray(v) for v in phis(box, controls))
    assert np.all(sound <= sampled + 1e-5)  # the sound Φ bounds every sampled successor's V from below
    np.testing.assert_allclose(sampled, one_at_a_time, rtol=1e-6, atol=1e-6)  # phis and phi agree (float32)
    # the sampled filter's u* search ranks controls by the sampled Φ, not the sound one
    u_star = float(sampled_u_star(box, jnp.float32(0.0)))
    lattice = jnp.linspace(SYSTEM.control_lower, SYSTEM.control_upper, 7)
    best = np.asarray(phis(box, lattice)[1])
    if np.max(best) > -np.inf:  # the search's score is the sampled Φ itself wherever one is finite
        np.testing.assert_array_equal(np.asarray(sampled_score(box, lattice)), best)
    assert float(phis(box, jnp.array([u_star]))[1][0]) >= best.max() - 1e-5
