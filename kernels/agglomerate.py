"""Connectivity-preserving (composite) coarsening of a voxel mesh, its operator and transfers.

A *piece mesh* is a voxel lattice on which one lattice cell may hold several elements and one
lattice node several node copies: the coarse levels of a multigrid hierarchy that never ties
together fine voxels the mask does not connect.

Data layout (shared by every kernel here):

* element ``e``: lattice cell ``epos[e] = (k, j, i)``, modulus ``E[e]``, and the node copies of
  its 8 corners ``conn[e, a]`` (local node ``a = di + 2 dj + 4 dk``, as in :mod:`.hex8`).
  Elements are sorted by layer ``k``; ``layer_ptr[k] : layer_ptr[k + 1]`` are layer ``k``'s.
* node copy ``n``: lattice node ``npos[n] = (k, j, i)``; vectors are ``(n_nodes, 3)`` float64
  (components along the lattice axes x, y, z); masks ``free`` are uint8 of the same shape.
* transfers: prolongation ``P`` (fine copies × coarse copies, the trilinear weights of the
  lattice, one scalar per node pair, the same for the 3 components) in CSR form by fine row
  (``p_ptr, p_col, p_w``) and by coarse row (``r_ptr, r_row, r_w``, the transpose). Fine
  vectors are addressed through ``rowmap`` (fine copy → row of the fine vector array), so the
  finest level can keep its bounding-box arrays (``rowmap`` = flat lattice index).

Coarsening rule (:func:`coarsen_pieces`): the elements of one coarse cell (its 2 × 2 × 2
children) that are connected through shared node copies form one coarse element; a coarse node
gets one copy per connected piece of the fine elements in its support (the 8 coarse cells around
it), so a coarse basis function spans one connected piece of the mask only. The prolongation of
a fine copy to a coarse lattice node picks the copy of the piece that holds the fine copy's
elements (they all share the fine copy, hence lie in one piece). On a mask without thin gaps this
is the ordinary 2× lattice hierarchy with trilinear ``P``.

Parallelism: the operator runs ``prange`` over element layers of equal parity (layers ``k`` and
``k + 2`` share no node copy); transfers gather by rows (race-free). Setup kernels are serial.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from voxlung.kernels.hex8 import _box_dense, _box_product, _sparse_modal_product, _wht8, _wht8_t

__all__ = ["piece_apply", "piece_apply_ref", "piece_diagonal", "piece_diagonal_ref",
           "prolong_add_csr", "restrict_csr", "prolong_ref", "restrict_ref",
           "prolong_add_rows", "restrict_rows", "row_weights",
           "node_incidence", "coarsen_pieces", "prolongation", "bsr_upper_pattern",
           "bsr_add_elements_upper", "bsr_sym_apply", "bsr_sym_apply_acc", "bsr_sym_apply_ref",
           "bsr_sym_full",
           "restrict_scatter", "bsr_upper_pattern_ref", "bsr_add_elements_upper_ref",
           "piece_apply_sub_w", "piece_apply_sub_w_ref", "piece_apply_sub_held",
           "piece_apply_sub_held_ref", "held_entries", "springs_sub_w",
           "springs_sub_w_ref"]


# ----------------------------------------------------------------------------- operator
@nb.njit(cache=True, parallel=True, fastmath=True)
def piece_apply(u, conn, E, layer_ptr, rows, cols, vals, out):
    """``out = Σ_e E_e P_eᵀ K_ref P_e u`` on a piece mesh (modal element form, unmasked).

    Parameters
    ----------
    u, out : float64 (n_nodes, 3)
    conn : int32 (n_elem, 8); E : float64 (n_elem,)
    layer_ptr : int64 (n_layers + 1,)
    rows, cols, vals : sparse modal element matrix for E = 1 (see :mod:`.hex8`).
    """
    nlay = layer_ptr.shape[0] - 1
    K, box = _box_dense(rows, cols, vals)
    out[...] = 0.0
    for parity in range(2):
        for kk in nb.prange((nlay - parity + 1) // 2):
            k = 2 * kk + parity
            _piece_layer(u, conn, E, layer_ptr[k], layer_ptr[k + 1], K, box, rows, cols, vals,
                         1.0, _NO_MASK, False, out)
    return out


@nb.njit(cache=True, fastmath=True)
def _piece_modal(u, n0, n1, n2, n3, n4, n5, n6, n7, c):
    # gather of component c at an element's 8 node copies, forward butterfly
    return _wht8(u[n0, c], u[n1, c], u[n2, c], u[n3, c], u[n4, c], u[n5, c], u[n6, c],
                 u[n7, c])


@nb.njit(cache=True, fastmath=True)
def _piece_add(out, n, c, v, w, masked):
    # out[n, c] += v, on the free rows only when masked
    if not masked or w[n, c] != 0:
        out[n, c] += v


@nb.njit(cache=True, fastmath=True)
def _piece_layer(u, conn, E, e0, e1, K, box, rows, cols, vals, sign, w, masked, out):
    # out += sign · (A u) over the elements e0:e1 of one layer, on the rows w keeps when
    # masked (box elements unrolled, others by the sparse loop)
    loc = np.empty(24)
    res = np.empty(24)
    for e in range(e0, e1):
        ee = sign * E[e]
        if ee == 0.0:
            continue
        if box:
            n0, n1, n2, n3 = conn[e, 0], conn[e, 1], conn[e, 2], conn[e, 3]
            n4, n5, n6, n7 = conn[e, 4], conn[e, 5], conn[e, 6], conn[e, 7]
            rs = _box_product(K, _piece_modal(u, n0, n1, n2, n3, n4, n5, n6, n7, 0),
                              _piece_modal(u, n0, n1, n2, n3, n4, n5, n6, n7, 1),
                              _piece_modal(u, n0, n1, n2, n3, n4, n5, n6, n7, 2))
            for c in range(3):
                f0, f1, f2, f3, f4, f5, f6, f7 = _wht8_t(rs[c])
                _piece_add(out, n0, c, ee * f0, w, masked)
                _piece_add(out, n1, c, ee * f1, w, masked)
                _piece_add(out, n2, c, ee * f2, w, masked)
                _piece_add(out, n3, c, ee * f3, w, masked)
                _piece_add(out, n4, c, ee * f4, w, masked)
                _piece_add(out, n5, c, ee * f5, w, masked)
                _piece_add(out, n6, c, ee * f6, w, masked)
                _piece_add(out, n7, c, ee * f7, w, masked)
            continue
        for a in range(8):
            n = conn[e, a]
            for c in range(3):
                loc[3 * a + c] = u[n, c]
        _sparse_modal_product(loc, rows, cols, vals, res)
        for a in range(8):
            n = conn[e, a]
            for c in range(3):
                _piece_add(out, n, c, ee * res[3 * a + c], w, masked)


#: the mask argument of the unmasked piece kernels (never read)
_NO_MASK = np.zeros((0, 3), dtype=np.uint8)


def piece_apply_ref(u, conn, E, K):
    """NumPy twin of :func:`piece_apply` with the dense 24 × 24 ``K_ref``."""
    ue = u[conn].reshape(-1, 24)
    fe = (ue @ K.T) * E[:, None]
    out = np.zeros_like(u)
    np.add.at(out, conn, fe.reshape(-1, 8, 3))
    return out


@nb.njit(cache=True)
def piece_diagonal(conn, E, kdiag, free, out):
    """Diagonal of ``W A W``: ``out[n, c] = Σ_{e ∋ n} E_e K_ref[3a+c, 3a+c]`` on free DOFs."""
    out[...] = 0.0
    for e in range(conn.shape[0]):
        for a in range(8):
            n = conn[e, a]
            for c in range(3):
                out[n, c] += E[e] * kdiag[3 * a + c]
    for n in range(out.shape[0]):
        for c in range(3):
            out[n, c] *= free[n, c]
    return out


def piece_diagonal_ref(conn, E, kdiag, free, n_nodes):
    """NumPy twin of :func:`piece_diagonal`."""
    out = np.zeros((n_nodes, 3))
    np.add.at(out, conn, E[:, None, None] * kdiag.reshape(8, 3))
    return out * free


# ----------------------------------------------------------------------------- transfers
@nb.njit(cache=True, parallel=True)
def prolong_add_csr(p_ptr, p_col, p_w, rowmap, xc, wc, wf, out):
    """``out[rowmap] += W_f P W_c xc`` (fine rows gather their coarse copies)."""
    for n in nb.prange(p_ptr.shape[0] - 1):
        r = rowmap[n]
        for c in range(3):
            if wf[r, c] == 0:
                continue
            s = 0.0
            for m in range(p_ptr[n], p_ptr[n + 1]):
                q = p_col[m]
                s += p_w[m] * xc[q, c] * wc[q, c]
            out[r, c] += s
    return out


@nb.njit(cache=True, parallel=True)
def restrict_csr(r_ptr, r_row, r_w, rowmap, rf, wf, wc, out):
    """``out = W_c Pᵀ W_f rf[rowmap]`` (coarse rows gather their fine copies)."""
    for q in nb.prange(r_ptr.shape[0] - 1):
        for c in range(3):
            if wc[q, c] == 0:
                out[q, c] = 0.0
                continue
            s = 0.0
            for m in range(r_ptr[q], r_ptr[q + 1]):
                r = rowmap[r_row[m]]
                s += r_w[m] * rf[r, c] * wf[r, c]
            out[q, c] = s
    return out


@nb.njit(cache=True, parallel=True)
def prolong_add_rows(p_ptr, p_col, rowmap, xc, wc, wf, out):
    """:func:`prolong_add_csr` without stored weights: a row of the trilinear ``P`` holds
    ``2^m`` entries of weight ``2^-m`` (``m`` = odd coordinates of the fine node), so the
    weight is ``1 / row length`` — the weights need no memory (8 B per entry less). An empty
    ``rowmap`` is the identity (fine rows = rows of ``out``: no index array stored)."""
    ident = rowmap.shape[0] == 0
    for n in nb.prange(p_ptr.shape[0] - 1):
        r = np.int64(n)
        if not ident:
            r = np.int64(rowmap[n])
        lo = p_ptr[n]
        hi = p_ptr[n + 1]
        if hi == lo:
            continue
        w = 1.0 / (hi - lo)
        for c in range(3):
            if wf[r, c] == 0:
                continue
            s = 0.0
            for m in range(lo, hi):
                q = p_col[m]
                s += xc[q, c] * wc[q, c]
            out[r, c] += w * s
    return out


@nb.njit(cache=True, parallel=True)
def restrict_rows(r_ptr, r_row, p_ptr, rowmap, rf, wf, wc, out):
    """:func:`restrict_csr` without stored weights: the weight of fine row ``n`` is
    ``1 / (p_ptr[n + 1] − p_ptr[n])`` (see :func:`prolong_add_rows`)."""
    for q in nb.prange(r_ptr.shape[0] - 1):
        for c in range(3):
            if wc[q, c] == 0:
                out[q, c] = 0.0
                continue
            s = 0.0
            for m in range(r_ptr[q], r_ptr[q + 1]):
                n = r_row[m]
                r = rowmap[n]
                s += rf[r, c] * wf[r, c] / (p_ptr[n + 1] - p_ptr[n])
            out[q, c] = s
    return out


def row_weights(p_ptr) -> np.ndarray:
    """The weights of the trilinear ``P`` in CSR order from its row lengths (NumPy; the
    twin input of :func:`prolong_add_rows` / :func:`restrict_rows`)."""
    cnt = np.diff(p_ptr)
    return np.repeat(1.0 / np.maximum(cnt, 1), cnt)


def _p_matrix(p_ptr, p_col, p_w, n_coarse):
    import scipy.sparse as sp

    return sp.csr_matrix((p_w, p_col, p_ptr), shape=(p_ptr.size - 1, n_coarse))


def prolong_ref(p_ptr, p_col, p_w, rowmap, xc, wc, wf, out):
    """NumPy twin of :func:`prolong_add_csr` (returns the updated ``out``, a copy)."""
    P = _p_matrix(p_ptr, p_col, p_w, xc.shape[0])
    out = out.copy()
    out[rowmap] += (P @ (xc * wc)) * wf[rowmap]
    return out


def restrict_ref(p_ptr, p_col, p_w, rowmap, rf, wf, wc):
    """NumPy twin of :func:`restrict_csr` from the prolongation's CSR form."""
    P = _p_matrix(p_ptr, p_col, p_w, wc.shape[0])
    return (P.T @ (rf[rowmap] * wf[rowmap])) * wc


# ----------------------------------------------------------------------------- setup
@nb.njit(cache=True)
def node_incidence(conn, n_nodes):
    """CSR ``(ptr, elem)`` of the elements touching each node copy."""
    cnt = np.zeros(n_nodes + 1, np.int64)
    for e in range(conn.shape[0]):
        for a in range(8):
            cnt[conn[e, a] + 1] += 1
    for n in range(n_nodes):
        cnt[n + 1] += cnt[n]
    fill = cnt[:-1].copy()
    elem = np.empty(cnt[-1], np.int64)
    for e in range(conn.shape[0]):
        for a in range(8):
            n = conn[e, a]
            elem[fill[n]] = e
            fill[n] += 1
    return cnt, elem


@nb.njit(cache=True)
def _find(parent, x):
    root = x
    while parent[root] != root:
        root = parent[root]
    while parent[x] != root:
        nxt = parent[x]
        parent[x] = root
        x = nxt
    return root


@nb.njit(cache=True)
def _union(parent, a, b):
    ra = _find(parent, a)
    rb = _find(parent, b)
    if ra != rb:
        if ra < rb:
            parent[rb] = ra
        else:
            parent[ra] = rb


@nb.njit(cache=True)
def coarsen_pieces(epos, conn, n_nodes, fk=2, fj=2, fi=2):
    """One composite coarsening step of a piece mesh (see the module docstring).

    Parameters
    ----------
    epos : int64 (n_elem, 3)
        Lattice cell ``(k, j, i)`` of each fine element.
    conn : int32 (n_elem, 8)
        Fine node copies of each element.
    n_nodes : int
    fk, fj, fi : {1, 2}
        Coarsening factor per lattice axis: 2 (default) halves it, 1 keeps it
        (semi-coarsening of an anisotropic lattice); a coarse cell holds
        ``fk · fj · fi`` children.

    Returns
    -------
    parent : int64 (n_elem,)
        Coarse element of each fine element (coarse elements unsorted).
    cpos : int64 (n_coarse_elem, 3)
        Coarse lattice cell of each coarse element.
    cconn : int32 (n_coarse_elem, 8)
        Coarse node copies of each coarse element.
    n_coarse_nodes : int
    """
    ne = conn.shape[0]
    ptr, inc = node_incidence(conn, n_nodes)
    # 1. coarse elements: children of one coarse cell connected through shared node copies
    par = np.arange(ne)
    for n in range(n_nodes):
        for x in range(ptr[n], ptr[n + 1]):
            e1 = inc[x]
            for y in range(x + 1, ptr[n + 1]):
                e2 = inc[y]
                if (epos[e1, 0] // fk == epos[e2, 0] // fk
                        and epos[e1, 1] // fj == epos[e2, 1] // fj
                        and epos[e1, 2] // fi == epos[e2, 2] // fi):
                    _union(par, e1, e2)
    label = -np.ones(ne, np.int64)
    parent = np.empty(ne, np.int64)
    nc = 0
    for e in range(ne):
        r = _find(par, e)
        if label[r] < 0:
            label[r] = nc
            nc += 1
        parent[e] = label[r]
    cpos = np.empty((nc, 3), np.int64)
    for e in range(ne):
        cpos[parent[e], 0] = epos[e, 0] // fk
        cpos[parent[e], 1] = epos[e, 1] // fj
        cpos[parent[e], 2] = epos[e, 2] // fi
    # 2. coarse node copies: items (coarse element q, corner a) = 8 q + a, joined when two
    #    coarse elements share a fine node copy and both have that coarse lattice node as corner
    items = np.arange(8 * nc)
    for n in range(n_nodes):
        for x in range(ptr[n], ptr[n + 1]):
            q1 = parent[inc[x]]
            for y in range(x + 1, ptr[n + 1]):
                q2 = parent[inc[y]]
                if q1 == q2:
                    continue
                for a1 in range(8):
                    a2 = 0
                    ok = True
                    for d in range(3):
                        o1 = (a1 >> (2 - d)) & 1  # d = 0: k (bit 2), 1: j (bit 1), 2: i (bit 0)
                        o2 = cpos[q1, d] + o1 - cpos[q2, d]
                        if o2 < 0 or o2 > 1:
                            ok = False
                            break
                        a2 |= o2 << (2 - d)
                    if ok:
                        _union(items, 8 * q1 + a1, 8 * q2 + a2)
    nlabel = -np.ones(8 * nc, np.int64)
    cconn = np.empty((nc, 8), np.int32)
    ncn = 0
    for t in range(8 * nc):
        r = _find(items, t)
        if nlabel[r] < 0:
            nlabel[r] = ncn
            ncn += 1
        cconn[t // 8, t % 8] = nlabel[r]
    return parent, cpos, cconn, ncn


@nb.njit(cache=True)
def prolongation(npos, conn, parent, cpos, cconn, n_coarse_nodes, fk=2, fj=2, fi=2):
    """Trilinear prolongation between a piece mesh and its composite coarsening
    (coarsening factors ``fk, fj, fi`` as in :func:`coarsen_pieces`; along an axis of factor 1
    fine and coarse nodes coincide).

    Returns ``(p_ptr, p_col, p_w)`` (CSR by fine copy) and ``(r_ptr, r_row, r_w)`` (the
    transpose, CSR by coarse copy), and the coarse copies' lattice nodes ``cnpos``. Weights
    are float32 (exact: powers of 1/2), indices int32 (16 bytes per entry for both forms).
    """
    nn = npos.shape[0]
    ptr, inc = node_incidence(conn, nn)
    p_ptr = np.zeros(nn + 1, np.int64)
    p_col = np.empty(8 * nn, np.int32)
    p_w = np.empty(8 * nn, np.float32)  # 1, 1/2, 1/4, 1/8: exact in float32
    cnpos = np.empty((n_coarse_nodes, 3), np.int64)
    m = 0
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    f = np.array([fk, fj, fi], np.int64)
    for n in range(nn):
        if ptr[n + 1] > ptr[n]:
            q = parent[inc[ptr[n]]]
            for d in range(3):
                lo[d] = npos[n, d] // f[d]
                hi[d] = (npos[n, d] + f[d] - 1) // f[d]
            for ck in range(lo[0], hi[0] + 1):
                for cj in range(lo[1], hi[1] + 1):
                    for ci in range(lo[2], hi[2] + 1):
                        w = 1.0
                        for d in range(3):
                            if lo[d] != hi[d]:
                                w *= 0.5
                        a = ((ck - cpos[q, 0]) << 2) | ((cj - cpos[q, 1]) << 1) | (ci - cpos[q, 2])
                        col = cconn[q, a]
                        cnpos[col, 0] = ck
                        cnpos[col, 1] = cj
                        cnpos[col, 2] = ci
                        p_col[m] = col
                        p_w[m] = w
                        m += 1
        p_ptr[n + 1] = m
    p_col = p_col[:m]
    p_w = p_w[:m]
    # transpose
    r_ptr = np.zeros(n_coarse_nodes + 1, np.int64)
    for x in range(m):
        r_ptr[p_col[x] + 1] += 1
    for q in range(n_coarse_nodes):
        r_ptr[q + 1] += r_ptr[q]
    fill = r_ptr[:-1].copy()
    r_row = np.empty(m, np.int32)
    r_w = np.empty(m, np.float32)
    for n in range(nn):
        for x in range(p_ptr[n], p_ptr[n + 1]):
            q = p_col[x]
            r_row[fill[q]] = n
            r_w[fill[q]] = p_w[x]
            fill[q] += 1
    return p_ptr, p_col, p_w, r_ptr, r_row, r_w, cnpos


# ----------------------------------------------------------------------------- Galerkin
def local_weights(factors=(2, 2, 2)) -> np.ndarray:
    """Trilinear weights inside one coarse cell: ``W[s, a, b]`` = weight of coarse corner ``b``
    at local node ``a`` of the child cell ``s`` (all indices ``di + 2 dj + 4 dk``), (8, 8, 8).
    ``factors`` ``(fk, fj, fi)``: the coarsening factor per axis (:func:`coarsen_pieces`);
    along an axis of factor 1 the child spans the coarse cell (its ``s`` bit is 0)."""
    w2 = np.array([[1.0, 0.0], [0.5, 0.5], [0.0, 1.0]])  # fine coordinate 0, 1, 2 -> corners
    w1 = np.array([[1.0, 0.0], [0.0, 1.0]])  # factor 1: fine coordinate 0, 1 = the corners
    W = np.zeros((8, 8, 8))
    for s in range(8):
        for a in range(8):
            for b in range(8):
                w = 1.0
                for bit in range(3):
                    fac = factors[2 - bit]  # bit 0: i (axis 2), bit 1: j, bit 2: k
                    f = ((s >> bit) & 1) + ((a >> bit) & 1)
                    if fac == 1:
                        w *= w1[f, (b >> bit) & 1] if f < 2 else 0.0
                    else:
                        w *= w2[f, (b >> bit) & 1]
                W[s, a, b] = w
    return W


@nb.njit(cache=True, parallel=True)
def galerkin_elements(q_lo, q_hi, child_ptr, child_idx, k_off, child_s, child_conn,
                      child_scale, child_K, Kref, G, wf, rowmap, wc, cconn, W, out):
    """Galerkin element matrices ``out[q - q_lo] = Σ_{e child of q} P̃_eᵀ K_e P̃_e`` for the
    coarse elements ``q_lo ≤ q < q_hi``.

    ``K_e = child_scale[e] · Kref`` when ``child_K`` is empty (fine voxels), else
    ``child_K[e − k_off]`` (the children's matrices from element ``k_off`` on);
    ``P̃_e = W_f P_e W_c`` is the local trilinear prolongation of child cell ``child_s[e]``
    masked by the fine (``wf[rowmap[n]]``) and coarse (``wc``) free DOFs. For a fine voxel
    whose DOFs and coarse corners are all free (most of them) the unmasked
    ``G[s] = P_sᵀ Kref P_s`` (:func:`galerkin_reference`) is used: 576 multiply-adds
    instead of ~10⁴.
    """
    use_K = child_K.shape[0] > 0
    block = 32  # coarse elements per task: work arrays allocated once per block
    nblk = (q_hi - q_lo + block - 1) // block
    for bk in nb.prange(nblk):
        Pm = np.zeros((24, 24))
        KP = np.empty((24, 24))
        for q in range(q_lo + bk * block, min(q_lo + (bk + 1) * block, q_hi)):
            Kq = out[q - q_lo]
            Kq[...] = 0.0
            allc = True
            for b in range(8):
                for c in range(3):
                    if wc[cconn[q, b], c] == 0:
                        allc = False
            for x in range(child_ptr[q], child_ptr[q + 1]):
                e = child_idx[x] - k_off
                s = child_s[e]
                if not use_K and allc:
                    allf = True
                    for a in range(8):
                        r = rowmap[child_conn[e, a]]
                        for c in range(3):
                            if wf[r, c] == 0:
                                allf = False
                    if allf:
                        sc = child_scale[e]
                        for i in range(24):
                            for j in range(24):
                                Kq[i, j] += sc * G[s, i, j]
                        continue
                for a in range(8):
                    r = rowmap[child_conn[e, a]]
                    for b in range(8):
                        w = W[s, a, b]
                        for c in range(3):
                            Pm[3 * a + c, 3 * b + c] = w * wf[r, c] * wc[cconn[q, b], c]
                # KP = K_e Pm (Pm couples equal components only)
                for i in range(24):
                    for j in range(24):
                        acc = 0.0
                        c = j % 3
                        for a in range(8):
                            pv = Pm[3 * a + c, j]
                            if pv != 0.0:
                                if use_K:
                                    acc += child_K[e, i, 3 * a + c] * pv
                                else:
                                    acc += Kref[i, 3 * a + c] * pv
                        KP[i, j] = acc
                sc = 1.0 if use_K else child_scale[e]
                for i in range(24):
                    c = i % 3
                    for j in range(24):
                        acc = 0.0
                        for a in range(8):
                            pv = Pm[3 * a + c, i]
                            if pv != 0.0:
                                acc += pv * KP[3 * a + c, j]
                        Kq[i, j] += sc * acc
    return out


def galerkin_reference(Kref, factors=(2, 2, 2)) -> np.ndarray:
    """``G[s] = P_sᵀ Kref P_s`` for the 8 child cells ``s`` of a coarse cell: (8, 24, 24)
    (``factors`` as in :func:`local_weights`; unused child positions are computed too)."""
    W = local_weights(factors)
    G = np.empty((8, 24, 24))
    for s in range(8):
        P = np.kron(W[s], np.eye(3))
        G[s] = P.T @ Kref @ P
    return G


@nb.njit(cache=True)
def bsr_pattern(conn, n_nodes):
    """Block sparsity of the assembled element matrices: ``(indptr, indices, diagpos)``."""
    ptr, inc = node_incidence(conn, n_nodes)
    mark = -np.ones(n_nodes, np.int64)
    cnt = np.zeros(n_nodes + 1, np.int64)
    for n in range(n_nodes):
        for x in range(ptr[n], ptr[n + 1]):
            e = inc[x]
            for b in range(8):
                m = conn[e, b]
                if mark[m] != n:
                    mark[m] = n
                    cnt[n + 1] += 1
    for n in range(n_nodes):
        cnt[n + 1] += cnt[n]
    indices = np.empty(cnt[-1], np.int32)
    diagpos = np.empty(n_nodes, np.int64)
    mark[:] = -1
    for n in range(n_nodes):
        k = cnt[n]
        for x in range(ptr[n], ptr[n + 1]):
            e = inc[x]
            for b in range(8):
                m = conn[e, b]
                if mark[m] != n:
                    mark[m] = n
                    indices[k] = m
                    k += 1
        indices[cnt[n]:cnt[n + 1]].sort()
        for k in range(cnt[n], cnt[n + 1]):
            if indices[k] == n:
                diagpos[n] = k
    return cnt, indices, diagpos


@nb.njit(cache=True)
def bsr_add_elements(Ke, conn, indptr, indices, data):
    """``data += Σ_e`` element matrices ``Ke[e]`` (24 × 24) scattered into 3 × 3 blocks."""
    return _bsr_add(Ke, conn, indptr, indices, data, False)


@nb.njit(cache=True)
def _bsr_add(Ke, conn, indptr, indices, data, upper):
    # scatter the element matrices into the 3 × 3 blocks of a block-CSR pattern (binary
    # search per block column); upper: only the blocks (r, col) with col ≥ r
    for e in range(Ke.shape[0]):
        for a in range(8):
            r = conn[e, a]
            for b in range(8):
                col = conn[e, b]
                if upper and col < r:
                    continue
                lo = indptr[r]
                hi = indptr[r + 1] - 1
                while lo < hi:  # binary search for the column
                    mid = (lo + hi) // 2
                    if indices[mid] < col:
                        lo = mid + 1
                    else:
                        hi = mid
                for i in range(3):
                    for j in range(3):
                        data[lo, i, j] += Ke[e, 3 * a + i, 3 * b + j]
    return data


@nb.njit(cache=True, parallel=True)
def bsr_apply(indptr, indices, data, x, out):
    """``out = A x`` for a block-CSR matrix with 3 × 3 blocks, ``x, out`` (n, 3)."""
    for n in nb.prange(indptr.shape[0] - 1):
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for k in range(indptr[n], indptr[n + 1]):
            m = indices[k]
            x0 = x[m, 0]
            x1 = x[m, 1]
            x2 = x[m, 2]
            s0 += data[k, 0, 0] * x0 + data[k, 0, 1] * x1 + data[k, 0, 2] * x2
            s1 += data[k, 1, 0] * x0 + data[k, 1, 1] * x1 + data[k, 1, 2] * x2
            s2 += data[k, 2, 0] * x0 + data[k, 2, 1] * x1 + data[k, 2, 2] * x2
        out[n, 0] = s0
        out[n, 1] = s1
        out[n, 2] = s2
    return out


def galerkin_elements_ref(child_idx_of_q, child_s, child_conn, Ke, wf, rowmap, wc, cconn_q,
                          factors=(2, 2, 2)):
    """NumPy twin of :func:`galerkin_elements` for one coarse element (list of children)."""
    W = local_weights(factors)
    out = np.zeros((24, 24))
    for e in child_idx_of_q:
        P = np.kron(W[child_s[e]], np.eye(3))
        P = wf[rowmap[child_conn[e]]].reshape(24)[:, None] * P * wc[cconn_q].reshape(24)[None]
        out += P.T @ Ke[e] @ P
    return out


# ----------------------------------------------------------------- symmetric (upper) storage
@nb.njit(cache=True)
def bsr_upper_pattern(indptr, indices):
    """The upper triangle (block columns ``m ≥ n`` of row ``n``) of a block pattern with
    sorted rows: ``(indptr, indices)`` of the kept blocks; the diagonal block comes first in
    each row (``diagpos = indptr[:-1]``) when the pattern has every diagonal block."""
    n = indptr.shape[0] - 1
    ptr = np.zeros(n + 1, np.int64)
    for r in range(n):
        c = 0
        for k in range(indptr[r], indptr[r + 1]):
            if indices[k] >= r:
                c += 1
        ptr[r + 1] = ptr[r] + c
    ind = np.empty(ptr[n], np.int32)
    for r in range(n):
        q = ptr[r]
        for k in range(indptr[r], indptr[r + 1]):
            if indices[k] >= r:
                ind[q] = indices[k]
                q += 1
    return ptr, ind


def bsr_upper_pattern_ref(indptr, indices):
    """NumPy twin of :func:`bsr_upper_pattern`."""
    rows = np.repeat(np.arange(indptr.size - 1), np.diff(indptr))
    keep = indices >= rows
    ptr = np.concatenate([[0], np.cumsum(np.bincount(rows[keep], minlength=indptr.size - 1))])
    return ptr.astype(np.int64), indices[keep].astype(np.int32)


@nb.njit(cache=True)
def bsr_add_elements_upper(Ke, conn, indptr, indices, data):
    """:func:`bsr_add_elements` into upper-triangle storage: only the blocks ``(r, col)``
    with ``col ≥ r`` are added (the element matrices are symmetric, so the lower blocks are
    their transposes)."""
    return _bsr_add(Ke, conn, indptr, indices, data, True)


def bsr_add_elements_upper_ref(Ke, conn, indptr, indices, n_nodes):
    """NumPy twin of :func:`bsr_add_elements_upper` (from zero): the upper blocks of the
    assembled ``Σ_e`` element matrices, ``(nnz, 3, 3)`` in the pattern's order."""
    import scipy.sparse as sp

    dof = (3 * conn.astype(np.int64)[:, :, None] + np.arange(3)).reshape(-1, 24)
    r = np.broadcast_to(dof[:, :, None], Ke.shape).ravel()
    c = np.broadcast_to(dof[:, None, :], Ke.shape).ravel()
    A = sp.coo_matrix((Ke.ravel(), (r, c)), shape=(3 * n_nodes, 3 * n_nodes)).tocsr()
    rows = np.repeat(np.arange(n_nodes), np.diff(indptr))
    out = np.empty((indices.size, 3, 3))
    for i in range(3):
        for j in range(3):
            out[:, i, j] = np.asarray(A[3 * rows + i, 3 * indices + j]).ravel()
    return out


@nb.njit(cache=True, parallel=True)
def bsr_sym_apply_acc(indptr, indices, data, layer_ptr, x, alpha, out):
    """``out += α A x`` for a symmetric block matrix stored by its upper triangle (3 × 3
    blocks, :func:`bsr_upper_pattern`; the diagonal block first in each row), ``x, out``
    (n, 3); ``α = −1`` is the in-place residual update ``r −= A x``.

    Each stored block ``B = A[n, m]`` (``m > n``) serves twice: ``out[n] += B x[m]`` and
    ``out[m] += Bᵀ x[n]``. Rows are node copies sorted by lattice layer (``layer_ptr``, as
    the piece meshes' node copies are) and a block couples layer ``k`` to ``k`` or ``k + 1``
    only, so layers of equal parity write disjoint rows: ``prange`` over them, race-free.
    Half the matrix memory of :func:`bsr_apply` (and of its memory traffic)."""
    nlay = layer_ptr.shape[0] - 1
    for parity in range(2):
        for kk in nb.prange((nlay - parity + 1) // 2):
            k = 2 * kk + parity
            for n in range(layer_ptr[k], layer_ptr[k + 1]):
                xn0 = alpha * x[n, 0]
                xn1 = alpha * x[n, 1]
                xn2 = alpha * x[n, 2]
                s0 = 0.0
                s1 = 0.0
                s2 = 0.0
                for q in range(indptr[n], indptr[n + 1]):
                    m = indices[q]
                    x0 = x[m, 0]
                    x1 = x[m, 1]
                    x2 = x[m, 2]
                    s0 += data[q, 0, 0] * x0 + data[q, 0, 1] * x1 + data[q, 0, 2] * x2
                    s1 += data[q, 1, 0] * x0 + data[q, 1, 1] * x1 + data[q, 1, 2] * x2
                    s2 += data[q, 2, 0] * x0 + data[q, 2, 1] * x1 + data[q, 2, 2] * x2
                    if m != n:
                        out[m, 0] += data[q, 0, 0] * xn0 + data[q, 1, 0] * xn1 \
                            + data[q, 2, 0] * xn2
                        out[m, 1] += data[q, 0, 1] * xn0 + data[q, 1, 1] * xn1 \
                            + data[q, 2, 1] * xn2
                        out[m, 2] += data[q, 0, 2] * xn0 + data[q, 1, 2] * xn1 \
                            + data[q, 2, 2] * xn2
                out[n, 0] += alpha * s0
                out[n, 1] += alpha * s1
                out[n, 2] += alpha * s2
    return out


def bsr_sym_apply(indptr, indices, data, layer_ptr, x, out):
    """``out = A x`` (:func:`bsr_sym_apply_acc` into a zeroed ``out``)."""
    out[...] = 0.0
    return bsr_sym_apply_acc(indptr, indices, data, layer_ptr, x, 1.0, out)


def bsr_sym_full(indptr, indices, data):
    """The full symmetric matrix (scipy BSR, float64) of upper-triangle storage: the NumPy
    twin of :func:`bsr_sym_apply` is ``bsr_sym_full(...) @ x``."""
    import scipy.sparse as sp

    n = indptr.shape[0] - 1
    U = sp.bsr_matrix((np.asarray(data, np.float64), indices, indptr), shape=(3 * n, 3 * n))
    rows = np.repeat(np.arange(n), np.diff(indptr))
    diag = rows == indices
    D = sp.bsr_matrix((np.asarray(data[diag], np.float64), indices[diag],
                       np.searchsorted(rows[diag], np.arange(n + 1))), shape=U.shape)
    return sp.bsr_matrix(U + U.T - D, blocksize=(3, 3))


def bsr_sym_apply_ref(indptr, indices, data, x):
    """NumPy twin of :func:`bsr_sym_apply`."""
    return (bsr_sym_full(indptr, indices, data) @ np.asarray(x).reshape(-1)).reshape(-1, 3)


@nb.njit(cache=True, parallel=True)
def restrict_scatter(p_ptr, p_col, layer_ptr, rf, wf, wc, out):
    """:func:`restrict_rows` from ``P``'s rows alone (no transposed pattern: 4 B per entry
    and 8 B per coarse copy less): ``out = W_c Pᵀ W_f rf``, the fine rows scattering into
    their coarse copies, rows of ``rf`` = rows of ``P`` (no ``rowmap``).

    The fine rows are sorted by lattice layer (``layer_ptr``); fine layers ``2m, 2m + 1``
    feed coarse layers ``m, m + 1`` only, so pairs of fine layers with ``m`` of equal parity
    write disjoint coarse rows: ``prange`` over them, race-free. (A semi-coarsened level,
    factor 1 along ``k``, maps fine layer ``k`` onto coarse layer ``k``: disjoint too.)"""
    out[...] = 0.0
    nlay = layer_ptr.shape[0] - 1
    ngrp = (nlay + 1) // 2
    for parity in range(2):
        for mm in nb.prange((ngrp - parity + 1) // 2):
            m = 2 * mm + parity
            lo = layer_ptr[2 * m]
            hi = layer_ptr[min(2 * m + 2, nlay)]
            for n in range(lo, hi):
                a = p_ptr[n]
                b = p_ptr[n + 1]
                if b == a:
                    continue
                w = 1.0 / (b - a)
                v0 = rf[n, 0] * wf[n, 0] * w
                v1 = rf[n, 1] * wf[n, 1] * w
                v2 = rf[n, 2] * wf[n, 2] * w
                for k in range(a, b):
                    q = p_col[k]
                    out[q, 0] += v0
                    out[q, 1] += v1
                    out[q, 2] += v2
    for q in nb.prange(out.shape[0]):
        for c in range(3):
            if wc[q, c] == 0:
                out[q, c] = 0.0
    return out


# ----------------------------------------------------------------- residual updates in place
@nb.njit(cache=True, parallel=True, fastmath=True)
def piece_apply_sub_w(u, conn, E, layer_ptr, rows, cols, vals, w, out):
    """``out −= W Σ_e E_e P_eᵀ K_ref P_e u`` in place (``w`` the 0/1 mask ``W``): the
    residual update ``r −= A d`` of a smoother without a vector for ``A d`` (one nodal
    vector less than :func:`piece_apply` + a subtraction). Same layout and layer-parity
    ``prange`` as :func:`piece_apply`."""
    nlay = layer_ptr.shape[0] - 1
    K, box = _box_dense(rows, cols, vals)
    for parity in range(2):
        for kk in nb.prange((nlay - parity + 1) // 2):
            k = 2 * kk + parity
            _piece_layer(u, conn, E, layer_ptr[k], layer_ptr[k + 1], K, box, rows, cols, vals,
                         -1.0, w, True, out)
    return out


def piece_apply_sub_w_ref(u, conn, E, K, w, out):
    """NumPy twin of :func:`piece_apply_sub_w` (a new array)."""
    return out - w * piece_apply_ref(u, conn, E, K)


def held_entries(w: np.ndarray) -> np.ndarray:
    """Flat indices (int64, ascending) of the entries a 0/1 DOF mask ``w`` removes
    (``w == 0``): the ``held`` argument of :func:`piece_apply_sub_held`."""
    return np.flatnonzero(np.asarray(w).reshape(-1) == 0).astype(np.int64)


@nb.njit(cache=True, parallel=True, fastmath=True)
def piece_apply_sub_held(u, conn, E, layer_ptr, rows, cols, vals, held, out):
    """:func:`piece_apply_sub_w` with the mask given by its zeros: ``out −= W A u`` where
    ``W`` removes the flat entries ``held`` of ``out`` (int64, :func:`held_entries`), which
    keep their values. The elements scatter without a mask test (the removed entries are
    saved before and restored after: O(len(held)) work), so each of the 24 writes of an
    element is one add instead of a load of the mask, a branch and an add: cheaper than
    :func:`piece_apply_sub_w` where the removed entries (the anchors) are few against the
    element writes, as in the finest smoother's product."""
    flat = out.reshape(-1)
    saved = np.empty(held.shape[0])
    for m in range(held.shape[0]):
        saved[m] = flat[held[m]]
    nlay = layer_ptr.shape[0] - 1
    K, box = _box_dense(rows, cols, vals)
    for parity in range(2):
        for kk in nb.prange((nlay - parity + 1) // 2):
            k = 2 * kk + parity
            _piece_layer(u, conn, E, layer_ptr[k], layer_ptr[k + 1], K, box, rows, cols, vals,
                         -1.0, _NO_MASK, False, out)
    for m in range(held.shape[0]):
        flat[held[m]] = saved[m]
    return out


def piece_apply_sub_held_ref(u, conn, E, K, held, out):
    """NumPy twin of :func:`piece_apply_sub_held` (a new array)."""
    w = np.ones(out.size)
    w[held] = 0.0
    return out - w.reshape(out.shape) * piece_apply_ref(u, conn, E, K)


@nb.njit(cache=True)
def springs_sub_w(s, x, w, nodes, blocks, out):
    """``out −= W S x`` for diagonal springs ``s`` (n, 3) (an empty ``s`` for none) and
    3 × 3 nodal blocks ``blocks`` on the distinct ``nodes`` (empty for none), in place."""
    if s.shape[0] > 0:
        for n in range(out.shape[0]):
            for c in range(3):
                if w[n, c] != 0:
                    out[n, c] -= s[n, c] * x[n, c]
    for m in range(nodes.shape[0]):
        n = nodes[m]
        x0 = x[n, 0]
        x1 = x[n, 1]
        x2 = x[n, 2]
        for a in range(3):
            if w[n, a] != 0:
                out[n, a] -= blocks[m, a, 0] * x0 + blocks[m, a, 1] * x1 + blocks[m, a, 2] * x2
    return out


def springs_sub_w_ref(s, x, w, nodes, blocks, out):
    """NumPy twin of :func:`springs_sub_w` (a new array)."""
    y = np.zeros_like(out)
    if s.shape[0] > 0:
        y += s * x
    if nodes.shape[0] > 0:
        y[nodes] += np.einsum("mab,mb->ma", blocks, x[nodes])
    return out - w * y
