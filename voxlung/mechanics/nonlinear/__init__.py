"""Geometric nonlinearity: total-Lagrangian hyperelasticity on the voxel lattice.

The same declaration as the linear solve (:class:`~voxlung.mechanics.MechanicsProblem`:
lattice, E, ν, Dirichlet conditions, pressure, body force, chest-wall springs) is solved with
large-deformation kinematics (DESIGN §3): Green–Lagrange strain ``E = ½(FᵀF − I)``, second
Piola–Kirchhoff stress ``S = λ tr(E) I + 2μ E`` (St Venant–Kirchhoff, ``law="svk"``) or the
compressible neo-Hookean ``W = ½ μ (I₁ − 3 − 2 ln J) + ¼ λ (J² − 1 − 2 ln J)``
(``law="neo-hookean"``, well posed in compression; :data:`LAWS`), equilibrium in the
reference configuration

    R(u) = f_int(u) + S_springs u − t f_ext = 0     on the free DOFs,

for the load factor ``t`` stepped from 0 to 1. Every load of the problem is scaled by
``t``: prescribed displacements, pressures, body force and nodal forces.

**Loads.** By default every load is a dead load: pressure tractions act on the
*reference* faces with the reference normal and area (``−p N dA₀``), the body force per
reference volume. ``pressure="follower"`` makes the pressures follow the deforming faces
(``−p n da``, :class:`FollowerPressure`, with its load stiffness in the tangent); the
difference is of the order of the strain times the load (a hydrostatic test has both
closed forms). Body forces stay dead. In a sequence (:func:`solve_nonlinear_sequence`)
one load pattern may follow (the breathing cycle's pleural pressure does).

**Integration (locking).** The shear energy ``μ E:E`` is integrated at the 2×2×2 Gauss
points, the volumetric energy ``½ λ (tr E)²`` at the voxel centre only (selective-reduced
integration). In the small-strain limit this is exactly the linear SRI element of
:mod:`voxlung.mechanics.element`, which does not lock as ν → 0.5 (full 2×2×2 integration of
the λ term locks the hex8 for ν ≳ 0.45); the shear part stays fully integrated, so no
hourglass modes appear. ``integration="full"`` follows the problem's choice.

**Solver.** Newton–Raphson with a backtracking (Armijo) line search on ``‖R‖``, each linear
solve by CG on the exact tangent ``K_T(u)``, preconditioned by the *linear-elastic*
multigrid of the problem (built once: the tangent at moderate strain is spectrally close to
the small-strain stiffness). The inner tolerance is Eisenstat–Walker's (choice 2,
``η_k = 0.9 (‖R_k‖/‖R_{k−1}‖)²``, safeguarded, at most 0.1, never below half Newton's
target; ``forcing="residual"`` keeps the earlier ``η_k = min(10⁻², max(0.1 ‖R_k‖/‖R_ref‖,
10⁻⁸))``), which keeps the convergence quadratic with fewer CG iterations. A tangent CG that
stops short of its tolerance is never used silently: one run to its cap is solved again with
a 4× cap and, capped again, fails the attempt (the step is cut back; ``cg_cap="retry"``,
default); with the explicit ``cg_cap="warn"`` the inexact direction is used, recorded and
warned about (:class:`LinearSolveCapWarning`, also in the result's ``warnings``). A solve
may start from a guess: ``x0`` or ``predictor="linear"`` (the linear solution) try the full
load from it first; a sequence may extrapolate from its two last equilibria
(``predictor="secant"``). Load stepping is adaptive: a step that fails
(too many Newton iterations, a stalled line search, an indefinite tangent, a NaN) is cut in
half and retried from the last converged state; a run whose step would fall below
``min_step`` stops with :class:`~voxlung.errors.NonlinearConvergenceError`, which carries
the last converged state. :func:`solve_nonlinear_sequence` follows a sequence of load
combinations (a breathing cycle's output times), each from the previous equilibrium.

**Limits of the material.** St Venant–Kirchhoff softens in compression: the uniaxial
nominal stress has its extreme ``−E/(3√3)`` at the stretch ``1/√3``, and a strong lateral
contraction makes the tangent indefinite (a uniaxial stretch of 1.5 at ν = 0.49 reaches
it before the full load; 1.3 does not). Such runs stop with the named error, never a wrong
answer. Lung strains of a breath (≲ 20 %) are far from this. The neo-Hookean law has no such
limit point (its energy grows without bound as ``J → 0``); an inverted voxel (``J ≤ 0``)
gives a NaN residual, which the line search refuses.

**Which law carries a breath (measured).** Neither carries every case yet, so the default
stays St Venant–Kirchhoff. On the toy lungs (gravity off, tidal 2–30 % of the lung volume)
both complete. On the tiny demo phantom's 400 mL breath (5 mm, peak strain 0.2, gravity
off) SVK completes (9 load-path nodes, 23 Newton iterations) and the neo-Hookean cycle stops
with an indefinite tangent between the last two nodes, at 60–70 % of the peak suction (an
inflation instability under the follower pleural pressure: neo-Hookean is softer than SVK
in tension); with gravity and the CT as the loaded state both stop (SVK in compression
under the weight, neo-Hookean at the inflation end). The nonlinear inverse cases of
:mod:`voxlung.cases.inverse` behave alike (neo-Hookean stops at 62 % of the load). A
strain-stiffening lung law (an exponential volumetric term, as the poromechanical lung
models of the literature use) is the next step.

Layout: :mod:`.laws` (the laws, their integration rule, :class:`SVKOperator`,
:class:`NeoHookeanOperator` and :func:`hyperelastic_operator`), :mod:`.follower`
(:class:`FollowerPressure`), :mod:`.newton` (the public :class:`NewtonSolver`,
:func:`follow_load`, :func:`time_limit`) and :mod:`.solve` (:func:`solve_nonlinear`,
:func:`solve_nonlinear_sequence` and their results),
:mod:`.path` (:func:`solve_nonlinear_path`: a one-parameter load path — a breathing cycle —
solved at Chebyshev nodes and interpolated to a stated tolerance).
"""

from voxlung.errors import NonlinearConvergenceError
from voxlung.mechanics.nonlinear.follower import FollowerPressure
from voxlung.mechanics.nonlinear.laws import (
    LAWS,
    HyperelasticOperator,
    NeoHookeanOperator,
    SVKOperator,
    hyperelastic_operator,
    integration_rule,
    neo_hookean_confined,
    neo_hookean_uniaxial,
    svk_uniaxial,
)
from voxlung.mechanics.nonlinear.newton import (
    LinearSolveCapWarning,
    NewtonSolver,
    NewtonStep,
    follow_load,
    time_limit,
)
from voxlung.mechanics.nonlinear.path import NonlinearPath, solve_nonlinear_path
from voxlung.mechanics.nonlinear.solve import (
    NonlinearSequence,
    NonlinearSolution,
    solve_nonlinear,
    solve_nonlinear_sequence,
)

__all__ = ["SVKOperator", "FollowerPressure", "NewtonStep", "NonlinearSolution", "solve_nonlinear",
           "integration_rule", "NonlinearConvergenceError", "svk_uniaxial",
           "NonlinearSequence", "solve_nonlinear_sequence", "time_limit", "NewtonSolver",
           "follow_load", "LinearSolveCapWarning", "LAWS", "HyperelasticOperator",
           "NeoHookeanOperator", "hyperelastic_operator", "neo_hookean_uniaxial",
           "neo_hookean_confined", "NonlinearPath", "solve_nonlinear_path"]
