"""The exact τ-constant fusion solve, per wavenumber (DCT-II / DST-II via pyfftw).

With ``τ`` constant the operator ``1 + a − βΔ_h − γ∇_h∇_h·`` is diagonal (γ = 0) or 3 × 3
block-diagonal (γ > 0, solved by Sherman–Morrison) in the cosine / mixed sine-cosine bases of
the mirror boundary (see :mod:`voxlung.fusion`). :class:`SpectralBasis` holds the FFTW plans
and the Laplacian's eigenvalues of one lattice; :func:`spectral_fuse` is the exact solve and
:class:`SpectralCurve` the α curve (residual, seminorm, GCV) of the same problem, per mode.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np

from voxlung.errors import InputError
from voxlung.fusion.operator import COMPONENT_AXIS
from voxlung.grid import VoxelGrid
from voxlung.kernels.fusion import add_back, curve_sums, difference_cf, mode_power

__all__ = ["SpectralBasis", "spectral_basis", "spectral_fuse", "spectral_finish",
           "forward_difference", "SpectralCurve"]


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
        FFTW planner flag. ``FFTW_ESTIMATE`` (default) plans at once; ``FFTW_MEASURE`` times
        candidate plans, which for 3-D r2r transforms takes far longer than it saves on a
        few solves, and pays only for many solves on one large lattice.

    Memory: λ and one scalar buffer (8 bytes per voxel each in float64); the τ-constant solve
    without divergence adds on first use the batched 3-component buffer (24 bytes per voxel)
    and the last transfer function (8).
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
            odd_axes = [a == COMPONENT_AXIS[c] and self.divergence for a in range(3)]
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
        a = COMPONENT_AXIS[c]
        shape = [1, 1, 1]
        shape[a] = self.shape[a]
        return self.sym[a].reshape(shape)

    def _shift(self, c: int, y: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Component ``c``'s DST index m (mode m + 1) onto the DCT grid (mode k = m + 1)."""
        a = COMPONENT_AXIS[c]
        out = np.full(self.shape, fill, dtype=y.dtype)
        dst = [slice(None)] * 3
        src = [slice(None)] * 3
        dst[a], src[a] = slice(1, None), slice(0, -1)
        out[tuple(dst)] = y[tuple(src)]
        return out

    def _unshift(self, c: int, y: np.ndarray) -> np.ndarray:
        a = COMPONENT_AXIS[c]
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


def forward_difference(basis: SpectralBasis, u_model, u_dir) -> None:
    """DCT-II of ``d = u_dir − u_model`` into ``basis.batch()``'s buffer (no divergence term):
    the difference is written by one numba pass straight into the component-first buffer
    ``(3,) + shape``, then one batched in-place plan transforms it."""
    buf, fwd, _ = basis.batch()
    difference_cf(_c(u_dir), _c(u_model), buf)
    fwd.execute()


def spectral_fuse(u_model, u_dir, basis: SpectralBasis, a: float, beta: float, gamma: float,
                  dtype) -> np.ndarray:
    """``f = u_model + g``, ``(1 + a − βΔ_h − γ∇∇·) g = a (u_dir − u_model)``, exactly.

    Parameters
    ----------
    u_model, u_dir : ndarray, shape ``basis.shape + (3,)``
        The two displacements (mm, components ``(x, y, z)`` last).
    basis : SpectralBasis
        Plans of the lattice (with the divergence bases when ``gamma > 0``).
    a : float
        The constant data weight ``α τ²`` (dimensionless).
    beta, gamma : float
        Smoothness and divergence weights (mm²).
    dtype : numpy dtype
        Of the returned field.

    Returns
    -------
    ndarray, shape ``u_model.shape``
        The fused field ``f`` (mm).
    """
    if not basis.divergence:
        forward_difference(basis, u_model, u_dir)
        return spectral_finish(u_model, basis, a, beta, dtype)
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


def spectral_finish(u_model, basis: SpectralBasis, a: float, beta: float, dtype) -> np.ndarray:
    """``f = u_model + IDCT(T · d̂)`` from the DCT ``d̂`` of the difference, held in the batched
    buffer by :func:`forward_difference` (no divergence term); ``T`` is
    :meth:`SpectralBasis.transfer` of ``(a, β)``. Returns ``f`` (mm), ``u_model.shape``."""
    buf, _, inv = basis.batch()
    buf *= basis.transfer(a, beta)
    inv.execute()
    f = np.empty(u_model.shape, dtype=dtype)
    add_back(_c(u_model), buf, f)
    return f


class SpectralCurve:
    """Residual, seminorm and GCV of the τ-constant problem as functions of α (exact, per mode).

    ``evaluate(α)`` returns ``(‖τ(u_dir − f)‖, (‖g‖² + β‖∇g‖² + γ‖∇·g‖²)^½, GCV)`` (mm, mm,
    mm²) of the solution at α, from the DCT coefficients of ``d``: without the divergence term
    one numba pass over the modes (:func:`voxlung.kernels.fusion.curve_sums`), the influence
    matrix's trace analytic per mode.
    """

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

