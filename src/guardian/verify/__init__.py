"""Neural network verification: output bounds over an input box (IBP, CROWN, α-CROWN, branch-and-bound, forward mode
with input splitting, MILP) and the state bounder."""

from guardian.verify.alpha_crown import alpha_crown_bounds
from guardian.verify.bab import bab_bounds
from guardian.verify.bounder import CrownBounder
from guardian.verify.crown import RELAXATIONS, crown_bounds
from guardian.verify.forward import forward_bounds, split_box
from guardian.verify.graph_crown import graph_crown_bounds
from guardian.verify.ibp import ibp_bounds, interval_step
from guardian.verify.methods import JITTABLE_METHODS, METHODS, output_bounds
from guardian.verify.milp import milp_bounds

__all__ = ["CrownBounder", "JITTABLE_METHODS", "METHODS", "RELAXATIONS", "alpha_crown_bounds", "bab_bounds", "crown_bounds", "forward_bounds",
           "graph_crown_bounds", "ibp_bounds", "interval_step", "milp_bounds", "output_bounds", "split_box"]
