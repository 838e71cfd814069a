"""guardian.draws: the same bits as jax.random's draws of any shape, eagerly and under jit, in both threefry modes."""

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from guardian import draws

SHAPES = st.lists(st.integers(1, 6), min_size=0, max_size=4).map(tuple)


@pytest.mark.parametrize("partitionable", [True, False])
@settings(max_examples=6, deadline=None)
@given(shape=SHAPES, seed=st.integers(0, 2**31 - 1), jit=st.booleans())
def test_draws_equal_jax_random_bit_for_bit(partitionable, shape, seed, jit):
    key = jax.random.PRNGKey(seed)
    bounds = np.random.default_rng(seed).normal(size=shape[-1:]).astype(np.float32)
    pairs = [(lambda k: jax.random.normal(k, shape), lambda k: draws.normal(k, shape)),
             (lambda k: jax.random.uniform(k, shape), lambda k: draws.uniform(k, shape)),
             (lambda k: jax.random.uniform(k, shape, minval=bounds, maxval=bounds + 2.0),
              lambda k: draws.uniform(k, shape, bounds, bounds + 2.0))]
    with jax.threefry_partitionable(partitionable):
        for theirs, ours in pairs:
            if jit:
                theirs, ours = jax.jit(theirs), jax.jit(ours)
            expected, drawn = np.asarray(theirs(key)), np.asarray(ours(key))
            assert drawn.shape == expected.shape == shape and drawn.dtype == expected.dtype
            np.testing.assert_array_equal(drawn, expected)
