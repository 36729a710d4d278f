"""Mechanics on the voxel lattice: hex8 elasticity, loads, anchors, multigrid solvers.

Public entry points: :func:`solve_static` and :class:`MechanicsProblem`
(public units: mm, Pa, kg/m³, m/s²); analytic problem factories for tests and
benchmarks live in :mod:`voxlung.mechanics.analytic`.
"""

from voxlung.mechanics.operator import ElasticityOperator, rigid_body_modes
from voxlung.mechanics.problem import (
    STANDARD_GRAVITY,
    MechanicsProblem,
    StaticSolution,
    solve_static,
)
from voxlung.mechanics.solvers import SolveInfo, pcg

__all__ = ["ElasticityOperator", "MechanicsProblem", "StaticSolution", "SolveInfo",
           "solve_static", "pcg", "rigid_body_modes", "STANDARD_GRAVITY"]
