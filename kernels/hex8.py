"""Matrix-free hex8 elasticity operator on the voxel lattice (numba) and its NumPy twin.

Data layout (shared by every kernel here):

* ``u``, ``out``: nodal vector fields, float64, shape ``(nz+1, ny+1, nx+1, 3)``;
  the last axis holds the components along the lattice axes (x, y, z).
* ``E``: element (voxel) moduli, float64, shape ``(nz, ny, nx)``; ``E == 0``
  marks an inactive voxel.
* ``free``: uint8 mask, shape like ``u``; 0 marks a DOF removed from the system
  (Dirichlet or untouched by any active voxel). The constrained operator is
  ``W A W`` with ``W = diag(free)``; :func:`hex8_apply` computes the unmasked
  ``A u`` and the caller applies ``W`` (inside CG and multigrid every vector
  already lies in the free subspace, so the input mask costs nothing there).

The fast kernel works in the monomial ("modal") basis of each element: a
Walsh–Hadamard butterfly turns the 8 nodal values of each component into
monomial coefficients, the element stiffness is sparse there (``rows, cols,
vals`` from :func:`voxlung.mechanics.element.modal_stiffness`, ~40 nonzeros
instead of 576), and the transposed butterfly brings the result back.
Race-free parallelism: element layers ``k`` of equal parity share no node, so
each parity is one ``prange`` over layers.
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["hex8_apply", "hex8_apply_w", "hex8_apply_ref", "hex8_diagonal", "hex8_diagonal_ref",
           "node_blocks_add", "node_blocks_add_ref", "node_blocks_add_w"]


@nb.njit(cache=True, inline="always")
def _butterfly(v, c):
    # forward: for bit b, (v0, v1) -> (v0 + v1, v1 - v0) on node pairs differing in bit b
    for step in (1, 2, 4):
        for a in range(8):
            if a & step == 0:
                i0 = 3 * a + c
                i1 = 3 * (a + step) + c
                x0 = v[i0]
                x1 = v[i1]
                v[i0] = x0 + x1
                v[i1] = x1 - x0


@nb.njit(cache=True, inline="always")
def _butterfly_t(v, c):
    # transpose of the forward butterfly: (w0, w1) -> (w0 - w1, w0 + w1)
    for step in (1, 2, 4):
        for a in range(8):
            if a & step == 0:
                i0 = 3 * a + c
                i1 = 3 * (a + step) + c
                w0 = v[i0]
                w1 = v[i1]
                v[i0] = w0 - w1
                v[i1] = w0 + w1


@nb.njit(cache=True, parallel=True, fastmath=True)
def hex8_apply(u, E, rows, cols, vals, out):
    """``out = A u`` for the hex8 stiffness ``A = Σ_e E_e P_eᵀ K_ref P_e`` (modal form).

    Parameters
    ----------
    u : float64 (nz+1, ny+1, nx+1, 3)
    E : float64 (nz, ny, nx)
    rows, cols : int32 (nnz,)
    vals : float64 (nnz,)
        Sparse modal element matrix for E = 1 (``K_c / 64``).
    out : float64 (nz+1, ny+1, nx+1, 3)
        Overwritten.
    """
    nz, ny, nx = E.shape
    nnz = vals.shape[0]
    out[...] = 0.0
    for parity in range(2):
        nlayers = (nz - parity + 1) // 2
        for kk in nb.prange(nlayers):
            k = 2 * kk + parity
            loc = np.empty(24)
            res = np.empty(24)
            for j in range(ny):
                for i in range(nx):
                    e = E[k, j, i]
                    if e == 0.0:
                        continue
                    for a in range(8):
                        di = a & 1
                        dj = (a >> 1) & 1
                        dk = (a >> 2) & 1
                        for c in range(3):
                            loc[3 * a + c] = u[k + dk, j + dj, i + di, c]
                    for c in range(3):
                        _butterfly(loc, c)
                    for q in range(24):
                        res[q] = 0.0
                    for n in range(nnz):
                        res[rows[n]] += vals[n] * loc[cols[n]]
                    for c in range(3):
                        _butterfly_t(res, c)
                    for a in range(8):
                        di = a & 1
                        dj = (a >> 1) & 1
                        dk = (a >> 2) & 1
                        for c in range(3):
                            out[k + dk, j + dj, i + di, c] += e * res[3 * a + c]
    return out


@nb.njit(cache=True, parallel=True, fastmath=True)
def hex8_apply_w(u, E, rows, cols, vals, w, out):
    """``out = W (A u)``: :func:`hex8_apply` with the 0/1 DOF mask ``w`` (uint8, shape of
    ``u``) applied inside the same parallel region instead of by a NumPy pass afterwards."""
    nz, ny, nx = E.shape
    nnz = vals.shape[0]
    out[...] = 0.0
    for parity in range(2):
        nlayers = (nz - parity + 1) // 2
        for kk in nb.prange(nlayers):
            k = 2 * kk + parity
            loc = np.empty(24)
            res = np.empty(24)
            for j in range(ny):
                for i in range(nx):
                    e = E[k, j, i]
                    if e == 0.0:
                        continue
                    for a in range(8):
                        di = a & 1
                        dj = (a >> 1) & 1
                        dk = (a >> 2) & 1
                        for c in range(3):
                            loc[3 * a + c] = u[k + dk, j + dj, i + di, c]
                    for c in range(3):
                        _butterfly(loc, c)
                    for q in range(24):
                        res[q] = 0.0
                    for n in range(nnz):
                        res[rows[n]] += vals[n] * loc[cols[n]]
                    for c in range(3):
                        _butterfly_t(res, c)
                    for a in range(8):
                        di = a & 1
                        dj = (a >> 1) & 1
                        dk = (a >> 2) & 1
                        for c in range(3):
                            out[k + dk, j + dj, i + di, c] += e * res[3 * a + c]
    for k in nb.prange(nz + 1):
        for j in range(ny + 1):
            for i in range(nx + 1):
                for c in range(3):
                    if w[k, j, i, c] == 0:
                        out[k, j, i, c] = 0.0
    return out


def _corner_slices(a: int, shape):
    nz, ny, nx = shape
    di, dj, dk = a & 1, (a >> 1) & 1, (a >> 2) & 1
    return (slice(dk, dk + nz), slice(dj, dj + ny), slice(di, di + nx))


def hex8_apply_ref(u, E, K):
    """NumPy reference twin of :func:`hex8_apply`, with the dense 24 × 24 ``K_ref``.

    ``out = Σ_e E_e P_eᵀ K_ref P_e u``: gather the 24 element DOFs of every
    voxel, multiply by ``K_ref``, scale by ``E_e`` and scatter-add to the nodes.
    """
    shape = E.shape
    ue = np.concatenate([u[_corner_slices(a, shape)] for a in range(8)], axis=-1)  # (..., 24)
    fe = (ue @ K.T) * E[..., None]
    out = np.zeros_like(u)
    for a in range(8):
        out[_corner_slices(a, shape)] += fe[..., 3 * a:3 * a + 3]
    return out


@nb.njit(cache=True, parallel=True)
def hex8_diagonal(E, free, kdiag, out):
    """Diagonal of ``W A W``: ``out[n, c] = Σ_{e ∋ n} E_e K_ref[3a+c, 3a+c]`` (free DOFs only).

    Node-gather form (each node sums its ≤ 8 voxels), so it is race-free.
    ``kdiag`` is ``diag(K_ref)`` (24,).
    """
    nz, ny, nx = E.shape
    for k in nb.prange(nz + 1):
        for j in range(ny + 1):
            for i in range(nx + 1):
                for c in range(3):
                    s = 0.0
                    for a in range(8):
                        ek = k - ((a >> 2) & 1)
                        ej = j - ((a >> 1) & 1)
                        ei = i - (a & 1)
                        if 0 <= ek < nz and 0 <= ej < ny and 0 <= ei < nx:
                            s += E[ek, ej, ei] * kdiag[3 * a + c]
                    out[k, j, i, c] = s * free[k, j, i, c]
    return out


def hex8_diagonal_ref(E, free, kdiag):
    """NumPy twin of :func:`hex8_diagonal`."""
    out = np.zeros(tuple(n + 1 for n in E.shape) + (3,))
    for a in range(8):
        out[_corner_slices(a, E.shape)] += E[..., None] * kdiag[3 * a:3 * a + 3]
    return out * free


@nb.njit(cache=True)
def node_blocks_add(x, nodes, blocks, out):
    """``out[n] += B_m x[n]`` for the 3 × 3 nodal blocks of a node list (springs).

    Parameters
    ----------
    x, out : float64 (N, 3)
        Nodal vectors (any node indexing: a lattice ``.reshape(-1, 3)`` or compressed).
    nodes : int64 (m,)
        Distinct node indices (so the loop is race-free; it is serial: surface nodes are a
        small fraction of all nodes).
    blocks : float64 (m, 3, 3)
    """
    for m in range(nodes.shape[0]):
        n = nodes[m]
        x0 = x[n, 0]
        x1 = x[n, 1]
        x2 = x[n, 2]
        for a in range(3):
            out[n, a] += blocks[m, a, 0] * x0 + blocks[m, a, 1] * x1 + blocks[m, a, 2] * x2
    return out


def node_blocks_add_ref(x, nodes, blocks, out):
    """NumPy twin of :func:`node_blocks_add`."""
    out[nodes] += np.einsum("nab,nb->na", blocks, x[nodes])
    return out


@nb.njit(cache=True)
def node_blocks_add_w(x, nodes, blocks, w, out):
    """``out[n] += W_n B_m x[n]``: :func:`node_blocks_add` with the DOF mask ``w`` (uint8
    (N, 3)) on the rows it writes."""
    for m in range(nodes.shape[0]):
        n = nodes[m]
        x0 = x[n, 0]
        x1 = x[n, 1]
        x2 = x[n, 2]
        for a in range(3):
            if w[n, a] != 0:
                out[n, a] += blocks[m, a, 0] * x0 + blocks[m, a, 1] * x1 + blocks[m, a, 2] * x2
    return out
