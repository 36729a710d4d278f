"""Tikhonov fusion of a model displacement and a registration displacement (DESIGN §5).

The fused field ``f`` minimises, over the lattice of a :class:`~voxlung.grid.VoxelGrid`,

.. math::

    J(f) = \\frac{\\alpha}{2}\\|\\tau (f - u_{dir})\\|^2 + \\frac{1}{2}\\|f - u_{model}\\|^2
         + \\frac{\\beta}{2}\\|\\nabla_h (f - u_{model})\\|^2
         + \\frac{\\gamma}{2}\\|\\nabla_h \\cdot (f - u_{model})\\|^2 ,

norms being plain sums over voxels and components (the voxel volume is a common factor and
drops out). With ``g = f − u_model`` and ``d = u_dir − u_model`` its Euler–Lagrange equation is

.. math::  (\\alpha\\tau^2 + 1 - \\beta\\Delta_h)\\, g - \\gamma\\,\\nabla_h(\\nabla_h\\cdot g)
           = \\alpha\\tau^2 d .

Discretisation and boundary (the lattice box, not the lung: data weight and mask only enter
through ``τ``):

* ``Δ_h`` is the 7-point Laplacian with the **physical** (anisotropic) spacing and a mirror
  (Neumann) condition at the box faces: the ghost value beyond a face equals the face voxel,
  i.e. ``−Δ_h = D⁺ᵀD⁺`` with ``D⁺`` the forward differences between neighbouring voxels.
  Its eigenvectors are the DCT-II cosines, eigenvalues
  ``λ_k = Σ_a (4/h_a²) sin²(π k_a / (2 N_a))``. The constant-coefficient problem (``τ`` constant)
  is therefore solved *exactly* by a DCT-II (FFTW ``REDFT10``), a division per mode and the
  inverse DCT (``REDFT01``). A periodic FFT would wrap the field around the box (the left face
  sees the right one); zero padding changes the problem near the faces and doubles the size.
  ``tests/test_fusion.py`` shows the DCT solve equals the dense Neumann solve to 1e-10 and the
  periodic FFT does not.
* With ``γ > 0`` (the divergence term) the divergence is the central difference of the
  component along its own axis; for the per-mode system to be exact the component normal to a
  face is mirrored *oddly* there (``g·n = 0`` half a voxel outside the face: "free slip" of the
  correction ``g``, i.e. ``f·n = u_model·n`` at the box), the tangential components evenly. Each
  component then has its own basis (DST-II along its own axis, DCT-II along the others), the
  divergence maps all three onto the DCT-II basis, and each mode is a 3 × 3 system
  ``diag(1 + α + βλ_c) + γ s sᵀ`` (``s_a = sin(π k_a/N_a)/h_a``), solved exactly by
  Sherman–Morrison.
* With a spatial ``τ`` (the registration's confidence map) the operator has variable
  coefficients: preconditioned CG on the SPD operator, the preconditioner being the exact
  constant-coefficient spectral solve with ``α`` replaced by ``α · q₁₀(τ²)``, the 10th
  percentile of τ² (measured on 32³, τ = 1 in a ball and 0.1 outside, rtol 1e-8: 4 / 9 / 22 /
  33 / 20 iterations at α = 0.1 / 1 / 10 / 100 / 1000 against 4 / 9 / 24 / 48 / 34 with
  ``α · mean(τ²)``; a shift at the low end of ``ατ²`` keeps the preconditioned spectrum above
  1 with few outliers, the percentile rather than the minimum keeps a few τ ≈ 0 voxels from
  pulling it to zero). Any constant shift leaves a condition number of about
  ``(1 + α max τ²)/(1 + α min τ²)``, so the count grows slowly with α (about 50 for a τ = 0 /
  1 mask at α = 1000).

Transforms are pyfftw's multi-dimensional real-to-real FFTW plans (``pyfftw.FFTW`` with
``direction=['FFTW_REDFT10'] * 3``: ``pyfftw.builders.dct`` only offers 1-D transforms, and one
3-D r2r plan is faster than three 1-D passes), built once per (shape, spacing, dtype) and cached
in a :class:`SpectralBasis` (the last two are kept, like ``pyfftw.interfaces.cache``; pass
``basis=`` to hold one yourself). Without the divergence term the τ-constant solve is
``f = u_model + IDCT(T · DCT(u_dir − u_model))`` with ``T = α/(1 + α + βλ)`` (the FFTW
normalisation folded in, kept per (α, β)): the difference is written by one numba pass
(``voxlung.kernels.fusion``) straight into a component-first aligned buffer ``(3,) + shape``,
one batched in-place plan pair (``howmany = 3``) transforms it, and one pass adds ``u_model``
back; with ``alpha="auto"`` the α curve is built from the same DCT and the final solve only
needs the inverse transforms.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from voxlung.errors import ConvergenceError, InputError
from voxlung.grid import VoxelGrid
from voxlung.kernels.fusion import add_back, curve_sums, difference_cf, mode_power

__all__ = ["fuse", "FusionResult", "SpectralBasis", "spectral_basis", "fusion_operator",
           "FusionCase", "make_fusion_case",
           "ALPHA_RULES"]

ALPHA_RULES = ("gcv", "discrepancy", "lcurve")
_COMPONENT_AXIS = (2, 1, 0)  # component x, y, z varies along array axis 2, 1, 0 ([z, y, x])


# ----------------------------------------------------------------------------- results
@dataclass(frozen=True, eq=False)
class FusionResult:
    """The fused displacement and how it was obtained.

    Attributes
    ----------
    f : ndarray, shape ``grid.shape + (3,)``
        Fused displacement (mm, LPS components ``(x, y, z)`` last).
    alpha : float
        Data weight α used (dimensionless).
    beta : float
        Smoothness weight β (mm²).
    divergence : float
        Divergence weight γ (mm²).
    method : str
        ``"spectral"`` (exact per-mode solve) or ``"cg"`` (preconditioned CG).
    iterations : int
        CG iterations of the final solve (0 for the spectral solve).
    residual_history : tuple of float
        Relative residual ``‖r‖/‖b‖`` per CG iteration of the final solve.
    alpha_rule : str or None
        ``"gcv"``, ``"discrepancy"``, ``"lcurve"`` when α was chosen automatically, else None.
    curve : dict or None
        The α curve of the rule: ``alpha`` (grid), ``residual_norm`` (mm, ``‖τ(u_dir − f)‖``),
        ``seminorm`` (mm, ``(‖g‖² + β‖∇g‖² + γ‖∇·g‖²)^½``), ``gcv`` (mm², where computed), the
        ``target`` of the discrepancy rule and the chosen point; lists, ready to plot.
    boundary : str
        The boundary handling used (see the module docstring).
    """

    f: np.ndarray = field(repr=False)
    alpha: float
    beta: float
    divergence: float
    method: str
    iterations: int = 0
    residual_history: tuple = ()
    alpha_rule: str | None = None
    curve: dict | None = field(default=None, repr=False)
    boundary: str = ""
    preconditioner_alpha: float | None = None

    def as_dict(self) -> dict:
        """JSON-ready summary (everything but the field)."""
        return {"alpha": self.alpha, "beta": self.beta, "divergence": self.divergence,
                "method": self.method, "iterations": self.iterations,
                "residual_history": list(self.residual_history), "alpha_rule": self.alpha_rule,
                "curve": self.curve, "boundary": self.boundary,
                "preconditioner_alpha": self.preconditioner_alpha}


# ----------------------------------------------------------------------------- spectral basis
def _eig_1d(n: int, h: float, odd: bool) -> np.ndarray:
    """Eigenvalues (mm⁻²) of ``−d²/dx²`` (3-point, mirror ghost) in FFTW output order."""
    k = np.arange(1, n + 1) if odd else np.arange(n)
    return (4.0 / h**2) * np.sin(np.pi * k / (2.0 * n)) ** 2


def _parseval_1d(n: int, odd: bool) -> np.ndarray:
    """Weights ``w`` with ``Σ x² = Σ w Y²`` for unnormalised FFTW REDFT10 / RODFT10 output."""
    w = np.full(n, 2.0 / (4.0 * n))
    w[-1 if odd else 0] = 1.0 / (4.0 * n)
    return w


class SpectralBasis:
    """Cached FFTW real-to-real plans and Laplacian eigenvalues for one lattice.

    Parameters
    ----------
    shape : tuple of int
        ``(nz, ny, nx)``.
    spacing_zyx : array_like, shape (3,)
        Spacing in array-axis order (mm).
    dtype : numpy dtype
        ``float64`` (default) or ``float32``.
    divergence : bool
        Build the per-component mixed DST/DCT bases needed by the divergence term.
    threads : int
        FFTW threads.
    planner_effort : str
        FFTW planner flag. ``FFTW_ESTIMATE`` (default) plans in milliseconds; ``FFTW_MEASURE``
        takes tens of seconds for 3-D r2r transforms and gains ~25 % at 256³.

    Memory: λ and one scalar buffer (8 bytes per voxel each in float64); the τ-constant solve
    without divergence adds on first use the batched 3-component buffer (24 bytes per voxel)
    and the last transfer function (8): about 0.6 GB at 256³ in float64.
    """

    def __init__(self, shape, spacing_zyx, *, dtype=np.float64, divergence: bool = False,
                 threads: int = 2, planner_effort: str = "FFTW_ESTIMATE"):
        import pyfftw

        self.shape = tuple(int(n) for n in shape)
        self.spacing_zyx = tuple(float(h) for h in spacing_zyx)
        self.dtype = np.dtype(dtype)
        self.divergence = bool(divergence)
        self.scale = 1.0 / float(np.prod([2 * n for n in self.shape]))
        ncomp = 3 if self.divergence else 1
        self.buffers, self.forward, self.inverse = [], [], []
        self.eig1d, self.weights1d = [], []
        for c in range(ncomp):
            odd_axes = [a == _COMPONENT_AXIS[c] and self.divergence for a in range(3)]
            buf = pyfftw.empty_aligned(self.shape, dtype=self.dtype)
            fwd = [("FFTW_RODFT10" if o else "FFTW_REDFT10") for o in odd_axes]
            inv = [("FFTW_RODFT01" if o else "FFTW_REDFT01") for o in odd_axes]
            kw = dict(axes=(0, 1, 2), flags=(planner_effort, "FFTW_DESTROY_INPUT"),
                      threads=int(threads))
            self.forward.append(pyfftw.FFTW(buf, buf, direction=fwd, **kw))
            self.inverse.append(pyfftw.FFTW(buf, buf, direction=inv, **kw))
            self.buffers.append(buf)
            self.eig1d.append([_eig_1d(n, h, o) for n, h, o in
                               zip(self.shape, self.spacing_zyx, odd_axes, strict=True)])
            self.weights1d.append([_parseval_1d(n, o) for n, o in
                                   zip(self.shape, odd_axes, strict=True)])
        # λ of component 0 (all components when there is no divergence term)
        self.lam = [self._lam3(c) for c in range(ncomp)]
        self.threads, self.planner_effort = int(threads), planner_effort
        self._batch = None        # (buffer (3,) + shape, forward, inverse), built on first use
        self._transfer = None     # ((a, β), T) of the last τ-constant solve
        if self.divergence:  # divergence symbol s_a(k_a) = sin(π k_a / N_a) / h_a on the DCT grid
            self.sym = [np.sin(np.pi * np.arange(n) / n) / h
                        for n, h in zip(self.shape, self.spacing_zyx, strict=True)]

    def batch(self):
        """``(buffer, forward, inverse)``: one in-place 3-D DCT-II / DCT-III plan pair over the
        three components of a component-first aligned buffer ``(3,) + shape`` (FFTW
        ``howmany = 3``; no divergence term). Built on first use and kept."""
        if self.divergence:
            raise InputError("the batched plan is the DCT of all three components; with the "
                             "divergence term each component has its own basis")
        if self._batch is None:
            import pyfftw

            buf = pyfftw.empty_aligned((3,) + self.shape, dtype=self.dtype)
            kw = dict(axes=(1, 2, 3), flags=(self.planner_effort, "FFTW_DESTROY_INPUT"),
                      threads=self.threads)
            fwd = pyfftw.FFTW(buf, buf, direction=["FFTW_REDFT10"] * 3, **kw)
            inv = pyfftw.FFTW(buf, buf, direction=["FFTW_REDFT01"] * 3, **kw)
            self._batch = (buf, fwd, inv)
        return self._batch

    def transfer(self, a: float, beta: float) -> np.ndarray:
        """``T = a · scale / (1 + a + βλ)``: the transfer ``g = T · d`` per mode with the FFTW
        normalisation folded in (no divergence term). The last one is kept."""
        key = (float(a), float(beta))
        if self._transfer is None or self._transfer[0] != key:
            self._transfer = None
            T = self.lam[0] * beta
            T += 1.0 + a
            np.divide(a * self.scale, T, out=T)
            self._transfer = (key, T)
        return self._transfer[1]

    def _lam3(self, c: int) -> np.ndarray:
        ez, ey, ex = self.eig1d[c]
        return (ez[:, None, None] + ey[None, :, None] + ex[None, None, :]).astype(self.dtype)

    def weights(self, c: int) -> np.ndarray:
        wz, wy, wx = self.weights1d[c if self.divergence else 0]
        return wz[:, None, None] * wy[None, :, None] * wx[None, None, :]

    def matches(self, shape, spacing_zyx, dtype, divergence) -> bool:
        return (self.shape == tuple(shape) and np.allclose(self.spacing_zyx, spacing_zyx)
                and self.dtype == np.dtype(dtype) and self.divergence == bool(divergence))

    # -- transforms of one component (comp-first arrays are (3, nz, ny, nx))
    def _plan(self, c: int) -> int:
        return c if self.divergence else 0

    def coeffs(self, fields) -> list[np.ndarray]:
        """Forward transforms of the three components (list of arrays, FFTW scaling)."""
        return [self._fwd(c, fields[c]) for c in range(3)]

    def _fwd(self, c: int, x: np.ndarray) -> np.ndarray:
        p = self._plan(c)
        self.buffers[p][...] = x
        self.forward[p].execute()
        return self.buffers[p].copy()

    def _inv(self, c: int, y: np.ndarray) -> np.ndarray:
        p = self._plan(c)
        self.buffers[p][...] = y
        self.inverse[p].execute()
        out = self.buffers[p].copy()
        out *= self.scale
        return out

    def solve_coeffs(self, bhat: list, shift: float, beta: float, gamma: float) -> list:
        """Exact per-mode solve of ``(1 + shift − βΔ_h − γ∇∇·) ĝ = b̂`` in coefficient space."""
        ncomp = 3 if self.divergence else 1
        diag = [1.0 + shift + beta * self.lam[c] for c in range(ncomp)]
        ghat = [bhat[c] / diag[c if self.divergence else 0] for c in range(3)]
        if self.divergence and gamma > 0:
            q, den = self._div_hat(ghat), np.ones(self.shape)
            for c in range(3):
                den += gamma * self._sym3(c) ** 2 / self._shift(c, diag[c], fill=1.0)
            q *= gamma / den
            for c in range(3):
                ghat[c] -= self._unshift(c, self._sym3(c) * q) / diag[c]
        return ghat

    def _sym3(self, c: int) -> np.ndarray:
        a = _COMPONENT_AXIS[c]
        shape = [1, 1, 1]
        shape[a] = self.shape[a]
        return self.sym[a].reshape(shape)

    def _shift(self, c: int, y: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Component ``c``'s DST index m (mode m + 1) onto the DCT grid (mode k = m + 1)."""
        a = _COMPONENT_AXIS[c]
        out = np.full(self.shape, fill, dtype=y.dtype)
        dst = [slice(None)] * 3
        src = [slice(None)] * 3
        dst[a], src[a] = slice(1, None), slice(0, -1)
        out[tuple(dst)] = y[tuple(src)]
        return out

    def _unshift(self, c: int, y: np.ndarray) -> np.ndarray:
        a = _COMPONENT_AXIS[c]
        out = np.zeros(self.shape, dtype=y.dtype)
        dst = [slice(None)] * 3
        src = [slice(None)] * 3
        dst[a], src[a] = slice(0, -1), slice(1, None)
        out[tuple(dst)] = y[tuple(src)]
        return out

    def _div_hat(self, ghat: list) -> np.ndarray:
        """DCT coefficients of ``∇_h · g`` from the component coefficients."""
        q = np.zeros(self.shape)
        for c in range(3):
            q += self._sym3(c) * self._shift(c, ghat[c])
        return q

    def solve(self, rhs: np.ndarray, shift: float, beta: float, gamma: float) -> np.ndarray:
        """Real-space solve for a comp-first field ``rhs`` of shape ``(3,) + shape``."""
        ghat = self.solve_coeffs(self.coeffs(rhs), shift, beta, gamma)
        return np.stack([self._inv(c, ghat[c]) for c in range(3)])


_BASES: OrderedDict = OrderedDict()
_BASES_KEEP = 2


def spectral_basis(grid: VoxelGrid, *, dtype=np.float64, divergence: bool = False,
                   threads: int = 2, planner_effort: str = "FFTW_ESTIMATE") -> SpectralBasis:
    """The cached :class:`SpectralBasis` of ``grid`` (built on first use; the last 2 are kept)."""
    key = (grid.shape, tuple(np.round(grid.spacing_zyx, 12)), np.dtype(dtype).str,
           bool(divergence), int(threads), planner_effort)
    if key in _BASES:
        _BASES.move_to_end(key)
        return _BASES[key]
    b = SpectralBasis(grid.shape, grid.spacing_zyx, dtype=dtype, divergence=divergence,
                      threads=threads, planner_effort=planner_effort)
    _BASES[key] = b
    while len(_BASES) > _BASES_KEEP:
        _BASES.popitem(last=False)
    return b


# ----------------------------------------------------------------------------- real-space operator
def _pad(x: np.ndarray, axis: int, sign: float) -> np.ndarray:
    lo = np.take(x, [0], axis=axis) * sign
    hi = np.take(x, [-1], axis=axis) * sign
    return np.concatenate([lo, x, hi], axis=axis)


def _sl(axis: int, s: slice) -> tuple:
    idx = [slice(None)] * 3
    idx[axis] = s
    return tuple(idx)


def _neg_laplacian(x: np.ndarray, spacing_zyx, odd_axis: int | None) -> np.ndarray:
    out = np.zeros_like(x)
    for a in range(3):
        p = _pad(x, a, -1.0 if a == odd_axis else 1.0)
        out -= (p[_sl(a, slice(2, None))] - 2.0 * x + p[_sl(a, slice(0, -2))]) / spacing_zyx[a] ** 2
    return out


def _divergence(g: np.ndarray, spacing_zyx) -> np.ndarray:
    """Central-difference ``∇_h · g`` (comp-first ``g``), normal components mirrored oddly."""
    q = np.zeros(g.shape[1:])
    for c in range(3):
        a = _COMPONENT_AXIS[c]
        p = _pad(g[c], a, -1.0)
        q += (p[_sl(a, slice(2, None))] - p[_sl(a, slice(0, -2))]) / (2.0 * spacing_zyx[a])
    return q


def _divergence_adjoint(q: np.ndarray, spacing_zyx) -> np.ndarray:
    out = np.empty((3,) + q.shape)
    for c in range(3):
        a = _COMPONENT_AXIS[c]
        p = _pad(q, a, 1.0)
        out[c] = -(p[_sl(a, slice(2, None))] - p[_sl(a, slice(0, -2))]) / (2.0 * spacing_zyx[a])
    return out


def fusion_operator(g: np.ndarray, *, weight, beta: float, divergence: float,
                    spacing_zyx) -> np.ndarray:
    """Apply ``(w + 1 − βΔ_h − γ∇_h∇_h·)`` to a comp-first field ``g`` (shape ``(3,) + shape``).

    ``weight`` is ``w = α τ²`` (scalar or array of the grid's shape). The matrix-free reference
    of the operator the spectral and CG solves invert (boundary as in the module docstring).
    """
    out = np.empty_like(g)
    for c in range(3):
        odd = _COMPONENT_AXIS[c] if divergence > 0 else None
        out[c] = (1.0 + weight) * g[c] + beta * _neg_laplacian(g[c], spacing_zyx, odd)
    if divergence > 0:
        out += divergence * _divergence_adjoint(_divergence(g, spacing_zyx), spacing_zyx)
    return out


# ----------------------------------------------------------------------------- validation
def _check_field(u, grid: VoxelGrid, name: str) -> np.ndarray:
    u = np.asarray(u)
    expect = grid.shape + (3,)
    if u.ndim != 4 or u.shape[-1] != 3:
        raise InputError(f"{name} is not a vector field: shape {u.shape}, expected {expect} "
                         "(components (x, y, z) in mm as the last axis)")
    if u.shape != expect:
        raise InputError(f"{name} has shape {u.shape} but the grid is {grid.shape}: expected "
                         f"{expect}; resample both fields onto one grid first")
    if not np.issubdtype(u.dtype, np.floating):
        u = u.astype(np.float64)
    if not np.isfinite(np.sum(u)) and not np.isfinite(u).all():
        bad = int(np.count_nonzero(~np.isfinite(u)))
        raise InputError(f"{name} holds {bad} NaN/inf values; fill or mask them (give τ = 0 "
                         "there) before fusing")
    return u


def _check_number(value, name: str, unit: str, *, positive_ok_zero=True) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number ({unit}), got {value!r}") from None
    if not math.isfinite(v) or v < 0:
        raise InputError(f"{name} must be finite and ≥ 0 ({unit}), got {value!r}")
    return v


def _check_tau(tau, mask, grid: VoxelGrid):
    """τ² as a scalar (constant τ) or an array; None means τ ≡ 1."""
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != grid.shape:
            raise InputError(f"mask has shape {mask.shape}, expected the grid's {grid.shape}")
        mask = mask.astype(bool)
        if not mask.any():
            raise InputError("mask is empty: no voxel would carry registration data")
    if tau is None and mask is None:
        return None
    t = np.ones(grid.shape) if tau is None else np.asarray(tau, dtype=np.float64)
    if t.ndim == 0:
        t = np.full(grid.shape, float(t))
    if t.shape != grid.shape:
        raise InputError(f"tau has shape {t.shape}, expected the grid's {grid.shape} "
                         "(one confidence per voxel) or a scalar")
    if not np.isfinite(t).all():
        raise InputError("tau holds NaN/inf values; it must be a confidence in [0, 1]")
    if t.min() < 0 or t.max() > 1:
        raise InputError(f"tau must lie in [0, 1] (a confidence), got values in "
                         f"[{t.min():.3g}, {t.max():.3g}]")
    if mask is not None:
        t = np.where(mask, t, 0.0)
    if not t.any():
        raise InputError("tau is zero everywhere" + (" inside the mask" if mask is not None
                                                      else "") +
                         ": the registration would carry no weight; give a confidence > 0")
    t2 = t * t
    if np.all(t2 == t2.flat[0]):
        return float(t2.flat[0])
    return t2


# ----------------------------------------------------------------------------- solvers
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


def _spectral_fuse(u_model, u_dir, basis: SpectralBasis, a: float, beta: float, gamma: float,
                   dtype) -> np.ndarray:
    """``f = u_model + g``, ``(1 + a − βΔ_h − γ∇∇·) g = a (u_dir − u_model)``, exactly."""
    if not basis.divergence:
        buf, fwd, _ = basis.batch()
        difference_cf(_c(u_dir), _c(u_model), buf)
        fwd.execute()
        return _spectral_finish(u_model, basis, a, beta, dtype)
    f = np.empty(u_model.shape, dtype=dtype)
    d = np.stack([u_dir[..., c] - u_model[..., c] for c in range(3)])
    g = basis.solve(a * d, a, beta, gamma)
    for c in range(3):
        np.add(u_model[..., c], g[c], out=f[..., c])
    return f


def _c(u: np.ndarray) -> np.ndarray:
    """``u`` as the kernels take it: C-contiguous float32 or float64 (a copy only if not)."""
    if u.dtype not in (np.float32, np.float64):
        return np.ascontiguousarray(u, dtype=np.float64)
    return u if u.flags.c_contiguous else np.ascontiguousarray(u)


def _spectral_finish(u_model, basis: SpectralBasis, a: float, beta: float, dtype) -> np.ndarray:
    """``f = u_model + IDCT(T · d̂)`` from the DCT ``d̂`` of the difference, held in the batched
    buffer (no divergence term)."""
    buf, _, inv = basis.batch()
    buf *= basis.transfer(a, beta)
    inv.execute()
    f = np.empty(u_model.shape, dtype=dtype)
    add_back(_c(u_model), buf, f)
    return f


class _SpectralCurve:
    """Residual, seminorm and GCV of the τ-constant problem as functions of α (exact, per mode)."""

    def __init__(self, basis: SpectralBasis, d_fields, t2: float, beta: float, gamma: float):
        """``d_fields``: the comp-first difference ``u_dir − u_model``, or None when its DCT is
        already in ``basis.batch()``'s buffer (no divergence term; the buffer is only read)."""
        self.basis, self.t2, self.beta, self.gamma = basis, t2, beta, gamma
        self.n = 3 * int(np.prod(basis.shape))
        if not basis.divergence:
            if d_fields is None:
                dhat = basis.batch()[0]
            else:
                dhat = np.stack(basis.coeffs(d_fields))
            self.power = mode_power(dhat, *basis.weights1d[0], np.empty(basis.shape))
            self.eig = [np.asarray(e, dtype=np.float64) for e in basis.eig1d[0]]
            self.round32 = basis.dtype == np.dtype(np.float32)
        else:
            self.dhat = basis.coeffs(d_fields)

    def evaluate(self, alpha: float) -> tuple[float, float, float]:
        a = alpha * self.t2
        b = self.basis
        if not b.divergence:   # one pass over the modes, h = a / (1 + a + βλ) the transfer of g
            res2, semi2, trace = (float(v) for v in
                                  curve_sums(self.power, *self.eig, float(a), float(self.beta),
                                             self.round32))
            trace *= 3.0
        else:
            ghat = b.solve_coeffs([a * dh for dh in self.dhat], a, self.beta, self.gamma)
            res2 = semi2 = trace = 0.0
            for c in range(3):
                w = b.weights(c)
                res2 += float(np.sum(w * (self.dhat[c] - ghat[c]) ** 2))
                semi2 += float(np.sum(w * (1.0 + self.beta * b.lam[c]) * ghat[c] ** 2))
                trace += float(np.sum(a / (1.0 + a + self.beta * b.lam[c])))
            wdct = np.multiply.outer(np.multiply.outer(*[_parseval_1d(n, False)
                                                         for n in b.shape[:2]]),
                                     _parseval_1d(b.shape[2], False))
            semi2 += self.gamma * float(np.sum(wdct * b._div_hat(ghat) ** 2))
            if self.gamma > 0:  # Sherman–Morrison correction of the trace, per mode
                diag = [1.0 + a + self.beta * b.lam[c] for c in range(3)]
                s2d = [b._sym3(c) ** 2 / b._shift(c, diag[c], fill=1.0) for c in range(3)]
                s2d2 = [b._sym3(c) ** 2 / b._shift(c, diag[c], fill=1.0) ** 2 for c in range(3)]
                trace -= float(np.sum(a * self.gamma * sum(s2d2) / (1.0 + self.gamma * sum(s2d))))
        # residual of the weighted data term ‖τ(u_dir − f)‖ = τ ‖d − g‖
        res2 *= self.t2
        gcv = self.n * res2 / (self.n - trace) ** 2
        return math.sqrt(res2), math.sqrt(semi2), gcv


class _CGCurve:
    """Residual and seminorm as functions of α by CG solves (spatial τ)."""

    def __init__(self, solve, d, t2, beta, gamma, spacing_zyx):
        self.solve, self.d, self.t2, self.beta, self.gamma = solve, d, t2, beta, gamma
        self.spacing = spacing_zyx
        self.x0 = None

    def evaluate(self, alpha: float):
        # warm start from the last point of the curve (neighbouring α: few iterations)
        g, _, _ = self.solve(alpha, x0=self.x0)
        self.x0 = g
        r = self.d - g
        res2 = float(np.sum(self.t2 * np.sum(r * r, axis=0)))
        semi2 = float(np.vdot(g, fusion_operator(g, weight=0.0, beta=self.beta,
                                                   divergence=self.gamma,
                                                   spacing_zyx=self.spacing)))
        return math.sqrt(res2), math.sqrt(max(semi2, 0.0)), float("nan")


def _choose_alpha(curve, rule: str, alphas: np.ndarray, *, target: float | None):
    """Evaluate the curve on ``alphas``, pick α by ``rule`` and refine it; return (α, dict)."""
    from scipy.optimize import brentq, minimize_scalar

    vals = np.array([curve.evaluate(float(a)) for a in alphas])
    res, semi, gcv = vals[:, 0], vals[:, 1], vals[:, 2]
    out = {"rule": rule, "alpha": alphas.tolist(), "residual_norm": res.tolist(),
           "seminorm": semi.tolist()}
    if np.isfinite(gcv).all():
        out["gcv"] = gcv.tolist()
    la = np.log10(alphas)
    if rule == "gcv":
        i = int(np.argmin(gcv))
        lo, hi = la[max(i - 1, 0)], la[min(i + 1, len(la) - 1)]
        opt = minimize_scalar(lambda x: curve.evaluate(10.0**x)[2], bounds=(lo, hi),
                              method="bounded", options={"xatol": 1e-3})
        chosen = 10.0 ** float(opt.x)
        out["bracketed"] = 0 < i < len(la) - 1
    elif rule == "discrepancy":
        out["target"] = target
        phi = res - target                      # decreasing in α
        sign_change = np.nonzero((phi[:-1] > 0) & (phi[1:] <= 0))[0]
        if len(sign_change):
            i = int(sign_change[0])
            chosen = 10.0 ** brentq(lambda x: curve.evaluate(10.0**x)[0] - target,
                                    la[i], la[i + 1], xtol=1e-4)
            out["bracketed"] = True
        else:   # the whole curve lies on one side: the end closest to the target
            chosen = float(alphas[0] if phi[0] <= 0 else alphas[-1])
            out["bracketed"] = False
    else:  # lcurve: maximum curvature of (log ‖r‖, log seminorm) in log α
        x, y = np.log(np.maximum(res, 1e-300)), np.log(np.maximum(semi, 1e-300))
        dx, dy = np.gradient(x, la), np.gradient(y, la)
        ddx, ddy = np.gradient(dx, la), np.gradient(dy, la)
        kappa = (dx * ddy - ddx * dy) / np.maximum((dx**2 + dy**2) ** 1.5, 1e-300)
        out["curvature"] = kappa.tolist()
        i = int(np.argmax(kappa[1:-1])) + 1
        chosen = float(alphas[i])
        out["bracketed"] = True
    r, s, gv = curve.evaluate(chosen)
    out["chosen"] = {"alpha": chosen, "residual_norm": r, "seminorm": s,
                     "gcv": gv if math.isfinite(gv) else None}
    return chosen, out


# ----------------------------------------------------------------------------- public
def fuse(u_model, u_dir, *, grid: VoxelGrid, alpha="auto", beta: float = 4.0, tau=None,
         mask=None, divergence: float = 0.0, noise_mm: float | None = None,
         alpha_rule: str | None = None, alphas=None, rtol: float = 1e-8, maxiter: int = 200,
         method: str = "auto", dtype=np.float64, basis: SpectralBasis | None = None,
         threads: int = 2, model_grid: VoxelGrid | None = None,
         dir_grid: VoxelGrid | None = None) -> FusionResult:
    """Fuse a model displacement with a registration displacement (Tikhonov, DESIGN §5).

    Minimises ``α/2 ‖τ(f − u_dir)‖² + ½‖f − u_model‖² + β/2 ‖∇(f − u_model)‖²
    (+ γ/2 ‖∇·(f − u_model)‖²)`` over ``f`` on the lattice of ``grid`` (see the module
    docstring for the discretisation and the boundary).

    Parameters
    ----------
    u_model : ndarray, shape ``grid.shape + (3,)``
        Forward-model displacement ``u_model`` (mm, LPS components ``(x, y, z)`` last).
    u_dir : ndarray, shape ``grid.shape + (3,)``
        Registration (DIR) displacement ``u_dir`` (mm, same convention).
    grid : VoxelGrid
        The lattice of both fields; the gradient uses its physical (anisotropic) spacing.
    alpha : float or "auto"
        Data weight α (dimensionless: the weight of the registration relative to the model).
        ``"auto"`` chooses it by ``alpha_rule``.
    beta : float
        Smoothness weight β of the correction ``g = f − u_model`` (mm²): corrections shorter
        than about ``√β`` mm are damped.
    tau : ndarray of shape ``grid.shape``, float or None
        Registration confidence τ (dimensionless, in [0, 1]); None means τ ≡ 1.
    mask : ndarray of bool, shape ``grid.shape``, optional
        Where the registration is used at all: τ is set to 0 outside (τ = mask if ``tau`` is
        None). The regulariser acts on the whole box.
    divergence : float
        Divergence weight γ (mm²); changes the boundary of the normal components (module doc).
    noise_mm : float, optional
        Noise σ of each component of ``u_dir`` (mm), e.g. from the registration's diagnostics;
        selects the discrepancy rule ``‖τ(u_dir − f)‖² = σ² · 3 Σ τ²``.
    alpha_rule : {"gcv", "discrepancy", "lcurve"}, optional
        Rule of ``alpha="auto"``: default "discrepancy" when ``noise_mm`` is given, else "gcv"
        (τ constant; the influence-matrix trace is analytic per mode) or "lcurve" (spatial τ).
    alphas : array_like, optional
        α grid of the curve (default ``logspace(-3, 4, 29)``).
    rtol, maxiter : float, int
        CG tolerance on ``‖r‖/‖b‖`` and iteration bound (spatial τ); exceeding the bound raises
        :class:`~voxlung.errors.ConvergenceError`.
    method : {"auto", "spectral", "cg"}
        "auto": spectral when τ is constant, else CG.
    dtype : float64 or float32
        Working precision of the spectral solve (float32 halves the memory: 256³ × 3 is 400 MB
        per float64 field).
    basis : SpectralBasis, optional
        Plans to reuse (default: the cached :func:`spectral_basis` of ``grid``).
    threads : int
        FFTW threads.
    model_grid, dir_grid : VoxelGrid, optional
        Grids the fields came on; refused unless they equal ``grid``.

    Returns
    -------
    FusionResult

    Raises
    ------
    InputError
        Fields not vector fields on ``grid`` / on different grids, NaN in a field, α < 0 or NaN,
        β < 0, τ outside [0, 1] or all zero, an unknown rule, GCV asked for a spatial τ, the
        discrepancy rule without ``noise_mm``.
    ConvergenceError
        CG exceeded ``maxiter``.

    Notes
    -----
    Measured cost (``benchmarks/bench_fusion.py --parts spectral --rounds 2``, loaded 2-core
    machine, pyfftw 2 threads, FFTW_ESTIMATE for the fusion and the baselines alike, warm plans,
    medians of 3 per round, ratio per round, median over the rounds): τ ≡ 1 at 256³, float64
    3-component fields, fixed α: 8.8 s = 7.6× one real-to-complex FFT of one 256³ float64
    field (7.4–7.8× over the rounds; 7.9× in a 3-round run at a heavier load), 2.5× one complex
    FFT, 7.5× one DCT-II (the floor is the 6 DCTs); ``alpha="auto"`` (GCV: 3 DCTs, ~45
    one-pass evaluations of the α curve, 3 inverse DCTs) 9.9 s = 8.5× the real FFT
    (8.1–9.0×), 2.8× the complex FFT. float32: 5.8× the (float64) real FFT. At 128³ and 192³
    the DCT-II plan of FFTW_ESTIMATE costs 2–3× the real FFT, and the fixed-α fusion 21× and
    15× it (7.0× one DCT).
    """
    if not isinstance(grid, VoxelGrid):
        raise InputError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
    for name, g in (("u_model", model_grid), ("u_dir", dir_grid)):
        if g is not None and not grid.same_as(g):
            raise InputError(f"{name} lives on another grid ({g!r}) than the fusion grid "
                             f"({grid!r}); resample it onto one grid first")
    u_model = _check_field(u_model, grid, "u_model")
    u_dir = _check_field(u_dir, grid, "u_dir")
    beta = _check_number(beta, "beta", "mm²")
    gamma = _check_number(divergence, "divergence", "mm²")
    if rtol <= 0 or not math.isfinite(rtol):
        raise InputError(f"rtol must be a positive number, got {rtol!r}")
    if int(maxiter) < 1:
        raise InputError(f"maxiter must be ≥ 1, got {maxiter!r}")
    auto = isinstance(alpha, str)
    if auto and alpha != "auto":
        raise InputError(f"alpha must be a number ≥ 0 or 'auto', got {alpha!r}")
    if not auto:
        alpha = _check_number(alpha, "alpha", "dimensionless")
    if noise_mm is not None:
        noise_mm = _check_number(noise_mm, "noise_mm", "mm")
    t2 = _check_tau(tau, mask, grid)
    spatial = isinstance(t2, np.ndarray)
    if method not in ("auto", "spectral", "cg"):
        raise InputError(f"method must be 'auto', 'spectral' or 'cg', got {method!r}")
    if method == "spectral" and spatial:
        raise InputError("method='spectral' needs a constant τ; a spatial τ is solved by CG "
                         "(method='auto' or 'cg')")
    use_cg = spatial or method == "cg"
    dtype = np.dtype(dtype)
    if dtype not in (np.dtype(np.float64), np.dtype(np.float32)):
        raise InputError(f"dtype must be float64 or float32, got {dtype}")
    if use_cg:
        dtype = np.dtype(np.float64)
    t2c = 1.0 if t2 is None else t2
    if basis is None:
        basis = spectral_basis(grid, dtype=dtype, divergence=gamma > 0, threads=threads)
    elif not basis.matches(grid.shape, grid.spacing_zyx, dtype, gamma > 0):
        raise InputError("basis was built for another grid, dtype or divergence setting")
    spacing = grid.spacing_zyx
    boundary = ("mirror (Neumann) at the box faces, DCT-II" if gamma == 0 else
                "tangential components mirrored, normal component odd (g·n = 0), DCT/DST-II")

    # --- α
    rule, curve_out = None, None
    if auto:
        rule = alpha_rule or ("discrepancy" if noise_mm is not None else
                              ("lcurve" if spatial else "gcv"))
        if rule not in ALPHA_RULES:
            raise InputError(f"alpha_rule must be one of {ALPHA_RULES}, got {rule!r}")
        if rule == "discrepancy" and noise_mm is None:
            raise InputError("alpha_rule='discrepancy' needs noise_mm (the registration's noise "
                             "σ per component, mm)")
        if rule == "gcv" and spatial:
            raise InputError("alpha_rule='gcv' needs a constant τ (the influence-matrix trace is "
                             "analytic only then); give noise_mm for the discrepancy rule, use "
                             "alpha_rule='lcurve', or a number for alpha")
        grid_alphas = (np.logspace(-3, 4, 29) if alphas is None
                       else np.asarray(alphas, dtype=np.float64))
        if grid_alphas.ndim != 1 or len(grid_alphas) < 3 or np.any(grid_alphas <= 0) \
                or np.any(np.diff(grid_alphas) <= 0):
            raise InputError("alphas must be ≥ 3 increasing positive numbers")
        spectral_batch = not spatial and not use_cg and gamma == 0
        if spectral_batch:   # d̂ = DCT(u_dir − u_model) stays in the batched buffer for the end
            buf, fwd, _ = basis.batch()
            difference_cf(_c(u_dir), _c(u_model), buf)
            fwd.execute()
            d = None
        else:
            d = np.stack([u_dir[..., c] - u_model[..., c] for c in range(3)]).astype(np.float64)
        target = None
        if noise_mm is not None:
            wsum = 3.0 * (float(np.sum(t2)) if spatial else t2c * grid.size)
            target = noise_mm * math.sqrt(wsum)
        if spatial:
            # the curve needs residual and seminorm to a few digits, not the final rtol
            curve_rtol = max(rtol, 1e-5)

            def solve_g(a, x0=None):
                return _cg_solve(d, t2, a, beta, gamma, basis, spacing, curve_rtol, maxiter,
                                 x0=x0)
            curve = _CGCurve(solve_g, d, t2, beta, gamma, spacing)
        else:
            curve = _SpectralCurve(basis, d, t2c, beta, gamma)
        alpha, curve_out = _choose_alpha(curve, rule, grid_alphas, target=target)
        del d, curve

    # --- final solve
    if auto and spectral_batch:
        f = _spectral_finish(u_model, basis, alpha * t2c, beta, dtype)
        return FusionResult(f=f, alpha=float(alpha), beta=beta, divergence=gamma,
                            method="spectral", alpha_rule=rule, curve=curve_out,
                            boundary=boundary)
    if not use_cg:
        f = _spectral_fuse(u_model, u_dir, basis, alpha * t2c, beta, gamma, dtype)
        return FusionResult(f=f, alpha=float(alpha), beta=beta, divergence=gamma,
                            method="spectral", alpha_rule=rule, curve=curve_out,
                            boundary=boundary)
    d = np.stack([u_dir[..., c] - u_model[..., c] for c in range(3)]).astype(np.float64)
    t2a = t2 if spatial else np.full(grid.shape, t2c)
    g, it, hist, pa = _cg_solve(d, t2a, alpha, beta, gamma, basis, spacing, rtol, maxiter,
                                full=True)
    f = np.empty(u_model.shape, dtype=np.float64)
    for c in range(3):
        np.add(u_model[..., c], g[c], out=f[..., c])
    return FusionResult(f=f, alpha=float(alpha), beta=beta, divergence=gamma, method="cg",
                        iterations=it, residual_history=tuple(hist), alpha_rule=rule,
                        curve=curve_out, boundary=boundary, preconditioner_alpha=pa)


def _cg_solve(d, t2, alpha, beta, gamma, basis, spacing, rtol, maxiter, *, full=False,
              x0=None):
    """CG on ``(ατ² + 1 − βΔ − γ∇∇·) g = ατ² d`` preconditioned by the spectral solve with the
    constant shift ``α · q₁₀(τ²)`` (module docstring: measured against ``α · mean(τ²)``)."""
    w = alpha * t2
    b = w[None] * d
    pa = alpha * float(np.quantile(t2, 0.1))

    def apply_A(x):
        return fusion_operator(x, weight=w, beta=beta, divergence=gamma, spacing_zyx=spacing)

    def precond(r):
        return basis.solve(r, pa, beta, gamma)

    g, it, hist = _pcg(apply_A, b, precond, rtol=rtol, maxiter=int(maxiter), x0=x0)
    return (g, it, hist, pa) if full else (g, it, hist)


# ----------------------------------------------------------------------------- synthetic case
@dataclass(frozen=True, eq=False)
class FusionCase:
    """A synthetic fusion problem with a known truth (tests, benchmarks, notebooks).

    ``u_model = truth + bias`` (a smooth model error), ``u_dir = truth + noise`` (white,
    σ = ``noise_mm`` per component); fields in mm, ``grid.shape + (3,)``.
    """

    grid: VoxelGrid
    truth: np.ndarray = field(repr=False)
    u_model: np.ndarray = field(repr=False)
    u_dir: np.ndarray = field(repr=False)
    noise_mm: float


def make_fusion_case(shape=(32, 32, 32), spacing=(1.0, 1.0, 1.0), *, noise_mm: float = 1.0,
                     bias_mm: float = 2.0, motion_mm: float = 8.0, seed: int = 0,
                     dtype=np.float64) -> FusionCase:
    """Build a :class:`FusionCase`: a smooth breathing-like truth (largest along z, SI), a
    smooth bias of amplitude ``bias_mm`` (mm) and white noise ``noise_mm`` (mm)."""
    grid = VoxelGrid(tuple(shape), spacing=spacing)
    rng = np.random.default_rng(seed)
    z, y, x = (np.linspace(0.0, 1.0, n)[s] for n, s in
               zip(grid.shape, (np.s_[:, None, None], np.s_[None, :, None],
                                np.s_[None, None, :]), strict=True))
    truth = np.empty(grid.shape + (3,), dtype=dtype)
    truth[..., 2] = motion_mm * (1 - z) ** 2 * (0.8 + 0.2 * np.cos(np.pi * x) * np.cos(np.pi * y))
    truth[..., 1] = 0.3 * motion_mm * np.sin(np.pi * y) * (0.5 + 0.5 * z)
    truth[..., 0] = 0.2 * motion_mm * np.sin(2 * np.pi * x) * np.sin(np.pi * z)
    bias = np.empty_like(truth)
    for c in range(3):
        ph = rng.uniform(0, 2 * np.pi, 3)
        bias[..., c] = bias_mm * (np.cos(np.pi * x + ph[0]) * np.cos(1.5 * np.pi * y + ph[1])
                                  * np.cos(np.pi * z + ph[2]))
    u_model = truth + bias
    u_dir = truth + rng.normal(0.0, noise_mm, truth.shape).astype(dtype)
    return FusionCase(grid=grid, truth=truth, u_model=u_model, u_dir=u_dir,
                      noise_mm=float(noise_mm))
