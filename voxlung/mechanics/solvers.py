"""Preconditioned conjugate gradients with an honest report.

:func:`pcg` records the relative residual ``‖b − A x‖ / ‖b‖`` of every
iteration, stops at ``rtol`` or ``maxiter``, and raises
:class:`~voxlung.errors.ConvergenceError` (with the history) when it did not
converge, when the preconditioner is not positive definite, or when a NaN
appears — never a silent wrong answer. Preconditioners:

* ``"gmg"``: :class:`~voxlung.mechanics.multigrid.GeometricMultigrid`
  (matrix-free; the scalable default),
* ``"amg"``: pyamg smoothed aggregation on the assembled BSR matrix with the
  six rigid-body modes as near-null space,
* ``"jacobi"``: diagonal scaling (for comparison),
* ``"direct"``: SuperLU on the assembled matrix (small problems, tests).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse.linalg as spla

from voxlung.errors import ConvergenceError
from voxlung.mechanics.operator import ElasticityOperator

__all__ = ["SolveInfo", "pcg", "solve_operator", "METHODS"]

METHODS = ("gmg", "amg", "jacobi", "direct")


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
    """

    method: str
    iterations: int = 0
    converged: bool = False
    residuals: list[float] = field(default_factory=list)
    rtol: float = 0.0
    setup_s: float = 0.0
    solve_s: float = 0.0
    levels: list = field(default_factory=list)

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
                "setup_s": self.setup_s, "solve_s": self.solve_s, "levels": self.levels}


def pcg(apply_A: Callable, b: np.ndarray, apply_M: Callable | None = None, *, x0=None,
        rtol: float = 1e-8, maxiter: int = 500, info: SolveInfo | None = None,
        callback: Callable | None = None, raise_on_failure: bool = True):
    """Solve ``A x = b`` by preconditioned CG, with six work vectors and no temporaries.

    Parameters
    ----------
    apply_A : callable ``(v, out) -> out``
        Writes ``A v`` into ``out`` (same shape as ``b``); ``A`` SPD.
    b : ndarray
    apply_M : callable ``(r, out) -> out``, optional
        Writes ``M⁻¹ r`` into ``out``; ``M`` SPD.
    x0 : ndarray, optional
        Initial guess (warm start); zero by default.
    rtol : float
        Stop when ``‖b − A x‖₂ ≤ rtol ‖b‖₂``.
    maxiter : int
    callback : callable ``(k, relres)``, optional
        Called after every iteration (progress bars).

    Returns
    -------
    x : ndarray
    info : SolveInfo
    """
    info = info or SolveInfo("pcg")
    info.rtol = rtol
    t0 = time.perf_counter()
    b = np.ascontiguousarray(b, dtype=np.float64)
    bnorm = float(np.linalg.norm(b))
    x = np.zeros_like(b) if x0 is None else np.array(x0, dtype=np.float64, copy=True)
    if bnorm == 0.0:
        info.converged, info.residuals = True, [0.0]
        info.solve_s = time.perf_counter() - t0
        return x, info
    q = np.empty_like(b)
    if x0 is not None:
        apply_A(x, q)
        r = b - q
    else:
        r = b.copy()
    res = float(np.linalg.norm(r)) / bnorm
    info.residuals = [res]
    z = np.empty_like(b)
    if apply_M is not None:
        apply_M(r, z)
    else:
        z[...] = r
    p = z.copy()
    rz = float(np.vdot(r, z))
    xf, rf, pf, qf = x.reshape(-1), r.reshape(-1), p.reshape(-1), q.reshape(-1)
    k = 0
    failure = None
    while res > rtol and k < maxiter:
        if not np.isfinite(rz):
            failure = "a NaN or infinity appeared in the residual"
            break
        if rz <= 0.0:
            failure = ("the preconditioner is not positive definite "
                       f"(r·M⁻¹r = {rz:.3e}) — a singular or indefinite system")
            break
        apply_A(p, q)
        pq = float(np.vdot(p, q))
        if not (pq > 0.0):
            failure = (f"the operator is not positive definite (pᵀAp = {pq:.3e}): the system "
                       "is singular (a floating part?) or a modulus is not positive")
            break
        alpha = rz / pq
        _axpy(pf, xf, alpha)
        _axpy(qf, rf, -alpha)
        k += 1
        res = float(np.linalg.norm(r)) / bnorm
        info.residuals.append(res)
        if callback is not None:
            callback(k, res)
        if res <= rtol:
            break
        if apply_M is not None:
            apply_M(r, z)
        else:
            z[...] = r
        rz_new = float(np.vdot(r, z))
        beta = rz_new / rz
        rz = rz_new
        p *= beta
        p += z
    info.iterations = k
    info.converged = bool(res <= rtol) and failure is None
    info.solve_s = time.perf_counter() - t0
    if not info.converged and raise_on_failure:
        why = failure or f"reached maxiter={maxiter}"
        raise ConvergenceError(
            f"{info.method}: CG stopped after {k} iterations at relative residual {res:.2e} "
            f"> rtol {rtol:.1e}: {why}. Try a looser rtol, a larger maxiter, or check the "
            "constraints and moduli.", info.residuals)
    return x, info


def _axpy(xv: np.ndarray, yv: np.ndarray, a: float) -> None:
    """``y += a x`` in place (BLAS daxpy on contiguous 1D views; no temporary)."""
    from scipy.linalg.blas import daxpy

    out = daxpy(xv, yv, a=a)
    if out is not yv and not np.shares_memory(out, yv):  # pragma: no cover - defensive
        yv[...] = out


def solve_operator(op: ElasticityOperator, b: np.ndarray, *, method: str = "gmg",
                   rtol: float = 1e-8, maxiter: int = 500, x0=None, callback=None,
                   mg_options: dict | None = None, raise_on_failure: bool = True,
                   preconditioner=None):
    """Solve ``op · x = b`` (nodal arrays, kernel units) with the named method.

    ``preconditioner`` lets a caller reuse a GMG/AMG set-up across solves
    (time stepping, Newton, adjoints): pass the object returned in
    ``info.preconditioner`` of an earlier call.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    info = SolveInfo(method)
    t0 = time.perf_counter()
    b = np.asarray(b, dtype=np.float64).reshape(op.shape)
    if np.any(b[op.free == 0]):
        b = b * op.free
    if x0 is not None:
        x0 = np.asarray(x0, dtype=np.float64).reshape(op.shape) * op.free
    if method == "gmg":
        from voxlung.mechanics.multigrid import GeometricMultigrid

        mg = preconditioner or GeometricMultigrid(op, **(mg_options or {}))
        info.setup_s = time.perf_counter() - t0
        info.levels = mg.describe()
        x, info = pcg(op.apply_masked, b, mg.apply, x0=x0, rtol=rtol, maxiter=maxiter, info=info,
                      callback=callback, raise_on_failure=raise_on_failure)
        info.preconditioner = mg
        return x, info
    if method == "jacobi":
        d = op.diagonal()
        dinv = np.zeros_like(d)
        np.divide(1.0, d, out=dinv, where=d > 0)
        info.setup_s = time.perf_counter() - t0
        return pcg(op.apply_masked, b, lambda r, out: np.multiply(dinv, r, out=out), x0=x0,
                   rtol=rtol, maxiter=maxiter,
                   info=info, callback=callback, raise_on_failure=raise_on_failure)
    A, nodes = op.assemble(compress=True)
    bv = b.reshape(-1, 3)[nodes].ravel()
    x0v = None if x0 is None else np.asarray(x0).reshape(-1, 3)[nodes].ravel()
    if method == "direct":
        lu = spla.splu(A.tocsc())
        info.setup_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        xv = lu.solve(bv)
        info.solve_s = time.perf_counter() - t1
        res = float(np.linalg.norm(bv - A @ xv) / max(np.linalg.norm(bv), 1e-300))
        if not np.all(np.isfinite(xv)):
            raise ConvergenceError("direct: the factorisation produced NaN (singular system)")
        info.converged, info.residuals, info.rtol = True, [1.0, res], rtol
    else:  # amg
        import pyamg

        B = rigid_modes_compressed(op, nodes)
        ml = pyamg.smoothed_aggregation_solver(
            A, B=B, strength=("symmetric", {"theta": 0.0}), smooth="jacobi",
            presmoother=("block_gauss_seidel", {"sweep": "symmetric"}),
            postsmoother=("block_gauss_seidel", {"sweep": "symmetric"}), max_coarse=300)
        M = ml.aspreconditioner(cycle="V")
        info.setup_s = time.perf_counter() - t0
        info.levels = [{"level": i, "dofs": int(lv.A.shape[0]), "nnz": int(lv.A.nnz)}
                       for i, lv in enumerate(ml.levels)]
        xv, info = pcg(_into(lambda v: A @ v), bv, _into(lambda v: M @ v), x0=x0v, rtol=rtol,
                       maxiter=maxiter, info=info, callback=callback,
                       raise_on_failure=raise_on_failure)
        info.preconditioner = ml
    x = np.zeros(op.shape)
    x.reshape(-1, 3)[nodes] = xv.reshape(-1, 3)
    return x * op.free, info


def _into(f):
    """Adapt ``v -> f(v)`` to the ``(v, out)`` convention of :func:`pcg`."""
    def g(v, out):
        out[...] = f(v)
        return out
    return g


def rigid_modes_compressed(op: ElasticityOperator, nodes: np.ndarray) -> np.ndarray:
    """Rigid-body modes on the kept nodes, zero on removed DOFs: ``(3 m, 6)``."""
    B = op.rigid_body_modes().reshape(-1, 3, 6)[nodes]
    B = B * op.free.reshape(-1, 3)[nodes][:, :, None]
    return np.ascontiguousarray(B.reshape(-1, 6))
