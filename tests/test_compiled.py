"""Compiled on first use: an eager call runs the cached jitted program, a traced call the plain code."""

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from guardian.compiled import compiled_function, compiled_method

TRACES = []


@dataclass(frozen=True, eq=False)
class Scaler:
    gain: float

    @compiled_method
    def apply(self, x):
        TRACES.append("apply")
        return self.gain * x


def scale(owner, x, gain=1.0):
    TRACES.append(("scale", gain))
    return owner.gain * gain * x


def test_an_eager_method_call_compiles_once_per_object_and_gives_the_same_result():
    TRACES.clear()
    a, b = Scaler(2.0), Scaler(3.0)
    x = jnp.arange(3.0)
    for _ in range(3):
        assert np.allclose(a.apply(x), 2.0 * x)
    assert TRACES == ["apply"]  # traced once, then the cached program
    assert np.allclose(b.apply(x), 3.0 * x) and TRACES == ["apply", "apply"]
    # inside a transformation the method is plain code, traced with the outer program
    assert np.allclose(jax.jit(a.apply)(x), 2.0 * x) and np.allclose(jax.vmap(a.apply)(x[:, None]), 2.0 * x[:, None])


def test_an_eager_function_call_compiles_once_per_owner_and_static_keywords():
    TRACES.clear()
    fast = compiled_function(scale)
    owner, x = Scaler(1.0), jnp.ones(2)
    for _ in range(2):
        assert np.allclose(fast(owner, x, gain=2.0), 2.0)
    assert np.allclose(fast(owner, x, gain=5.0), 5.0)
    assert np.allclose(fast(Scaler(3.0), x, gain=5.0), 15.0)
    assert TRACES == [("scale", 2.0), ("scale", 5.0), ("scale", 5.0)]
    assert np.allclose(jax.jit(lambda y: fast(owner, y, gain=4.0))(x), 4.0)
    assert len(TRACES) == 4  # traced with the outer program, not cached
