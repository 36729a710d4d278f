"""Relaxation on one level: Jacobi-preconditioned Chebyshev smoothing and its ``λ_max``.

A level's smoother works on ``D⁻¹A`` (``D`` the diagonal of the level operator ``A``):
Chebyshev polynomials of degree ``degree`` on ``[λ_max / ratio, λ_max]`` (Saad's three-term
recurrence), with ``λ_max`` of ``D⁻¹A`` estimated by CG-Lanczos (:func:`lambda_max`).

- :class:`Level` — one level's operator, transfer to the next coarser level, ``D⁻¹``,
  ``λ_max`` and smoother vectors (:func:`make_level`, refreshed by :func:`refresh_level`);
- :class:`Chebyshev` — the smoother settings and its sweeps, on one vector
  (:meth:`Chebyshev.smooth`) or a pair (:meth:`Chebyshev.smooth_pair`).

The vector updates of each Chebyshev step run as one fused numba kernel
(:mod:`voxlung.kernels.vector`, :mod:`voxlung.kernels.pair`); ``_FUSED = False`` selects
the NumPy reference path (tests).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from voxlung.kernels import pair as _pair
from voxlung.kernels import vector as _v
from voxlung.threads import serial_below

__all__ = ["Level", "Chebyshev", "make_level", "refresh_level", "lambda_max",
           "lambda_max_threads", "inverse_diagonal"]

#: Fused numba vector updates in the smoother (False: the NumPy reference path).
_FUSED = True

#: Storage of the smoothers' inverse diagonals ``D⁻¹`` (preconditioner-only data).
_DINV_DTYPE = np.float32


@dataclass
class Level:
    """One smoothed level of the V-cycle (all but the coarsest)."""

    op: object               # .apply(x, out), .diagonal(), .free, .shape
    transfer: object         # .restrict(r_fine, out_coarse), .prolong_add(x_coarse, out_fine)
    dinv: np.ndarray
    lmax: float
    r: np.ndarray
    d: np.ndarray
    t: np.ndarray | None     # None: the operator updates residuals in place (apply_sub)
    x: np.ndarray | None     # coarse levels only (the finest writes into the caller's array)
    b: np.ndarray | None


def inverse_diagonal(op, out: np.ndarray | None = None) -> np.ndarray:
    """``D⁻¹`` of ``op`` (0 where the diagonal is not positive), in ``_DINV_DTYPE`` or into
    ``out``; the operator does not keep its diagonal for it.

    ``D⁻¹`` only scales the smoother (a preconditioner): float32 (half its memory) changes the
    V-cycle only to float32 rounding of ``D``, not the CG iteration counts."""
    diag = op.diagonal(keep=False)
    if out is None:
        out = np.zeros(diag.shape, dtype=_DINV_DTYPE)
    else:
        out[...] = 0.0
    np.divide(1.0, diag, out=out, where=diag > 0)
    return out


def make_level(op, transfer, *, finest: bool, smoother_dtype) -> Level:
    """The smoother's data of one level: ``D⁻¹``, ``λ_max`` and its vectors."""
    dinv = inverse_diagonal(op)
    lmax = lambda_max_threads(op, dinv)
    s = op.shape
    # an operator with an in-place residual update (r −= A d) needs no vector for A d
    t = None if getattr(op, "in_place_residual", False) else np.zeros(s)
    # the level's vectors in smoother_dtype (compact storage: t is None on every level,
    # so every product of the smoother reads d and updates r in place)
    dt = smoother_dtype if t is None else np.float64
    # the finest level smooths into the caller's output and reads the caller's rhs
    xb = (None, None) if finest else (np.zeros(s, dt), np.zeros(s, dt))
    return Level(op, transfer, dinv, lmax, np.zeros(s, dt), np.zeros(s, dt), t, *xb)


def refresh_level(L: Level, op) -> None:
    """Point ``L`` at the operator ``op`` of new moduli on the same structure: its ``D⁻¹``
    (in place) and ``λ_max`` follow; the vectors stay."""
    L.op = op
    inverse_diagonal(op, L.dinv)
    L.lmax = lambda_max_threads(op, L.dinv)


def lambda_max_threads(op, dinv) -> float:
    """:func:`lambda_max` under the V-cycle's thread rule: a level below
    :data:`~voxlung.threads.PARALLEL_MIN_DOFS` unknowns on one numba thread (the small
    levels' Lanczos products would otherwise wake a thread team each, a large part of the
    set-up on shared cores)."""
    with serial_below(int(np.prod(op.shape))):
        return lambda_max(op, dinv)


def lambda_max(op, dinv, iters: int = 15) -> float:
    """Largest eigenvalue of ``D⁻¹A`` (× 1.05) from the Lanczos tridiagonal matrix of
    ``iters`` Jacobi-preconditioned CG steps on a random right-hand side.

    CG-Lanczos finds the extreme eigenvalue far faster than power iteration; an
    under-estimate would make the Chebyshev smoother amplify the top of the spectrum.
    """
    rng = np.random.default_rng(0)
    r = rng.standard_normal(op.shape)
    r *= op.free
    z = dinv * r
    p = z.copy()
    q = np.empty(op.shape)
    rz = float(np.vdot(r, z))
    alphas, betas = [], []
    rf, zf, pf, qf, df = (v.reshape(-1) for v in (r, z, p, q, dinv))
    for _ in range(iters):
        if rz <= 0.0:
            break
        op.apply_masked(p, q)
        pq = float(np.vdot(p, q))
        if pq <= 0.0:
            break
        alpha = rz / pq
        rz_new = _v.jacobi_residual_step(rf, qf, zf, df, alpha)
        alphas.append(alpha)
        betas.append(rz_new / rz)
        rz = rz_new
        _v.cg_direction(pf, zf, betas[-1])
    if not alphas:
        return 1.0
    k = len(alphas)
    T = np.zeros((k, k))
    for m in range(k):
        T[m, m] = 1.0 / alphas[m] + (betas[m - 1] / alphas[m - 1] if m > 0 else 0.0)
        if m + 1 < k:
            T[m, m + 1] = T[m + 1, m] = np.sqrt(betas[m]) / alphas[m]
    return 1.05 * float(np.linalg.eigvalsh(T).max())


@dataclass(frozen=True)
class Chebyshev:
    """Chebyshev smoothing in ``D⁻¹A`` of ``degree`` steps on the finest level and
    ``coarse_degree`` on the others, on ``[λ_max / ratio, λ_max]``."""

    degree: int
    coarse_degree: int
    ratio: float

    def _bounds(self, L: Level, finest: bool):
        """``(θ, δ, σ, ρ₀, degree)`` of the recurrence on ``L``."""
        lmax = L.lmax
        lmin = lmax / self.ratio
        theta = 0.5 * (lmax + lmin)
        delta = 0.5 * (lmax - lmin)
        sigma = theta / delta
        return theta, delta, sigma, 1.0 / sigma, self.degree if finest else self.coarse_degree

    def smooth(self, L: Level, x: np.ndarray, b: np.ndarray, zero_guess: bool,
               finest: bool) -> None:
        """Chebyshev smoothing of ``A x = b`` in place (Saad's three-term recurrence).

        ``zero_guess`` promises ``x = 0`` (it is then overwritten, not read). The vector
        updates of each step run as one fused kernel (:mod:`voxlung.kernels.vector`)."""
        theta, delta, sigma, rho, degree = self._bounds(L, finest)
        if _FUSED and L.t is None:  # residual updated in place by the operator: no t
            xf, rf, df, dinvf = (v.reshape(-1) for v in (x, L.r, L.d, L.dinv))
            np.copyto(L.r, b)
            if not zero_guess:
                L.op.apply_sub(x, L.r)
            _v.cheb_start_r(xf, rf, df, dinvf, 1.0 / theta, zero_guess)
            for _ in range(1, degree):
                L.op.apply_sub(L.d, L.r)
                rho_new = 1.0 / (2.0 * sigma - rho)
                _v.cheb_step_r(xf, rf, df, dinvf, rho_new * rho, 2.0 * rho_new / delta)
                rho = rho_new
            return
        if L.t is None:  # the reference paths below need the product vector
            L.t = np.zeros(L.r.shape)
        if not _FUSED:
            _smooth_reference(L, x, b, zero_guess, theta, delta, sigma, rho, degree)
            return
        r, d, t = L.r, L.d, L.t
        xf, rf, df, tf, dinvf = (v.reshape(-1) for v in (x, r, d, t, L.dinv))
        if not zero_guess:
            L.op.apply_masked(x, t)
        _v.cheb_start(xf, b.reshape(-1), tf, rf, df, dinvf, 1.0 / theta, zero_guess)
        for _ in range(1, degree):
            L.op.apply_masked(d, t)
            rho_new = 1.0 / (2.0 * sigma - rho)
            _v.cheb_step(xf, rf, df, tf, dinvf, rho_new * rho, 2.0 * rho_new / delta)
            rho = rho_new

    def smooth_pair(self, L: Level, vectors, x, b, zero_guess: bool, finest: bool,
                    product: Callable) -> None:
        """:meth:`smooth` on a pair (fused kernels only): ``vectors`` are the level's pair
        work vectors ``(r, d, t)`` and ``product(op, v, out)`` the pair operator product."""
        r, d, t = vectors
        theta, delta, sigma, rho, degree = self._bounds(L, finest)
        xf, rf, df, tf, bf = (v.reshape(-1, 2) for v in (x, r, d, t, b))
        dinvf = L.dinv.reshape(-1)
        if not zero_guess:
            product(L.op, x, t)
        _pair.cheb_start2(xf, bf, tf, rf, df, dinvf, 1.0 / theta, zero_guess)
        for _ in range(1, degree):
            product(L.op, d, t)
            rho_new = 1.0 / (2.0 * sigma - rho)
            _pair.cheb_step2(xf, rf, df, tf, dinvf, rho_new * rho, 2.0 * rho_new / delta)
            rho = rho_new


def _smooth_reference(L: Level, x, b, zero_guess, theta, delta, sigma, rho, degree) -> None:
    """NumPy reference path of :meth:`Chebyshev.smooth` (for comparison and tests)."""
    r, d, t = L.r, L.d, L.t
    if zero_guess:
        x[...] = 0.0
        r[...] = b
    else:
        L.op.apply_masked(x, t)
        np.subtract(b, t, out=r)
    np.multiply(L.dinv, r, out=d)
    d /= theta
    for it in range(degree):
        x += d
        if it == degree - 1:
            break
        L.op.apply_masked(d, t)
        r -= t
        rho_new = 1.0 / (2.0 * sigma - rho)
        d *= rho_new * rho
        d += (2.0 * rho_new / delta) * (L.dinv * r)
        rho = rho_new
