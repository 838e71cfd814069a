"""GUARDIAN (the paper's eq. gdn) and the standard HJ filter (eq. hj), one implementation.

Φ(X̄, u) = min_{s ∈ X̄, d ∈ D} V(f(s, u, d)) is computed soundly: f(X̄, u, D) is enclosed in a
box by interval arithmetic and the exact minimum of V's interpolant over that box is taken. The
filter passes u_nominal when Φ(X̄, u_nominal) >= 0, else applies u* = argmax_u Φ(X̄, u) found on
a tensor lattice of the control box U ⊂ Rᵐ refined around its best point, ties broken toward
u_nominal (one jitted search over a fixed `search_size()` = num_controls^m + num_refine^m + 1
candidates, so its cost grows geometrically with m: 563 for m = 2 at the defaults 21 and 11;
lower them for m >= 3). m = 1 is the same code with controls of shape (1,). The u* search
runs over `ValueFunction.safe_hull(X̄)`, the part of X̄ that can hold a state in Ω*: Theorem 1
assumes x_t ∈ Ω* (its induction hypothesis), and states of X̄ with V < 0 would make Φ flat in u
(no control saves them), handing the choice to the tie-break.

Off the grid: V = -inf there, so Φ(X̄, u) = -inf wherever the enclosure f(X̄, u, D) leaves the
grid. X̄ itself may reach past the grid: the enclosure still holds the successors of every state of
X̄, on the grid or not, so Φ(X̄, u_nominal) >= 0 still means V(x_{t+1}) >= 0 for every state of X̄,
and u_nominal is passed — the normal path, with no fault bit. Where the filter intervenes on an X̄
that reaches past the grid, the Decision carries FAULT_OFF_GRID and u* is chosen for the safe hull
(inside the grid), ties going to the most conservative control; where every successor leaves the
grid, u* maximizes the minimum of V over the successors' part inside the grid.

Other fallbacks (never a crash, never an unchecked u_nominal): an invalid X̄ (NaN, crossed bounds)
is replaced by the whole grid; a non-finite u_nominal is never passed.

Theorem 1 also assumes Ω* robustly control invariant: a filter built on a V whose certificate
(`guardian.reach.with_certificate`, in V.metadata) does not certify {V >= 0}, or that carries none,
warns at construction (`UncertifiedValueWarning`, with the certified fraction).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from guardian.compiled import compiled_method
from guardian.filters.base import (
    ASSUMPTION_FAILED, ASSUMPTION_HELD, ASSUMPTION_NOT_CHECKED, FAULT_INVALID_NOMINAL, FAULT_INVALID_STATE_SET, FAULT_NONE, FAULT_OFF_GRID, Decision,
    SafetyFilter,
)
from guardian.reach.assumptions import AssumptionMaps
from guardian.reach.certify import uncertified_message
from guardian.reach.value_function import ValueFunction
from guardian.sets import Box
from guardian.systems.base import ControlAffineSystem

TIE_TOLERANCE = 1e-6  # Φ values this close count as equal when breaking ties toward u_nominal


class UncertifiedValueWarning(UserWarning):
    """A filter runs on a V whose safe set {V >= 0} is not certified robustly control invariant."""


@dataclass(frozen=True, eq=False)
class GuardianFilter(SafetyFilter):
    """GUARDIAN: the HJ filter over the state set X̄ (a Box of shape (n,))."""

    system: ControlAffineSystem
    value_fn: ValueFunction
    num_controls: int = 21
    num_refine: int = 11
    assumptions: AssumptionMaps | None = None  # given, each intervention checks Assumption 2 at X̄

    def __post_init__(self):
        message = uncertified_message(self.value_fn)
        if message is not None:
            warnings.warn(f"{type(self).__name__}: {message}; Theorem 1's premise that Ω* is invariant is unchecked",
                          UncertifiedValueWarning, stacklevel=3)

    def successors(self, state_set: Box, controls: jax.Array) -> Box:
        """Returns the enclosures f(X̄, u, D) for each of `controls` (K, m), leaves (K, n)."""
        return jax.vmap(lambda u: self.system.enclose(state_set, u))(self.system.as_controls(controls))

    def phis(self, state_set: Box, controls: jax.Array) -> jax.Array:
        """Returns Φ(X̄, u) for each of `controls` ((K, m), or (K,) for m = 1), shape (K,): a sound
        lower bound on min V(f(s, u, d)) over s ∈ X̄, d ∈ D (-inf where f(X̄, u, D) leaves the grid)."""
        return self._phis_and_inside(state_set, controls)[0]

    def _phis_and_inside(self, state_set: Box, controls: jax.Array) -> tuple:
        """Returns (Φ (K,), the successor boxes clipped to the grid (leaves (K, n)), min V over each (K,)):
        Φ is that minimum where the successor box is valid and on the grid (there the clip changes
        nothing), -inf elsewhere; one minimum per control serves both."""
        successors, inside = self._clipped_successors(state_set, controls)
        inside_min = self.value_fn.min_over_boxes(inside)
        on_grid = jax.vmap(lambda b: b.is_valid() & self.value_fn.grid.box.contains_box(b))(successors)
        return jnp.where(on_grid, inside_min, -jnp.inf), inside, inside_min

    def _clipped_successors(self, state_set: Box, controls: jax.Array) -> tuple:
        """Returns (the successor boxes f(X̄, u, D), the same clipped to the grid), leaves (K, n) each."""
        successors = self.successors(state_set, controls)
        return successors, jax.vmap(lambda b: b.clip_to(self.value_fn.grid.box))(successors)

    def _search_score(self, state_set: Box, controls: jax.Array) -> tuple:
        """Returns (the u* search's score per control (K,), the successor boxes clipped to the grid):
        Φ, or where every Φ is -inf, min V over the clipped successor boxes."""
        phis, inside, inside_min = self._phis_and_inside(state_set, controls)
        return jnp.where(jnp.max(phis) > -jnp.inf, phis, inside_min), inside

    @compiled_method
    def phi(self, state_set: Box, u: jax.Array) -> jax.Array:
        """Returns Φ(X̄, u) for one control (shape (m,), or a scalar for m = 1; see `phis`)."""
        return self.phis(state_set, self.system.as_controls(u))[0]

    def _best(self, state_set, controls, u_nominal, off_grid):
        """Returns (control, Φ) maximizing Φ over `controls` (K, m).

        Ties are broken toward u_nominal (Euclidean distance), except where X̄ leaves the grid
        (`off_grid`) or no control reaches Φ >= 0: there Φ often cannot tell controls apart (the
        same corner of X̄ is lost under every control), and the tie goes to the control whose
        successor box has the highest V at its centre (the most conservative choice), then toward
        u_nominal. Where every successor box leaves the grid (all Φ = -inf), the score is
        the minimum of V over the successors' part inside the grid instead.
        """
        score, inside = self._search_score(state_set, controls)
        near_best = score >= jnp.max(score) - TIE_TOLERANCE
        centre_value = jax.vmap(lambda b: self.value_fn.interpolate(b.center))(inside)
        by_centre = off_grid | (jnp.max(score) < 0.0)
        second = jnp.where(near_best, jnp.where(by_centre, centre_value, 0.0), -jnp.inf)
        near_second = second >= jnp.max(second) - TIE_TOLERANCE
        offset = controls - u_nominal
        distance = jnp.where(near_second, jnp.sqrt(jnp.sum(offset * offset, axis=-1)), jnp.inf)
        index = jnp.argmin(distance)
        return controls[index], score[index]

    def search_size(self) -> int:
        """Returns the number of controls the u* search evaluates Φ at: num_controls^m (the coarse
        lattice) + num_refine^m (the local lattice) + 1 (the clipped u_nominal)."""
        m = self.system.control_dim
        return self.num_controls ** m + self.num_refine ** m + 1

    def safe_control(self, state_set: Box, u_nominal: jax.Array = 0.0,
                     off_grid: jax.Array = False) -> jax.Array:
        """Returns u* ∈ argmax_u Φ(X̄, u) in u_nominal's shape: the best of a coarse tensor lattice of
        U (`num_controls` per input), then of a `num_refine`-per-input lattice over one coarse cell
        on each side of that point, and u_nominal clipped to U (a fixed `search_size()` candidates)."""
        control_shape = jnp.shape(u_nominal)
        box = self.system.control_box
        lo, hi = box.lower, box.upper
        u_nominal = jnp.clip(self.system.as_control(u_nominal), lo, hi)
        coarse = box.lattice(self.num_controls)
        u_coarse, _ = self._best(state_set, coarse, u_nominal, off_grid)
        spacing = (hi - lo) / (self.num_controls - 1)
        local = Box.tree_unflatten(None, (u_coarse - spacing, u_coarse + spacing))
        fine = jnp.clip(local.lattice(self.num_refine), lo, hi)
        candidates = jnp.concatenate([coarse, fine, u_nominal[None]])
        u_star, _ = self._best(state_set, candidates, u_nominal, off_grid)
        return u_star.reshape(control_shape)

    @compiled_method
    def step(self, state_set: Box, u_nominal: jax.Array) -> Decision:
        """Returns the Decision (compiled on the first eager call, `guardian.compiled`): u_nominal if Φ(X̄, u_nominal) >= 0 (also for an X̄ partly off the
        grid), else u* (argmax Φ over the safe hull of X̄, where Assumption 2 is checked given
        `assumptions`), with FAULT_OFF_GRID where it intervened on an X̄ that leaves the grid.

        u_nominal has m elements (a scalar for m = 1); the Decision's controls have its shape.
        A u_nominal with any non-finite element is never passed (FAULT_INVALID_NOMINAL).
        """
        return self.refined_step(state_set, (), u_nominal)[2]

    def refined_step(self, state_set: Box, aux, u_nominal: jax.Array, refine=None) -> tuple:
        """Returns (X̄, aux, Decision) as `SafetyFilter.refined_step`: `step` on `state_set`, except that
        where Φ(X̄, u_nominal) < 0 and `refine` is given, the step is decided on refine() = (X̄', aux')
        alone (u_nominal passed if Φ(X̄', u_nominal) >= 0, else u* searched over X̄'). The refinement
        and the u* search sit in the one branch a passing step never runs."""
        if state_set.lower.shape != (self.system.state_dim,):
            raise ValueError(f"state_set must have {self.system.state_dim} dimensions, "
                             f"got a box of shape {state_set.lower.shape}")
        grid_box = self.value_fn.grid.box
        m = self.system.control_dim
        if jnp.size(u_nominal) != m:
            raise ValueError(f"GuardianFilter.step: u_nominal must have {m} element(s), got shape {jnp.shape(u_nominal)}")
        control_shape = jnp.shape(u_nominal)
        u_nominal = self.system.as_control(jnp.asarray(u_nominal, dtype=jnp.float32))
        nominal_ok = jnp.all(jnp.isfinite(u_nominal))
        u_nom = self.system.clip_control(jnp.where(nominal_ok, u_nominal, 0.0))
        not_checked = jnp.int32(ASSUMPTION_NOT_CHECKED)

        def assess(given: Box, given_aux) -> tuple:
            """Returns (X̄ as given, X̄ with an invalid box replaced by the grid, valid, on the grid,
            Φ(X̄, u_nominal), aux)."""
            valid = given.is_valid()
            usable = Box.tree_unflatten(None, (jnp.where(valid, given.lower, grid_box.lower).astype(jnp.float32),
                                               jnp.where(valid, given.upper, grid_box.upper).astype(jnp.float32)))
            phi = jnp.where(nominal_ok, self.phi(usable, u_nom), -jnp.inf)
            return given, usable, valid, grid_box.contains_box(usable), phi, given_aux

        def passing(assessed) -> tuple:
            return assessed, u_nom, assessed[4], not_checked, jnp.asarray(False)

        def intervening(assessed) -> tuple:  # the u* search over the safe hull of X̄
            _, usable, _, on_grid, _, _ = assessed
            hull = self.value_fn.safe_hull(usable).clip_to(grid_box)
            u_star = self.safe_control(hull, u_nom, ~on_grid).astype(jnp.float32)
            held = not_checked if self.assumptions is None else \
                jnp.where(self.assumptions.assumption_2(hull), ASSUMPTION_HELD, ASSUMPTION_FAILED)
            return assessed, u_star, self.phi(usable, u_star), jnp.int32(held), jnp.asarray(True)

        def intervention():  # runs only on steps that would intervene (outside vmap)
            if refine is None:
                return intervening(first)
            tighter = assess(*refine())
            return jax.lax.cond(tighter[4] >= 0, lambda: passing(tighter), lambda: intervening(tighter))

        first = assess(state_set, aux)
        assessed, applied, phi_applied, assumption_2, intervened = jax.lax.cond(
            ~(first[4] >= 0), intervention, lambda: passing(first))
        given, _, valid, on_grid, phi_nominal, aux = assessed
        fault = (jnp.where(valid, FAULT_NONE, FAULT_INVALID_STATE_SET)
                 | jnp.where(on_grid | ~intervened, FAULT_NONE, FAULT_OFF_GRID)
                 | jnp.where(nominal_ok, FAULT_NONE, FAULT_INVALID_NOMINAL)).astype(jnp.int32)
        return given, aux, Decision(applied.reshape(control_shape), u_nominal.reshape(control_shape), phi_nominal,
                                    phi_applied, intervened, fault, assumption_2)


@dataclass(frozen=True, eq=False)
class HJFilter(GuardianFilter):
    """The standard HJ filter of eq. (hj): GUARDIAN on the zero-width box at the point estimate."""

    uses_state_set = False
