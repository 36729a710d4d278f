"""The inverse Young's modulus: which E makes the model move like the images.

Given a static problem (mask, anchors, loads: pleural pressure, gravity, support) and a target
displacement ``d`` at the voxel centres (a registration's or a fused field, mm, LPS), find the
modulus ``E* = exp(θ*)`` that minimises::

    J(θ) = ½ Σ_v w_v |u_v(e^θ) − d_v|²  +  β R(θ)

over ``θ = log E`` (positivity by construction; bounds from ``bounds_pa``) with L-BFGS-B, where
``u(E)`` is the voxel-centre displacement of the forward model (the mean of the 8 corner nodes,
:class:`~voxlung.mechanics.problem.StaticSolution`), ``w`` a per-voxel weight and ``R`` an H¹ or
TV regulariser of ``θ``.

Gradient by the adjoint (one forward and one adjoint solve per evaluation). With ``A(E) x = b``
the discrete equilibrium on the free DOFs (``A = Σ_e E_e K⁰_e`` plus springs, symmetric) and
``u = C x`` the voxel-centre map::

    A λ = Cᵀ W (C x − d),        ∂J/∂θ_e = −E_e λ_eᵀ K⁰ x_e

(:func:`voxlung.kernels.sensitivity.hex8_sensitivity`). The adjoint solve re-uses the forward
solve's :class:`~voxlung.mechanics.solvers.LinearSolver` (same operator, same preconditioner)
and both solves start warm from the previous evaluation's solutions.

Coarse to fine: the parameter grid is refined in stages — label regions (two lungs, lobes) →
blocks of ``k`` voxels → voxels — each stage started from the previous one's estimate; a stage
with ``n`` parameters sets ``θ = P φ`` (``P`` piecewise constant) and its gradient is ``Pᵀ ∂J/∂θ``.

**What the data determine.** E enters only through strain: voxels whose 8 corners are anchored
(the hilum) do not strain at all, and stiff tissue embedded in soft tissue (the phantom's base,
~2 kPa under ~0.3 kPa) strains little and moves with its surroundings, so the data bound its E
mainly from below; there the estimate leans on the regulariser (toward its neighbours: too
soft). On the quick phantom (``benchmarks/bench_inverse.py``, part ``phantom``) the median
relative error is largest in the basal third; :func:`relative_weight`, which makes the small
motions count, lowers it there and overall.

**Scale.** Displacements fix E only relative to the loads: doubling every load doubles E*.
The estimate is reported with the loads it assumes (:attr:`ModulusEstimate.loads`), and a
problem without a load is refused (:class:`NoLoadError`).

**Large deformation.** ``kinematics="nonlinear"`` (:class:`NonlinearModulusObjective`) puts
the total-Lagrangian St Venant–Kirchhoff model in place of ``A(E) x = b``: each evaluation is a
Newton solve from the last equilibrium, the adjoint one CG solve on its tangent, and the
gradient ``−E_e λ_eᵀ f_e(u)`` (the law operator's ``sensitivity``). A line-search
trial so far out that the model has no equilibrium is rejected (a misfit far above any
reachable one) and the line search backtracks. On data from a nonlinear solve on the 2× finer
lattice the nonlinear inverse errs markedly less than the linear inverse on the same data, at
a higher cost per evaluation (``benchmarks/bench_inverse.py --only-kinematics``).

:func:`voxlung.cases.inverse.make_inverse_case` is the one factory of test cases with a known E
whose data come from a finer lattice than the inverse uses (no inverse crime); tests, the
benchmark and the notebook use it.

Layout, by role: :mod:`~voxlung.inverse.estimate` (the driver :func:`estimate_modulus` and
:class:`ModulusEstimate`), :mod:`~voxlung.inverse.objective` (the misfit and its adjoint
gradient, linear and nonlinear), :mod:`~voxlung.inverse.regularise` (H¹ / TV on log E and the
``"auto"`` weight), :mod:`~voxlung.inverse.stages` (the coarse → fine parameter grids),
:mod:`~voxlung.inverse.data` (noise level and relative weight of a target) and
:mod:`~voxlung.inverse.checks` (every input check, :class:`NoLoadError`) and
:mod:`~voxlung.inverse.plausibility` (whether an estimate is to be trusted: the data before
the fit, the fit after it; :class:`EstimateWarning`, :attr:`ModulusEstimate.warnings`) and
:mod:`~voxlung.inverse.uncertainty` (the Laplace posterior of log E around an estimate: sd,
credible intervals, model resolution, point spreads).
"""

from __future__ import annotations

from voxlung.inverse.checks import NoLoadError
from voxlung.inverse.data import noise_level, relative_weight
from voxlung.inverse.estimate import MAX_FAILED_FORWARD, ModulusEstimate, estimate_modulus
from voxlung.inverse.objective import (
    KINEMATICS,
    WARM_NEWTON,
    ModulusObjective,
    NonlinearModulusObjective,
    make_objective,
)
from voxlung.inverse.plausibility import (
    AT_BOUND_FRACTION,
    NEGLIGIBLE_DISPLACEMENT_MM,
    WARNING_CODES,
    EstimateWarning,
    check_fit,
    check_target,
    load_work,
)
from voxlung.inverse.regularise import (
    PRIOR_LOG_JUMP,
    auto_reg_weight,
    h1_regulariser,
    neighbour_pairs,
    tv_regulariser,
)
from voxlung.inverse.stages import DEFAULT_STAGES, STAGES, prolong_modulus

__all__ = ["ModulusEstimate", "ModulusObjective", "NonlinearModulusObjective", "NoLoadError",
           "make_objective",
           "estimate_modulus", "h1_regulariser", "tv_regulariser",
           "relative_weight", "prolong_modulus",
           "noise_level", "STAGES", "DEFAULT_STAGES", "PRIOR_LOG_JUMP",
           "neighbour_pairs", "auto_reg_weight", "KINEMATICS", "WARM_NEWTON",
           "MAX_FAILED_FORWARD", "EstimateWarning", "WARNING_CODES", "check_target",
           "check_fit", "load_work", "NEGLIGIBLE_DISPLACEMENT_MM", "AT_BOUND_FRACTION"]
