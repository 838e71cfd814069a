"""Neural network verification: output bounds over an input box (IBP, CROWN, α-CROWN, branch-and-bound, forward mode
with input splitting, MILP) and the state bounder.

`output_bounds(net, box, method)` is the entry point, and its box holds the network's own float32
output `net(x)` at every float32 x of the box, as well as the output in real arithmetic: each
method bounds the network in real arithmetic, in float32, and `output_bounds` pads its box by
`rounding.rounding_error(net, box)`, a bound on the float32 forward error plus one on the method's
own rounding, scaled by the magnitudes of the terms each layer sums (not by |bound|), computed
with interval arithmetic in one pass (docs/soundness.md; the forward part is proved, the method
part argued). `CrownBounder` and the camera-model bounder go through `output_bounds`, and
`guardian.bounds.MonotoneBounder` pads a network estimator with the same bound. The method
functions themselves (`crown_bounds`, ...) return the unpadded box, for comparisons with other
verifiers.
"""

from guardian.verify.alpha_crown import alpha_crown_bounds
from guardian.verify.bab import bab_bounds
from guardian.verify.bounder import CrownBounder
from guardian.verify.crown import crown_bounds
from guardian.verify.forward import forward_bounds, split_box
from guardian.verify.ibp import ibp_bounds, interval_step
from guardian.verify.methods import JITTABLE_METHODS, METHODS, output_bounds
from guardian.verify.milp import milp_bounds, milp_range
from guardian.verify.relaxations import RELAXATIONS
from guardian.verify.rounding import pad_for_rounding, rounding_error

__all__ = ["CrownBounder", "JITTABLE_METHODS", "METHODS", "RELAXATIONS", "alpha_crown_bounds", "bab_bounds", "crown_bounds", "forward_bounds",
           "ibp_bounds", "interval_step", "milp_bounds", "milp_range", "output_bounds", "pad_for_rounding",
           "rounding_error", "split_box"]
