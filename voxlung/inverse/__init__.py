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
soft). On the quick phantom (1.25 mm mechanical truth, 5 mm inverse lattice, measured with
``benchmarks/bench_inverse.py``) the median relative error is 6–9 % in the middle and apical
thirds and 28–35 % in the basal third with the partial-volume weight (10.2–10.5 % overall);
:func:`relative_weight`, which makes the small motions count, brings it to 5–7 %, 20–25 % and
8.2–8.6 % overall.

**Scale.** Displacements fix E only relative to the loads: doubling every load doubles E*.
The estimate is reported with the loads it assumes (:attr:`ModulusEstimate.loads`), and a
problem without a load is refused (:class:`NoLoadError`).

**Large deformation.** ``kinematics="nonlinear"`` (:class:`NonlinearModulusObjective`) puts
the total-Lagrangian St Venant–Kirchhoff model in place of ``A(E) x = b``: each evaluation is a
Newton solve from the last equilibrium, the adjoint one CG solve on its tangent, and the
gradient ``−E_e λ_eᵀ f_e(u)`` (:func:`voxlung.kernels.svk.svk_sensitivity`). A line-search
trial so far out that the model has no equilibrium is rejected (a misfit far above any
reachable one) and the line search backtracks. Measured on 536 lung voxels with data from a
nonlinear solve on the 2× finer lattice (9 mm peak, 1.2–1.7 mm from the linear answer): median
error 7 % (gradient + nodule) and 9 % (two regions) in 18–67 s, where the linear inverse on the
same data errs 18 % and 21 % in 2–3 s.

:func:`voxlung.cases.inverse.make_inverse_case` is the one factory of test cases with a known E
whose data come from a finer lattice than the inverse uses (no inverse crime); tests, the
benchmark and the notebook use it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage, optimize

from voxlung import threads as thread_policy
from voxlung.errors import InputError, NonlinearConvergenceError
from voxlung.kernels.hex8 import hex8_apply
from voxlung.kernels.sensitivity import hex8_sensitivity
from voxlung.lattice import corner_mean, scatter_corners
from voxlung.mechanics.element import modal_stiffness
from voxlung.mechanics.problem import MechanicsProblem
from voxlung.mechanics.solvers import SolveInfo, pcg, pcg_with
from voxlung.threads import run_kernel

__all__ = ["ModulusEstimate", "ModulusObjective", "NonlinearModulusObjective", "NoLoadError",
           "make_objective",
           "estimate_modulus", "h1_regulariser", "tv_regulariser",
           "relative_weight", "prolong_modulus",
           "noise_level", "STAGES", "PRIOR_LOG_JUMP"]

STAGES = ("regions", "blocks", "voxels")

#: The prior scale of the jump of log E between face neighbours used by the ``"auto"`` weight
#: rule (:func:`auto_reg_weight`): 0.1 = a 10 % change of E from one voxel to the next.
PRIOR_LOG_JUMP = 0.1


class NoLoadError(InputError):
    """The problem applies no load: displacements alone fix E only up to a scale."""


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
        unit) and how β was chosen.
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
        The data noise level estimated from the target (:func:`noise_level`), mm.
    converged : bool
        Every stage ended by L-BFGS-B's tolerance (not by ``maxiter``).
    solver : dict
        The linear solves: method, rtol, CG iterations in all, preconditioner refreshes, and
        (linear kinematics) ``solve_costs``: the first solve (it builds the preconditioner)
        and the medians of the later forward and adjoint solves — the inverse's inner loop
        (:meth:`ModulusObjective.solve_costs`).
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
                "solver": _jsonable(self.solver)}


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


# =============================================================================== regularisers
def _neighbour_pairs(mask: np.ndarray, spacing_xyz) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Face-neighbour pairs ``(i, j)`` of mask voxels (indices into ``np.flatnonzero(mask)``)
    and their weights ``(h_min / h_axis)²`` (anisotropic spacing)."""
    index = -np.ones(mask.shape, dtype=np.int64)
    index[mask] = np.arange(int(mask.sum()))
    h = np.asarray(spacing_xyz, dtype=np.float64)[::-1]  # (hz, hy, hx) for array axes
    I, J, W = [], [], []
    for ax in range(3):
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[ax], b[ax] = slice(0, -1), slice(1, None)
        both = mask[tuple(a)] & mask[tuple(b)]
        I.append(index[tuple(a)][both])
        J.append(index[tuple(b)][both])
        W.append(np.full(int(both.sum()), (h.min() / h[ax]) ** 2))
    return np.concatenate(I), np.concatenate(J), np.concatenate(W)


def h1_regulariser(theta, pairs) -> tuple[float, np.ndarray]:
    """``R = ½ Σ_(i,j) w_ij (θ_i − θ_j)²`` over face-neighbour pairs, and ``∂R/∂θ``."""
    i, j, w = pairs
    d = theta[i] - theta[j]
    g = np.zeros_like(theta)
    wd = w * d
    np.add.at(g, i, wd)
    np.subtract.at(g, j, wd)
    return 0.5 * float(np.dot(wd, d)), g


def tv_regulariser(theta, pairs, eps: float = 0.02) -> tuple[float, np.ndarray]:
    """Smoothed anisotropic total variation ``R = Σ_(i,j) w_ij (√((θ_i − θ_j)² + ε²) − ε)``
    (ε in log E: jumps well above ε cost their size, not its square), and ``∂R/∂θ``."""
    i, j, w = pairs
    d = theta[i] - theta[j]
    s = np.sqrt(d * d + eps * eps)
    g = np.zeros_like(theta)
    wd = w * d / s
    np.add.at(g, i, wd)
    np.subtract.at(g, j, wd)
    return float(np.sum(w * (s - eps))), g


_REGULARISERS = {"h1": h1_regulariser, "tv": tv_regulariser}


def noise_level(u, mask) -> float:
    """Noise level of a displacement field (mm): the robust spread of its discrete Laplacian.

    White noise of standard deviation σ per component gives a 7-point Laplacian of standard
    deviation ``√42 σ``; a smooth field contributes little. Returns
    ``1.4826 · MAD(Δu) / √42`` over the voxels whose 6 neighbours are all in ``mask``, pooled
    over the components (0 when no voxel qualifies).
    """
    u = np.asarray(u, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    inner = ndimage.binary_erosion(m, border_value=0)
    if not inner.any():
        return 0.0
    lap = -6.0 * u
    for ax in range(3):
        lap = lap + np.roll(u, 1, axis=ax) + np.roll(u, -1, axis=ax)
    v = lap[inner].ravel()
    mad = np.median(np.abs(v - np.median(v)))
    return float(1.4826 * mad / np.sqrt(42.0))


def relative_weight(u_target, weight, *, floor_mm: float = 1.0) -> np.ndarray:
    """A misfit weight that fits every voxel's motion relative to its size:
    ``weight / max(|d|, floor_mm)``.

    The plain misfit is dominated by the voxels that move most (the soft apex moves ~10× the
    stiff base under a pleural pressure); dividing by ``|d|`` makes the small motions of stiff
    tissue count too. ``floor_mm`` (mm) keeps nearly still voxels, whose ``|d|`` is mostly
    noise, from taking over: use at least twice the displacement noise.

    Parameters
    ----------
    u_target : ndarray ``grid.shape + (3,)``, mm
    weight : ndarray ``grid.shape`` (bool or float), e.g. the mask or a confidence map
    floor_mm : float
        > 0, mm.
    """
    if not (np.isfinite(floor_mm) and floor_mm > 0):
        raise InputError(f"floor_mm must be > 0 mm, got {floor_mm!r}")
    mag = np.linalg.norm(np.nan_to_num(np.asarray(u_target, dtype=np.float64)), axis=-1)
    return np.asarray(weight, dtype=np.float64) / np.maximum(mag, float(floor_mm))


def prolong_modulus(E_coarse, factor: int, mask) -> np.ndarray:
    """A modulus on a lattice ``factor`` times coarser
    (:meth:`voxlung.grid.VoxelGrid.downsample`) repeated onto the fine lattice, to start
    :func:`estimate_modulus` there (e.g. a 10 mm estimate starting a ``stages=("voxels",)``
    run on 5 mm). Fine mask voxels whose coarse voxel has no
    modulus get the coarse estimate's geometric mean; 0 outside ``mask``. Pa."""
    Ec = np.asarray(E_coarse, dtype=np.float64)
    f = int(factor)
    mask = np.asarray(mask, dtype=bool)
    if f < 1 or tuple(n * f for n in Ec.shape) != mask.shape:
        raise InputError(f"E_coarse {Ec.shape} times {factor} is not the fine shape "
                         f"{mask.shape}")
    ok = Ec > 0
    if not ok.any():
        raise InputError("E_coarse has no positive modulus")
    E = np.repeat(np.repeat(np.repeat(Ec, f, 0), f, 1), f, 2)
    fill = float(np.exp(np.mean(np.log(Ec[ok]))))
    return np.where(mask, np.where(E > 0, E, fill), 0.0)


# =============================================================================== objective
class ModulusObjective:
    """The misfit ``½ Σ w |u(e^θ) − d|²`` of a problem and a target, with its adjoint gradient.

    Holds the discretised system and one :class:`~voxlung.mechanics.solvers.LinearSolver`
    (preconditioner refreshed for each new E, shared by the forward and the adjoint solve) and
    the last solutions (warm starts). ``θ`` is ``log E`` (E in Pa) on the mask voxels, in the
    order of ``np.flatnonzero(problem.mask)``.

    Parameters
    ----------
    problem : MechanicsProblem
    u_target : ndarray ``grid.shape + (3,)``, mm, LPS
    weight : ndarray ``grid.shape``, optional
        Non-negative misfit weight per voxel (default: 1 on the mask).
    method : str
        Preconditioner of the solves (``"gmg"``).
    rtol : float
        Relative residual of every linear solve.
    """

    def __init__(self, problem: MechanicsProblem, u_target, weight=None, *,
                 method: str = "gmg", rtol: float = 1e-8, maxiter: int = 1000):
        self.problem = problem
        self.rtol, self.maxiter = float(rtol), int(maxiter)
        self.system = problem.discretise()
        s = self.system
        self.solver = s.solver(method)
        self._vs = tuple(slice(a, b) for a, b in zip(s.offset, s.stop, strict=True))
        self.mask_c = s.mask  # cropped mask
        self.n = int(self.mask_c.sum())
        d = np.asarray(u_target, dtype=np.float64)[self._vs]
        self.d = d[self.mask_c]  # (n, 3) world mm
        w = np.ones(problem.grid.shape) if weight is None else np.asarray(weight, float)
        self.w = w[self._vs][self.mask_c]
        self.w_sum = float(self.w.sum())
        self.direction = np.asarray(problem.grid.direction, dtype=np.float64)
        self.to_mm = 1.0 / s.units.length_per_mm
        self.stress_per_pa = s.units.stress_per_pa
        self.rows, self.cols, self.vals = modal_stiffness(s.operator.K_ref)
        self._x = None
        self._lam = None
        self.n_forward = 0
        self.n_adjoint = 0
        self.last_info = None
        self._fresh_its = None
        self.n_refresh = 0
        self.cg_iterations = 0
        #: one record per linear solve: ``kind`` ("forward" / "adjoint"), ``iterations``,
        #: ``seconds`` (CG, any preconditioner refresh and, for a forward solve, the new E's
        #: system: ``system_s``), ``refresh_s``, ``warm`` (x0 given)
        self.solve_log: list[dict] = []
        #: start each solve from the best multiple of the last solution (zero when that
        #: multiple is ≤ 0): :func:`~voxlung.mechanics.solvers.pcg`'s ``guard_x0``
        self.guard_warm_start = True

    # ---------------------------------------------------------------- pieces
    def E_full(self, theta) -> np.ndarray:
        """E on the whole grid (Pa): ``exp(θ)`` on the mask, the problem's E elsewhere."""
        E = np.array(self.problem.E, dtype=np.float64)
        Ec = E[self._vs]
        Ec[self.mask_c] = np.exp(theta)
        return E

    def theta_of(self, E) -> np.ndarray:
        """``log E`` on the mask voxels (the parameter vector) from a grid-shaped E."""
        return np.log(np.asarray(E, dtype=np.float64)[self._vs][self.mask_c])

    def _C(self, x) -> np.ndarray:
        """Voxel-centre displacement (n, 3) world mm of a nodal kernel-unit field."""
        c = corner_mean(x)[self.mask_c]  # lattice components, kernel length
        return (c @ self.direction.T) * self.to_mm

    def _Ct(self, y) -> np.ndarray:
        """Adjoint of :meth:`_C`: (n, 3) → nodal field."""
        v = np.zeros(self.mask_c.shape + (3,))
        v[self.mask_c] = (np.asarray(y) @ self.direction) * self.to_mm / 8.0
        return scatter_corners(v)

    def _system(self, theta):
        return self.system.with_E(self.E_full(theta))

    def _solve(self, sys_, b, x0, kind: str = "forward"):
        """Solve ``A(E) x = b`` by CG with the held preconditioner, refreshed lazily.

        The preconditioner built for an earlier E stays SPD, so CG still converges with it,
        only in more iterations; it is refreshed (``LinearSolver.update``) when a solve needs
        more than ``max(2 n₀, n₀ + 10)`` iterations, ``n₀`` the count right after the last
        refresh (and on the first solve). Each solve appends its cost to :attr:`solve_log`."""
        t0 = time.perf_counter()
        op = sys_.operator
        b = np.asarray(b, dtype=np.float64).reshape(op.shape) * op.free
        warm = x0 is not None
        x0 = None if x0 is None else x0 * op.free
        its = 0
        if self._fresh_its is not None:
            limit = max(2 * self._fresh_its, self._fresh_its + 10)
            x, info = pcg_with(op, self.solver.preconditioner, b, x0=x0,
                               rtol=self.rtol, maxiter=min(limit, self.maxiter),
                               info=SolveInfo(self.solver.method), raise_on_failure=False,
                               guard_x0=self.guard_warm_start)
            warm = info.warm_start
            its = info.iterations
            if info.converged:
                self.last_info = info
                self.cg_iterations += info.iterations
                self._log(kind, its, t0, 0.0, warm)
                return x * op.free
            x0 = x  # continue from there after the refresh
        t_ref = time.perf_counter()
        self.solver.update(sys_)
        refresh_s = time.perf_counter() - t_ref
        self.n_refresh += 1
        x, info = pcg_with(op, self.solver.preconditioner, b, x0=x0,
                           rtol=self.rtol, maxiter=self.maxiter,
                           info=SolveInfo(self.solver.method), guard_x0=self.guard_warm_start)
        warm = warm and info.warm_start
        self._fresh_its = max(info.iterations, 1)
        self.last_info = info
        self.cg_iterations += info.iterations
        # the first solve builds the preconditioner (on first access above): counted in it
        self._log(kind, its + info.iterations, t0, refresh_s, warm)
        return x * op.free

    def _log(self, kind, its, t0, refresh_s, warm) -> None:
        self.solve_log.append({"kind": kind, "iterations": int(its),
                               "seconds": time.perf_counter() - t0,
                               "refresh_s": float(refresh_s), "warm": bool(warm)})

    def solve_costs(self) -> dict:
        """Medians of :attr:`solve_log` per kind, the first solve (which builds the
        preconditioner) apart: ``{"first": {...}, "forward": {...}, "adjoint": {...}}``,
        each with ``n``, ``median_s``, ``median_iterations``, ``refreshes`` and
        ``warm_starts`` (solves that started from a positive multiple of the last solution;
        the others started from zero: the last solution pointed away)."""
        out = {}
        if self.solve_log:
            f = self.solve_log[0]
            out["first"] = {"kind": f["kind"], "seconds": f["seconds"],
                            "iterations": f["iterations"]}
        for kind in ("forward", "adjoint"):
            rows = [r for r in self.solve_log[1:] if r["kind"] == kind]
            if rows:
                out[kind] = {"n": len(rows),
                             "median_s": float(np.median([r["seconds"] for r in rows])),
                             "median_iterations": float(np.median([r["iterations"]
                                                                   for r in rows])),
                             "refreshes": sum(r["refresh_s"] > 0 for r in rows),
                             "warm_starts": sum(r["warm"] for r in rows)}
        return out

    def _total(self, sys_, x):
        return x if sys_.prescribed is None else x + sys_.prescribed

    def forward(self, theta) -> tuple[np.ndarray, object]:
        """Voxel-centre displacement (n, 3) mm at ``θ`` and the system (one solve)."""
        t0 = time.perf_counter()
        sys_ = self._system(theta)
        t_sys = time.perf_counter() - t0
        x = self._solve(sys_, sys_.rhs, self._x)
        self.solve_log[-1]["seconds"] += t_sys  # the new E's system belongs to the forward
        self.solve_log[-1]["system_s"] = t_sys
        self._x = x
        self.n_forward += 1
        return self._C(self._total(sys_, x)), sys_

    def displacement(self, theta) -> np.ndarray:
        """The model's voxel-centre displacement on the grid, ``grid.shape + (3,)``, mm."""
        u, _ = self.forward(theta)
        out = np.zeros(self.problem.grid.shape + (3,))
        oc = out[self._vs]
        oc[self.mask_c] = u
        return out

    def _sensitivity(self, sys_, lam, u_tot) -> np.ndarray:
        """``−E_e λ_eᵀ K⁰ u_e`` on the mask voxels: ∂(λᵀ b − λᵀ A u)/∂θ."""
        Ek = sys_.operator.E
        g = np.empty(Ek.shape)
        args = (np.ascontiguousarray(lam), np.ascontiguousarray(u_tot), Ek, self.rows,
                self.cols, self.vals, g)
        run_kernel(hex8_sensitivity, lam.size, *args)
        return -(Ek * g)[self.mask_c]

    def misfit(self, theta) -> tuple[float, np.ndarray, float]:
        """``(J, ∂J/∂θ, rms)``: misfit (mm²), its gradient (n,) and the weighted RMS (mm).
        One forward and one adjoint solve."""
        u, sys_ = self.forward(theta)
        r = u - self.d
        wr = self.w[:, None] * r
        J = 0.5 * float(np.sum(wr * r))
        b = self._Ct(wr) * sys_.operator.free
        lam = self._adjoint_solve(sys_, b, self._lam)
        self._lam = lam
        self.n_adjoint += 1
        g = self._gradient(sys_, lam)
        rms = float(np.sqrt(2.0 * J / self.w_sum))
        return J, g, rms

    # the three model-specific pieces (the nonlinear objective overrides them)
    def _adjoint_solve(self, sys_, b, x0) -> np.ndarray:
        """``A(E)ᵀ λ = b`` (``A`` symmetric: the forward solve's operator)."""
        return self._solve(sys_, b, x0, kind="adjoint")

    def _gradient(self, sys_, lam) -> np.ndarray:
        """``−λᵀ ∂R/∂θ`` on the mask voxels at the last forward state."""
        return self._sensitivity(sys_, lam, self._total(sys_, self._x))

    def _dR(self, sys_, dtheta) -> np.ndarray:
        """``(∂R/∂θ) δθ`` at the last forward state (nodal, kernel force, unconstrained)."""
        op = sys_.operator
        dA_u = np.empty(op.shape)  # raw kernel: δE may be negative (with_E would drop it)
        hex8_apply(np.ascontiguousarray(self._total(sys_, self._x)),
                   op.E * _on_box(dtheta, self.mask_c), self.rows, self.cols, self.vals, dA_u)
        return dA_u

    # ------------------------------------------------------ linearisation (tests)
    def linearised(self, theta, dtheta) -> np.ndarray:
        """``δu = (∂u/∂θ) δθ`` (n, 3) mm: ``A δx = −(∂A/∂θ · δθ) u``."""
        _, sys_ = self.forward(theta)
        dx = self._adjoint_solve(sys_, -self._dR(sys_, dtheta) * sys_.operator.free, None)
        return self._C(dx)

    def adjoint(self, theta, y) -> np.ndarray:
        """``(∂u/∂θ)ᵀ y`` (n,) for ``y`` (n, 3) mm."""
        _, sys_ = self.forward(theta)
        lam = self._adjoint_solve(sys_, self._Ct(y) * sys_.operator.free, None)
        return self._gradient(sys_, lam)


class NonlinearModulusObjective(ModulusObjective):
    """:class:`ModulusObjective` with a large-deformation forward model (total-Lagrangian
    St Venant–Kirchhoff, :mod:`voxlung.mechanics.nonlinear`).

    The forward model is the equilibrium ``R(u; θ) = f_int(u; e^θ) + S u − f_ext(u) = 0`` on
    the free DOFs (``f_ext`` the pleural pressure — a follower load on the deformed pleura by
    default, as the scene engine's nonlinear cycle applies it — plus the dead body force),
    solved by Newton with line search from the previous evaluation's equilibrium (load
    stepping from rest when that fails). The internal force is linear in E,
    ``f_int(u; E) = Σ_e E_e f_e(u)``, so with the tangent ``K_T = ∂R/∂u`` at the solution::

        K_Tᵀ λ = Cᵀ W (C u − d),        ∂J/∂θ_e = −E_e λ_eᵀ f_e(u)

    (:func:`voxlung.kernels.svk.svk_sensitivity`). ``K_T`` is symmetric (the SVK Hessian plus
    springs, and the follower load stiffness of a uniform pressure on a closed surface), so
    the adjoint is one CG solve on the forward's last tangent, preconditioned by the linear
    multigrid of the current E (refreshed for every forward evaluation).

    Parameters
    ----------
    problem, u_target, weight, method, rtol, maxiter
        As :class:`ModulusObjective`; ``rtol`` is the adjoint's CG tolerance.
    pressure : {"follower", "dead"}
        How the pleural pressure acts (see :func:`~voxlung.mechanics.nonlinear.solve_nonlinear`).
    newton_rtol : float
        Newton tolerance of every forward solve (relative residual).
    max_newton : int
        Newton iterations per attempt before the load is stepped from rest.
    """

    def __init__(self, problem: MechanicsProblem, u_target, weight=None, *,
                 method: str = "gmg", rtol: float = 1e-8, maxiter: int = 1000,
                 pressure: str = "follower", newton_rtol: float = 1e-10, max_newton: int = 12):
        from voxlung.mechanics.nonlinear import FollowerPressure, SVKOperator

        if pressure not in ("follower", "dead"):
            raise InputError(f"pressure must be 'follower' or 'dead', got {pressure!r}")
        super().__init__(problem, u_target, weight, method=method, rtol=rtol, maxiter=maxiter)
        self.pressure = pressure
        self.newton_rtol, self.max_newton = float(newton_rtol), int(max_newton)
        fol = FollowerPressure(self.system) if pressure == "follower" else None
        self.follower = None if fol is None or fol.empty else fol
        self._svk_cls = SVKOperator
        self._svk = None
        self._newton = None
        self._u = None
        self.newton_iterations = 0
        self.load_stepped = 0

    def _refresh(self, sys_):
        from voxlung.mechanics.nonlinear import NewtonSolver

        self.solver.update(sys_)
        self.n_refresh += 1
        self._svk = self._svk_cls(sys_.operator)
        self._newton = NewtonSolver(sys_, self._svk, self.solver.preconditioner,
                               rtol=self.newton_rtol, max_newton=self.max_newton,
                               cg_maxiter=self.maxiter, follower=self.follower)
        return self._newton

    def forward(self, theta, *, from_rest: bool = False) -> tuple[np.ndarray, object]:
        """Voxel-centre displacement (n, 3) mm at ``θ`` and the system (one Newton solve).

        Newton starts from the last equilibrium. When that fails, the load is carried from
        rest with adaptive steps only on the first solve or with ``from_rest``; otherwise
        :class:`~voxlung.errors.NonlinearConvergenceError` is raised at once (a line-search
        trial far from the last iterate: the optimiser then backtracks, see
        :func:`estimate_modulus`), which costs one Newton attempt instead of a load path."""
        from voxlung.mechanics.nonlinear import follow_load

        sys_ = self._system(theta)
        newton = self._refresh(sys_)
        first = self._x is None
        x0 = np.zeros(sys_.operator.shape) if first else self._x
        if not first:  # from a nearby equilibrium Newton converges in a few steps, or not
            newton.max_newton = min(self.max_newton, WARM_NEWTON)
        x, rec = newton.solve(x0, 1.0, 1.0)
        newton.max_newton = self.max_newton
        attempts = [rec]
        if not rec.converged and not (first or from_rest):
            self.newton_iterations += rec.newton_iterations
            self.cg_iterations += int(sum(rec.cg_iterations))
            raise NonlinearConvergenceError(
                f"no equilibrium reached from the last one ({rec.reason})", rec.residuals,
                attempts=(rec,))
        if not rec.converged:  # carry the load from rest
            self.load_stepped += 1
            x, t, why = follow_load(newton, np.zeros(sys_.operator.shape), auto=True, dt=1.0,
                                min_step=1.0 / 256, max_steps=200, steps=[],
                                attempts=attempts)
            if why:
                raise NonlinearConvergenceError(
                    f"the nonlinear forward model of the inverse did not converge ({why}) at a "
                    f"modulus between {float(np.exp(theta.min())):.3g} and "
                    f"{float(np.exp(theta.max())):.3g} Pa: the load is too large for these "
                    "moduli (St Venant–Kirchhoff has a limit point). Narrow bounds_pa, start "
                    "from a stiffer init, or use kinematics='linear'",
                    [r for s_ in attempts for r in s_.residuals], load_factor=t,
                    attempts=tuple(attempts))
        self.newton_iterations += sum(s_.newton_iterations for s_ in attempts)
        self.cg_iterations += int(sum(sum(s_.cg_iterations) for s_ in attempts))
        self._x = x
        self._u = newton.displacement(x, 1.0)
        self.n_forward += 1
        return self._C(self._u), sys_

    def _adjoint_solve(self, sys_, b, x0) -> np.ndarray:
        """CG on the tangent ``K_T(u)`` at the last forward solution (symmetric)."""
        svk, fol, free, u = self._svk, self.follower, sys_.operator.free, self._u

        def apply_A(v, out):
            svk.tangent(u, v, out)
            if fol is not None:
                out -= fol.tangent(u, v)
            out *= free
            return out

        b = np.asarray(b, dtype=np.float64).reshape(u.shape) * free
        x, info = pcg(apply_A, b, self.solver.preconditioner.apply,
                      x0=None if x0 is None else x0 * free, rtol=self.rtol,
                      maxiter=self.maxiter, info=SolveInfo("svk-tangent"))
        self.last_info = info
        self.cg_iterations += info.iterations
        return x * free

    def _gradient(self, sys_, lam) -> np.ndarray:
        from voxlung.kernels.svk import svk_sensitivity

        svk = self._svk
        g = np.empty(svk.E.shape)
        svk._run(svk_sensitivity, np.ascontiguousarray(lam), np.ascontiguousarray(self._u),
                 svk.E, svk.lam1, svk.mu1, svk.G, svk.wmu, svk.wlam, g)
        return -(svk.E * g)[self.mask_c]

    def _dR(self, sys_, dtheta) -> np.ndarray:
        from voxlung.kernels.svk import svk_force

        svk = self._svk
        out = np.empty(svk.shape)  # f_int is linear in E: (∂R/∂θ) δθ = f_int(u; E δθ)
        svk._run(svk_force, np.ascontiguousarray(self._u), svk.E * _on_box(dtheta, self.mask_c),
                 svk.lam1, svk.mu1, svk.G, svk.wmu, svk.wlam, out)
        return out


def _on_box(values, mask):
    out = np.zeros(mask.shape)
    out[mask] = values
    return out


# =============================================================================== stages
def _groups_regions(labels_c: np.ndarray, mask_c: np.ndarray) -> np.ndarray:
    _, inv = np.unique(labels_c[mask_c], return_inverse=True)
    return inv.astype(np.int64).ravel()


def _groups_blocks(labels_c: np.ndarray, mask_c: np.ndarray, k: int) -> np.ndarray:
    idx = np.argwhere(mask_c) // k
    keys = np.column_stack([labels_c[mask_c].astype(np.int64), idx])
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    return inv.astype(np.int64).ravel()


def _stage_list(stages, block) -> list[tuple[str, int | None]]:
    if isinstance(stages, str):
        stages = (stages,)
    ks = list(block) if isinstance(block, (list, tuple)) else [block]
    out = []
    for s in stages:
        if s not in STAGES:
            raise InputError(f"stages must be drawn from {STAGES}, got {s!r}")
        if s == "blocks":
            for k in ks:
                if isinstance(k, bool) or int(k) != k or int(k) < 1:
                    raise InputError(f"block must be an integer >= 1 (voxels per block edge), "
                                     f"got {k!r}")
                out.append((s, int(k)))
        else:
            out.append((s, None))
    if not out:
        raise InputError("stages is empty: name at least one of 'regions', 'blocks', 'voxels'")
    return out


# =============================================================================== checks
def _check_inputs(problem, u_target, weight, init, bounds_pa, regions):
    if not isinstance(problem, MechanicsProblem):
        raise InputError(f"problem must be a MechanicsProblem, got {type(problem).__name__}")
    shape = problem.grid.shape
    mask = problem.mask
    u = np.asarray(u_target, dtype=np.float64) if not isinstance(u_target, np.ndarray) \
        else u_target.astype(np.float64, copy=False)
    if u.shape != shape + (3,):
        raise InputError(f"u_target has shape {u.shape}; expected {shape + (3,)} (the "
                         "voxel-centre displacement on the problem's grid, mm, LPS components "
                         "x, y, z last): resample the displacement field onto the mask's grid")
    bad = ~np.isfinite(u[mask])
    if bad.any():
        raise InputError(f"u_target has {int(bad.any(axis=-1).sum())} voxels with NaN/inf "
                         "inside the mask; fill them or exclude them with weight=0 and a "
                         "finite value")
    if weight is None:
        w = mask.astype(np.float64)
    else:
        w = np.asarray(weight)
        if w.shape != shape:
            raise InputError(f"weight has shape {w.shape}; expected the grid shape {shape}")
        w = w.astype(np.float64)
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise InputError("weight must be finite and >= 0 (a bool mask or per-voxel "
                             "weights of the misfit)")
        w = np.where(mask, w, 0.0)
    if not np.any(w > 0):
        raise InputError("weight is zero on every voxel of the mask: there is no data to fit; "
                         "give weight > 0 where the displacement is known")
    lo, hi = _check_bounds(bounds_pa)
    if init is None:
        E0 = np.array(problem.E, dtype=np.float64)
    else:
        try:
            E0 = np.asarray(init, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError("init must be a number or an array of the grid shape (Pa)") \
                from None
        if E0.ndim == 0:
            E0 = np.full(shape, float(E0))
        elif E0.shape != shape:
            raise InputError(f"init has shape {E0.shape}; expected a number or {shape} (Pa)")
        E0 = np.array(E0)
    Em = E0[mask]
    if not np.all(np.isfinite(Em)) or np.any(Em <= 0):
        raise InputError("init must be a finite modulus > 0 Pa inside the mask (the "
                         "estimate works on log E)")
    if regions is not None:
        lab = np.asarray(regions)
        if lab.shape != shape:
            raise InputError(f"regions has shape {lab.shape}; expected a label array of the "
                             f"grid shape {shape}")
        if not np.issubdtype(lab.dtype, np.integer) and lab.dtype != bool:
            if not np.all(np.isfinite(lab)) or np.any(lab != np.round(lab)):
                raise InputError("regions must hold integer labels")
        lab = lab.astype(np.int64)
    else:
        lab, _ = ndimage.label(mask)
    return u, w, E0, (lo, hi), lab


def _check_bounds(bounds_pa):
    try:
        lo, hi = (float(v) for v in bounds_pa)
    except (TypeError, ValueError):
        raise InputError(f"bounds_pa must be a pair (low, high) in Pa, got {bounds_pa!r}") \
            from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        raise InputError(f"bounds_pa must satisfy 0 < low < high < inf (Pa), got {bounds_pa!r}")
    return lo, hi


def _check_load(objective: ModulusObjective) -> None:
    s = objective.system
    if not np.any(s.load):
        what = ("only prescribed displacements" if s.prescribed is not None else
                "no pressure, no gravity, no body force and no nodal force")
        raise NoLoadError(
            f"the problem applies {what}: displacements alone fix E only up to a scale "
            "(E and 2E move alike under prescribed displacements; with no force nothing moves). "
            "Give the load the motion answers to — the pleural pressure change "
            "(pleural_pressure=, Pa) and/or gravity with a density — so that E is fixed "
            "relative to it")


def auto_reg_weight(noise_mm: float, data_rms_mm: float, *,
                    prior_log_jump: float = PRIOR_LOG_JUMP) -> tuple[float, str]:
    """The ``"auto"`` H¹/TV weight: ``β = σ² / s²`` (a MAP weight).

    With Gaussian data noise σ per component and Gaussian increments of log E between face
    neighbours of scale ``s`` (:data:`PRIOR_LOG_JUMP`), the negative log posterior is
    ``(1/σ²) [½ Σ w |u − d|² + (σ²/s²) · ½ Σ (θ_i − θ_j)²]``. σ is the target's noise level
    (:func:`noise_level`) floored at 1 % of the data's RMS (the discretisation error of a
    model fitted to data from another lattice: noiseless data still need some smoothing).
    """
    sigma = max(float(noise_mm), 0.01 * float(data_rms_mm))
    beta = sigma ** 2 / prior_log_jump ** 2
    rule = (f"MAP: beta = sigma^2 / s^2 with sigma = max(noise estimate {noise_mm:.3g} mm, "
            f"1 % of the data RMS {data_rms_mm:.3g} mm) = {sigma:.3g} mm and s = "
            f"{prior_log_jump:g} (prior log-E jump between neighbours)")
    return beta, rule


# =============================================================================== driver
def estimate_modulus(problem: MechanicsProblem, u_target, *, weight=None, regions=None,
                     stages: Sequence[str] = STAGES, block: int | Sequence[int] = 4,
                     init=None, bounds_pa=(1.0, 1e6), regularisation: str = "h1",
                     reg_weight: float | str = "auto", maxiter: int = 30, rtol: float = 1e-8,
                     method: str = "gmg", tv_eps: float = 0.02,
                     progress: bool | Callable = False,
                     blas_threads: int | None = 1, threads: int | None = None,
                     ftol: float = 1e-10, kinematics: str = "linear",
                     pressure: str = "follower") -> ModulusEstimate:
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
    stages : sequence of {"regions", "blocks", "voxels"}
        The parameter grids, run in order, each started from the previous estimate.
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
    reg_weight : float or "auto"
        β (mm², the misfit's unit); ``"auto"``: :func:`auto_reg_weight` (reported with its
        rule in :attr:`ModulusEstimate.regularisation`).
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
        ``maxiter`` in practice; 1e-6 ends a stage that has stalled (the demo: the regions
        stage stops after ~9 of its 20 iterations, its misfit unchanged to 4 digits).
    progress : bool or callable
        A tqdm bar per stage (iterations, misfit), or ``progress(record)`` called with each
        history record.
    blas_threads : int or None
        OpenBLAS threads while the estimate runs (restored after; None: leave them). One is
        fastest for CG on these systems on a loaded machine
        (see :func:`voxlung.threads.blas_threads`).
    threads : int or None
        numba threads of the kernels while the estimate runs (restored after; None: numba's
        setting). On a machine whose cores are busy with other work, 1 can be much faster
        than 2 (a parallel product waits for its descheduled partner thread).
    kinematics : {"linear", "nonlinear"}
        The forward model: small-strain elasticity (one CG solve per evaluation) or
        large-deformation St Venant–Kirchhoff (:class:`NonlinearModulusObjective`: a Newton
        solve warm-started from the last equilibrium, the adjoint on its tangent). For a
        scene whose ``nonlinear_geometry`` effect is on; each evaluation costs a few linear
        solves more (measured on the 5-mm test lungs: see ``tests/test_inverse_nonlinear.py``).
    pressure : {"follower", "dead"}
        ``kinematics="nonlinear"`` only: the pleural pressure on the deformed pleura
        (default, as the scene's nonlinear cycle) or on the reference faces.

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
                         ftol=ftol, kinematics=kinematics, pressure=pressure)


KINEMATICS = ("linear", "nonlinear")

#: the (normalised) objective reported for a line-search trial whose nonlinear forward model
#: has no equilibrium: 100× the misfit of no motion at all, so the trial is rejected
_FAILED_OBJECTIVE = 100.0
#: Newton iterations allowed from the last equilibrium before a trial counts as having none
#: (quadratic convergence from a nearby state takes 3–5 at the inverse's tolerance)
WARM_NEWTON = 6
#: such trials tolerated per estimate before the error is raised
MAX_FAILED_FORWARD = 25


def make_objective(problem: MechanicsProblem, u_target, weight=None, *,
                   kinematics: str = "linear", pressure: str = "follower", method: str = "gmg",
                   rtol: float = 1e-8) -> ModulusObjective:
    """The misfit objective of a problem for a forward model: :class:`ModulusObjective`
    (``"linear"``) or :class:`NonlinearModulusObjective` (``"nonlinear"``)."""
    if kinematics not in KINEMATICS:
        raise InputError(f"kinematics must be one of {KINEMATICS}, got {kinematics!r}")
    if kinematics == "linear":
        return ModulusObjective(problem, u_target, weight, method=method, rtol=rtol)
    return NonlinearModulusObjective(problem, u_target, weight, method=method, rtol=rtol,
                                     pressure=pressure)


def _estimate(problem, u_target, *, weight, regions, stages, block, init, bounds_pa,
              regularisation, reg_weight, maxiter, rtol, method, tv_eps, progress, ftol,
              kinematics, pressure):
    t_start = time.perf_counter()
    if not (math.isfinite(ftol) and 0 < ftol < 1):
        raise InputError(f"ftol must be a number in (0, 1), got {ftol!r}")
    if kinematics not in KINEMATICS:
        raise InputError(f"kinematics must be one of {KINEMATICS}, got {kinematics!r}")
    if pressure not in ("follower", "dead"):
        raise InputError(f"pressure must be 'follower' or 'dead', got {pressure!r}")
    u, w, E0, (lo, hi), labels = _check_inputs(problem, u_target, weight, init, bounds_pa,
                                               regions)
    plan = _stage_list(stages, block)
    if regularisation not in _REGULARISERS:
        raise InputError(f"regularisation must be one of {tuple(_REGULARISERS)}, got "
                         f"{regularisation!r}")
    if not (isinstance(reg_weight, str) and reg_weight == "auto"):
        try:
            beta = float(reg_weight)
        except (TypeError, ValueError):
            raise InputError(f"reg_weight must be a number >= 0 or 'auto', got "
                             f"{reg_weight!r}") from None
        if not (np.isfinite(beta) and beta >= 0):
            raise InputError(f"reg_weight must be a finite number >= 0 or 'auto', got "
                             f"{reg_weight!r}")
    if isinstance(maxiter, bool) or int(maxiter) != maxiter or int(maxiter) < 1:
        raise InputError(f"maxiter must be an integer >= 1, got {maxiter!r}")
    if not (0.0 < float(rtol) < 1.0):
        raise InputError(f"rtol must be in (0, 1), got {rtol!r}")

    obj = make_objective(problem, u, w, kinematics=kinematics, pressure=pressure, method=method,
                         rtol=rtol)
    _check_load(obj)
    mask_c = obj.mask_c
    labels_c = labels[obj._vs]
    pairs = _neighbour_pairs(mask_c, problem.grid.spacing)
    reg_fn = _REGULARISERS[regularisation]
    noise = noise_level(u, problem.mask)
    data_rms = float(np.sqrt(np.sum(obj.w[:, None] * obj.d ** 2) / obj.w_sum))
    if isinstance(reg_weight, str):
        beta, rule = auto_reg_weight(noise, data_rms)
    else:
        rule = "given"
    reg_info = {"kind": regularisation, "weight": beta, "rule": rule,
                "on": "log E over face-neighbour voxel pairs, weight (h_min/h_axis)^2",
                "stages": [s for s, _ in plan if s != "regions"]}
    if regularisation == "tv":
        reg_info["eps"] = tv_eps
    J_scale = max(0.5 * float(np.sum(obj.w[:, None] * obj.d ** 2)), 1e-300)

    theta = np.clip(obj.theta_of(np.where(problem.mask, E0, 1.0)), np.log(lo), np.log(hi))
    history: list[dict] = []
    params: list[dict] = []
    failed: list[float] = []  # nonlinear forward solves that found no equilibrium
    converged = True
    for stage, k in plan:
        if stage == "regions":
            groups = _groups_regions(labels_c, mask_c)
        elif stage == "blocks":
            groups = _groups_blocks(labels_c, mask_c, k)
        else:
            groups = np.arange(obj.n, dtype=np.int64)
        ng = int(groups.max()) + 1
        counts = np.bincount(groups, minlength=ng).astype(np.float64)
        phi0 = np.bincount(groups, weights=theta, minlength=ng) / counts  # log-mean per group
        b_s = 0.0 if stage == "regions" else beta
        cache: dict = {}
        t_stage = time.perf_counter()
        n0 = obj.n_forward + obj.n_adjoint

        def fun(phi, groups=groups, ng=ng, b_s=b_s, cache=cache):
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
                failed.append(float(np.exp(th.min())))
                if len(failed) > MAX_FAILED_FORWARD:
                    raise
                return _FAILED_OBJECTIVE, np.zeros_like(phi)
            R, gR = reg_fn(th, pairs, tv_eps) if regularisation == "tv" else reg_fn(th, pairs)
            total = J + b_s * R
            gt = g + b_s * gR
            gphi = np.bincount(groups, weights=gt, minlength=ng)
            cache["last"] = (phi.copy(), total, J, R, rms, float(np.linalg.norm(gphi)))
            return total / J_scale, gphi / J_scale

        bar = None
        if progress is True:
            from tqdm.auto import tqdm

            desc = f"inverse E: {stage}" + (f" k={k}" if k else "") + f" ({ng} parameters)"
            bar = tqdm(total=int(maxiter), desc=desc, unit="it")

        def record(phi, stage=stage, k=k, cache=cache, t_stage=t_stage, bar=bar):
            _, total, J, R, rms, gn = cache["last"]
            cache["it"] = cache.get("it", 0) + 1
            rec = {"stage": stage if k is None else f"{stage}:{k}",
                   "iteration": cache["it"], "objective": total, "misfit": J,
                   "misfit_rms_mm": rms, "regulariser": R, "grad_norm": gn,
                   "n_solves": obj.n_forward + obj.n_adjoint,
                   "time_s": time.perf_counter() - t_start}
            history.append(rec)
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"misfit {rms:.3f} mm", refresh=False)
            elif callable(progress):
                progress(rec)

        try:
            res = optimize.minimize(fun, phi0, jac=True, method="L-BFGS-B",
                                    bounds=[(np.log(lo), np.log(hi))] * ng, callback=record,
                                    options={"maxiter": int(maxiter), "ftol": float(ftol),
                                             "gtol": 1e-9, "maxcor": 20})
        finally:
            if bar is not None:
                bar.close()
        theta = res.x[groups]
        converged = converged and bool(res.success)
        last = cache.get("last")
        params.append({"kind": stage, **({"k": k} if k else {}), "n": ng,
                       "iterations": int(res.nit), "evaluations": int(res.nfev),
                       "solves": obj.n_forward + obj.n_adjoint - n0,
                       "misfit_rms_mm": None if last is None else last[4],
                       "regularised": b_s > 0, "message": str(res.message),
                       "success": bool(res.success), "time_s": time.perf_counter() - t_stage})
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
                      forward_without_equilibrium=len(failed))
    return ModulusEstimate(obj.E_full(theta), loads, reg_info, params, history, rms,
                           obj.n_forward, obj.n_adjoint, time.perf_counter() - t_start,
                           mask=problem.mask.copy(), noise_mm=noise, converged=converged,
                           solver=solver)
