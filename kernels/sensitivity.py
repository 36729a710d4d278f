"""Per-element sensitivity of the hex8 energy to the modulus (numba) and its NumPy twin.

For the stiffness ``K(E) = Σ_e E_e P_eᵀ K_ref P_e`` the derivative of an adjoint-weighted
residual ``λᵀ K(E) u`` with respect to one element's modulus is the element contraction

    g_e = λ_eᵀ K_ref u_e,

``λ_e`` and ``u_e`` the 24 element DOFs of the nodal fields ``λ`` and ``u``. The inverse Young's
modulus (:mod:`voxlung.inverse`) needs it once per gradient: ``dJ/dθ_e = −E_e g_e`` for
``θ = log E``.

Data layout as in :mod:`voxlung.kernels.hex8`: nodal fields ``(nz+1, ny+1, nx+1, 3)`` with the
components along the lattice axes, element moduli ``(nz, ny, nx)`` with ``E == 0`` marking an
inactive voxel (its ``g`` is 0). The fast kernel uses the sparse modal element matrix
(``rows, cols, vals`` of :func:`voxlung.mechanics.element.modal_stiffness`): a Walsh–Hadamard
butterfly takes both element vectors to monomial coefficients, where ``K_ref`` has ~40
nonzeros instead of 576. Each element writes only its own output, so layers run in parallel
without races.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from voxlung.kernels.hex8 import _butterfly

__all__ = ["hex8_sensitivity", "hex8_sensitivity_ref"]


@nb.njit(cache=True, parallel=True)
def hex8_sensitivity(lam, u, E, rows, cols, vals, out):
    """``out[e] = λ_eᵀ K_ref u_e`` on active elements (``E > 0``), 0 elsewhere.

    Parameters
    ----------
    lam, u : float64 (nz+1, ny+1, nx+1, 3)
        Nodal fields (kernel units, lattice components).
    E : float64 (nz, ny, nx)
        Element moduli; only their sign is used (0 = inactive).
    rows, cols : int32 (nnz,)
    vals : float64 (nnz,)
        Sparse modal element matrix for E = 1 (``K_c / 64``).
    out : float64 (nz, ny, nx)
        Overwritten.
    """
    nz, ny, nx = E.shape
    nnz = vals.shape[0]
    for k in nb.prange(nz):
        a_loc = np.empty(24)
        b_loc = np.empty(24)
        for j in range(ny):
            for i in range(nx):
                if E[k, j, i] == 0.0:
                    out[k, j, i] = 0.0
                    continue
                for a in range(8):
                    di = a & 1
                    dj = (a >> 1) & 1
                    dk = (a >> 2) & 1
                    for c in range(3):
                        a_loc[3 * a + c] = lam[k + dk, j + dj, i + di, c]
                        b_loc[3 * a + c] = u[k + dk, j + dj, i + di, c]
                for c in range(3):
                    _butterfly(a_loc, c)
                    _butterfly(b_loc, c)
                s = 0.0
                for n in range(nnz):
                    s += vals[n] * a_loc[rows[n]] * b_loc[cols[n]]
                out[k, j, i] = s
    return out


def _corner_slices(a: int, shape):
    nz, ny, nx = shape
    di, dj, dk = a & 1, (a >> 1) & 1, (a >> 2) & 1
    return (slice(dk, dk + nz), slice(dj, dj + ny), slice(di, di + nx))


def hex8_sensitivity_ref(lam, u, E, K):
    """NumPy reference twin of :func:`hex8_sensitivity`, with the dense 24 × 24 ``K_ref``.

    Gather the 24 element DOFs of both fields for every voxel and contract
    ``λ_eᵀ K_ref u_e``; inactive voxels (``E == 0``) give 0.
    """
    shape = E.shape
    le = np.concatenate([lam[_corner_slices(a, shape)] for a in range(8)], axis=-1)
    ue = np.concatenate([u[_corner_slices(a, shape)] for a in range(8)], axis=-1)
    g = np.einsum("...p,pq,...q->...", le, K, ue)
    return np.where(E != 0.0, g, 0.0)
