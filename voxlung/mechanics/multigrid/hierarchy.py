"""How the hierarchy is built: coarsening, coarse constraints and springs, Galerkin set-up.

Two constructions (see :mod:`voxlung.mechanics.multigrid`):

- the ``"box"`` hierarchy (:func:`box_hierarchy`): 2 × 2 × 2 boxes of the bounding box,
  rediscretised levels (``coarsen_E``), a matrix-free Galerkin level 1 on request;
  :func:`refresh_box` follows new moduli;
- the composite ``"topology"`` hierarchy: :func:`topology_structure` builds the
  E-independent structure once (pieces, node copies, transfers' patterns, block sparsity;
  one dict per coarse level), :func:`topology_transfers` its transfers and
  :func:`topology_numerics` the coarse operators for given moduli — the exact Galerkin
  levels ``W_c Pᵀ A P W_c`` assembled element by element (the level-1 and level-2 element
  matrices streamed by lattice layers, never all stored) or rediscretised piece meshes.

Also the choices that ``"auto"`` makes (:func:`auto_coarsening`, :func:`auto_storage`) and
the semi-coarsening rule (:func:`coarsening_factors`).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from voxlung.kernels import agglomerate as _ag
from voxlung.kernels import transfer as _t
from voxlung.mechanics.multigrid.levels import (
    AssembledOperator,
    GalerkinLevel,
    PieceOperator,
    geometry,
)
from voxlung.mechanics.multigrid.transfers import BoxTransfer, PieceTransfer
from voxlung.mechanics.operator import ElasticityOperator

__all__ = ["COARSENINGS", "COARSEN_AXES", "SEMI_RATIO", "COARSE_NODES_GALERKIN",
           "COARSE_NODES_REDISCRETISED", "coarsen_E", "coarsening_factors", "fine_piece_mesh",
           "coarsen_piece_mesh", "auto_coarsening", "auto_storage", "default_coarse_nodes",
           "box_hierarchy", "refresh_box", "topology_structure", "topology_transfers",
           "topology_numerics", "release_free_heap"]

#: Coarse-space constructions (see the package docstring); ``"auto"`` picks one of them.
COARSENINGS = ("auto", "box", "topology")
#: axes the topology hierarchy coarsens (``coarsen_axes=``): ``"auto"`` semi-coarsens
#: anisotropic levels (:func:`coarsening_factors`), ``"all"`` halves every axis
COARSEN_AXES = ("auto", "all")
#: ``coarsen_axes="auto"``: an axis is halved when its spacing is below this fraction of
#: the coarsest axis's
SEMI_RATIO = 0.7

#: Default ``coarse_nodes`` of the topology hierarchy with Galerkin levels (and of the box
#: hierarchy ``coarsening="auto"`` builds on a full lattice), and of the others.
COARSE_NODES_GALERKIN = 600
COARSE_NODES_REDISCRETISED = 3000

# (k, j, i) offsets of the 8 local nodes a = di + 2 dj + 4 dk
_OFF_KJI = np.array([[(a >> 2) & 1, (a >> 1) & 1, a & 1] for a in range(8)], dtype=np.int64)

_LIBC = None


def release_free_heap() -> None:
    """Return the C heap's free pages to the OS (glibc ``malloc_trim``; a no-op elsewhere).

    The set-up's temporaries (element matrices, index arrays, Lanczos vectors) are freed
    into heap holes that glibc keeps resident (its mmap threshold rises to the size of the
    largest block freed, up to 32 MB, so later arrays below that come from the heap). It
    does not bound the solve's own heap growth; its own cost is small against a set-up."""
    global _LIBC
    if _LIBC is None:
        try:
            import ctypes

            _LIBC = ctypes.CDLL("libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _LIBC = False
    if _LIBC:
        _LIBC.malloc_trim(0)


# ----------------------------------------------------------------------- the choices of "auto"
def auto_coarsening(op, *, storage: str = "box", coarse: str | None = None) -> str:
    """The hierarchy ``coarsening="auto"`` builds for ``op``: ``"box"`` when the mask fills
    its whole lattice (every voxel active; box storage; ``coarse`` not given), else
    ``"topology"`` (see :meth:`GeometricMultigrid.auto_coarsening
    <voxlung.mechanics.multigrid.GeometricMultigrid.auto_coarsening>` for the reason)."""
    if storage != "box" or coarse is not None or getattr(op, "storage", "box") != "box":
        return "topology"
    E = np.asarray(op.E)
    return "box" if E.size and bool(np.all(E > 0)) else "topology"


def auto_storage(op, *, coarsening: str, coarse: str | None = None,
                 smoother_dtype=np.float64) -> str:
    """The layout ``storage="auto"`` picks: ``"compact"`` for the topology hierarchy on a
    mask that leaves part of its lattice empty (and always for an already compact ``op`` or
    a float32 smoother, which needs it), else ``"box"`` (see
    :meth:`GeometricMultigrid.auto_storage
    <voxlung.mechanics.multigrid.GeometricMultigrid.auto_storage>`)."""
    if getattr(op, "storage", "box") == "compact" or np.dtype(smoother_dtype) != np.float64:
        return "compact"
    if coarsening != "topology" or coarse not in (None, "galerkin"):
        return "box"
    E = np.asarray(op.E)
    return "compact" if E.size and not bool(np.all(E > 0)) else "box"


def default_coarse_nodes(coarsening: str, coarse: str, requested: str) -> int:
    """``coarse_nodes`` when not given: :data:`COARSE_NODES_GALERKIN` for the exact Galerkin
    levels of the topology hierarchy and for the box hierarchy that ``coarsening="auto"``
    (``requested``) builds on a full lattice — they coarsen further at no iteration —, else
    :data:`COARSE_NODES_REDISCRETISED`."""
    if (coarsening == "topology" and coarse == "galerkin") or (
            requested == "auto" and coarsening == "box"):
        return COARSE_NODES_GALERKIN
    return COARSE_NODES_REDISCRETISED


# ----------------------------------------------------------------------- the box hierarchy
def coarsen_E(E: np.ndarray) -> np.ndarray:
    """Arithmetic mean of the 8 children of each coarse voxel (missing children count 0)."""
    nz, ny, nx = E.shape
    pad = [(0, n % 2) for n in E.shape]
    Ep = np.pad(E, pad)
    return Ep.reshape((nz + 1) // 2, 2, (ny + 1) // 2, 2, (nx + 1) // 2, 2).mean(axis=(1, 3, 5))


def _coarsen_fixed(fixed: np.ndarray, coarse_shape) -> np.ndarray:
    """Coarse Dirichlet DOFs of the box hierarchy: fixed if any fine DOF within one fine
    node is fixed."""
    grown = ndimage.maximum_filter(fixed, size=(3, 3, 3, 1), mode="constant", cval=False)
    out = np.zeros(tuple(coarse_shape) + (3,), dtype=bool)
    sub = grown[::2, ::2, ::2]
    out[:sub.shape[0], :sub.shape[1], :sub.shape[2]] = sub
    return out


def _restrict_blocks_box(cur, cshape):
    """Lumped restriction of ``cur``'s block springs to the coarse lattice ``cshape``."""
    nodes, B = cur.spring_blocks
    ones = np.ones(cur.shape, dtype=np.uint8)
    ones_c = np.ones(tuple(cshape) + (3,), dtype=np.uint8)
    Bc = np.zeros(tuple(cshape) + (3, 3))
    for a in range(3):
        fa = np.zeros(cur.shape)
        fa.reshape(-1, 3)[nodes] = B[:, a, :]
        ca = np.zeros(tuple(cshape) + (3,))
        _t.restrict(fa, ones, ones_c, ca)
        Bc[..., a, :] = ca
    Bv = Bc.reshape(-1, 3, 3)
    nodes_c = np.flatnonzero(np.abs(Bv).reshape(-1, 9).max(1) > 0)
    return nodes_c, np.ascontiguousarray(Bv[nodes_c])


def _box_coarse_operator(cur: ElasticityOperator) -> ElasticityOperator:
    """The rediscretised box level below ``cur``: voxels of twice the size, the mean of
    the 8 child moduli, coarse Dirichlet DOFs and lumped springs."""
    cshape = _t.coarse_node_shape(cur.node_shape)
    Ec = coarsen_E(cur.E)
    fixed_c = _coarsen_fixed(cur.fixed, cshape)
    springs_c = None
    if cur.springs is not None:
        springs_c = np.zeros(tuple(cshape) + (3,))
        ones = np.ones(cur.shape, dtype=np.uint8)
        _t.restrict(cur.springs, ones, np.ones(springs_c.shape, np.uint8), springs_c)
    blocks_c = None if cur.spring_blocks is None else _restrict_blocks_box(cur, cshape)
    return ElasticityOperator(Ec, cur.spacing * 2.0, cur.nu, fixed=fixed_c, springs=springs_c,
                              integration=cur.integration, spring_blocks=blocks_c)


def box_hierarchy(op, coarse, coarse_nodes, max_levels):
    """Level operators and transfers of the ``"box"`` hierarchy: ``(ops, transfers)``.

    Level 1 is the matrix-free :class:`~.levels.GalerkinLevel` with ``coarse="galerkin"``,
    every other level rediscretised."""
    ops = [op]
    cur = op
    while len(ops) < max_levels and int(np.prod(cur.node_shape)) > coarse_nodes and \
            min(cur.E.shape) >= 2:
        nxt = _box_coarse_operator(cur)
        if len(ops) == 1 and coarse == "galerkin":
            ops.append(GalerkinLevel(cur, nxt))  # nxt: geometry for the next coarsening
        else:
            ops.append(nxt)
        cur = nxt
    transfers = [BoxTransfer(a.free, b.free) for a, b in zip(ops[:-1], ops[1:], strict=True)]
    return ops, transfers


def refresh_box(ops: list, op) -> list:
    """The level operators of the box hierarchy ``ops`` for the fine operator ``op`` of
    new moduli (same lattice, constraints and springs)."""
    new = [op]
    for lvl_op in ops[1:]:
        prev = new[-1]
        nxt = geometry(lvl_op).with_E(coarsen_E(geometry(prev).E))
        if isinstance(lvl_op, GalerkinLevel):
            nxt = GalerkinLevel(prev, nxt)
        new.append(nxt)
    return new


# ----------------------------------------------------------------------- the composite pieces
def fine_piece_mesh(op: ElasticityOperator):
    """The fine lattice as a piece mesh: elements = active voxels, copies = active nodes.

    Returns ``(epos, conn, npos, rowmap, vox)``: the voxels' lattice positions ``(m, 3)``
    (k, j, i), their 8 node copies ``(m, 8)``, the copies' lattice positions ``(n, 3)``,
    the row of each copy in the operator's vectors and the flat voxel indices (``None``
    for a compact operator, whose moduli are already over its active voxels)."""
    if op.storage == "compact":  # already a piece mesh: rows are the compact node indices
        epos = np.stack(np.unravel_index(op.voxels, op.voxel_shape), axis=1).astype(np.int64)
        npos = np.stack(np.unravel_index(op.nodes, op.node_shape), axis=1).astype(np.int64)
        return epos, op.conn, npos, np.arange(op.nodes.size, dtype=np.int32), None
    vox = np.flatnonzero(op.E.ravel() > 0)
    epos = np.stack(np.unravel_index(vox, op.E.shape), axis=1).astype(np.int64)
    rowmap = np.flatnonzero(op.active.ravel())
    index = np.full(int(np.prod(op.node_shape)), -1, dtype=np.int32)
    index[rowmap] = np.arange(rowmap.size, dtype=np.int32)
    corners = epos[:, None, :] + _OFF_KJI[None]
    flat = np.ravel_multi_index(tuple(corners[..., d] for d in range(3)), op.node_shape)
    conn = index[flat]
    npos = np.stack(np.unravel_index(rowmap, op.node_shape), axis=1).astype(np.int64)
    return epos, conn, npos, rowmap, vox


def coarsening_factors(spacing, rule: str = "auto") -> tuple[int, int, int]:
    """Coarsening factor per lattice axis ``(k, j, i)`` for a level of ``spacing``
    ``(hx, hy, hz)`` (mm or kernel units): ``rule="all"`` halves every axis; ``"auto"``
    halves only the axes finer than ``SEMI_RATIO`` × the coarsest one (semi-coarsening of
    an anisotropic lattice, e.g. 0.98 × 0.98 × 2 mm → the in-plane axes only, giving
    1.95 × 1.95 × 2 mm), every axis when none is."""
    if rule == "all":
        return (2, 2, 2)
    h = np.asarray(spacing, dtype=np.float64)[::-1]  # (hz, hy, hx): lattice axes k, j, i
    fine = h < SEMI_RATIO * h.max()
    if not fine.any():
        return (2, 2, 2)
    return tuple(2 if f else 1 for f in fine)


def coarsen_piece_mesh(epos, conn, n_nodes, factors=(2, 2, 2)):
    """Composite coarsening with coarse elements sorted by lattice cell and coarse node
    copies by lattice node (memory locality). Returns ``(parent, cpos, cconn, cnpos)``."""
    parent, cpos, cconn, ncn = _ag.coarsen_pieces(epos, conn, n_nodes, *factors)
    order = np.lexsort((cpos[:, 2], cpos[:, 1], cpos[:, 0]))
    inv = np.empty_like(order)
    inv[order] = np.arange(order.size)
    parent = inv[parent]
    cpos = cpos[order]
    cconn = cconn[order]
    cnpos = np.empty((ncn, 3), dtype=np.int64)
    cnpos[cconn.ravel()] = (cpos[:, None, :] + _OFF_KJI[None]).reshape(-1, 3)
    norder = np.lexsort((cnpos[:, 2], cnpos[:, 1], cnpos[:, 0]))
    ninv = np.empty_like(norder)
    ninv[norder] = np.arange(norder.size)
    cconn = ninv[cconn].astype(np.int32)
    return parent, cpos, cconn, cnpos[norder]


def _layer_ptr(cpos):
    nlay = int(cpos[:, 0].max()) + 1 if cpos.size else 0
    return np.searchsorted(cpos[:, 0], np.arange(nlay + 1)).astype(np.int64)


def _lump_blocks(blocks_f, wf_rows, p_ptr, p_col, p_w):
    """Lumped ``Pᵀ (W_f S W_f) P`` of nodal 3 × 3 spring blocks: each fine block, masked by
    the fine free DOFs, goes to the coarse copies of its prolongation row with the weights of
    ``P`` (row-sum lumping, as for the diagonal springs). Returns ``(rows_c, blocks_c)``."""
    rows, B = blocks_f
    w = wf_rows[rows].astype(np.float64)
    B = B * w[:, :, None] * w[:, None, :]
    cnt = (p_ptr[rows + 1] - p_ptr[rows]).astype(np.int64)
    start = np.repeat(p_ptr[rows].astype(np.int64) - (np.cumsum(cnt) - cnt), cnt)
    e = start + np.arange(int(cnt.sum()))
    src = np.repeat(np.arange(rows.size), cnt)
    cols, inv = np.unique(p_col[e], return_inverse=True)
    Bc = np.zeros((cols.size, 3, 3))
    np.add.at(Bc, inv, p_w[e][:, None, None] * B[src])
    return cols.astype(np.int64), Bc


def _column_sums(p_col, rows, values, ncn, weights=None):
    """``Σ`` over the prolongation rows feeding each coarse copy, per component: ``(ncn, 3)``
    (of ``values[row, c]``, times ``weights`` per entry when given)."""
    return np.stack([np.bincount(p_col, weights=values[rows, c] if weights is None
                                 else weights * values[rows, c], minlength=ncn)
                     for c in range(3)], axis=1)


class _FineRows:
    """What one coarsening reads of its finer level, over the finer level's node copies:
    free DOFs, fixed DOFs, diagonal springs and spring blocks."""

    def __init__(self, free, fixed, springs, blocks):
        self.free, self.fixed, self.springs, self.blocks = free, fixed, springs, blocks

    @classmethod
    def of_operator(cls, op, rowmap):
        blocks = None
        if op.spring_blocks is not None:  # fine block springs on the compressed rows
            blocks = (np.searchsorted(rowmap, op.spring_blocks[0]), op.spring_blocks[1])
        return cls(op.free.reshape(-1, 3)[rowmap], op.fixed.reshape(-1, 3)[rowmap],
                   None if op.springs is None else op.springs.reshape(-1, 3)[rowmap], blocks)


def _coarse_constraints(fine: _FineRows, p_ptr, p_col, p_w, rows, ncn, galerkin: bool):
    """``(free_c, springs_c, blocks_c)`` of a composite coarse level: a coarse DOF is removed
    only when no free fine DOF feeds it (Galerkin levels), or fixed when any fine DOF within
    one fine node is (rediscretised); springs lumped, ``Pᵀ S P`` by row sums."""
    if galerkin:
        free_c = (_column_sums(p_col, rows, fine.free, ncn) > 0).astype(np.uint8)
    else:
        free_c = (~(_column_sums(p_col, rows, fine.fixed, ncn) > 0)).astype(np.uint8)
    springs_c = None
    if fine.springs is not None:  # lumped P^T S P
        springs_c = _column_sums(p_col, rows, fine.springs, ncn, weights=p_w)
    blocks_c = None if fine.blocks is None else _lump_blocks(
        fine.blocks, fine.free, p_ptr, p_col, p_w)
    return free_c, springs_c, blocks_c


def _children(parent, epos, cpos, factors):
    """Each coarse element's children, kept for :meth:`update` (set-up structure only; the
    solve never reads it): ``(child_ptr, child_idx, child_s)`` with int32 indices and int8
    child positions ``s = 4 dk + 2 dj + di`` in the coarse cell."""
    child_idx = np.argsort(parent, kind="stable").astype(np.int32)
    child_ptr = np.searchsorted(parent[child_idx], np.arange(cpos.shape[0] + 1))
    if child_ptr[-1] < 2**31:
        child_ptr = child_ptr.astype(np.int32)
    child_s = (epos - np.array(factors) * cpos[parent]) @ np.array([4, 2, 1])
    return child_ptr, child_idx, child_s.astype(np.int8)


def _compact_layout(lvl: dict, npos, cnpos, p_ptr, p_col, galerkin: bool) -> None:
    """The compact hierarchy's storage of one level, in place: fine rows sorted by lattice
    layer (``Pᵀ`` by scatter, no row map, int32 row pointers) and the Galerkin matrix by its
    upper triangle (the diagonal block leads each row)."""
    lvl["fine_layer_ptr"] = _layer_ptr(npos)
    lvl["r"] = None
    lvl["rowmap"] = np.zeros(0, np.int32)  # the identity, not stored
    if p_ptr[-1] < 2**31:  # int32 row pointers (half of int64)
        lvl["p"] = (p_ptr.astype(np.int32), p_col)
    if galerkin:
        ptr, ind = _ag.bsr_upper_pattern(*lvl["pattern"][:2])
        if ptr[-1] < 2**31:
            ptr = ptr.astype(np.int32)
        lvl["pattern"] = (ptr, ind, ptr[:-1])
        lvl["node_layer_ptr"] = _layer_ptr(cnpos)


def _coarsen_once(epos, conn, npos, fine: _FineRows, rowmap, spacing, factors, *,
                  galerkin: bool, symmetric: bool) -> dict | None:
    """One composite coarsening of the piece mesh ``(epos, conn, npos)``: the level's
    structure dict, or ``None`` when it would not reduce the node copies."""
    n = npos.shape[0]
    parent, cpos, cconn, cnpos = coarsen_piece_mesh(epos, conn, n, factors)
    ncn = cnpos.shape[0]
    if ncn >= n:
        return None
    p_ptr, p_col, p_w, r_ptr, r_row, r_w, _ = _ag.prolongation(
        npos, conn, parent, cpos, cconn, ncn, *factors)
    # the kernel returns a view of its 8-entries-per-row work buffer: keep an exact
    # copy (the buffer is larger than the pattern it holds)
    p_col = p_col.copy()
    rows = np.repeat(np.arange(n), np.diff(p_ptr))
    free_c, springs_c, blocks_c = _coarse_constraints(fine, p_ptr, p_col, p_w, rows, ncn,
                                                      galerkin)
    child_ptr, child_idx, child_s = _children(parent, epos, cpos, factors)
    lvl = {"parent": parent.astype(np.int32), "cpos": cpos, "conn": cconn, "npos": cnpos,
           "free": free_c, "springs": springs_c, "blocks": blocks_c,
           "spacing": spacing * np.array(factors[::-1], dtype=np.float64),  # (hx, hy, hz)
           "layer_ptr": _layer_ptr(cpos), "rowmap": rowmap,
           "p": (p_ptr, p_col), "r": (r_ptr, r_row),  # weights: 1 / row length
           "child_ptr": child_ptr, "child_idx": child_idx,
           "child_s": child_s, "child_conn": conn,
           "factors": factors}
    if galerkin:
        lvl["pattern"] = _ag.bsr_pattern(cconn, ncn)
    if symmetric:  # compact rows sorted by lattice layer: Pᵀ by scatter
        _compact_layout(lvl, npos, cnpos, p_ptr, p_col, galerkin)
    return lvl


def topology_structure(op, *, coarse: str, coarse_nodes: int, max_levels: int,
                       coarsen_axes: str, symmetric: bool) -> tuple[list, np.ndarray | None]:
    """The E-independent structure of the composite hierarchy on ``op``: one dict per
    coarse level (pieces, node copies, transfers' patterns, coarse constraints and springs,
    the children kept for :func:`topology_numerics`, the Galerkin block sparsity), and the
    fine voxels' flat indices (``None`` for a compact ``op``). ``symmetric``: the compact
    layout (upper-triangle Galerkin blocks, restriction by scatter)."""
    epos, conn, npos, rowmap, vox = fine_piece_mesh(op)
    galerkin = coarse == "galerkin"
    fine = _FineRows.of_operator(op, rowmap)
    spacing = op.spacing
    struct = []
    while len(struct) + 1 < max_levels and npos.shape[0] > coarse_nodes:
        lvl = _coarsen_once(epos, conn, npos, fine, rowmap, spacing,
                            coarsening_factors(spacing, coarsen_axes),
                            galerkin=galerkin, symmetric=symmetric)
        if lvl is None:
            break
        struct.append(lvl)
        epos, conn, npos = lvl["cpos"], lvl["conn"], lvl["npos"]
        fine = _FineRows(lvl["free"], lvl["free"] == 0, lvl["springs"], lvl["blocks"])
        rowmap = np.arange(npos.shape[0], dtype=np.int32)
        spacing = lvl["spacing"]
    for lv in struct:  # kept lattice positions of the copies: int32 (half of int64)
        lv["npos"] = lv["npos"].astype(np.int32)
        if galerkin:  # the Galerkin numerics never read the cells or parents
            del lv["parent"], lv["cpos"]
    return struct, vox


def topology_transfers(struct: list, ops: list) -> list:
    """The :class:`~.transfers.PieceTransfer` between consecutive levels of ``ops`` (which
    then hold the restriction patterns: they are dropped from ``struct``)."""
    transfers = [PieceTransfer(lv["p"], lv["r"], lv["rowmap"], f.free, c.free,
                               layer_ptr=lv.get("fine_layer_ptr"))
                 for lv, f, c in zip(struct, ops[:-1], ops[1:], strict=True)]
    for lv in struct:
        lv.pop("r", None)  # the transfers hold what they use
    return transfers


# ----------------------------------------------------------------------- composite numerics
def topology_numerics(op, struct: list, fine_voxels, coarse: str, coarse_dtype,
                      symmetric: bool) -> list:
    """Coarse operators of the composite hierarchy ``struct`` for the fine moduli ``op.E``:
    assembled Galerkin levels (:class:`~.levels.AssembledOperator`, blocks stored in
    ``coarse_dtype``, by their upper triangle when ``symmetric``) or rediscretised piece
    meshes (:class:`~.levels.PieceOperator`, ``coarse="rediscretise"``)."""
    Ef = op.E if fine_voxels is None else op.E.ravel()[fine_voxels]
    if not struct:  # small enough to factorise the fine level itself
        return []
    if coarse == "rediscretise":
        out = []
        for lv in struct:
            Ef = (np.bincount(lv["parent"], weights=Ef, minlength=lv["cpos"].shape[0])
                  / float(np.prod(lv["factors"])))
            out.append(PieceOperator(lv["conn"], Ef, lv["layer_ptr"], lv["npos"],
                                     lv["spacing"], op.nu, lv["free"] == 0, lv["springs"],
                                     op.integration, lv["blocks"]))
        return out
    asm = _GalerkinAssembly(op, struct, Ef, coarse_dtype, symmetric)
    if len(struct) == 1:
        asm.level_one_whole()
    else:
        asm.streamed()
    out = []
    for i, lv in enumerate(struct):
        out.append(AssembledOperator(lv["pattern"], asm.datas[i], lv["free"], lv["springs"],
                                     lv["blocks"], dtype=coarse_dtype,
                                     layer_ptr=lv.get("node_layer_ptr")))
        asm.datas[i] = None
    return out


class _GalerkinAssembly:
    """The element-by-element assembly of the composite Galerkin levels ``W_c Pᵀ A P W_c``
    (:func:`voxlung.kernels.agglomerate.galerkin_elements`): each coarse element's 24 × 24
    matrix from its children's, summed into the levels' block CSR ``datas`` (accumulated in
    the storage dtype: a float32 hierarchy never holds a float64 copy)."""

    def __init__(self, op, struct, Ef, coarse_dtype, symmetric):
        self.op, self.struct, self.Ef = op, struct, Ef
        self.Ws = [_ag.local_weights(lv["factors"]) for lv in struct]
        self.G = _ag.galerkin_reference(op.K_ref, struct[0]["factors"])
        self.empty = np.zeros((0, 24, 24))
        self.fine_free = op.free.reshape(-1, 3)
        # identity row maps (compact levels) are not stored: materialised for the set-up only
        self.rowmaps = [lv["rowmap"] if lv["rowmap"].size else np.arange(
            (self.fine_free if i == 0 else struct[i - 1]["free"]).shape[0], dtype=np.int32)
            for i, lv in enumerate(struct)]
        self.datas = [np.zeros((lv["pattern"][1].size, 3, 3), dtype=coarse_dtype)
                      for lv in struct]
        self._add = _ag.bsr_add_elements_upper if symmetric else _ag.bsr_add_elements

    def elements(self, i, lo, hi, K_child, k_off):
        """Element matrices ``(hi − lo, 24, 24)`` of level ``i + 1``'s elements ``lo:hi``
        from their children's ``K_child`` (offset ``k_off``; unused on level 1, whose
        children are fine voxels of modulus ``Ef``)."""
        lv = self.struct[i]
        wf = self.fine_free if i == 0 else self.struct[i - 1]["free"]
        res = np.empty((hi - lo, 24, 24))
        _ag.galerkin_elements(lo, hi, lv["child_ptr"], lv["child_idx"], k_off,
                              lv["child_s"][k_off:], lv["child_conn"][k_off:],
                              self.Ef, K_child, self.op.K_ref, self.G, wf, self.rowmaps[i],
                              lv["free"], lv["conn"], self.Ws[i], res)
        return res

    def add(self, i, K, lo, hi):
        ip, ind, _ = self.struct[i]["pattern"]
        self._add(K, self.struct[i]["conn"][lo:hi], ip, ind, self.datas[i])

    def level_one_whole(self):
        n_e1 = self.struct[0]["conn"].shape[0]
        self.add(0, self.elements(0, 0, n_e1, self.empty, 0), 0, n_e1)

    def streamed(self):
        """Levels 1 and 2 streamed by layers: their element matrices are never all stored
        (level-1 elements of f2 layers make one level-2 layer, level-2 elements of f3 layers
        one level-3 layer: f = 2, or 1 where the axis k is not coarsened); level 3 and
        deeper are stored whole."""
        struct = self.struct
        lp1, lp2 = struct[0]["layer_ptr"], struct[1]["layer_ptr"]
        deep = len(struct) > 2
        f2 = struct[1]["factors"][0]
        f3 = struct[2]["factors"][0] if deep else 2
        K_prev = None
        if deep:
            lp3 = struct[2]["layer_ptr"]
            K_prev = np.empty((struct[2]["conn"].shape[0], 24, 24))
        pending = []  # level-2 element matrices of the current level-3 layer
        for m in range(lp2.size - 1):
            lo2, hi2 = lp2[m], lp2[m + 1]
            lo1 = lp1[min(f2 * m, lp1.size - 1)]
            hi1 = lp1[min(f2 * (m + 1), lp1.size - 1)]
            if hi1 > lo1:
                K1 = self.elements(0, lo1, hi1, self.empty, 0)
                self.add(0, K1, lo1, hi1)
                K2 = self.elements(1, lo2, hi2, K1, lo1)
                del K1
                self.add(1, K2, lo2, hi2)
                if deep:
                    pending.append(K2)
                del K2
            if deep and (m % f3 == f3 - 1 or m == lp2.size - 2):
                q = m // f3
                lo3, hi3 = lp3[min(q, lp3.size - 1)], lp3[min(q + 1, lp3.size - 1)]
                if hi3 > lo3:
                    K_prev[lo3:hi3] = self.elements(2, lo3, hi3, np.concatenate(pending),
                                                    lp2[f3 * q])
                pending = []
        if deep:
            self.add(2, K_prev, 0, K_prev.shape[0])
        for i in range(3, len(struct)):
            K_new = self.elements(i, 0, struct[i]["conn"].shape[0], K_prev, 0)
            self.add(i, K_new, 0, K_new.shape[0])
            K_prev = K_new
        del K_prev
