"""Preconditioned conjugate gradients with an honest report.

:func:`pcg` records the relative residual ``‖b − A x‖ / ‖b‖`` of every
iteration, stops at ``rtol`` or ``maxiter``, and raises
:class:`~voxlung.errors.ConvergenceError` (with the history) when it did not
converge, when the preconditioner is not positive definite, or when a NaN
appears — never a silent wrong answer.

:class:`LinearSolver` is the solver object: it holds one preconditioner of the registry in
:mod:`voxlung.mechanics.preconditioners` (``"gmg"``, ``"amg"``, ``"jacobi"``, ``"direct"``),
built on the first solve and re-used by every later one (several right-hand sides, warm
starts); :meth:`LinearSolver.update` follows a new operator on the same lattice (another E).
Every method, ``"direct"`` included, runs through :func:`pcg`, so every result carries a
computed residual checked against ``rtol``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from voxlung.errors import ConvergenceError, InputError
from voxlung.kernels import pair as _pair
from voxlung.kernels import vector as _v
from voxlung.mechanics import preconditioners as _pre
from voxlung.mechanics.operator import ElasticityOperator
from voxlung.mechanics.preconditioners import METHODS, rigid_modes_compressed

__all__ = ["SolveInfo", "LinearSolver", "pcg", "block_pcg2", "solve_operator", "check_tolerances",
           "METHODS", "rigid_modes_compressed", "ENGINES", "REFRESHES", "CG_STORAGES",
           "pcg_with"]


@dataclass
class SolveInfo:
    """What a linear solve did.

    Attributes
    ----------
    method : str
    iterations : int
    converged : bool
    residuals : list of float
        Relative residual ``‖r_k‖ / ‖b‖`` after each iteration (index 0 = start).
    rtol : float
    setup_s, solve_s : float
        Wall-clock seconds for preconditioner setup and for the iterations.
    levels : list of dict
        Multigrid hierarchy (GMG) or AMG level sizes.
    preconditioner_info : dict
        ``describe()`` of the preconditioner (builds, updates, set-up time, options).
    preconditioner : object
        The preconditioner used (pass a :class:`LinearSolver` around to re-use it); None
        in the result of a solve that made and dropped its own solver
        (:meth:`MechanicsProblem.solve <voxlung.mechanics.problem.MechanicsProblem.solve>`).
    failure : str
        Why CG broke down before its tolerance (a NaN, an operator or preconditioner that
        is not positive definite); ``""`` when it converged or ran to ``maxiter``.
    """

    method: str
    iterations: int = 0
    converged: bool = False
    residuals: list[float] = field(default_factory=list)
    rtol: float = 0.0
    setup_s: float = 0.0
    solve_s: float = 0.0
    levels: list = field(default_factory=list)
    preconditioner_info: dict = field(default_factory=dict)
    preconditioner: object = field(default=None, repr=False, compare=False)
    #: set when the solve was one column of a block (two right-hand sides) CG:
    #: ``{"columns": 2, "column": j, "iterations": block iterations, "solve_s": the block's
    #: seconds}`` (``solve_s`` of the columns then splits the block's time: all of it on
    #: column 0, 0 on column 1, so that sums over solves stay right)
    block: dict | None = None
    #: whether CG started from the given ``x0`` (False: from zero, also when ``guard_x0``
    #: dropped an ``x0`` whose residual was not below ``‖b‖``)
    warm_start: bool = False
    #: the factor ``γ`` applied to ``x0`` by ``guard_x0`` (1.0 without it, 0.0 cold)
    warm_start_scale: float = 1.0
    #: set when the solve followed a ``LinearSolver.update(..., refresh="lazy")``:
    #: ``{"limit": iterations allowed with the kept preconditioner, "kept_iterations": those
    #: run with it, "refreshed": whether it was refreshed (and CG went on from there),
    #: "refresh_s": seconds of that refresh (also counted in setup_s)}``
    lazy: dict | None = None
    failure: str = ""
    #: where CG's vectors lived: ``"box"`` (the operator's bounding-box arrays) or
    #: ``"compact"`` (active nodes only, on the preconditioner's compact operator:
    #: :meth:`LinearSolver.solve`)
    cg_storage: str = "box"

    @property
    def convergence_factor(self) -> float:
        """Mean residual reduction per iteration ``(r_k / r_0)^(1/k)``."""
        if self.iterations == 0 or not self.residuals or self.residuals[-1] <= 0:
            return 0.0
        return float((self.residuals[-1] / self.residuals[0]) ** (1.0 / self.iterations))

    def as_dict(self) -> dict:
        return {"method": self.method, "iterations": self.iterations,
                "converged": self.converged, "rtol": self.rtol,
                "final_residual": self.residuals[-1] if self.residuals else None,
                "setup_s": self.setup_s, "solve_s": self.solve_s, "levels": self.levels,
                "preconditioner": {k: v for k, v in self.preconditioner_info.items()
                                   if k != "levels"},
                "cg_storage": self.cg_storage,
                **({"block": dict(self.block)} if self.block else {}),
                **({"lazy": dict(self.lazy)} if self.lazy else {})}


#: CG vector-update engines: fused serial numba passes (default) or NumPy/BLAS (reference).
ENGINES = ("numba", "numpy")

#: what :meth:`LinearSolver.update` does with the preconditioner: refresh it now, or keep it
#: and refresh only when a solve shows it has gone stale
REFRESHES = ("always", "lazy")

#: where :class:`LinearSolver` keeps CG's vectors: ``"auto"`` (over active nodes only
#: wherever the preconditioner runs a compact V-cycle under the box operator, else in the
#: box) or ``"box"``
CG_STORAGES = ("auto", "box")


def pcg(apply_A: Callable, b: np.ndarray, apply_M: Callable | None = None, *, x0=None,
        rtol: float = 1e-8, maxiter: int = 500, info: SolveInfo | None = None,
        callback: Callable | None = None, raise_on_failure: bool = True,
        engine: str = "numba", work: np.ndarray | None = None, guard_x0: bool = False,
        overwrite_b: bool = False, vectors: tuple = (), x_out: np.ndarray | None = None):
    """Solve ``A x = b`` by preconditioned CG, with four work vectors (``x, r, p`` and
    ``z``, which also holds ``q = A p``; five unpreconditioned) and no temporaries.

    Parameters
    ----------
    apply_A : callable ``(v, out) -> out``
        Writes ``A v`` into ``out`` (same shape as ``b``); ``A`` SPD.
    b : ndarray
    apply_M : callable ``(r, out) -> out``, optional
        Writes ``M⁻¹ r`` into ``out``; ``M`` SPD.
    x0 : ndarray, optional
        Initial guess (warm start); zero by default.
    guard_x0 : bool
        Start from ``γ x0`` with the ``γ`` that minimises the energy error
        ``‖x* − γ x0‖_A`` (``γ = x0ᵀb / x0ᵀA x0``, no extra product), and from zero when
        ``γ ≤ 0``: a warm start from the solution of another right-hand side (the last
        adjoint of an inverse) is then never worse than none in the energy norm.
        ``info.warm_start`` and ``info.warm_start_scale`` say what was used.
    rtol : float
        Stop when ``‖b − A x‖₂ ≤ rtol ‖b‖₂``.
    maxiter : int
    callback : callable ``(k, relres)``, optional
        Called after every iteration (progress bars).
    engine : {"numba", "numpy"}
        Vector updates: ``"numba"`` (default) runs each iteration's updates as three fused
        serial passes (:func:`~voxlung.kernels.vector.cg_step`: ``x += αp, r −= αq`` and
        ``‖r‖²``; :func:`~voxlung.kernels.vector.dot`;
        :func:`~voxlung.kernels.vector.cg_direction`) instead of seven NumPy/BLAS passes whose
        thread team is slow on a shared machine; ``"numpy"`` is the reference path (same
        iterates to rounding).
    work : ndarray, optional
        A float64 C-contiguous array of ``b``'s shape to hold ``q = A p`` (overwritten):
        a vector that ``apply_M`` overwrites before reading may serve
        (:meth:`GeometricMultigrid.work_vector
        <voxlung.mechanics.multigrid.GeometricMultigrid.work_vector>`), since ``q`` is dead
        whenever ``apply_M`` runs. Ignored when it does not fit. Without it, ``q`` lives in
        ``z``'s memory when ``apply_M`` is given (``apply_M`` must write its whole ``out``
        before reading it, as every preconditioner here does), so ``work`` then saves
        nothing more; unpreconditioned, ``q`` has its own vector.
    overwrite_b : bool
        Let the residual ``r`` live in ``b``'s memory (``b`` is then destroyed; only when
        ``b`` is already a float64 C-contiguous array): one vector less.
    vectors : tuple of ndarray
        Up to two float64 C-contiguous arrays of ``b``'s shape for ``z`` and ``p``
        (overwritten; ignored where they do not fit): memory the caller needs only after
        the solve, such as the box array a compact solution is scattered into
        (:func:`pcg_with`).
    x_out : ndarray, optional
        A float64 C-contiguous array of ``b``'s shape to hold the iterate ``x`` (and the
        returned solution; ignored where it does not fit).

    Returns
    -------
    x : ndarray
    info : SolveInfo
    """
    if engine not in ENGINES:
        raise InputError(f"engine must be one of {ENGINES}, got {engine!r}")
    fused = engine == "numba"
    dot = _v.dot if fused else _v.dot_ref
    info = info or SolveInfo("pcg")
    info.rtol = rtol
    t0 = time.perf_counter()
    own_b = isinstance(b, np.ndarray) and b.dtype == np.float64 and b.flags.c_contiguous
    b = np.ascontiguousarray(b, dtype=np.float64)
    bnorm = float(np.sqrt(dot(b.reshape(-1), b.reshape(-1))))
    x = _start_vector(b, x0, x_out)
    if bnorm == 0.0:  # A x = 0 has the solution 0, whatever the warm start
        x[...] = 0.0
        info.converged, info.residuals = True, [0.0]
        info.solve_s = time.perf_counter() - t0
        return x, info
    z, q, lent = _work_vectors(b, x, apply_M, work, vectors)
    r = _initial_residual(apply_A, b, x, q, x0, guard_x0=guard_x0,
                          in_b=overwrite_b and own_b, dot=dot, info=info)
    k, res, failure = _cg_iterations(apply_A, apply_M, bnorm, x, r, z, q, lent, rtol=rtol,
                                     maxiter=maxiter, callback=callback, fused=fused,
                                     dot=dot, info=info)
    info.iterations = k
    info.converged = bool(res <= rtol) and failure is None
    info.failure = failure or ""
    info.solve_s = time.perf_counter() - t0
    if not info.converged and raise_on_failure:
        why = failure or f"reached maxiter={maxiter}"
        raise ConvergenceError(
            f"{info.method}: CG stopped after {k} iterations at relative residual {res:.2e} "
            f"> rtol {rtol:.1e}: {why}. Try a looser rtol, a larger maxiter, or check the "
            "constraints and moduli.", info.residuals)
    return x, info


def _fits(v, b) -> bool:
    """``v`` can serve as a work vector of ``b``'s shape (float64, C-contiguous, not ``b``)."""
    return (v is not None and v.shape == b.shape and v.dtype == np.float64
            and v.flags.c_contiguous and v is not b)


def _start_vector(b, x0, x_out):
    """CG's iterate: ``x_out`` (where it fits) or a new array, holding ``x0`` (or 0)."""
    if _fits(x_out, b):
        x = x_out
        if x0 is None:
            x[...] = 0.0
        else:
            x[...] = x0
        return x
    return np.zeros_like(b) if x0 is None else np.array(x0, dtype=np.float64, copy=True)


def _work_vectors(b, x, apply_M, work, vectors):
    """``(z, q, lent)``: the preconditioned residual ``z`` (None unpreconditioned), the
    product vector ``q`` and the lent vectors left for ``p``.

    ``z = M⁻¹ r`` is dead from the direction update until the next ``apply_M``, which
    overwrites it, and ``q = A p`` is dead from the residual update until the next product:
    without a work vector ``q`` lives in ``z``'s memory (four vectors of CG's own, not
    five)."""
    lent = [v for v in vectors if _fits(v, b) and v is not work and v is not x][:2]
    z = (lent.pop(0) if lent else np.empty_like(b)) if apply_M is not None else None
    q = work if _fits(work, b) else (z if z is not None else np.empty_like(b))
    return z, q, lent


def _initial_residual(apply_A, b, x, q, x0, *, guard_x0, in_b, dot, info):
    """``r = b − A x0`` (in ``b``'s memory when ``in_b``), ``x0`` first scaled by the
    energy-optimal ``γ`` with ``guard_x0`` (``x`` is then ``γ x0``, or 0)."""
    info.warm_start = x0 is not None
    if x0 is None:
        return b if in_b else b.copy()
    apply_A(x, q)
    gamma = 1.0
    if guard_x0:
        # the start γ x0 with the least energy error ‖x* − γ x0‖_A: γ = x0ᵀb / x0ᵀA x0
        # (γ = 0, no warm start, when x0 points away from the solution)
        xq = dot(x.reshape(-1), q.reshape(-1))
        gamma = dot(x.reshape(-1), b.reshape(-1)) / xq if xq > 0.0 else 0.0
        if not (np.isfinite(gamma) and gamma > 0.0):
            gamma = 0.0
            info.warm_start = False
        info.warm_start_scale = float(gamma) if info.warm_start else 0.0
    if gamma == 0.0:  # no warm start after all
        x[...] = 0.0
        return b if in_b else b.copy()
    if gamma != 1.0:
        x *= gamma
        return np.subtract(b, gamma * q, out=b if in_b else None)
    return np.subtract(b, q, out=b if in_b else None)


def _cg_iterations(apply_A, apply_M, bnorm, x, r, z, q, lent, *, rtol, maxiter, callback,
                   fused, dot, info):
    """The CG iterations from the residual ``r`` of ``x`` (updated in place): ``(k, relative
    residual, failure)``, ``failure`` None or why CG broke down. ``info.residuals`` gets the
    history."""
    xf, rf, qf = x.reshape(-1), r.reshape(-1), q.reshape(-1)
    rr = dot(rf, rf)
    res = float(np.sqrt(rr)) / bnorm
    info.residuals = [res]
    if apply_M is not None:
        apply_M(r, z)
    else:
        z = r  # unpreconditioned: z is r itself (never written through z)
    zf = z.reshape(-1)
    if lent:
        p = lent.pop(0)
        p[...] = z
    else:
        p = z.copy()
    pf = p.reshape(-1)
    rz = dot(rf, zf) if apply_M is not None else rr
    k = 0
    while res > rtol and k < maxiter:
        if not np.isfinite(rz):
            return k, res, "a NaN or infinity appeared in the residual"
        if rz <= 0.0:
            return k, res, ("the preconditioner is not positive definite "
                            f"(r·M⁻¹r = {rz:.3e}) — a singular or indefinite system")
        apply_A(p, q)
        pq = dot(pf, qf)
        if not (pq > 0.0):
            return k, res, (f"the operator is not positive definite (pᵀAp = {pq:.3e}): the "
                            "system is singular (a floating part?) or a modulus is not "
                            "positive")
        alpha = rz / pq
        rr = (_v.cg_step if fused else _v.cg_step_ref)(xf, rf, pf, qf, alpha)
        k += 1
        res = float(np.sqrt(rr)) / bnorm if rr >= 0.0 else float("nan")
        info.residuals.append(res)
        if callback is not None:
            callback(k, res)
        if res <= rtol:
            break
        if not np.isfinite(res):
            return k, res, "a NaN or infinity appeared in the residual"
        if apply_M is not None:
            apply_M(r, z)
            rz_new = dot(rf, zf)
        else:
            rz_new = rr
        beta = rz_new / rz
        rz = rz_new
        (_v.cg_direction if fused else _v.cg_direction_ref)(pf, zf, beta)
    return k, res, None

#: block CG stops its block iterations (and finishes each column alone) when the 2 × 2
#: matrix ``PᵀAP`` of its search directions has a condition number above this (the two
#: directions have become dependent: proportional right-hand sides, or one column converged
#: to rounding)
BLOCK_COND_MAX = 1e10


def block_pcg2(apply_A2: Callable, b: np.ndarray, apply_M2: Callable, *, rtol: float = 1e-8,
               maxiter: int = 500, infos=None):
    """Block preconditioned CG for two right-hand sides at once (O'Leary's block CG).

    The two columns share one Krylov space: every iteration applies ``A`` and ``M⁻¹`` to
    both columns in one pass (``apply_A2``, ``apply_M2`` on pairs,
    :mod:`voxlung.kernels.pair`) and minimises the energy error of each column over both
    columns' directions, so each column's energy error after k block iterations is at most
    that of k single CG iterations (the residual criterion usually stops it no later).
    Each column stops on its own criterion
    ``‖b_j − A x_j‖ ≤ rtol ‖b_j‖``
    (the columns are scaled to unit norm inside, which changes no iterate). When the 2 × 2
    matrix ``PᵀAP`` loses rank (cond > :data:`BLOCK_COND_MAX`: proportional right-hand
    sides) or stops being positive definite, the block loop stops and the caller finishes
    the unconverged columns with single CG from the block's iterate.

    Parameters
    ----------
    apply_A2, apply_M2 : callable ``(v2, out2) -> out2``
        ``A`` and ``M⁻¹`` on a pair (shape ``b.shape``), both SPD.
    b : ndarray ``(..., 2)``
        The two right-hand sides, stacked on the last axis; both nonzero.
    infos : list of two SolveInfo, optional

    Returns
    -------
    x : ndarray ``b.shape``
    infos : list of two SolveInfo
        Per column: residual history, ``iterations`` (the block iterations), ``converged``.
    complete : bool
        False when the block loop stopped on a rank loss before both columns converged.
    """
    infos = infos or [SolveInfo("pcg"), SolveInfo("pcg")]
    t0 = time.perf_counter()
    shape = b.shape
    bn = np.sqrt((b.reshape(-1, 2) ** 2).sum(axis=0))
    if not np.all(bn > 0):
        raise InputError("block_pcg2 needs two nonzero right-hand sides")
    R = np.ascontiguousarray(b / bn)
    X = np.zeros(shape)
    for inf in infos:
        inf.rtol = rtol
        inf.residuals = [1.0]
    k, res, complete = _block_iterations(apply_A2, apply_M2, R, X, rtol=rtol,
                                         maxiter=maxiter, infos=infos)
    X *= bn
    dt = time.perf_counter() - t0
    for j, inf in enumerate(infos):
        inf.iterations = k
        inf.converged = bool(res[j] <= rtol)
        inf.block = {"columns": 2, "column": j, "iterations": k, "solve_s": dt}
        inf.solve_s = dt if j == 0 else 0.0
    return X, infos, complete and bool(res.max() <= rtol)


def _block_iterations(apply_A2, apply_M2, R, X, *, rtol, maxiter, infos):
    """Block CG iterations on the unit-norm pair residual ``R`` and iterate ``X`` (both
    updated in place): ``(k, per-column relative residuals, complete)``; ``complete`` False
    when ``PᵀAP`` or ``ZᵀR`` lost rank or definiteness. Appends each column's residual to
    its info."""
    Z = np.empty(R.shape)
    Q = np.empty(R.shape)
    Rf, Xf, Zf, Qf = (v.reshape(-1, 2) for v in (R, X, Z, Q))
    apply_M2(R, Z)
    P = Z.copy()
    Pf = P.reshape(-1, 2)
    G = _pair.gram2(Zf, Rf, np.empty((2, 2)))
    G = 0.5 * (G + G.T)
    PQ = np.empty((2, 2))
    rr = np.empty(2)
    res = np.ones(2)
    k = 0
    while res.max() > rtol and k < maxiter:
        apply_A2(P, Q)
        _pair.gram2(Pf, Qf, PQ)
        PQ = 0.5 * (PQ + PQ.T)
        if not (np.all(np.isfinite(PQ)) and PQ[0, 0] > 0 and PQ[1, 1] > 0
                and np.linalg.det(PQ) > 0 and np.linalg.cond(PQ) < BLOCK_COND_MAX):
            return k, res, False
        alpha = np.linalg.solve(PQ, G)
        _pair.block_step2(Xf, Rf, Pf, Qf, alpha, rr)
        k += 1
        res = np.sqrt(np.maximum(rr, 0.0))
        for j in range(2):
            infos[j].residuals.append(float(res[j]))
        if res.max() <= rtol or not np.all(np.isfinite(res)):
            break
        apply_M2(R, Z)
        Gn = _pair.gram2(Zf, Rf, np.empty((2, 2)))
        Gn = 0.5 * (Gn + Gn.T)
        if not (np.all(np.isfinite(Gn)) and np.linalg.det(G) > 0):
            return k, res, False
        beta = np.linalg.solve(G, Gn)
        G = Gn
        _pair.block_direction2(Pf, Zf, beta)
    return k, res, True


def check_tolerances(rtol, maxiter) -> tuple[float, int]:
    """Validate ``rtol`` (0 < rtol < 1) and ``maxiter`` (an integer ≥ 1); InputError otherwise."""
    try:
        r = float(rtol)
    except (TypeError, ValueError):
        raise InputError(f"rtol must be a number, got {rtol!r}") from None
    if not (np.isfinite(r) and 0.0 < r < 1.0):
        raise InputError(f"rtol must be a relative residual in (0, 1), got {rtol!r} "
                         "(e.g. 1e-8)")
    if isinstance(maxiter, bool) or int(maxiter) != maxiter or int(maxiter) < 1:
        raise InputError(f"maxiter must be an integer >= 1, got {maxiter!r}")
    return r, int(maxiter)


class LinearSolver:
    """CG with one preconditioner of the registry, re-used across solves.

    Parameters
    ----------
    system : DiscreteSystem or ElasticityOperator
        What to solve (:meth:`MechanicsProblem.discretise
        <voxlung.mechanics.problem.MechanicsProblem.discretise>`), or a bare operator.
    method : {"gmg", "amg", "jacobi", "direct"}
        Preconditioner (see :mod:`voxlung.mechanics.preconditioners`).
    options : dict, optional
        Options of the preconditioner (``mg_options`` for GMG).
    preconditioner : Preconditioner, optional
        An already built one (its ``update`` is called when the operator differs).
    cg_storage : {"auto", "box"}
        Where CG's vectors live. ``"auto"`` (default): where the preconditioner runs its
        V-cycle on a compact copy of the operator (GMG's default on every lung-like mask:
        :meth:`GeometricMultigrid.auto_storage
        <voxlung.mechanics.multigrid.GeometricMultigrid.auto_storage>`), CG runs there
        too — the right-hand side is gathered onto the active nodes once, every CG vector
        and operator product covers active nodes only, and the solution is scattered back
        to the box once; the caller sees box arrays either way. Elsewhere, and with
        ``"box"``, CG runs on the box operator. On lungs, which fill only part of their
        box, the compact path takes the same iterations with less time and memory per
        DOF; a compact :class:`~voxlung.mechanics.problem.DiscreteSystem` (what
        ``MechanicsProblem.solve`` discretises lungs into) runs CG on its own compact
        operator and needs less still (see the ``popi`` section of
        ``benchmarks/bench_solver.py`` and ``docs/benchmarks``).

    The preconditioner is built on the first :meth:`solve` (its time is that solve's
    ``setup_s``); later solves re-use it (``setup_s`` 0, ``preconditioner_info["builds"]``
    unchanged).
    """

    def __init__(self, system, method: str = "gmg", options: dict | None = None, *,
                 preconditioner=None, cg_storage: str = "auto"):
        if method not in _pre.REGISTRY:
            raise InputError(f"method must be one of {tuple(_pre.REGISTRY)}, got {method!r}")
        if cg_storage not in CG_STORAGES:
            raise InputError(f"cg_storage must be one of {CG_STORAGES}, got {cg_storage!r}")
        self.cg_storage = cg_storage
        self.system = None if isinstance(system, ElasticityOperator) else system
        self.operator = system if isinstance(system, ElasticityOperator) else system.operator
        self.method = method
        self.options = dict(options or {})
        self._M = preconditioner
        self._unreported_setup = 0.0
        #: iterations of the last solve with a freshly built or refreshed preconditioner
        #: (the yardstick ``n₀`` of ``refresh="lazy"``; None before the first solve)
        self.fresh_iterations: int | None = None
        #: whether the held preconditioner was kept from an earlier E (``refresh="lazy"``)
        self._stale = False
        if preconditioner is not None and preconditioner.operator is not self.operator:
            preconditioner.update(self.operator)
            self._unreported_setup = preconditioner.setup_s

    @property
    def preconditioner(self):
        """The preconditioner (built on first use)."""
        if self._M is None:
            self._M = _pre.build(self.method, self.operator, **self.options)
            self._unreported_setup = self._M.setup_s
        return self._M

    def update(self, system, *, refresh: str = "always") -> None:
        """Follow a new system or operator on the same lattice and constraints (another E).

        Parameters
        ----------
        system : DiscreteSystem or ElasticityOperator
            E.g. ``old_system.with_E(E_new)``.
        refresh : {"always", "lazy"}
            ``"always"`` (default): the preconditioner's ``update`` refreshes it now,
            re-using what does not depend on E (GMG: :meth:`GeometricMultigrid.update
            <voxlung.mechanics.multigrid.GeometricMultigrid.update>`). ``"lazy"``: it is
            checked (same lattice, constraints and active voxels; finite moduli) and kept;
            the next :meth:`solve` runs CG with the kept one, at most
            ``max(2 n₀, n₀ + 10)`` iterations (``n₀``: the count of the last solve with a
            fresh preconditioner), and only if that does not converge refreshes it and goes
            on from the iterate it reached (the policy the inverse problem uses; before
            the first solve there is no ``n₀``, and it is refreshed at once). A
            preconditioner built for another E is still SPD, so CG converges with it, only
            in more iterations: how many more depends on how E changed.

        Cost of the two paths (the ``repeated_solves`` section of
        ``benchmarks/bench_solver.py``: a rough random change of E per voxel, CG
        warm-started from the first solution): for so rough a change the saved update buys
        about the iterations it costs, and both paths cost alike. For the small steps of an
        inverse iteration the kept preconditioner is what makes a forward solve cheap (no
        refresh needed). A change of E's pattern (a 1000 × stiffer half) exceeds the limit;
        the solve then refreshes and finishes.

        Raises
        ------
        InputError
            ``refresh`` not one of :data:`REFRESHES`; an operator of another lattice,
            constraints or active voxels (as the preconditioner's ``update``).
        """
        if refresh not in REFRESHES:
            raise InputError(f"refresh must be one of {REFRESHES}, got {refresh!r}")
        op = system if isinstance(system, ElasticityOperator) else system.operator
        if self._M is not None:
            if refresh == "lazy" and self.fresh_iterations is not None:
                self._M.check_update(op)
                self._stale = op is not self._M.operator  # back to its own op: fresh
            else:
                self._M.update(op)
                self._unreported_setup = self._M.setup_s
                self._stale = False
        self.system = None if isinstance(system, ElasticityOperator) else system
        self.operator = op

    def solve(self, b=None, *, x0=None, rtol: float = 1e-8, maxiter: int = 500,
              callback: Callable | None = None, raise_on_failure: bool = True):
        """Solve ``A x = b`` (nodal arrays, kernel units; ``b`` defaults to the system's
        right-hand side). Returns ``(x, SolveInfo)``; ``x`` is zero on removed DOFs.

        Raises
        ------
        InputError
            rtol outside (0, 1), maxiter < 1, arrays of the wrong shape.
        ConvergenceError
            CG did not reach ``rtol`` (unless ``raise_on_failure=False``).
        """
        rtol, maxiter = check_tolerances(rtol, maxiter)
        op = self.operator
        if b is None:
            if self.system is None:
                raise InputError("solve() needs a right-hand side b for a bare operator")
            b = self.system.rhs
        b = np.asarray(b, dtype=np.float64)
        if b.size != int(np.prod(op.shape)):
            raise InputError(f"right-hand side has shape {b.shape}, expected {op.shape}")
        b = b.reshape(op.shape)
        if np.any(b[op.free == 0]):
            b = b * op.free
        if x0 is not None:
            x0 = np.asarray(x0, dtype=np.float64)
            if x0.size != b.size:
                raise InputError(f"x0 has shape {x0.shape}, expected {op.shape}")
            x0 = x0.reshape(op.shape) * op.free
        info = SolveInfo(self.method)
        M = self.preconditioner
        info.setup_s, self._unreported_setup = self._unreported_setup, 0.0
        if self._stale:
            x, info = self._solve_lazy(b, x0, rtol, maxiter, info, callback, raise_on_failure)
        else:
            x, info = self._pcg(b, x0, rtol=rtol, maxiter=maxiter, info=info,
                                callback=callback, raise_on_failure=raise_on_failure)
            self.fresh_iterations = max(info.iterations, 1)
        d = M.describe()
        info.levels = d.get("levels", [])
        info.preconditioner_info = d
        info.preconditioner = M
        x *= op.free
        return x, info

    def _pcg(self, b, x0, *, rtol, maxiter, info, callback, raise_on_failure):
        """:func:`pcg_with` on this solver's operator and preconditioner."""
        return pcg_with(self.operator, self._M, b, x0=x0, cg_storage=self.cg_storage,
                        rtol=rtol, maxiter=maxiter, info=info, callback=callback,
                        raise_on_failure=raise_on_failure)

    def _solve_lazy(self, b, x0, rtol, maxiter, info, callback, raise_on_failure):
        """CG with the kept preconditioner up to the lazy limit; refresh and go on if not
        converged by then (``info.lazy`` records which)."""
        op, M = self.operator, self._M
        n0 = self.fresh_iterations
        limit = min(max(2 * n0, n0 + 10), maxiter)
        x, info = self._pcg(b, x0, rtol=rtol, maxiter=limit, info=info, callback=callback,
                            raise_on_failure=False)
        info.lazy = {"limit": limit, "kept_iterations": info.iterations, "refreshed": False,
                     "refresh_s": 0.0}
        if info.converged or limit >= maxiter:
            if not info.converged and raise_on_failure:
                raise ConvergenceError(
                    f"{self.method}-CG did not reach rtol {rtol:g} in {maxiter} iterations "
                    f"with the preconditioner kept from an earlier E (relative residual "
                    f"{info.residuals[-1]:.3g}): raise maxiter or update(refresh='always')",
                    info.residuals)
            return x, info
        t0 = time.perf_counter()
        M.update(op)
        refresh_s = time.perf_counter() - t0
        self._stale = False
        first = info
        if not np.isfinite(first.residuals[-1]):  # a breakdown: start again from x0
            x = x0
        x, info = self._pcg(b, x, rtol=rtol, maxiter=maxiter - first.iterations,
                            info=SolveInfo(self.method), callback=callback,
                            raise_on_failure=raise_on_failure)
        self.fresh_iterations = max(info.iterations, 1)
        info.residuals = first.residuals + info.residuals[1:]
        info.iterations += first.iterations
        info.solve_s += first.solve_s
        info.setup_s = first.setup_s + refresh_s
        info.warm_start = first.warm_start
        info.lazy = {**first.lazy, "refreshed": True, "refresh_s": refresh_s}
        return x, info

    def solve_pair(self, b0: np.ndarray, b1: np.ndarray, *, rtol: float = 1e-8,
                   maxiter: int = 500) -> tuple[list, list]:
        """Solve ``A x_j = b_j`` for two right-hand sides; ``([x0, x1], [info0, info1])``.

        With a preconditioner that has a pair path (GMG on its default hierarchy:
        :meth:`~voxlung.mechanics.multigrid.GeometricMultigrid.apply_pair`) the two run as
        one block CG (:func:`block_pcg2`: each operator and V-cycle sweep serves both
        columns); a column it leaves unconverged (rank loss) is finished by single CG from
        the block's iterate. Otherwise, or when a right-hand side is zero, two single
        solves. Every column meets its own ``rtol``; the infos say which path ran
        (``info.block``).

        Cost: the block CG takes about as many iterations as the slower single solve, but
        a block iteration costs about two single ones (the two-column operator product is
        compute-bound), so the pair is no reliable gain in time over two single solves
        (``benchmarks/bench_scenes.py`` times both). Memory: about 11 more box-sized nodal
        vectors at the peak than one single solve (5 pair CG vectors and 3 pair smoother
        vectors, freed at the end).

        Raises
        ------
        InputError, ConvergenceError
            As :meth:`solve`.
        """
        rtol, maxiter = check_tolerances(rtol, maxiter)
        op = self.operator
        bs = []
        for b in (b0, b1):
            b = np.asarray(b, dtype=np.float64)
            if b.size != int(np.prod(op.shape)):
                raise InputError(f"right-hand side has shape {b.shape}, expected {op.shape}")
            bs.append(b.reshape(op.shape) * op.free)
        M = self.preconditioner
        if self._stale:  # block CG has no lazy path: refresh a kept preconditioner first
            M.update(op)
            self._unreported_setup += M.setup_s
            self._stale = False
        mg = getattr(M, "mg", None)
        if mg is None or not getattr(mg, "supports_pair", False) or \
                not all(np.any(b) for b in bs):
            out = [self.solve(b, rtol=rtol, maxiter=maxiter) for b in bs]
            return [o[0] for o in out], [o[1] for o in out]
        infos = [SolveInfo(self.method), SolveInfo(self.method)]
        infos[0].setup_s, self._unreported_setup = self._unreported_setup, 0.0

        def apply_A2(x, out):
            return mg.pair_product(op, x, out)

        try:
            X, infos, complete = block_pcg2(apply_A2, np.stack(bs, axis=-1), mg.apply_pair,
                                            rtol=rtol, maxiter=maxiter, infos=infos)
        finally:
            mg.release_pair()  # the pair vectors live only as long as the block solve
        xs = [np.ascontiguousarray(X[..., j]) * op.free for j in range(2)]
        d = M.describe()
        for j, inf in enumerate(infos):
            if not inf.converged:  # finish alone from the block's iterate
                k, t_block = inf.iterations, inf.solve_s
                xs[j], single = self.solve(bs[j], x0=xs[j], rtol=rtol,
                                           maxiter=max(maxiter - k, 1))
                inf.residuals = inf.residuals + single.residuals[1:]
                inf.iterations = k + single.iterations
                inf.converged = single.converged
                inf.solve_s = t_block + single.solve_s
                inf.block = {**inf.block, "finished_alone_iterations": single.iterations,
                             "complete": complete}
            inf.levels = d.get("levels", [])
            inf.preconditioner_info = d
            inf.preconditioner = M
        return xs, infos


def pcg_with(op: ElasticityOperator, M, b: np.ndarray, *, x0=None, cg_storage: str = "auto",
             info: SolveInfo | None = None, **pcg_options):
    """:func:`pcg` for ``op x = b`` preconditioned by ``M`` (a preconditioner of the registry),
    on box arrays in and out, with CG's vectors where ``cg_storage`` says
    (:class:`LinearSolver`): with ``"auto"`` and a preconditioner that offers a compact form
    of ``op`` (:meth:`~voxlung.mechanics.preconditioners.Preconditioner.compact_view`: GMG's
    compact V-cycle), ``b`` and ``x0`` are gathered onto the active nodes, CG runs there
    and ``x`` is scattered back to the box (zero on inactive nodes); otherwise CG runs on
    ``op`` with ``M.apply``. ``pcg_options``: :func:`pcg`'s (``rtol``, ``maxiter``,
    ``callback``, ``raise_on_failure``, ``guard_x0``, ...). Returns ``(x, info)``;
    ``info.cg_storage`` says which ran."""
    if cg_storage not in CG_STORAGES:
        raise InputError(f"cg_storage must be one of {CG_STORAGES}, got {cg_storage!r}")
    info = SolveInfo(getattr(M, "method", "custom")) if info is None else info
    view = getattr(M, "compact_view", lambda op: None)(op) if cg_storage == "auto" else None
    if view is None:
        work = getattr(M, "work_vector", lambda: None)()  # CG's A p in the V-cycle's scratch
        return pcg(op.apply_masked, b, M.apply, x0=x0, info=info, work=work, **pcg_options)
    cop, apply_c, work = view
    # the box solution's memory holds CG's compact iterate and, where they fit, z and p;
    # the residual lives in the gathered right-hand side's; the iterate is then scattered
    # over the box in place (kernels.vector.expand_in_place)
    out = np.empty(op.shape)
    n = int(np.prod(cop.shape))
    flat = out.reshape(-1)
    parts = [flat[i * n:(i + 1) * n].reshape(cop.shape) for i in range(min(3, flat.size // n))]
    bc = cop.compress(b)
    x0c = None if x0 is None else cop.compress(x0)
    info.cg_storage = "compact"
    xc, info = pcg(cop.apply_masked, bc, apply_c, x0=x0c, info=info, work=work,
                   overwrite_b=True, x_out=parts[0], vectors=tuple(parts[1:]), **pcg_options)
    del bc, x0c, parts
    if xc.base is not None and np.shares_memory(xc, out):
        _v.expand_in_place(flat, cop.nodes, cop.nodes.size)
        return out, info
    return cop.expand(xc, out), info


def solve_operator(op: ElasticityOperator, b: np.ndarray, *, method: str = "gmg",
                   rtol: float = 1e-8, maxiter: int = 500, x0=None, callback=None,
                   mg_options: dict | None = None, raise_on_failure: bool = True,
                   preconditioner=None):
    """Solve ``op · x = b`` (nodal arrays, kernel units) with the named method — a one-call
    form of :class:`LinearSolver`.

    ``preconditioner`` re-uses a set-up across calls: pass ``info.preconditioner`` of an
    earlier call (any method). For repeated solves prefer holding a :class:`LinearSolver`.
    """
    if preconditioner is not None and not isinstance(preconditioner, _pre.Preconditioner):
        raise InputError("preconditioner must come from an earlier solve's info.preconditioner "
                         "(a voxlung.mechanics.preconditioners object)")
    opts = mg_options if method == "gmg" else None
    solver = LinearSolver(op, method, opts, preconditioner=preconditioner)
    return solver.solve(b, x0=x0, rtol=rtol, maxiter=maxiter, callback=callback,
                        raise_on_failure=raise_on_failure)
