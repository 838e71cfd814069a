"""One entry point for every verification method: `output_bounds(net, box, method, **budget)`.

| method | module | what it returns | per-step use |
| --- | --- | --- | --- |
| "ibp" | `ibp` | interval bounds, layer by layer | yes (loosest, fastest) |
| "crown" | `crown` | backward linear bounds (the paper's) | yes (the default) |
| "alpha-crown" | `alpha_crown` | CROWN with optimized ReLU slopes, within CROWN's box | yes |
| "bab" | `bab` | branch-and-bound over ReLU splits: anytime, exact with enough budget | yes, with a small budget |
| "forward" | `forward` | forward-mode linear bounds, hull over `splits` pieces per input dimension | yes, for few inputs |
| "milp" | `milp` | the exact range by a mixed-integer program (HiGHS) | no: offline reference, not jit-able |

All return a Box of the flattened outputs over the flattened input box and are sound; the budget
keywords are those of the method's function (`iterations`, `rounds`, `batch`, `time_limit`, ...).
`output_bounds` pads every method's box by `rounding.rounding_error` (its float32 forward error and
the method's own rounding), so that the box holds the float32 output `net(x)` too.
Every method bounds any `Network` graph (skip connections, joins, max pooling) through `graph.prepare` and
the rules of `operators`; "milp" raises ValueError for layers it cannot encode exactly (the smooth activations).
"""

from __future__ import annotations

from guardian.compiled import compiled_function
from guardian.sets import Box
from guardian.verify.alpha_crown import alpha_crown_bounds
from guardian.verify.bab import bab_bounds
from guardian.verify.crown import crown_bounds
from guardian.verify.forward import forward_bounds
from guardian.verify.ibp import ibp_bounds
from guardian.verify.milp import milp_bounds
from guardian.verify.rounding import pad_for_rounding

METHODS = {"ibp": ibp_bounds, "crown": crown_bounds, "alpha-crown": alpha_crown_bounds, "bab": bab_bounds,
           "forward": forward_bounds, "milp": milp_bounds}
JITTABLE_METHODS = ("ibp", "crown", "alpha-crown", "bab", "forward")


def _padded_bounds(net, box: Box, method: str, **budget) -> Box:
    """Returns the `method` box padded by `rounding_error`."""
    return pad_for_rounding(net, box, METHODS[method](net, box, **budget))


_compiled_bounds = compiled_function(_padded_bounds)


def output_bounds(net, box: Box, method: str = "crown", **budget) -> Box:
    """Returns the `method` box of the flattened outputs (m,) of `net` over the flattened input box (n,), padded by
    `rounding_error` (it holds `net(x)` in float32 and in real arithmetic for every x of the box).

    Called outside `jax.jit`, a jit-able method compiles on first use and reuses the program for the same
    method, budget, network structure and shapes (`guardian.compiled`); inside a trace it is inlined."""
    if method not in METHODS:
        raise ValueError(f"output_bounds: method must be one of {sorted(METHODS)}, got {method!r}")
    if method in JITTABLE_METHODS:
        return _compiled_bounds(net, box, method=method, **budget)
    return _padded_bounds(net, box, method, **budget)
