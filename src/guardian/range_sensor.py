"""Range measurements to landmarks, their measurement history, and the Fisher-information analysis.

y_i = ‖ℓ_i − p‖ (m) for landmarks ℓ_i ∈ R², i = 1..L (four in the paper). The estimator sees the last three
measurements stacked newest first, [y_t, y_{t−1}, y_{t−2}] (12 entries). The paper's analog of
the Fisher information is I(p) = JᵀJ / ε² with J = ∂h/∂p (4×2), and κ(p) = λ₁(I)/λ₂(I), its
condition number: large κ means the ranges carry little information in one direction.
`least_squares_shift` is the physical scale of an ε-attack: how far it can move the position of
the (linearized) least-squares fix from the four ranges.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

HISTORY_LENGTH = 3  # measurements per estimator input, newest first

LAYOUTS = {
    "square": ((0.0, 0.0), (10.0, 0.0), (0.0, 10.0), (10.0, 10.0)),
    # three landmarks on the diagonal x + y = 10: poorly conditioned across that line
    "triangle": ((0.0, 0.0), (10.0, 0.0), (0.0, 10.0), (5.0, 5.0)),
}


def landmarks(layout: str) -> np.ndarray:
    """Returns the landmark positions of `layout`, shape (L, 2) (m): a named layout ("square",
    "triangle") or a custom one written "x1,y1;x2,y2;..." with at least three landmarks."""
    if layout in LAYOUTS:
        return np.asarray(LAYOUTS[layout], dtype=np.float32)
    try:
        positions = np.array([[float(v) for v in point.split(",")] for point in layout.split(";")], dtype=np.float32)
    except ValueError:
        positions = np.zeros((0, 0))
    if positions.ndim != 2 or positions.shape[1] != 2 or positions.shape[0] < 3 or not np.isfinite(positions).all():
        raise ValueError(f"unknown landmark layout {layout!r}: name one of {sorted(LAYOUTS)} or write "
                         f"'x1,y1;x2,y2;x3,y3;...' (>= 3 landmarks, m)")
    return positions


def layout_spec(positions) -> str:
    """Returns the canonical custom-layout string "x1,y1;x2,y2;..." of landmark positions (L, 2) (m)."""
    return ";".join(f"{float(x):g},{float(y):g}" for x, y in np.asarray(positions, dtype=float))


def ranges(position: jax.Array, landmark_positions: jax.Array) -> jax.Array:
    """Returns y = ‖ℓ_i − p‖ for position p (2,) and landmarks (L, 2): shape (L,) (m)."""
    return jnp.sqrt(jnp.sum((jnp.asarray(landmark_positions) - position) ** 2, axis=-1))


def history_observation(positions: jax.Array, landmark_positions: jax.Array) -> jax.Array:
    """Returns [y_t, y_{t−1}, y_{t−2}] (3L,) for positions (3, 2) ordered newest first."""
    return jax.vmap(lambda p: ranges(p, landmark_positions))(positions).reshape(-1)


def stationary_observation(position: jax.Array, landmark_positions: jax.Array) -> jax.Array:
    """Returns the history (3L,) of a state resting at `position` (2,): the same ranges three times."""
    return jnp.tile(ranges(position, landmark_positions), HISTORY_LENGTH)


def range_jacobian(position: jax.Array, landmark_positions: jax.Array) -> jax.Array:
    """Returns J = ∂h/∂p at position (2,): the unit vectors from the landmarks to p, shape (L, 2)."""
    return jax.jacfwd(ranges)(jnp.asarray(position, dtype=jnp.float32), landmark_positions)


def fisher_information(position: jax.Array, landmark_positions: jax.Array, eps: float) -> jax.Array:
    """Returns I(p) = JᵀJ / ε², shape (2, 2) (1/m²·m²/m² = 1/ε² units)."""
    jac = range_jacobian(position, landmark_positions)
    return jac.T @ jac / eps**2


def condition_number(position: jax.Array, landmark_positions: jax.Array, eps: float) -> jax.Array:
    """Returns κ(p) = λ₁(I(p)) / λ₂(I(p)) >= 1 (inf where I is singular)."""
    eigenvalues = jnp.linalg.eigvalsh(fisher_information(position, landmark_positions, eps))
    return eigenvalues[-1] / eigenvalues[0]


def least_squares_shift(position: jax.Array, landmark_positions: jax.Array, eps: float) -> jax.Array:
    """Returns max over ‖Δy‖∞ <= ε of ‖J⁺ Δy‖₂ (m): the largest move of the linearized least-squares
    position fix at `position` (2,) when every range is perturbed by at most ε (at a vertex of the
    ε-cube, as the map is linear)."""
    pseudo_inverse = jnp.linalg.pinv(range_jacobian(position, landmark_positions))  # (2, L)
    num = pseudo_inverse.shape[1]
    signs = jnp.asarray(list(itertools.product((-1.0, 1.0), repeat=num)), dtype=pseudo_inverse.dtype)
    return eps * jnp.max(jnp.linalg.norm(signs @ pseudo_inverse.T, axis=1))
