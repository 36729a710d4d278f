"""Grid transfers between a nodal lattice and its 2×-coarser lattice (numba + NumPy twins).

Fine node ``f`` and coarse node ``c`` along one axis: ``f = 2c`` coincide; an
odd fine node ``2c + 1`` is the midpoint of coarse nodes ``c`` and ``c + 1``.
Trilinear prolongation ``P`` is the tensor product of that 1D rule;
restriction is ``Pᵀ``. Masks ``wf``, ``wc`` (uint8, nodal shape × 3) make the
transfers act on free DOFs only: ``P̃ = W_f P W_c``.

Arrays: fine ``(Nz, Ny, Nx, 3)``, coarse ``(Mz, My, Mx, 3)`` with
``M = (N - 1 + 1) // 2 + 1`` along each axis (odd element counts are padded by
an empty coarse half element).
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["prolong_add", "restrict", "prolong_ref", "restrict_ref", "coarse_node_shape"]


def coarse_node_shape(fine_node_shape):
    """Coarse nodal shape for a fine nodal shape (both without the component axis)."""
    return tuple((n - 1 + 1) // 2 + 1 for n in fine_node_shape)


@nb.njit(cache=True, parallel=True)
def prolong_add(xc, wc, wf, out):
    """``out += W_f P (W_c xc)``."""
    Nz, Ny, Nx, _ = out.shape
    for k in nb.prange(Nz):
        k0 = k // 2
        k1 = k0 + (k & 1)
        for j in range(Ny):
            j0 = j // 2
            j1 = j0 + (j & 1)
            for i in range(Nx):
                i0 = i // 2
                i1 = i0 + (i & 1)
                for c in range(3):
                    if wf[k, j, i, c] == 0:
                        continue
                    s = 0.0
                    for kc in (k0, k1):
                        for jc in (j0, j1):
                            for ic in (i0, i1):
                                s += xc[kc, jc, ic, c] * wc[kc, jc, ic, c]
                    # each distinct corner was counted (2^#odd / #distinct) times: the
                    # duplicates of an even axis make the sum 2^(#even) times too big,
                    # and odd axes need the factor 1/2 each: divide by 8 overall.
                    out[k, j, i, c] += s * 0.125
    return out


@nb.njit(cache=True, parallel=True)
def restrict(rf, wf, wc, out):
    """``out = W_c Pᵀ (W_f rf)``."""
    Mz, My, Mx, _ = out.shape
    Nz, Ny, Nx, _ = rf.shape
    for kc in nb.prange(Mz):
        for jc in range(My):
            for ic in range(Mx):
                for c in range(3):
                    if wc[kc, jc, ic, c] == 0:
                        out[kc, jc, ic, c] = 0.0
                        continue
                    s = 0.0
                    for dk in (-1, 0, 1):
                        k = 2 * kc + dk
                        if k < 0 or k >= Nz:
                            continue
                        wk = 1.0 if dk == 0 else 0.5
                        for dj in (-1, 0, 1):
                            j = 2 * jc + dj
                            if j < 0 or j >= Ny:
                                continue
                            wj = wk if dj == 0 else 0.5 * wk
                            for di in (-1, 0, 1):
                                i = 2 * ic + di
                                if i < 0 or i >= Nx:
                                    continue
                                wi = wj if di == 0 else 0.5 * wj
                                s += wi * rf[k, j, i, c] * wf[k, j, i, c]
                    out[kc, jc, ic, c] = s
    return out


def _p1d(n_fine: int, n_coarse: int) -> np.ndarray:
    P = np.zeros((n_fine, n_coarse))
    for f in range(n_fine):
        if f % 2 == 0:
            P[f, f // 2] = 1.0
        else:
            P[f, f // 2] = P[f, f // 2 + 1] = 0.5
    return P


def prolong_ref(xc, wc, wf, fine_shape):
    """NumPy twin: ``W_f P (W_c xc)`` with ``P = Pz ⊗ Py ⊗ Px`` as dense 1D matrices."""
    Pz, Py, Px = (_p1d(nf, nc) for nf, nc in zip(fine_shape, xc.shape[:3], strict=True))
    y = np.einsum("kK,jJ,iI,KJIc->kjic", Pz, Py, Px, xc * wc)
    return y * wf


def restrict_ref(rf, wf, wc):
    """NumPy twin: ``W_c Pᵀ (W_f rf)``."""
    coarse = coarse_node_shape(rf.shape[:3])
    Pz, Py, Px = (_p1d(nf, nc) for nf, nc in zip(rf.shape[:3], coarse, strict=True))
    y = np.einsum("kK,jJ,iI,kjic->KJIc", Pz, Py, Px, rf * wf)
    return y * wc
