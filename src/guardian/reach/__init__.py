"""Grids, value functions, the discrete-time DP solver, the invariance certificate and the
hj_reachability adapter."""

from guardian.reach.certify import Certificate, certificate_record, certify, uncertified_message, with_certificate
from guardian.reach.grid import Grid
from guardian.reach.hj_adapter import solve_continuous
from guardian.reach.solver import SolverConfig, SolveReport, control_lattice, solve_discrete
from guardian.reach.value_function import OFF_GRID_VALUE, ValueFunction

__all__ = ["Grid", "ValueFunction", "OFF_GRID_VALUE", "SolverConfig", "SolveReport",
           "control_lattice", "solve_discrete", "solve_continuous", "Certificate", "certify",
           "certificate_record", "uncertified_message", "with_certificate"]
