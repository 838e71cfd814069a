"""GUARDIAN: safety filtering for systems with neural-network perception under adversarial attack.

Rober, Rose, How (2026). The public API, every kind of object from the top level: sets (`Box`);
systems (the classes and the paper's constructors); grids, value functions, the solvers and their
config, the invariance certificate and Assumption 1's maps; state bounders (verified bounds with a
calibrated error, per-cell error models, the camera model, monotone and point estimators); filters;
the runtime and the closed loop. Networks, their loaders and training live in `guardian.nn`, the
verification methods behind `output_bounds` in `guardian.verify`.
"""

__version__ = "0.1.0"

from guardian.bounds import MonotoneBounder, PointBounder, StateBounder
from guardian.error_model import BandedBounder, ErrorBands
from guardian.filters import Decision, GuardianFilter, HJFilter, PassThrough
from guardian.reach import Grid, SolverConfig, ValueFunction, certify, solve_continuous, solve_discrete, with_certificate
from guardian.reach.assumptions import assumption_maps
from guardian.sensors.cell_bounder import CellBounder
from guardian.sensors.sensor_model import SensorModel
from guardian.sets import Box
from guardian.runtime import Guardian, use_synchronous_dispatch
from guardian.sim import ClosedLoop, Trajectory
from guardian.systems import ControlAffineSystem, LinearSystem, scalar_system, unicycle_system
from guardian.verify import CrownBounder, output_bounds

__all__ = [
    "Box", "ControlAffineSystem", "LinearSystem", "scalar_system", "unicycle_system", "Grid", "ValueFunction",
    "SolverConfig", "solve_discrete", "solve_continuous", "certify", "with_certificate", "assumption_maps",
    "StateBounder", "CrownBounder", "BandedBounder", "ErrorBands", "CellBounder", "SensorModel", "MonotoneBounder",
    "PointBounder", "output_bounds", "Decision", "GuardianFilter", "HJFilter", "PassThrough", "ClosedLoop",
    "Trajectory", "Guardian", "use_synchronous_dispatch",
]
