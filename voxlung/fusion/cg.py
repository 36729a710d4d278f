"""The fusion with a spatial confidence τ: preconditioned CG on the variable-coefficient operator.

``(ατ² + 1 − βΔ_h − γ∇_h∇_h·) g = ατ² d`` is SPD; its preconditioner is the exact
constant-coefficient spectral solve (:meth:`~voxlung.fusion.spectral.SpectralBasis.solve`) with
``α`` replaced by ``α · q₁₀(τ²)``, the 10th percentile of τ² (the choice is argued in
:mod:`voxlung.fusion`). :class:`CGCurve` is the α curve of the same problem by warm-started
CG solves.
"""

from __future__ import annotations

import math

import numpy as np

from voxlung.errors import ConvergenceError
from voxlung.fusion.operator import fusion_operator
from voxlung.fusion.spectral import SpectralBasis

__all__ = ["cg_solve", "CGCurve"]


def _pcg(apply_A, b, precond, *, rtol, maxiter, x0=None):
    nb = math.sqrt(float(np.vdot(b, b)))
    if nb == 0.0:
        return np.zeros_like(b), 0, []
    x = precond(b) if x0 is None else x0.copy()
    r = b - apply_A(x)
    hist = []
    nr = math.sqrt(float(np.vdot(r, r)))
    if nr <= rtol * nb:
        return x, 0, [nr / nb]
    z = precond(r)
    p = z.copy()
    rz = float(np.vdot(r, z))
    for it in range(1, maxiter + 1):
        Ap = apply_A(p)
        a = rz / float(np.vdot(p, Ap))
        x += a * p
        r -= a * Ap
        nr = math.sqrt(float(np.vdot(r, r)))
        hist.append(nr / nb)
        if nr <= rtol * nb:
            return x, it, hist
        z = precond(r)
        rz_new = float(np.vdot(r, z))
        p *= rz_new / rz
        p += z
        rz = rz_new
    raise ConvergenceError(f"fusion CG did not reach rtol={rtol:g} in {maxiter} iterations "
                           f"(last relative residual {hist[-1]:.3g}); raise maxiter or check τ",
                           history=hist)



def cg_solve(d, t2, alpha: float, *, beta: float, gamma: float, basis: SpectralBasis,
             spacing_zyx, rtol: float, maxiter: int, x0=None):
    """CG on ``(ατ² + 1 − βΔ − γ∇∇·) g = ατ² d`` preconditioned by the spectral solve with the
    constant shift ``α · q₁₀(τ²)`` (:mod:`voxlung.fusion` compares it with ``α · mean(τ²)``).

    Parameters
    ----------
    d : ndarray, shape ``(3,) + shape``
        Component-first difference ``u_dir − u_model`` (mm).
    t2 : ndarray, shape ``shape``
        τ² (dimensionless).
    alpha : float
        Data weight α.
    beta, gamma : float
        Smoothness and divergence weights (mm²).
    basis : SpectralBasis
        Plans of the preconditioner.
    spacing_zyx : sequence of 3 float
        Spacing in array-axis order (mm).
    rtol, maxiter : float, int
        Tolerance on ``‖r‖/‖b‖`` and iteration bound (:class:`~voxlung.errors.ConvergenceError`
        beyond it).
    x0 : ndarray, optional
        Start (default: the preconditioner applied to the right-hand side).

    Returns
    -------
    g : ndarray, shape ``(3,) + shape``
        The correction ``f − u_model`` (mm).
    iterations : int
    history : list of float
        ``‖r‖/‖b‖`` per iteration.
    shift : float
        The preconditioner's constant weight ``α · q₁₀(τ²)``.
    """
    w = alpha * t2
    b = w[None] * d
    pa = alpha * float(np.quantile(t2, 0.1))

    def apply_A(x):
        return fusion_operator(x, weight=w, beta=beta, divergence=gamma,
                               spacing_zyx=spacing_zyx)

    def precond(r):
        return basis.solve(r, pa, beta, gamma)

    g, it, hist = _pcg(apply_A, b, precond, rtol=rtol, maxiter=int(maxiter), x0=x0)
    return g, it, hist, pa


class CGCurve:
    """Residual and seminorm as functions of α by CG solves (spatial τ).

    ``evaluate(α)`` returns ``(‖τ(d − g)‖, (gᵀ(1 − βΔ_h − γ∇∇·)g)^½, NaN)`` (mm, mm; no GCV:
    the influence-matrix trace is not available), each solve to ``rtol`` and warm-started from
    the last point of the curve.
    """

    def __init__(self, d, t2, *, beta: float, gamma: float, basis: SpectralBasis, spacing_zyx,
                 rtol: float, maxiter: int):
        self.d, self.t2, self.beta, self.gamma = d, t2, beta, gamma
        self.basis, self.spacing = basis, spacing_zyx
        self.rtol, self.maxiter = rtol, maxiter
        self.x0 = None

    def evaluate(self, alpha: float):
        # warm start from the last point of the curve (neighbouring α: few iterations)
        g, _, _, _ = cg_solve(self.d, self.t2, alpha, beta=self.beta, gamma=self.gamma,
                              basis=self.basis, spacing_zyx=self.spacing, rtol=self.rtol,
                              maxiter=self.maxiter, x0=self.x0)
        self.x0 = g
        r = self.d - g
        res2 = float(np.sum(self.t2 * np.sum(r * r, axis=0)))
        semi2 = float(np.vdot(g, fusion_operator(g, weight=0.0, beta=self.beta,
                                                   divergence=self.gamma,
                                                   spacing_zyx=self.spacing)))
        return math.sqrt(res2), math.sqrt(max(semi2, 0.0)), float("nan")
