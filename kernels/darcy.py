"""Darcy flow and Biot coupling kernels on the voxel lattice (numba) and their NumPy twins.

Pressure lives on the voxels (P0, cell-centred), displacement on the voxel corners (Q1,
hex8). Data layout (shared by every kernel here):

* ``p``, ``out`` (cell fields): float64, shape ``(nz, ny, nx)``.
* ``tx``, ``ty``, ``tz``: face transmissibilities between face-neighbour voxels, float64,
  shapes ``(nz, ny, nx-1)``, ``(nz, ny-1, nx)``, ``(nz-1, ny, nx)``: ``tx[k, j, i]`` couples
  voxel ``(k, j, i)`` to ``(k, j, i+1)`` (zero where either voxel is inactive).
* ``diag``: a cell diagonal (storage, drained faces), float64 ``(nz, ny, nx)``.
* ``u``: nodal vector field ``(nz+1, ny+1, nx+1, 3)``, components along the lattice axes
  (x, y, z); ``hx, hy, hz`` the voxel size.

Kernels:

* :func:`tpfa_apply` — the two-point-flux (cell-centred finite volume) operator
  ``out_e = diag_e p_e + Σ_f t_ef (p_e − p_f)`` over the ≤ 6 face neighbours ``f``; a
  gather over cells, so race-free.
* :func:`voxel_divergence` — the volumetric strain ``∇·u`` of each hex8 at its centre
  (the B-matrix divergence row, one-point rule — the same point at which the selective-
  reduced elasticity evaluates its volumetric part): at the centre ``∂N_a/∂x = s_a / (4 h_x)``
  with ``s_a = ±1`` the corner's side.
* :func:`divergence_transpose` — its transpose, cell → node: ``out_{n,c} = Σ_{e ∋ n}
  q_e ∂N_a/∂x_c`` (a node gather over its ≤ 8 voxels, race-free).
* :func:`pore_pressure_corners` + :func:`gather_corners` — the pore pressure's force
  ``Σ q J F⁻ᵀ ∇N`` on the deformed skeleton and its tangent (2×2×2 Gauss), per voxel
  corner then gathered per node; the NumPy twin is
  :class:`voxlung.mechanics.poro.PorePressureForce` with ``engine="numpy"``.
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["tpfa_apply", "tpfa_apply_ref", "voxel_divergence", "voxel_divergence_ref",
           "divergence_transpose", "divergence_transpose_ref"]


@nb.njit(cache=True, parallel=True, fastmath=True)
def tpfa_apply(p, tx, ty, tz, diag, out):
    """``out = (D + T) p``: two-point flux operator plus a cell diagonal.

    Parameters
    ----------
    p : float64 (nz, ny, nx)
    tx, ty, tz : float64 (nz, ny, nx-1), (nz, ny-1, nx), (nz-1, ny, nx)
        Face transmissibilities.
    diag : float64 (nz, ny, nx)
    out : float64 (nz, ny, nx)
        Overwritten.
    """
    nz, ny, nx = p.shape
    for k in nb.prange(nz):
        for j in range(ny):
            for i in range(nx):
                pe = p[k, j, i]
                s = diag[k, j, i] * pe
                if i > 0:
                    s += tx[k, j, i - 1] * (pe - p[k, j, i - 1])
                if i < nx - 1:
                    s += tx[k, j, i] * (pe - p[k, j, i + 1])
                if j > 0:
                    s += ty[k, j - 1, i] * (pe - p[k, j - 1, i])
                if j < ny - 1:
                    s += ty[k, j, i] * (pe - p[k, j + 1, i])
                if k > 0:
                    s += tz[k - 1, j, i] * (pe - p[k - 1, j, i])
                if k < nz - 1:
                    s += tz[k, j, i] * (pe - p[k + 1, j, i])
                out[k, j, i] = s
    return out


def tpfa_apply_ref(p, tx, ty, tz, diag):
    """NumPy twin of :func:`tpfa_apply`: face fluxes ``t (p_e − p_f)`` added to both cells."""
    out = diag * p
    for t, ax in ((tx, 2), (ty, 1), (tz, 0)):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[ax] = slice(0, -1)
        hi[ax] = slice(1, None)
        flux = t * (p[tuple(lo)] - p[tuple(hi)])  # from the lower cell to the upper one
        out[tuple(lo)] += flux
        out[tuple(hi)] -= flux
    return out


@nb.njit(cache=True, parallel=True, fastmath=True)
def voxel_divergence(u, hx, hy, hz, out):
    """``out_e = ∇·u`` at the centre of every voxel (the hex8 divergence row).

    Parameters
    ----------
    u : float64 (nz+1, ny+1, nx+1, 3)
    hx, hy, hz : float
    out : float64 (nz, ny, nx)
        Overwritten (computed for every voxel; the caller masks inactive ones).
    """
    nz, ny, nx = out.shape
    cx = 0.25 / hx
    cy = 0.25 / hy
    cz = 0.25 / hz
    for k in nb.prange(nz):
        for j in range(ny):
            for i in range(nx):
                s = 0.0
                for a in range(8):
                    di = a & 1
                    dj = (a >> 1) & 1
                    dk = (a >> 2) & 1
                    s += ((2 * di - 1) * cx * u[k + dk, j + dj, i + di, 0]
                          + (2 * dj - 1) * cy * u[k + dk, j + dj, i + di, 1]
                          + (2 * dk - 1) * cz * u[k + dk, j + dj, i + di, 2])
                out[k, j, i] = s
    return out


def voxel_divergence_ref(u, spacing):
    """NumPy twin of :func:`voxel_divergence`: mean over the 4 edges of each direction of the
    difference quotient, e.g. ``∂u_x/∂x ≈ ¼ Σ_edges (u_x(i+1) − u_x(i)) / h_x``."""
    hx, hy, hz = spacing
    ux, uy, uz = u[..., 0], u[..., 1], u[..., 2]

    def avg4(a, ax):  # mean over the 4 corners of the face normal to ax (drop that axis)
        others = [d for d in range(3) if d != ax]
        for d in others:
            sl0 = [slice(None)] * a.ndim
            sl1 = [slice(None)] * a.ndim
            sl0[d] = slice(0, -1)
            sl1[d] = slice(1, None)
            a = 0.5 * (a[tuple(sl0)] + a[tuple(sl1)])
        return a

    dx = np.diff(ux, axis=2) / hx
    dy = np.diff(uy, axis=1) / hy
    dz = np.diff(uz, axis=0) / hz
    return avg4(dx, 2) + avg4(dy, 1) + avg4(dz, 0)


@nb.njit(cache=True, parallel=True, fastmath=True)
def divergence_transpose(q, hx, hy, hz, out):
    """``out = Dᵀ q``: the transpose of :func:`voxel_divergence`, cell → node.

    ``out[n, c] = Σ_{voxels e ∋ n} q_e · ∂N_a/∂x_c(centre)`` — the nodal force of a cell
    pressure field ``q`` (times volume) through ``∫ q ∇·v``.

    Parameters
    ----------
    q : float64 (nz, ny, nx)
    hx, hy, hz : float
    out : float64 (nz+1, ny+1, nx+1, 3)
        Overwritten.
    """
    nz, ny, nx = q.shape
    cx = 0.25 / hx
    cy = 0.25 / hy
    cz = 0.25 / hz
    for k in nb.prange(nz + 1):
        for j in range(ny + 1):
            for i in range(nx + 1):
                sx = 0.0
                sy = 0.0
                sz = 0.0
                for a in range(8):
                    di = a & 1
                    dj = (a >> 1) & 1
                    dk = (a >> 2) & 1
                    ke = k - dk
                    je = j - dj
                    ie = i - di
                    if ke < 0 or je < 0 or ie < 0 or ke >= nz or je >= ny or ie >= nx:
                        continue
                    v = q[ke, je, ie]
                    sx += (2 * di - 1) * cx * v
                    sy += (2 * dj - 1) * cy * v
                    sz += (2 * dk - 1) * cz * v
                out[k, j, i, 0] = sx
                out[k, j, i, 1] = sy
                out[k, j, i, 2] = sz
    return out


def divergence_transpose_ref(q, spacing):
    """NumPy twin of :func:`divergence_transpose`: scatter ``q_e s_a / (4 h)`` to the 8
    corners of every voxel."""
    hx, hy, hz = spacing
    nz, ny, nx = q.shape
    out = np.zeros((nz + 1, ny + 1, nx + 1, 3))
    for a in range(8):
        di, dj, dk = a & 1, (a >> 1) & 1, (a >> 2) & 1
        sl = (slice(dk, dk + nz), slice(dj, dj + ny), slice(di, di + nx))
        out[sl + (0,)] += (2 * di - 1) * q / (4 * hx)
        out[sl + (1,)] += (2 * dj - 1) * q / (4 * hy)
        out[sl + (2,)] += (2 * dk - 1) * q / (4 * hz)
    return out


# --------------------------------------------------------------------------- large deformation
@nb.njit(cache=True, parallel=True, fastmath=True)
def pore_pressure_corners(u, du, q, dN, tangent, fe):
    """Per-voxel corner forces of the pore pressure on the deformed skeleton.

    ``fe[k, j, i, a, :] = q_e Σ_g P_g ∇N_a(g)`` with, at each of the 8 Gauss points ``g``,
    ``F = I + Σ_a u_a ⊗ ∇N_a(g)`` and ``P = cof F = J F⁻ᵀ`` (``tangent`` false) or its
    derivative along ``dF = Σ_a du_a ⊗ ∇N_a(g)`` (``tangent`` true):
    ``d(cof F) = J (tr A · F⁻ᵀ − (A F⁻¹)ᵀ)``, ``A = F⁻¹ dF``.

    Parameters
    ----------
    u, du : float64 (nz+1, ny+1, nx+1, 3)
        Displacement and (tangent only) its increment.
    q : float64 (nz, ny, nx)
        ``α p_e V / 8`` per voxel (0 skips the voxel).
    dN : float64 (8, 8, 3)
        ``∇N_a`` at Gauss point ``g`` for corner ``a = di + 2 dj + 4 dk``.
    tangent : bool
    fe : float64 (nz, ny, nx, 8, 3)
        Overwritten.
    """
    nz, ny, nx = q.shape
    for k in nb.prange(nz):
        F = np.empty((3, 3))
        dF = np.empty((3, 3))
        C = np.empty((3, 3))
        Fi = np.empty((3, 3))
        A = np.empty((3, 3))
        for j in range(ny):
            for i in range(nx):
                for a in range(8):
                    for r in range(3):
                        fe[k, j, i, a, r] = 0.0
                qe = q[k, j, i]
                if qe == 0.0:
                    continue
                for g in range(8):
                    for r in range(3):
                        for c in range(3):
                            F[r, c] = 1.0 if r == c else 0.0
                            dF[r, c] = 0.0
                    for a in range(8):
                        di = a & 1
                        dj = (a >> 1) & 1
                        dk = (a >> 2) & 1
                        for r in range(3):
                            ur = u[k + dk, j + dj, i + di, r]
                            for c in range(3):
                                F[r, c] += ur * dN[g, a, c]
                            if tangent:
                                dr = du[k + dk, j + dj, i + di, r]
                                for c in range(3):
                                    dF[r, c] += dr * dN[g, a, c]
                    # cofactor matrix: C = J F^-T
                    C[0, 0] = F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1]
                    C[0, 1] = F[1, 2] * F[2, 0] - F[1, 0] * F[2, 2]
                    C[0, 2] = F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0]
                    C[1, 0] = F[0, 2] * F[2, 1] - F[0, 1] * F[2, 2]
                    C[1, 1] = F[0, 0] * F[2, 2] - F[0, 2] * F[2, 0]
                    C[1, 2] = F[0, 1] * F[2, 0] - F[0, 0] * F[2, 1]
                    C[2, 0] = F[0, 1] * F[1, 2] - F[0, 2] * F[1, 1]
                    C[2, 1] = F[0, 2] * F[1, 0] - F[0, 0] * F[1, 2]
                    C[2, 2] = F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]
                    if tangent:
                        J = F[0, 0] * C[0, 0] + F[0, 1] * C[0, 1] + F[0, 2] * C[0, 2]
                        for r in range(3):
                            for c in range(3):
                                Fi[r, c] = C[c, r] / J
                        tr = 0.0
                        for r in range(3):
                            for c in range(3):
                                s = 0.0
                                for m in range(3):
                                    s += Fi[r, m] * dF[m, c]
                                A[r, c] = s
                            tr += A[r, r]
                        # dC[r, c] = J (tr Fi[c, r] − (A Fi)[c, r]) = tr C[r, c] − J (A Fi)[c, r]
                        for r in range(3):
                            for c in range(3):
                                s = 0.0
                                for m in range(3):
                                    s += A[c, m] * Fi[m, r]
                                dF[r, c] = tr * C[r, c] - J * s  # reuse dF as dC
                        for a in range(8):
                            for r in range(3):
                                s = 0.0
                                for c in range(3):
                                    s += dF[r, c] * dN[g, a, c]
                                fe[k, j, i, a, r] += qe * s
                    else:
                        for a in range(8):
                            for r in range(3):
                                s = 0.0
                                for c in range(3):
                                    s += C[r, c] * dN[g, a, c]
                                fe[k, j, i, a, r] += qe * s
    return fe


@nb.njit(cache=True, parallel=True, fastmath=True)
def gather_corners(fe, out):
    """Node sums of per-voxel corner vectors: ``out[n] = Σ_{e ∋ n} fe[e, a_e(n)]``
    (a node gather over its ≤ 8 voxels, race-free). ``fe`` (nz, ny, nx, 8, 3), ``out``
    (nz+1, ny+1, nx+1, 3), overwritten."""
    nz, ny, nx = fe.shape[:3]
    for K in nb.prange(nz + 1):
        for J in range(ny + 1):
            for I in range(nx + 1):
                for r in range(3):
                    out[K, J, I, r] = 0.0
                for a in range(8):
                    di = a & 1
                    dj = (a >> 1) & 1
                    dk = (a >> 2) & 1
                    k = K - dk
                    j = J - dj
                    i = I - di
                    if 0 <= k < nz and 0 <= j < ny and 0 <= i < nx:
                        for r in range(3):
                            out[K, J, I, r] += fe[k, j, i, a, r]
    return out
