"""The driver of the inverse: :func:`estimate_modulus`, stage by stage (see :mod:`voxlung.inverse`).

:func:`estimate_modulus` sets the thread policy and calls :func:`_estimate`, which reads as
its steps: every check (:mod:`~voxlung.inverse.checks`), the objective
(:mod:`~voxlung.inverse.objective`), the regulariser and its weight
(:func:`_fit_setup`, :mod:`~voxlung.inverse.regularise`), one L-BFGS-B run per stage of the
coarse → fine plan (:func:`_run_stage`, :mod:`~voxlung.inverse.stages`) and the summary
(:func:`_summary` → :class:`ModulusEstimate`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import optimize

import voxlung.threads as thread_policy
from voxlung.errors import NonlinearConvergenceError
from voxlung.inverse.checks import (
    check_inputs,
    check_iterations,
    check_load,
    check_model_options,
    check_regularisation,
)
from voxlung.inverse.data import noise_level
from voxlung.inverse.objective import ModulusObjective, make_objective
from voxlung.inverse.plausibility import check_fit, check_target, issue_warnings
from voxlung.inverse.regularise import (
    DATA_RMS_FLOOR,
    REGULARISERS,
    auto_reg_weight,
    neighbour_pairs,
)
from voxlung.inverse.stages import (
    ADAPTIVE_MARK,
    ADAPTIVE_MAX_ROUNDS,
    ADAPTIVE_MIN_GAIN,
    DEFAULT_STAGES,
    block_groups,
    child_groups,
    leaf_groups,
    leaf_indicator,
    mark_leaves,
    region_groups,
    stage_plan,
)
from voxlung.mechanics.problem import MechanicsProblem

__all__ = ["ModulusEstimate", "estimate_modulus", "MAX_FAILED_FORWARD", "DISCREPANCY_TAU",
           "DISCREPANCY_RTOL", "DISCREPANCY_MAX_FITS"]

#: the (normalised) objective reported for a line-search trial whose nonlinear forward model
#: has no equilibrium: 100× the misfit of no motion at all, so the trial is rejected
_FAILED_OBJECTIVE = 100.0
#: such trials tolerated per estimate before the error is raised
MAX_FAILED_FORWARD = 25
#: ``reg_weight="discrepancy"``: τ (the target misfit RMS is τ σ √3), the relative tolerance
#: on it, the fits of the final stage at most, and the β range searched (× the "auto" β)
DISCREPANCY_TAU = 1.1
DISCREPANCY_RTOL = 0.05
DISCREPANCY_MAX_FITS = 8
DISCREPANCY_RANGE = 1e4


# =============================================================================== results
@dataclass(frozen=True, eq=False)
class ModulusEstimate:
    """The estimated Young's modulus and how it was found.

    Attributes
    ----------
    E : ndarray ``grid.shape``, Pa
        The estimate inside the mask; outside it, the problem's E.
    loads : dict
        The loads the estimate assumes (:meth:`MechanicsProblem.load_summary` plus ν and a
        note): E is fixed only up to their scale.
    regularisation : dict
        ``{"kind", "weight", "rule", ...}``: the regulariser, its weight β (mm², the misfit's
        unit) and how β was chosen; ``reg_weight="discrepancy"`` adds ``tau``, ``sigma_mm``,
        ``target_misfit_rms_mm``, ``achieved_misfit_rms_mm``, ``reached``, ``rtol``,
        ``auto_weight`` and ``trials`` (β and misfit RMS of each fit).
    parameterisation : list of dict
        The coarse → fine stages run, e.g. ``[{"kind": "regions", "n": 2}, {"kind": "blocks",
        "k": 4, "n": 61}, {"kind": "voxels", "n": 2270}]``, each with its iterations, result
        and time.
    history : list of dict
        One record per L-BFGS iteration: ``stage``, ``iteration``, ``objective`` (mm²),
        ``misfit_rms_mm``, ``regulariser``, ``grad_norm``, ``n_solves``, ``time_s``.
    misfit_rms_mm : float
        Weighted RMS of ``|u(E*) − d|`` over the weighted voxels, mm.
    n_forward, n_adjoint : int
        Linear solves made.
    time_s : float
        Wall-clock seconds of :func:`estimate_modulus`.
    mask : ndarray bool
        The voxels whose E was estimated.
    noise_mm : float
        The data noise level estimated from the target
        (:func:`~voxlung.inverse.data.noise_level`), mm.
    converged : bool
        Every stage ended by L-BFGS-B's tolerance (not by ``maxiter``, not by an abnormal
        line search).
    solver : dict
        The linear solves: method, rtol, CG iterations in all, preconditioner refreshes, and
        (linear kinematics) ``solve_costs``: the first solve (it builds the preconditioner)
        and the medians of the later forward and adjoint solves — the inverse's inner loop
        (:meth:`ModulusObjective.solve_costs`).
    warnings : tuple of EstimateWarning
        Why not to trust the estimate (:mod:`~voxlung.inverse.plausibility`): a negligible or
        load-inconsistent target (found before the fit), E at its bounds, a stage stopped by
        its iteration limit or not converged. Empty for a fit to be trusted (:attr:`ok`).
    checks : dict
        The facts behind them: the load's work on the target and its cosine, the fractions
        of the mask voxels at each bound, the stages stopped at their iteration limit.
    leaf_edge : int ndarray ``grid.shape`` or None
        An ``"adaptive"`` stage ran: the edge (voxels) of the leaf block each mask voxel
        ended in (1 = refined to voxels; 0 outside the mask). Not in :meth:`as_dict`.
    """

    E: np.ndarray
    loads: dict
    regularisation: dict
    parameterisation: list
    history: list
    misfit_rms_mm: float
    n_forward: int
    n_adjoint: int
    time_s: float
    mask: np.ndarray | None = field(default=None, repr=False)
    noise_mm: float | None = None
    converged: bool | None = None
    solver: dict = field(default_factory=dict)
    warnings: tuple = ()
    checks: dict = field(default_factory=dict)
    leaf_edge: np.ndarray | None = field(default=None, repr=False)

    @property
    def ok(self) -> bool:
        """Converged and without :attr:`warnings`."""
        return bool(self.converged) and not self.warnings

    def as_dict(self) -> dict:
        """JSON-ready summary (no arrays; E summarised by its quantiles inside the mask)."""
        Em = self.E[self.mask] if self.mask is not None else self.E.ravel()
        q = np.quantile(Em, [0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0])
        return {"E_pa_quantiles": dict(zip(("min", "p05", "p25", "median", "p75", "p95",
                                             "max"), (float(v) for v in q), strict=True)),
                "E_pa_geometric_mean": float(np.exp(np.mean(np.log(Em)))),
                "loads": _jsonable(self.loads), "regularisation": _jsonable(self.regularisation),
                "parameterisation": _jsonable(self.parameterisation),
                "history": _jsonable(self.history), "misfit_rms_mm": float(self.misfit_rms_mm),
                "noise_mm": None if self.noise_mm is None else float(self.noise_mm),
                "n_forward": int(self.n_forward), "n_adjoint": int(self.n_adjoint),
                "time_s": float(self.time_s), "converged": self.converged,
                "solver": _jsonable(self.solver),
                "warnings": [w.as_dict() for w in self.warnings],
                "checks": _jsonable(self.checks)}


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


# =============================================================================== driver
def estimate_modulus(problem: MechanicsProblem, u_target, *, weight=None, regions=None,
                     stages: Sequence[str] = DEFAULT_STAGES, block: int | Sequence[int] = 4,
                     init=None, bounds_pa=(1.0, 1e6), regularisation: str = "h1",
                     reg_weight: float | str = "auto", maxiter: int = 30, rtol: float = 1e-8,
                     method: str = "gmg", tv_eps: float = 0.02,
                     progress: bool | Callable = False,
                     blas_threads: int | None = 1, threads: int | None = None,
                     ftol: float = 1e-10, kinematics: str = "linear",
                     pressure: str = "follower", noise_mm: float | None = None,
                     discrepancy_tau: float = DISCREPANCY_TAU,
                     law: str = "svk") -> ModulusEstimate:
    """Estimate the Young's modulus that makes the model reproduce a displacement field.

    Minimises ``½ Σ_v w_v |u_v(E) − d_v|² + β R(log E)`` over ``log E`` on the mask voxels by
    L-BFGS-B with adjoint gradients, on coarse → fine parameter grids (see the module notes).

    Parameters
    ----------
    problem : MechanicsProblem
        Mask, anchors, ν, loads and support (its E is the default start and the value kept
        outside the mask). Must apply a load (pleural pressure, gravity, body or nodal force).
    u_target : ndarray ``grid.shape + (3,)``
        Target displacement at the voxel centres, mm, LPS components, ``X → X + u(X)``.
    weight : ndarray ``grid.shape``, bool or float, optional
        Weight ``w`` of each voxel's misfit (e.g. a registration confidence); default 1 on the
        mask. Ignored outside the mask.
    regions : int ndarray ``grid.shape``, optional
        Labels of the ``"regions"`` stage (one parameter per label present in the mask; lobes,
        lungs); default the mask's connected components. Blocks never straddle two labels.
    stages : sequence of {"regions", "blocks", "voxels", "adaptive"}
        The parameter grids, run in order, each started from the previous estimate.
        ``"adaptive"``: blocks refined only where the data ask (:mod:`~voxlung.inverse.stages`):
        it starts from blocks of the largest ``block`` (rounded up to a power of 2), fits,
        splits the leaves that carry 70 % of the refinement indicator's ``Σ η²`` into their 8
        children, fits again, … until a round lowers the objective by less than 2 %
        (:data:`~voxlung.inverse.stages.ADAPTIVE_MIN_GAIN`) of its part above the noise's
        own misfit ``½ · 3σ² · Σ w`` (σ as for ``"discrepancy"``), the objective reaches
        that floor, no leaf is larger than a voxel,
        or after 6 rounds (each of ``maxiter`` iterations); its record lists every round
        (:attr:`ModulusEstimate.leaf_edge`: the final leaves).
    block : int or sequence of int
        Block edge ``k`` (voxels) of the ``"blocks"`` stage; a sequence runs one blocks stage
        per entry (e.g. ``(8, 4)``).
    init : float or ndarray, optional
        Starting modulus, Pa (default the problem's E); clipped into ``bounds_pa``.
    bounds_pa : (float, float)
        Bounds of E, Pa, ``0 < low < high``.
    regularisation : {"h1", "tv"}
        ``R`` on log E over face-neighbour voxel pairs: ``½ Σ (θ_i − θ_j)²`` (smooth E) or
        ``Σ √((θ_i − θ_j)² + ε²) − ε`` (piecewise-constant E, sharp jumps). Applied in the
        blocks and voxels stages; the regions stage (a few parameters) is unregularised.
    reg_weight : float, "auto" or "discrepancy"
        β (mm², the misfit's unit); ``"auto"``:
        :func:`~voxlung.inverse.regularise.auto_reg_weight` (reported with its rule in
        :attr:`ModulusEstimate.regularisation`); ``"discrepancy"``: Morozov's discrepancy
        principle — the earlier stages run with the ``"auto"`` β, then the final stage is fitted
        for several β (a bracketing search by factors of 10 from the ``"auto"`` β, then
        regula falsi on ``log β``, each fit warm-started from the last) until the misfit RMS
        is within 5 % (:data:`~voxlung.inverse.estimate.DISCREPANCY_RTOL`; at most
        ``(τ − 1) / 2``, so that the misfit accepted is above the noise's) of the target
        ``τ σ √3`` (σ per component, the RMS is of the 3-vector), at most 8 fits
        (:data:`~voxlung.inverse.estimate.DISCREPANCY_MAX_FITS`); ``regularisation`` reports
        the rule, β, the target, the misfit reached and every trial. Where no β in
        ``[10⁻⁴, 10⁴] ×`` the ``"auto"`` β reaches the target (data without noise: the
        model's own error exceeds it) the closest trial is kept and ``reached`` is False.
    maxiter : int
        L-BFGS-B iterations per stage.
    rtol : float
        Relative residual of every forward and adjoint solve.
    method : str
        Preconditioner of the solves (``"gmg"`` default).
    tv_eps : float
        ε of the TV regulariser (log E).
    ftol : float
        L-BFGS-B's relative objective-decrease tolerance per stage (``(f_k − f_{k+1}) /
        max(|f_k|, |f_{k+1}|, 1) ≤ ftol`` stops a stage). The default runs each stage to
        ``maxiter`` in practice; 1e-6 ends a stage that has stalled (its misfit no longer
        changing in its leading digits) before ``maxiter``.
    progress : bool or callable
        A tqdm bar per stage (iterations, misfit), or ``progress(record)`` called with each
        history record.
    blas_threads : int or None
        OpenBLAS threads while the estimate runs (restored after; None: leave them). One is
        fastest for CG on these systems when the cores are shared with other work
        (see :func:`voxlung.threads.blas_threads`).
    threads : int or None
        numba threads of the kernels while the estimate runs (restored after; None: numba's
        setting). On a machine whose cores are busy with other work, 1 can be much faster
        than 2 (a parallel product waits for its descheduled partner thread).
    kinematics : {"linear", "nonlinear"}
        The forward model: small-strain elasticity (one CG solve per evaluation) or
        large-deformation St Venant–Kirchhoff
        (:class:`~voxlung.inverse.objective.NonlinearModulusObjective`: a Newton solve
        warm-started from the last equilibrium, the adjoint on its tangent). For a
        scene whose ``nonlinear_geometry`` effect is on; each evaluation costs a few linear
        solves more (the 5-mm test lungs of ``tests/test_inverse_nonlinear.py``).
    pressure : {"follower", "dead"}
        ``kinematics="nonlinear"`` only: the pleural pressure on the deformed pleura
        (default, as the scene's nonlinear cycle) or on the reference faces.
    noise_mm : float, optional
        σ, the data noise per component (mm) for ``reg_weight="discrepancy"`` (and the
        report); default the estimate from the target
        (:func:`~voxlung.inverse.data.noise_level`) floored at 1 % of the data's RMS.
    discrepancy_tau : float
        τ ≥ 1 of the discrepancy principle (default 1.1).
    law : {"svk", "neo-hookean"}
        ``kinematics="nonlinear"`` only: the hyperelastic law of the forward model
        (:data:`~voxlung.mechanics.nonlinear.laws.LAWS`; default St Venant–Kirchhoff, as
        the scene's ``material.law``).

    Returns
    -------
    ModulusEstimate

    Raises
    ------
    InputError
        ``u_target`` of the wrong shape or not finite in the mask, ``weight`` zero everywhere or
        negative, ``init`` ≤ 0 or not finite, invalid ``bounds_pa``, ``stages``, ``block``,
        ``regularisation``, ``reg_weight``, ``maxiter`` — all before any solve.
    NoLoadError
        The problem applies no load.
    NonlinearConvergenceError
        ``kinematics="nonlinear"``: a forward solve could not carry the load (a modulus so
        low that St Venant–Kirchhoff meets its limit point); the message says what to change.
    """
    with thread_policy.blas_threads(blas_threads), thread_policy.numba_threads(threads):
        return _estimate(problem, u_target, weight=weight, regions=regions, stages=stages,
                         block=block, init=init, bounds_pa=bounds_pa,
                         regularisation=regularisation, reg_weight=reg_weight, maxiter=maxiter,
                         rtol=rtol, method=method, tv_eps=tv_eps, progress=progress,
                         ftol=ftol, kinematics=kinematics, pressure=pressure,
                         noise_mm=noise_mm, discrepancy_tau=discrepancy_tau, law=law)


def _estimate(problem, u_target, *, weight, regions, stages, block, init, bounds_pa,
              regularisation, reg_weight, maxiter, rtol, method, tv_eps, progress, ftol,
              kinematics, pressure, noise_mm, discrepancy_tau, law="svk"
              ) -> ModulusEstimate:
    t_start = time.perf_counter()
    check_model_options(ftol=ftol, kinematics=kinematics, pressure=pressure)
    u, w, E0, (lo, hi), labels = check_inputs(problem, u_target, weight, init, bounds_pa,
                                              regions)
    plan = stage_plan(stages, block)
    beta = check_regularisation(regularisation, reg_weight)
    check_iterations(maxiter, rtol)
    discrepancy = isinstance(reg_weight, str) and reg_weight == "discrepancy"
    _check_discrepancy(noise_mm, discrepancy_tau)

    obj = make_objective(problem, u, w, kinematics=kinematics, pressure=pressure, method=method,
                         rtol=rtol, law=law)
    check_load(obj)
    found, target_facts = check_target(problem, u, w, system=obj.system)
    issue_warnings(found)  # now: the fit may take minutes
    fit = _fit_setup(obj, u, labels, regularisation=regularisation, reg_weight=reg_weight,
                     beta=beta, tv_eps=tv_eps, plan=plan, bounds=(lo, hi), noise_mm=noise_mm)
    run = _Run(t_start=t_start, progress=progress, maxiter=int(maxiter), ftol=float(ftol))
    theta = np.clip(obj.theta_of(np.where(problem.mask, E0, 1.0)), np.log(lo), np.log(hi))
    params: list[dict] = []
    converged = True
    leaf_edge = None
    for n_stage, (stage, k) in enumerate(plan):
        if discrepancy and n_stage == len(plan) - 1:
            theta, record, edge, fit = _discrepancy_stage(fit, run, stage, k, theta,
                                                          tau=float(discrepancy_tau))
            if edge is not None:
                leaf_edge = np.zeros(problem.grid.shape, dtype=np.int64)
                leaf_edge[obj.crop][obj.mask_c] = edge
        elif stage == "adaptive":
            theta, record, edge = _run_adaptive(fit, run, k, theta)
            leaf_edge = np.zeros(problem.grid.shape, dtype=np.int64)
            leaf_edge[obj.crop][obj.mask_c] = edge
        else:
            theta, record = _run_stage(fit, run, stage, k, theta)
        params.append(record)
        converged = converged and record["success"]
    est = _summary(fit, run, theta, params, converged, kinematics=kinematics,
                   pressure=pressure, method=method, rtol=rtol)
    after, facts = check_fit(est.E, problem.mask, (lo, hi), params)
    issue_warnings(after)
    return dataclasses.replace(est, warnings=tuple(found + after),
                               checks={**target_facts, **facts}, leaf_edge=leaf_edge)


# =============================================================================== pieces
@dataclass(frozen=True, eq=False)
class _Fit:
    """What every stage shares: the objective, the regulariser and the scales."""

    obj: ModulusObjective
    labels_c: np.ndarray        # region labels inside the objective's crop
    pairs: tuple                # face-neighbour pairs of the mask voxels
    regularisation: str
    tv_eps: float
    beta: float                 # regulariser weight (mm²)
    reg_info: dict
    noise_mm: float
    J_scale: float              # the misfit of no motion (mm²): L-BFGS-B sees J / J_scale
    log_bounds: tuple

    def regulariser(self, theta) -> tuple[float, np.ndarray]:
        reg_fn = REGULARISERS[self.regularisation]
        if self.regularisation == "tv":
            return reg_fn(theta, self.pairs, self.tv_eps)
        return reg_fn(theta, self.pairs)


@dataclass(eq=False)
class _Run:
    """The options and the records of one estimate, across its stages."""

    t_start: float
    progress: bool | Callable
    maxiter: int
    ftol: float
    history: list = field(default_factory=list)
    failed: list = field(default_factory=list)  # nonlinear forward solves with no equilibrium


def _check_discrepancy(noise_mm, tau) -> None:
    """``noise_mm`` None or > 0 (mm), ``tau`` ≥ 1."""
    from voxlung.errors import InputError

    if noise_mm is not None:
        try:
            ok = np.isfinite(float(noise_mm)) and float(noise_mm) > 0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise InputError(f"noise_mm must be a number > 0 (mm) or None, got {noise_mm!r}")
    try:
        ok = np.isfinite(float(tau)) and float(tau) >= 1.0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(f"discrepancy_tau must be a number >= 1, got {tau!r}")


def _fit_setup(obj: ModulusObjective, u, labels, *, regularisation, reg_weight, beta, tv_eps,
               plan, bounds, noise_mm=None) -> _Fit:
    """The regulariser on the objective's mask, its weight β (given or ``"auto"``; the
    ``"auto"`` start of ``"discrepancy"``) and how it was chosen, and the objective's scale."""
    problem = obj.problem
    pairs = neighbour_pairs(obj.mask_c, problem.grid.spacing)
    noise = noise_level(u, problem.mask) if noise_mm is None else float(noise_mm)
    data_rms = float(np.sqrt(np.sum(obj.w[:, None] * obj.d ** 2) / obj.w_sum))
    if isinstance(reg_weight, str):
        beta, rule = auto_reg_weight(noise, data_rms)
        if reg_weight == "discrepancy":
            rule = "discrepancy (start: " + rule + ")"
    else:
        rule = "given"
    reg_info = {"kind": regularisation, "weight": beta, "rule": rule,
                "on": "log E over face-neighbour voxel pairs, weight (h_min/h_axis)^2",
                "stages": [s for s, _ in plan if s != "regions"]}
    if regularisation == "tv":
        reg_info["eps"] = tv_eps
    J_scale = max(0.5 * float(np.sum(obj.w[:, None] * obj.d ** 2)), 1e-300)
    lo, hi = bounds
    return _Fit(obj=obj, labels_c=labels[obj.crop], pairs=pairs, regularisation=regularisation,
                tv_eps=tv_eps, beta=beta, reg_info=reg_info, noise_mm=noise, J_scale=J_scale,
                log_bounds=(np.log(lo), np.log(hi)))


def _groups(fit: _Fit, stage: str, k: int | None) -> np.ndarray:
    """The parameter of each mask voxel in ``stage``."""
    if stage == "regions":
        return region_groups(fit.labels_c, fit.obj.mask_c)
    if stage == "blocks":
        return block_groups(fit.labels_c, fit.obj.mask_c, k)
    return np.arange(fit.obj.n, dtype=np.int64)


def _run_stage(fit: _Fit, run: _Run, stage: str, k: int | None, theta,
               groups=None) -> tuple[np.ndarray, dict]:
    """One L-BFGS-B run on the parameters of ``stage`` (or the given ``groups``) from
    ``theta`` (log E per mask voxel), started from the log-mean of each group. Returns the
    new ``theta`` and the stage record."""
    obj = fit.obj
    if groups is None:
        groups = _groups(fit, stage, k)
    ng = int(groups.max()) + 1
    counts = np.bincount(groups, minlength=ng).astype(np.float64)
    phi0 = np.bincount(groups, weights=theta, minlength=ng) / counts  # log-mean per group
    b_s = 0.0 if stage == "regions" else fit.beta
    cache: dict = {}
    t_stage = time.perf_counter()
    n0 = obj.n_forward + obj.n_adjoint
    fun = _stage_objective(fit, run, groups, ng, b_s, cache)
    bar = _progress_bar(run, stage, k, ng)
    record = _recorder(fit, run, stage, k, cache, bar)
    try:
        res = optimize.minimize(fun, phi0, jac=True, method="L-BFGS-B",
                                bounds=[fit.log_bounds] * ng, callback=record,
                                options={"maxiter": run.maxiter, "ftol": run.ftol,
                                         "gtol": 1e-9, "maxcor": 20})
    finally:
        if bar is not None:
            bar.close()
    last = cache.get("last")
    return res.x[groups], {
        "kind": stage, **({"k": k} if k else {}), "n": ng, "iterations": int(res.nit),
        "evaluations": int(res.nfev), "solves": obj.n_forward + obj.n_adjoint - n0,
        "misfit_rms_mm": None if last is None else last[4], "regularised": b_s > 0,
        "objective": float(res.fun) * fit.J_scale,
        "message": str(res.message), "success": bool(res.success),
        "status": int(res.status),
        "time_s": time.perf_counter() - t_stage}


def _noise_floor(fit: _Fit) -> float:
    """The misfit ``½ Σ w |r|²`` (mm²) of noise alone: ``½ · 3σ² · Σ w``, σ the noise level
    floored at 1 % of the data's RMS (as the ``"auto"`` and ``"discrepancy"`` rules)."""
    obj = fit.obj
    data_rms = float(np.sqrt(np.sum(obj.w[:, None] * obj.d ** 2) / obj.w_sum))
    sigma = max(float(fit.noise_mm), DATA_RMS_FLOOR * data_rms)
    return 0.5 * 3.0 * sigma ** 2 * obj.w_sum


def _run_adaptive(fit: _Fit, run: _Run, k0: int, theta) -> tuple[np.ndarray, dict,
                                                                    np.ndarray]:
    """The ``"adaptive"`` stage: fit on leaf blocks (edge ``k0`` first), split the Dörfler-marked
    leaves (:func:`~voxlung.inverse.stages.mark_leaves` of
    :func:`~voxlung.inverse.stages.leaf_indicator` at the fit), fit again, until a round gains
    less than :data:`ADAPTIVE_MIN_GAIN` of the objective above the noise floor
    (:func:`_noise_floor`), the objective reaches that floor, no leaf can be split, or
    :data:`ADAPTIVE_MAX_ROUNDS` (each round ``maxiter`` L-BFGS-B iterations). Returns
    ``theta``, the stage record and the leaf edge per mask voxel."""
    obj = fit.obj
    t0 = time.perf_counter()
    n0 = obj.n_forward + obj.n_adjoint
    edge = np.full(obj.n, int(k0), dtype=np.int64)
    rounds: list[dict] = []
    prev = None
    stop = "rounds"
    floor = _noise_floor(fit)
    while True:
        leaves = leaf_groups(fit.labels_c, obj.mask_c, edge)
        theta, rec = _run_stage(fit, run, "adaptive", int(edge.max()), theta, groups=leaves)
        rec["round"] = len(rounds) + 1
        rec["max_leaf_edge"] = int(edge.max())
        rounds.append(rec)
        now = rec["objective"]
        if now <= floor:
            stop = "misfit at the noise level"
            break
        if prev is not None and prev - now < ADAPTIVE_MIN_GAIN * (prev - floor):
            stop = f"gain below {ADAPTIVE_MIN_GAIN:g} of the objective above the noise level"
            break
        if len(rounds) >= ADAPTIVE_MAX_ROUNDS:
            break
        if edge.max() <= 1:
            stop = "every leaf is a voxel"
            break
        _, g, _ = obj.misfit(theta)
        _, gR = fit.regulariser(theta)
        eta = leaf_indicator(g + fit.beta * gR, leaves,
                             child_groups(fit.labels_c, obj.mask_c, edge), edge)
        marked = mark_leaves(eta, ADAPTIVE_MARK)
        if not marked.any():
            stop = "no leaf asks to be split"
            break
        rec["split_leaves"] = int(marked.sum())
        split = marked[leaves]
        edge = np.where(split, np.maximum(edge // 2, 1), edge)
        prev = now
    last = rounds[-1]
    ks, counts = np.unique(edge, return_counts=True)
    record = {"kind": "adaptive", "k": int(k0), "n": last["n"],
              "iterations": int(sum(r["iterations"] for r in rounds)),
              "evaluations": int(sum(r["evaluations"] for r in rounds)),
              "solves": obj.n_forward + obj.n_adjoint - n0,
              "misfit_rms_mm": last["misfit_rms_mm"], "regularised": last["regularised"],
              "objective": last["objective"], "message": last["message"],
              "success": last["success"], "status": last["status"], "stop": stop,
              "mark_share": ADAPTIVE_MARK, "min_gain": ADAPTIVE_MIN_GAIN,
              "noise_floor": floor,
              "leaf_voxels_by_edge": {int(k): int(c) for k, c in zip(ks, counts, strict=True)},
              "rounds": [{key: r[key] for key in ("round", "n", "max_leaf_edge", "iterations",
                                                   "misfit_rms_mm", "objective", "solves")}
                         | {"split_leaves": r.get("split_leaves", 0)} for r in rounds],
              "time_s": time.perf_counter() - t0}
    return theta, record, edge


def _discrepancy_stage(fit: _Fit, run: _Run, stage: str, k, theta, *, tau: float):
    """The final stage fitted for the β whose misfit RMS is ``τ σ √3`` (see
    :func:`estimate_modulus`, ``reg_weight="discrepancy"``): returns ``theta``, the stage
    record, the leaf edges (adaptive stage, else None) and the fit with the chosen β."""
    data_rms = float(np.sqrt(np.sum(fit.obj.w[:, None] * fit.obj.d ** 2) / fit.obj.w_sum))
    sigma = max(float(fit.noise_mm), DATA_RMS_FLOOR * data_rms)
    target = tau * sigma * np.sqrt(3.0)
    # the tolerance stays below τ − 1: an accepted misfit is above the noise's own
    rtol = min(DISCREPANCY_RTOL, 0.5 * (tau - 1.0)) if tau > 1.0 else DISCREPANCY_RTOL
    tol = np.log1p(rtol)
    beta0 = fit.beta
    trials: list[dict] = []
    results: dict = {}

    def trial(log_b, start):
        f = dataclasses.replace(fit, beta=float(np.exp(log_b)))
        if stage == "adaptive":
            th, rec, edge = _run_adaptive(f, run, k, start)
        else:
            (th, rec), edge = _run_stage(f, run, stage, k, start), None
        rms = float(rec["misfit_rms_mm"])
        trials.append({"beta": f.beta, "misfit_rms_mm": rms, "solves": rec["solves"]})
        results[log_b] = (th, rec, edge, f, float(np.log(rms / target)))
        return results[log_b][4]

    lb0 = float(np.log(max(beta0, 1e-300)))
    lo_lim, hi_lim = lb0 - np.log(DISCREPANCY_RANGE), lb0 + np.log(DISCREPANCY_RANGE)
    a, fa = lb0, trial(lb0, theta)
    b, fb = a, fa
    step = np.log(10.0) * (-1.0 if fa > 0 else 1.0)
    while abs(fa) > tol and len(trials) < DISCREPANCY_MAX_FITS:
        nb = b + step
        if not lo_lim <= nb <= hi_lim:
            break
        start = results[b][0]
        b, fb = nb, trial(nb, start)
        if np.sign(fb) != np.sign(fa) or abs(fb) <= tol:
            break
        a, fa = b, fb
    if np.sign(fb) != np.sign(fa):  # bracketed: regula falsi (Illinois) on log β
        side = 0
        while len(trials) < DISCREPANCY_MAX_FITS:
            c = (a * fb - b * fa) / (fb - fa)
            start = results[min(results, key=lambda x: abs(x - c))][0]
            fc = trial(c, start)
            if abs(fc) <= tol:
                break
            if np.sign(fc) == np.sign(fb):
                b, fb = c, fc
                if side == -1:
                    fa *= 0.5
                side = -1
            else:
                a, fa = c, fc
                if side == 1:
                    fb *= 0.5
                side = 1
    th, rec, edge, f, _ = min(results.values(), key=lambda r: abs(r[4]))
    achieved = float(rec["misfit_rms_mm"])
    reached = abs(np.log(achieved / target)) <= tol
    info = dict(f.reg_info, weight=f.beta, rule=(
        f"discrepancy principle: misfit RMS = tau sigma sqrt(3) = {target:.3g} mm with "
        f"tau = {tau:g}, sigma = {sigma:.3g} mm per component (max of the noise "
        f"{fit.noise_mm:.3g} mm and {100 * DATA_RMS_FLOOR:g} % of the data RMS); "
        f"{len(trials)} fits of the final stage"), tau=tau, sigma_mm=sigma,
        target_misfit_rms_mm=target, achieved_misfit_rms_mm=achieved, reached=bool(reached),
        rtol=rtol, auto_weight=beta0, trials=trials)
    f = dataclasses.replace(f, reg_info=info)
    rec = dict(rec, discrepancy_fits=len(trials))
    return th, rec, edge, f


def _stage_objective(fit: _Fit, run: _Run, groups, ng: int, b_s: float, cache: dict):
    """``φ ↦ (J(Pφ) + β_s R(Pφ), Pᵀ∇)`` scaled by ``1 / J_scale``; the last evaluation is kept
    in ``cache["last"]`` for the records."""
    obj = fit.obj

    def fun(phi):
        th = phi[groups]
        try:
            J, g, rms = obj.misfit(th)
        except NonlinearConvergenceError:
            # a trial step of the line search so far out that the large-deformation model
            # has no equilibrium (SVK's limit point): report a misfit far above any
            # reachable one, so that the line search backtracks toward the last iterate.
            # A stage's start has no iterate to go back to: that failure is the answer
            if "last" not in cache:
                raise
            run.failed.append(float(np.exp(th.min())))
            if len(run.failed) > MAX_FAILED_FORWARD:
                raise
            return _FAILED_OBJECTIVE, np.zeros_like(phi)
        R, gR = fit.regulariser(th)
        total = J + b_s * R
        gt = g + b_s * gR
        gphi = np.bincount(groups, weights=gt, minlength=ng)
        cache["last"] = (phi.copy(), total, J, R, rms, float(np.linalg.norm(gphi)))
        return total / fit.J_scale, gphi / fit.J_scale

    return fun


def _progress_bar(run: _Run, stage: str, k: int | None, ng: int):
    """A tqdm bar for the stage when ``progress is True``, else None."""
    if run.progress is not True:
        return None
    from tqdm.auto import tqdm

    desc = f"inverse E: {stage}" + (f" k={k}" if k else "") + f" ({ng} parameters)"
    return tqdm(total=run.maxiter, desc=desc, unit="it")


def _recorder(fit: _Fit, run: _Run, stage: str, k: int | None, cache: dict, bar):
    """L-BFGS-B's callback: one history record per iteration, shown on the bar or passed to
    a ``progress`` callable."""
    obj = fit.obj

    def record(phi):
        _, total, J, R, rms, gn = cache["last"]
        cache["it"] = cache.get("it", 0) + 1
        rec = {"stage": stage if k is None else f"{stage}:{k}",
               "iteration": cache["it"], "objective": total, "misfit": J,
               "misfit_rms_mm": rms, "regulariser": R, "grad_norm": gn,
               "n_solves": obj.n_forward + obj.n_adjoint,
               "time_s": time.perf_counter() - run.t_start}
        run.history.append(rec)
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"misfit {rms:.3f} mm", refresh=False)
        elif callable(run.progress):
            run.progress(rec)

    return record


def _summary(fit: _Fit, run: _Run, theta, params: list, converged: bool, *, kinematics: str,
             pressure: str, method: str, rtol: float) -> ModulusEstimate:
    """The estimate at ``theta``: the fit's RMS, the loads it assumes, the solves it made."""
    obj = fit.obj
    problem = obj.problem
    u_fit = (obj.forward(theta, from_rest=True) if kinematics == "nonlinear"
             else obj.forward(theta))[0]
    rms = float(np.sqrt(np.sum(obj.w[:, None] * (u_fit - obj.d) ** 2) / obj.w_sum))
    loads = dict(problem.load_summary())
    loads.update(nu=problem.nu, pleural_pressure_pa=loads.get("pleural_pressure_Pa"),
                 kinematics=kinematics,
                 scale_note="E* is fixed only relative to these loads: scaling every load by "
                            "c scales E* by c (the displacements are unchanged)")
    if kinematics == "nonlinear":
        loads["pressure"] = pressure
    solver = {"method": method, "rtol": float(rtol), "cg_iterations": obj.cg_iterations,
              "preconditioner_refreshes": obj.n_refresh, "kinematics": kinematics}
    if kinematics == "linear":
        solver["solve_costs"] = obj.solve_costs()
    if kinematics == "nonlinear":
        solver.update(newton_iterations=obj.newton_iterations,
                      forward_load_stepped=obj.load_stepped,
                      forward_without_equilibrium=len(run.failed))
    return ModulusEstimate(obj.E_full(theta), loads, fit.reg_info, params, run.history, rms,
                           obj.n_forward, obj.n_adjoint, time.perf_counter() - run.t_start,
                           mask=problem.mask.copy(), noise_mm=fit.noise_mm,
                           converged=converged, solver=solver)
