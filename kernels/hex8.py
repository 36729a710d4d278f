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
instead of 576), and the transposed butterfly brings the result back. A box element's
nonzeros lie on the fixed blocks of :data:`BOX_GROUPS`, so for it the kernels run the
butterflies and the product as straight-line code on scalars (``_box_product``); any
other element matrix takes a loop over its nonzeros (both are tested against the twin).
Race-free parallelism: element layers ``k`` of equal parity share no node, so
each parity is one ``prange`` over layers.
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["BOX_GROUPS", "box_pattern", "hex8_apply", "hex8_apply_w", "hex8_apply_ref",
           "hex8_apply_sub_w", "hex8_apply_sub_w_ref", "hex8_diagonal", "hex8_diagonal_ref",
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


# ------------------------------------------------------------------ box-element fast path
#: The modal nonzeros ``(q, s)`` (``q = 3 m + c``: monomial ``m``, component ``c``) that a box
#: element's ``K_c`` can have, with one-point (SRI) or 2 × 2 × 2 volumetric integration: the
#: normal strains {3, 7, 14} coupled 3 × 3, the shears {4, 6}, {5, 12}, {8, 13}, the bilinear
#: modes {11, 16, 18} coupled 3 × 3 and {9, 20}, {10, 17}, {15, 19} (zero under SRI), and the
#: trilinear modes 21, 22, 23 alone. The constant modes 0–2 (rigid shifts) have none.
BOX_GROUPS = ((3, 7, 14), (4, 6), (5, 12), (8, 13), (11, 16, 18), (9, 20), (10, 17), (15, 19),
              (21,), (22,), (23,))


def box_pattern() -> np.ndarray:
    """Boolean (24, 24): the modal entries the unrolled box-element product reads
    (:data:`BOX_GROUPS`, each group a dense block)."""
    P = np.zeros((24, 24), dtype=bool)
    for g in BOX_GROUPS:
        P[np.ix_(g, g)] = True
    return P


_BOX = box_pattern()


@nb.njit(cache=True)
def _box_dense(rows, cols, vals):
    """The dense modal matrix of a triplet and whether it fits :data:`BOX_GROUPS` (then the
    kernels use the unrolled product; otherwise the generic sparse loop)."""
    K = np.zeros((24, 24))
    ok = True
    for n in range(vals.shape[0]):
        K[rows[n], cols[n]] += vals[n]
        if not _BOX[rows[n], cols[n]]:
            ok = False
    return K, ok


@nb.njit(cache=True, fastmath=True)
def _wht8(v0, v1, v2, v3, v4, v5, v6, v7):
    # forward butterfly of one component's 8 corner values (corner a = di + 2 dj + 4 dk):
    # the monomial coefficients 1..7 (x, y, xy, z, xz, yz, xyz); the constant one is unused
    a0 = v0 + v1
    a1 = v1 - v0
    a2 = v2 + v3
    a3 = v3 - v2
    a4 = v4 + v5
    a5 = v5 - v4
    a6 = v6 + v7
    a7 = v7 - v6
    b0 = a0 + a2
    b1 = a1 + a3
    b2 = a2 - a0
    b3 = a3 - a1
    b4 = a4 + a6
    b5 = a5 + a7
    b6 = a6 - a4
    b7 = a7 - a5
    return (b1 + b5, b2 + b6, b3 + b7, b4 - b0, b5 - b1, b6 - b2, b7 - b3)


@nb.njit(cache=True, fastmath=True)
def _wht8_t(w):
    # transposed butterfly of the modal coefficients (0, w1, ..., w7): the 8 corner values
    w1, w2, w3, w4, w5, w6, w7 = w
    a0 = -w1
    a1 = w1
    a2 = w2 - w3
    a3 = w2 + w3
    a4 = w4 - w5
    a5 = w4 + w5
    a6 = w6 - w7
    a7 = w6 + w7
    b0 = a0 - a2
    b1 = a1 - a3
    b2 = a0 + a2
    b3 = a1 + a3
    b4 = a4 - a6
    b5 = a5 - a7
    b6 = a4 + a6
    b7 = a5 + a7
    return (b0 - b4, b1 - b5, b2 - b6, b3 - b7, b0 + b4, b1 + b5, b2 + b6, b3 + b7)


@nb.njit(cache=True, fastmath=True)
def _box_product(K, x, y, z):
    # the modal element product on the BOX_GROUPS pattern: x, y, z are the monomial
    # coefficients 1..7 of each component; returns the same for the result
    x1, x2, x3, x4, x5, x6, x7 = x
    y1, y2, y3, y4, y5, y6, y7 = y
    z1, z2, z3, z4, z5, z6, z7 = z
    rx1 = K[3, 3] * x1 + K[3, 7] * y2 + K[3, 14] * z4
    ry2 = K[7, 3] * x1 + K[7, 7] * y2 + K[7, 14] * z4
    rz4 = K[14, 3] * x1 + K[14, 7] * y2 + K[14, 14] * z4
    ry1 = K[4, 4] * y1 + K[4, 6] * x2
    rx2 = K[6, 4] * y1 + K[6, 6] * x2
    rz1 = K[5, 5] * z1 + K[5, 12] * x4
    rx4 = K[12, 5] * z1 + K[12, 12] * x4
    rz2 = K[8, 8] * z2 + K[8, 13] * y4
    ry4 = K[13, 8] * z2 + K[13, 13] * y4
    rz3 = K[11, 11] * z3 + K[11, 16] * y5 + K[11, 18] * x6
    ry5 = K[16, 11] * z3 + K[16, 16] * y5 + K[16, 18] * x6
    rx6 = K[18, 11] * z3 + K[18, 16] * y5 + K[18, 18] * x6
    rx3 = K[9, 9] * x3 + K[9, 20] * z6
    rz6 = K[20, 9] * x3 + K[20, 20] * z6
    ry3 = K[10, 10] * y3 + K[10, 17] * z5
    rz5 = K[17, 10] * y3 + K[17, 17] * z5
    rx5 = K[15, 15] * x5 + K[15, 19] * y6
    ry6 = K[19, 15] * x5 + K[19, 19] * y6
    return ((rx1, rx2, rx3, rx4, rx5, rx6, K[21, 21] * x7),
            (ry1, ry2, ry3, ry4, ry5, ry6, K[22, 22] * y7),
            (rz1, rz2, rz3, rz4, rz5, rz6, K[23, 23] * z7))


@nb.njit(cache=True, fastmath=True)
def _modal(u, k, j, i, c):
    # lattice gather of component c at voxel (k, j, i)'s corners, forward butterfly
    return _wht8(u[k, j, i, c], u[k, j, i + 1, c], u[k, j + 1, i, c], u[k, j + 1, i + 1, c],
                 u[k + 1, j, i, c], u[k + 1, j, i + 1, c], u[k + 1, j + 1, i, c],
                 u[k + 1, j + 1, i + 1, c])


@nb.njit(cache=True, fastmath=True)
def _scatter(out, k, j, i, c, e, w):
    # out[corners of voxel (k, j, i), c] += e · (transposed butterfly of w)
    f0, f1, f2, f3, f4, f5, f6, f7 = _wht8_t(w)
    out[k, j, i, c] += e * f0
    out[k, j, i + 1, c] += e * f1
    out[k, j + 1, i, c] += e * f2
    out[k, j + 1, i + 1, c] += e * f3
    out[k + 1, j, i, c] += e * f4
    out[k + 1, j, i + 1, c] += e * f5
    out[k + 1, j + 1, i, c] += e * f6
    out[k + 1, j + 1, i + 1, c] += e * f7


@nb.njit(cache=True, fastmath=True)
def _sparse_modal_product(loc, rows, cols, vals, res):
    # res = (the element matrix given by its modal nonzeros) loc, for 24 gathered element
    # DOFs loc (overwritten by its butterfly): butterfly, sparse product, transposed one
    for c in range(3):
        _butterfly(loc, c)
    for q in range(24):
        res[q] = 0.0
    for n in range(vals.shape[0]):
        res[rows[n]] += vals[n] * loc[cols[n]]
    for c in range(3):
        _butterfly_t(res, c)


@nb.njit(cache=True, fastmath=True)
def _generic_element(u, k, j, i, e, stride, m, rows, cols, vals, loc, res, out):
    # the modal product of any element matrix (sparse loop over its nonzeros); component c
    # sits at index stride * c + m of the last axis (stride 1, m 0 for one vector; stride 2
    # and column m on a pair's (..., 6) view)
    for a in range(8):
        for c in range(3):
            loc[3 * a + c] = u[k + ((a >> 2) & 1), j + ((a >> 1) & 1), i + (a & 1), stride * c + m]
    _sparse_modal_product(loc, rows, cols, vals, res)
    for a in range(8):
        for c in range(3):
            out[k + ((a >> 2) & 1), j + ((a >> 1) & 1), i + (a & 1), stride * c + m] += (
                e * res[3 * a + c])


@nb.njit(cache=True, fastmath=True)
def _apply_layer(u, E, k, K, box, rows, cols, vals, scale, out):
    # one element layer k of scale · A u added to out (box elements unrolled, any other
    # element matrix generic)
    ny, nx = E.shape[1], E.shape[2]
    loc = np.empty(24)
    res = np.empty(24)
    for j in range(ny):
        for i in range(nx):
            e = scale * E[k, j, i]
            if e == 0.0:
                continue
            if box:
                rx, ry, rz = _box_product(K, _modal(u, k, j, i, 0), _modal(u, k, j, i, 1),
                                          _modal(u, k, j, i, 2))
                _scatter(out, k, j, i, 0, e, rx)
                _scatter(out, k, j, i, 1, e, ry)
                _scatter(out, k, j, i, 2, e, rz)
            else:
                _generic_element(u, k, j, i, e, 1, 0, rows, cols, vals, loc, res, out)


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

    Notes
    -----
    A box element's matrix fits :data:`BOX_GROUPS`; its product is then unrolled on
    scalars (45 multiply-adds, nothing through memory but the gather and scatter), faster
    than the generic sparse loop, which any other matrix takes.
    """
    nz = E.shape[0]
    K, box = _box_dense(rows, cols, vals)
    out[...] = 0.0
    for parity in range(2):
        nlayers = (nz - parity + 1) // 2
        for kk in nb.prange(nlayers):
            _apply_layer(u, E, 2 * kk + parity, K, box, rows, cols, vals, 1.0, out)
    return out


@nb.njit(cache=True, fastmath=True)
def _zero_unset_layer(w, out, k):
    # out[k, ...] = 0 where the 0/1 DOF mask w is 0 (one node layer)
    for j in range(out.shape[1]):
        for i in range(out.shape[2]):
            for c in range(3):
                if w[k, j, i, c] == 0:
                    out[k, j, i, c] = 0.0


@nb.njit(cache=True, parallel=True, fastmath=True)
def hex8_apply_w(u, E, rows, cols, vals, w, out):
    """``out = W (A u)``: :func:`hex8_apply` with the 0/1 DOF mask ``w`` (uint8, shape of
    ``u``) applied inside the same parallel region instead of by a NumPy pass afterwards."""
    nz, ny, nx = E.shape
    K, box = _box_dense(rows, cols, vals)
    out[...] = 0.0
    for parity in range(2):
        nlayers = (nz - parity + 1) // 2
        for kk in nb.prange(nlayers):
            _apply_layer(u, E, 2 * kk + parity, K, box, rows, cols, vals, 1.0, out)
    for k in nb.prange(nz + 1):
        _zero_unset_layer(w, out, k)
    return out


@nb.njit(cache=True, parallel=True, fastmath=True)
def hex8_apply_sub_w(u, E, rows, cols, vals, w, out):
    """``out = W (out − A u)`` in place: the residual update ``r −= W A u`` with no vector
    for ``A u`` (:func:`hex8_apply_w`'s element loop, scattering ``−E_e``).

    Equals ``out − hex8_apply_w(u, …)`` wherever ``w`` is 1 and sets the entries where
    ``w`` is 0 to zero: the same thing for a residual that is already zero there (every
    residual of the multigrid smoother and V-cycle)."""
    nz, ny, nx = E.shape
    K, box = _box_dense(rows, cols, vals)
    for parity in range(2):
        nlayers = (nz - parity + 1) // 2
        for kk in nb.prange(nlayers):
            _apply_layer(u, E, 2 * kk + parity, K, box, rows, cols, vals, -1.0, out)
    for k in nb.prange(nz + 1):
        _zero_unset_layer(w, out, k)
    return out


def hex8_apply_sub_w_ref(u, E, K, w, out):
    """NumPy twin of :func:`hex8_apply_sub_w` (a new array): ``W (out − A u)``."""
    return w * (out - hex8_apply_ref(u, E, K))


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
