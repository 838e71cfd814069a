"""Discrete-time control-affine systems, one module per system of the paper."""

from guardian.systems.base import ControlAffineSystem, LinearSystem, pad_outward
from guardian.systems.scalar import analytic_value, scalar_system
from guardian.systems.unicycle import UnicycleSystem, unicycle_system

__all__ = ["ControlAffineSystem", "LinearSystem", "pad_outward", "scalar_system", "analytic_value",
           "UnicycleSystem", "unicycle_system"]
