"""Mechanics on the voxel lattice: hex8 elasticity, loads, constraints, multigrid solvers.

Public entry points: :func:`solve_static` and :class:`MechanicsProblem` (an immutable
declaration; public units: mm, Pa, kg/m³, m/s², N/m³ for body forces, N for every force),
its loads (:class:`Pressure` on a :class:`FaceSet`) and Dirichlet conditions
(:class:`Dirichlet` on a :class:`NodeSet`); :meth:`MechanicsProblem.discretise` gives the
:class:`DiscreteSystem` and :class:`LinearSolver` solves it with a preconditioner of
:mod:`voxlung.mechanics.preconditioners`. Analytic problem factories for tests and
benchmarks live in :mod:`voxlung.mechanics.analytic`.
"""

from voxlung.mechanics.constraints import Dirichlet, NodeSet
from voxlung.mechanics.loads import FaceSet, Pressure
from voxlung.mechanics.operator import ElasticityOperator, rigid_body_modes
from voxlung.mechanics.problem import (
    STANDARD_GRAVITY,
    DiscreteSystem,
    MechanicsProblem,
    StaticSolution,
    solve_static,
)
from voxlung.mechanics.solvers import LinearSolver, SolveInfo, pcg
from voxlung.mechanics.units import MM_KPA, SI, UnitSystem

__all__ = ["ElasticityOperator", "MechanicsProblem", "DiscreteSystem", "StaticSolution",
           "SolveInfo", "LinearSolver", "Dirichlet", "NodeSet", "Pressure", "FaceSet",
           "UnitSystem", "MM_KPA", "SI", "solve_static", "pcg", "rigid_body_modes",
           "STANDARD_GRAVITY"]
