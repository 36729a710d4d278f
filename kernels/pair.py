"""Two right-hand sides at once: the kernels of the block (two-column) CG and V-cycle (numba)
and their NumPy twins.

A *pair* is two nodal vectors stored interleaved: an extra trailing axis of length 2 on the
single-vector layout (``(nz+1, ny+1, nx+1, 3, 2)`` on the lattice, ``(n, 3, 2)`` on node
copies, ``(N, 2)`` flat). Every kernel here does for both columns what its single-vector
model (:mod:`voxlung.kernels.hex8`, :mod:`~voxlung.kernels.agglomerate`,
:mod:`~voxlung.kernels.vector`) does for one, in one pass: the indices, moduli, masks,
weights and matrix entries are read once for the two columns, which is what makes a block
iteration cost less than two single ones. The DOF masks (``w``, ``wf``, ``wc``) and the
Jacobi diagonals stay single (shared by both columns).

Column ``j`` of every result equals the single-vector kernel applied to column ``j``
(``*_ref`` twins do exactly that; ``tests/test_pair_kernels.py`` checks the agreement).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from voxlung.kernels.hex8 import (
    _box_dense,
    _box_product,
    _generic_element,
    _modal,
    _scatter,
)

__all__ = ["hex8_apply_w2", "hex8_apply_w2_ref", "node_blocks_add_w2", "node_blocks_add_w2_ref",
           "diag_add2", "diag_add2_ref", "bsr_apply2", "bsr_apply2_ref", "prolong_add_rows2",
           "prolong_add_rows2_ref", "restrict_rows2", "restrict_rows2_ref", "cheb_start2",
           "cheb_start2_ref", "cheb_step2", "cheb_step2_ref", "gram2", "gram2_ref",
           "block_step2", "block_step2_ref", "block_direction2", "block_direction2_ref"]


# ----------------------------------------------------------------------------- operators
@nb.njit(cache=True, fastmath=True)
def _apply_layer2(u6, E, k, K, box, rows, cols, vals, o6):
    # one element layer of A u for both columns, on the (..., 6) view (column j of
    # component c at 2 c + j): box elements unrolled one column after the other (gather,
    # product, scatter; the element's modulus and position read once), others generic
    ny, nx = E.shape[1], E.shape[2]
    loc = np.empty(24)
    res = np.empty(24)
    for j in range(ny):
        for i in range(nx):
            e = E[k, j, i]
            if e == 0.0:
                continue
            if box:
                for m in range(2):
                    rx, ry, rz = _box_product(K, _modal(u6, k, j, i, m),
                                              _modal(u6, k, j, i, 2 + m),
                                              _modal(u6, k, j, i, 4 + m))
                    _scatter(o6, k, j, i, m, e, rx)
                    _scatter(o6, k, j, i, 2 + m, e, ry)
                    _scatter(o6, k, j, i, 4 + m, e, rz)
            else:
                for m in range(2):
                    _generic_element(u6, k, j, i, e, 2, m, rows, cols, vals, loc, res, o6)


@nb.njit(cache=True, parallel=True, fastmath=True)
def hex8_apply_w2(u, E, rows, cols, vals, w, out):
    """``out[..., j] = W (A u[..., j])`` for both columns:
    :func:`~voxlung.kernels.hex8.hex8_apply_w` on a pair ``u, out``
    ``(nz+1, ny+1, nx+1, 3, 2)`` (C-contiguous); ``w`` uint8 ``(nz+1, ny+1, nx+1, 3)``;
    ``rows, cols, vals`` the modal stiffness.

    Box elements take the unrolled product of :mod:`~voxlung.kernels.hex8`, one column
    after the other inside each element: the element product is compute-bound, so a second
    column shares only the modulus and the loop and the pair costs about two single-vector
    products. Gathering both columns before either scatters is slower.
    """
    nz, ny, nx = E.shape
    u6 = u.reshape((nz + 1, ny + 1, nx + 1, 6))
    o6 = out.reshape((nz + 1, ny + 1, nx + 1, 6))
    K, box = _box_dense(rows, cols, vals)
    o6[...] = 0.0
    for parity in range(2):
        nlayers = (nz - parity + 1) // 2
        for kk in nb.prange(nlayers):
            _apply_layer2(u6, E, 2 * kk + parity, K, box, rows, cols, vals, o6)
    for k in nb.prange(nz + 1):
        for j in range(ny + 1):
            for i in range(nx + 1):
                for c in range(3):
                    if w[k, j, i, c] == 0:
                        out[k, j, i, c, 0] = 0.0
                        out[k, j, i, c, 1] = 0.0
    return out


def hex8_apply_w2_ref(u, E, K, w):
    """NumPy twin of :func:`hex8_apply_w2` with the dense 24 × 24 ``K_ref`` (a new array)."""
    from voxlung.kernels.hex8 import hex8_apply_ref

    return np.stack([hex8_apply_ref(u[..., j], E, K) * w for j in range(2)], axis=-1)


@nb.njit(cache=True)
def node_blocks_add_w2(x, nodes, blocks, w, out):
    """``out[n, :, j] += W_n B_m x[n, :, j]`` for both columns:
    :func:`~voxlung.kernels.hex8.node_blocks_add_w` on pairs ``x, out`` ``(N, 3, 2)``; ``w``
    uint8 ``(N, 3)``."""
    for m in range(nodes.shape[0]):
        n = nodes[m]
        for j in range(2):
            x0 = x[n, 0, j]
            x1 = x[n, 1, j]
            x2 = x[n, 2, j]
            for a in range(3):
                if w[n, a] != 0:
                    out[n, a, j] += (blocks[m, a, 0] * x0 + blocks[m, a, 1] * x1
                                     + blocks[m, a, 2] * x2)
    return out


def node_blocks_add_w2_ref(x, nodes, blocks, w, out):
    """NumPy twin of :func:`node_blocks_add_w2`."""
    out[nodes] += np.einsum("nab,nbj->naj", blocks, x[nodes]) * w[nodes][..., None]
    return out


@nb.njit(cache=True)
def diag_add2(s, x, out):
    """``out[i, j] += s[i] x[i, j]``: a diagonal (the axis springs) on a flat pair
    ``x, out`` ``(N, 2)``, ``s`` ``(N,)``."""
    for i in range(s.shape[0]):
        si = s[i]
        out[i, 0] += si * x[i, 0]
        out[i, 1] += si * x[i, 1]
    return out


def diag_add2_ref(s, x, out):
    """NumPy twin of :func:`diag_add2`."""
    out += s[:, None] * x
    return out


@nb.njit(cache=True, parallel=True)
def bsr_apply2(indptr, indices, data, x, out):
    """``out[:, :, j] = A x[:, :, j]`` for a block-CSR matrix with 3 × 3 blocks (float64 or
    float32 entries, float64 sums): :func:`~voxlung.kernels.agglomerate.bsr_apply` on pairs
    ``x, out`` ``(n, 3, 2)``."""
    for n in nb.prange(indptr.shape[0] - 1):
        s = np.zeros((3, 2))
        for k in range(indptr[n], indptr[n + 1]):
            m = indices[k]
            for b in range(3):
                a0 = np.float64(data[k, b, 0])
                a1 = np.float64(data[k, b, 1])
                a2 = np.float64(data[k, b, 2])
                for j in range(2):
                    s[b, j] += a0 * x[m, 0, j] + a1 * x[m, 1, j] + a2 * x[m, 2, j]
        for b in range(3):
            out[n, b, 0] = s[b, 0]
            out[n, b, 1] = s[b, 1]
    return out


def bsr_apply2_ref(indptr, indices, data, x):
    """NumPy twin of :func:`bsr_apply2` (scipy's block-CSR product per column)."""
    import scipy.sparse as sp

    n = indptr.size - 1
    A = sp.bsr_matrix((np.asarray(data, np.float64), indices, indptr), shape=(3 * n, 3 * n))
    return np.stack([(A @ x[:, :, j].reshape(-1)).reshape(n, 3) for j in range(2)], axis=-1)


# ----------------------------------------------------------------------------- transfers
@nb.njit(cache=True, parallel=True)
def prolong_add_rows2(p_ptr, p_col, rowmap, xc, wc, wf, out):
    """:func:`~voxlung.kernels.agglomerate.prolong_add_rows` on pairs: ``xc`` ``(nc, 3, 2)``,
    ``out`` ``(N, 3, 2)``; ``wc``, ``wf`` the single masks."""
    for n in nb.prange(p_ptr.shape[0] - 1):
        r = rowmap[n]
        lo = p_ptr[n]
        hi = p_ptr[n + 1]
        if hi == lo:
            continue
        w = 1.0 / (hi - lo)
        for c in range(3):
            if wf[r, c] == 0:
                continue
            s0 = 0.0
            s1 = 0.0
            for m in range(lo, hi):
                q = p_col[m]
                if wc[q, c] != 0:
                    s0 += xc[q, c, 0]
                    s1 += xc[q, c, 1]
            out[r, c, 0] += w * s0
            out[r, c, 1] += w * s1
    return out


def prolong_add_rows2_ref(p_ptr, p_col, rowmap, xc, wc, wf, out):
    """NumPy twin of :func:`prolong_add_rows2` (returns the updated ``out``, a copy)."""
    from voxlung.kernels.agglomerate import prolong_ref, row_weights

    pw = row_weights(p_ptr)
    return np.stack([prolong_ref(p_ptr, p_col, pw, rowmap, xc[:, :, j], wc, wf, out[:, :, j])
                     for j in range(2)], axis=-1)


@nb.njit(cache=True, parallel=True)
def restrict_rows2(r_ptr, r_row, p_ptr, rowmap, rf, wf, wc, out):
    """:func:`~voxlung.kernels.agglomerate.restrict_rows` on pairs: ``rf`` ``(N, 3, 2)``,
    ``out`` ``(nc, 3, 2)``."""
    for q in nb.prange(r_ptr.shape[0] - 1):
        for c in range(3):
            if wc[q, c] == 0:
                out[q, c, 0] = 0.0
                out[q, c, 1] = 0.0
                continue
            s0 = 0.0
            s1 = 0.0
            for m in range(r_ptr[q], r_ptr[q + 1]):
                n = r_row[m]
                r = rowmap[n]
                if wf[r, c] != 0:
                    w = 1.0 / (p_ptr[n + 1] - p_ptr[n])
                    s0 += rf[r, c, 0] * w
                    s1 += rf[r, c, 1] * w
            out[q, c, 0] = s0
            out[q, c, 1] = s1
    return out


def restrict_rows2_ref(p_ptr, p_col, rowmap, rf, wf, wc):
    """NumPy twin of :func:`restrict_rows2` from the prolongation's CSR form (a new array)."""
    from voxlung.kernels.agglomerate import restrict_ref, row_weights

    pw = row_weights(p_ptr)
    return np.stack([restrict_ref(p_ptr, p_col, pw, rowmap, rf[:, :, j], wf, wc)
                     for j in range(2)], axis=-1)


# ----------------------------------------------------------------------------- vectors
@nb.njit(cache=True)
def cheb_start2(x, b, t, r, d, dinv, s, zero_guess):
    """:func:`~voxlung.kernels.vector.cheb_start` on flat pairs ``(N, 2)`` with the single
    Jacobi diagonal ``dinv`` ``(N,)``."""
    for i in range(x.shape[0]):
        di_ = s * dinv[i]
        for j in range(2):
            ri = b[i, j] if zero_guess else b[i, j] - t[i, j]
            r[i, j] = ri
            di = di_ * ri
            d[i, j] = di
            x[i, j] = di if zero_guess else x[i, j] + di
    return x


def cheb_start2_ref(x, b, t, r, d, dinv, s, zero_guess):
    """NumPy twin of :func:`cheb_start2`."""
    r[...] = b if zero_guess else b - t
    d[...] = s * dinv[:, None] * r
    if zero_guess:
        x[...] = d
    else:
        x += d
    return x


@nb.njit(cache=True)
def cheb_step2(x, r, d, t, dinv, a, c):
    """:func:`~voxlung.kernels.vector.cheb_step` on flat pairs ``(N, 2)``."""
    for i in range(x.shape[0]):
        ci = c * dinv[i]
        for j in range(2):
            ri = r[i, j] - t[i, j]
            r[i, j] = ri
            di = a * d[i, j] + ci * ri
            d[i, j] = di
            x[i, j] += di
    return x


def cheb_step2_ref(x, r, d, t, dinv, a, c):
    """NumPy twin of :func:`cheb_step2`."""
    r -= t
    d *= a
    d += c * (dinv[:, None] * r)
    x += d
    return x


@nb.njit(cache=True)
def gram2(a, b, out):
    """``out = aᵀ b`` (2 × 2) of flat pairs ``(N, 2)``: the four dot products in one pass."""
    s00 = 0.0
    s01 = 0.0
    s10 = 0.0
    s11 = 0.0
    for i in range(a.shape[0]):
        a0 = a[i, 0]
        a1 = a[i, 1]
        b0 = b[i, 0]
        b1 = b[i, 1]
        s00 += a0 * b0
        s01 += a0 * b1
        s10 += a1 * b0
        s11 += a1 * b1
    out[0, 0] = s00
    out[0, 1] = s01
    out[1, 0] = s10
    out[1, 1] = s11
    return out


def gram2_ref(a, b, out):
    """NumPy twin of :func:`gram2`."""
    out[...] = a.T @ b
    return out


@nb.njit(cache=True)
def block_step2(x, r, p, q, alpha, rr):
    """Block-CG update ``x += p α``, ``r −= q α`` (α 2 × 2) on flat pairs; writes the
    squared column norms of the new ``r`` into ``rr`` (2,) (one pass)."""
    a00 = alpha[0, 0]
    a01 = alpha[0, 1]
    a10 = alpha[1, 0]
    a11 = alpha[1, 1]
    s0 = 0.0
    s1 = 0.0
    for i in range(x.shape[0]):
        p0 = p[i, 0]
        p1 = p[i, 1]
        q0 = q[i, 0]
        q1 = q[i, 1]
        x[i, 0] += p0 * a00 + p1 * a10
        x[i, 1] += p0 * a01 + p1 * a11
        r0 = r[i, 0] - (q0 * a00 + q1 * a10)
        r1 = r[i, 1] - (q0 * a01 + q1 * a11)
        r[i, 0] = r0
        r[i, 1] = r1
        s0 += r0 * r0
        s1 += r1 * r1
    rr[0] = s0
    rr[1] = s1
    return rr


def block_step2_ref(x, r, p, q, alpha, rr):
    """NumPy twin of :func:`block_step2`."""
    x += p @ alpha
    r -= q @ alpha
    rr[...] = (r * r).sum(axis=0)
    return rr


@nb.njit(cache=True)
def block_direction2(p, z, beta):
    """New block search directions ``p = z + p β`` (β 2 × 2) in place on flat pairs."""
    b00 = beta[0, 0]
    b01 = beta[0, 1]
    b10 = beta[1, 0]
    b11 = beta[1, 1]
    for i in range(p.shape[0]):
        p0 = p[i, 0]
        p1 = p[i, 1]
        p[i, 0] = z[i, 0] + p0 * b00 + p1 * b10
        p[i, 1] = z[i, 1] + p0 * b01 + p1 * b11
    return p


def block_direction2_ref(p, z, beta):
    """NumPy twin of :func:`block_direction2`."""
    p[...] = z + p @ beta
    return p
