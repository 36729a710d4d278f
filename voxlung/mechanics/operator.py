"""The elasticity operator on the voxel lattice: matrix-free apply, diagonal, assembly.

All quantities here are in kernel units (see :mod:`voxlung.mechanics.units`)
and in the lattice frame: vector components are along the array axes
(x = i, y = j, z = k). Nodal arrays have shape ``(nz+1, ny+1, nx+1, 3)``.

The operator is ``A = W (K(E) + S) W + (I − W)`` restricted to the free DOFs:
``K(E) = Σ_e E_e P_eᵀ K_ref P_e`` is the hex8 stiffness, ``S`` the elastic-foundation
springs — a diagonal per DOF (``springs``, axis springs) and/or one symmetric 3 × 3 block per
listed node (``spring_blocks``, e.g. the normal springs ``k A n nᵀ`` of
:func:`voxlung.mechanics.loads.normal_springs`) — and ``W`` the 0/1 mask of free DOFs. The same
object serves CG, multigrid smoothing, Newton and adjoint solves: it is linear
in ``E``, so :meth:`ElasticityOperator.with_E` makes a sibling cheaply.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from voxlung.kernels import agglomerate as _ag
from voxlung.kernels import hex8 as _k
from voxlung.mechanics.element import modal_stiffness, node_offsets, reference_stiffness
from voxlung.threads import PARALLEL_MIN_DOFS, run_kernel

__all__ = ["ElasticityOperator", "CompactElasticityOperator", "rigid_body_modes", "active_nodes",
           "PARALLEL_MIN_DOFS", "STORAGES", "piece_mesh_diagonal", "piece_mesh_assemble"]

#: Storage layouts of the operator and its vectors: ``"box"`` (nodal arrays over the bounding
#: box) and ``"compact"`` (over active voxels and nodes only, :class:`CompactElasticityOperator`).
STORAGES = ("box", "compact")

#: Below this many nodal DOFs an operator product (and a multigrid level) runs on one numba
#: thread: waking the thread team for a small product costs more than the product, all the
#: more when the cores are shared.


def active_nodes(E: np.ndarray) -> np.ndarray:
    """Boolean nodal mask ``(nz+1, ny+1, nx+1)``: nodes touched by a voxel with ``E > 0``."""
    act = E > 0
    out = np.zeros(tuple(n + 1 for n in E.shape), dtype=bool)
    for dk, dj, di in ((a >> 2 & 1, a >> 1 & 1, a & 1) for a in range(8)):
        out[dk:dk + E.shape[0], dj:dj + E.shape[1], di:di + E.shape[2]] |= act
    return out


def rigid_body_modes(node_shape, spacing, *, centre=None) -> np.ndarray:
    """The six rigid-body modes on a nodal lattice: shape ``(n_nodes * 3, 6)``.

    Columns: translations along x, y, z, then rotations about the x, y, z axes
    through ``centre`` (default: the lattice centre), in kernel length units.
    """
    nz, ny, nx = node_shape
    hx, hy, hz = spacing
    z, y, x = np.meshgrid(np.arange(nz) * hz, np.arange(ny) * hy, np.arange(nx) * hx,
                          indexing="ij")
    if centre is None:
        centre = ((nx - 1) * hx / 2, (ny - 1) * hy / 2, (nz - 1) * hz / 2)
    x, y, z = (x - centre[0]).ravel(), (y - centre[1]).ravel(), (z - centre[2]).ravel()
    n = x.size
    B = np.zeros((n, 3, 6))
    B[:, 0, 0] = 1.0
    B[:, 1, 1] = 1.0
    B[:, 2, 2] = 1.0
    B[:, 1, 3], B[:, 2, 3] = -z, y  # about x
    B[:, 0, 4], B[:, 2, 4] = z, -x  # about y
    B[:, 0, 5], B[:, 1, 5] = -y, x  # about z
    return B.reshape(n * 3, 6)


def _check_blocks(spring_blocks, n_nodes):
    """Normalise ``(nodes, blocks)``: int64 distinct indices, float64 (m, 3, 3) blocks."""
    if spring_blocks is None:
        return None
    nodes, blocks = spring_blocks
    nodes = np.ascontiguousarray(nodes, dtype=np.int64)
    if nodes.ndim != 1:
        nodes = nodes.reshape(-1)
    blocks = np.ascontiguousarray(blocks, dtype=np.float64)
    if blocks.shape != (nodes.size, 3, 3):
        raise ValueError(f"spring_blocks: blocks of shape {blocks.shape} for {nodes.size} nodes")
    if nodes.size and (nodes.min() < 0 or nodes.max() >= n_nodes
                       or np.unique(nodes).size != nodes.size):
        raise ValueError("spring_blocks: node indices must be distinct and inside the lattice")
    if nodes.size == 0:
        return None
    return nodes, blocks


class ElasticityOperator:
    """Matrix-free ``W (K(E) + S) W`` on a box of voxels (kernel units, lattice frame).

    Parameters
    ----------
    E : ndarray, shape (nz, ny, nx)
        Young's modulus per voxel (kernel stress units); 0 marks inactive voxels.
    spacing : array_like, shape (3,)
        Voxel size ``(hx, hy, hz)`` in kernel length units.
    nu : float
        Poisson's ratio (one value per problem), ``-1 < ν < 0.5``.
    fixed : ndarray of bool, shape (nz+1, ny+1, nx+1, 3), optional
        Dirichlet DOFs (removed from the unknowns).
    springs : ndarray, shape (nz+1, ny+1, nx+1, 3), optional
        Diagonal elastic-foundation stiffness per DOF (kernel force / length).
    spring_blocks : tuple (nodes, blocks), optional
        Nodal 3 × 3 spring blocks: ``nodes`` int (m,) distinct flat indices into the node
        lattice, ``blocks`` (m, 3, 3) symmetric positive semidefinite (kernel force /
        length); added to ``springs`` where both are given.
    integration : {"sri", "full"}
        Volumetric integration; ``"sri"`` avoids locking (default).
    """

    def __init__(self, E, spacing, nu, *, fixed=None, springs=None, integration: str = "sri",
                 spring_blocks=None):
        self.E = np.ascontiguousarray(E, dtype=np.float64)
        self._set_element(spacing, nu, integration)
        self.node_shape = tuple(n + 1 for n in self.E.shape)
        self.active = active_nodes(self.E)
        if fixed is None:
            fixed = np.zeros(self.node_shape + (3,), dtype=bool)
        self.fixed = np.asarray(fixed, dtype=bool)
        if self.fixed.shape != self.node_shape + (3,):
            raise ValueError(f"fixed has shape {self.fixed.shape}, expected "
                             f"{self.node_shape + (3,)}")
        self.free = (self.active[..., None] & ~self.fixed).astype(np.uint8)
        self._active_dofs = None  # made on first use (unconstrained products only)
        self.springs = None if springs is None else np.ascontiguousarray(springs, np.float64)
        self.spring_blocks = _check_blocks(spring_blocks, int(np.prod(self.node_shape)))
        self._diag = None

    def _set_element(self, spacing, nu, integration) -> None:
        """The element of this lattice: spacing ``(hx, hy, hz)``, ν, integration rule, the
        unit-modulus stiffness ``K_ref`` and its modal form."""
        self.spacing = np.asarray(spacing, dtype=np.float64).reshape(3)
        self.nu = float(nu)
        self.integration = integration
        self.K_ref = reference_stiffness(self.spacing, self.nu, integration=integration)
        self._modal = modal_stiffness(self.K_ref)

    # ----------------------------------------------------------------- sizes
    @property
    def modal(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(rows, cols, vals)``: the element stiffness ``K_ref`` in the sparse modal form
        the hex8 kernels take (:func:`voxlung.mechanics.element.modal_stiffness`)."""
        return self._modal

    @property
    def active_dofs(self) -> np.ndarray:
        """DOFs of active nodes, uint8 ``shape`` (the mask of unconstrained products; made
        on first use and kept: 3 B per box node that a plain solve never spends)."""
        if self._active_dofs is None:
            self._active_dofs = np.repeat(self.active[..., None], 3, axis=-1).astype(np.uint8)
        return self._active_dofs

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """Shape of nodal vectors ``(nz+1, ny+1, nx+1, 3)``."""
        return self.node_shape + (3,)

    @property
    def n_free(self) -> int:
        """Number of unknowns (free DOFs)."""
        return int(self.free.sum())

    @property
    def n_active_voxels(self) -> int:
        return int(np.count_nonzero(self.E))

    def with_E(self, E) -> ElasticityOperator:
        """Same lattice, constraints and springs with another modulus field."""
        return ElasticityOperator(E, self.spacing, self.nu, fixed=self.fixed,
                                  springs=self.springs, integration=self.integration,
                                  spring_blocks=self.spring_blocks)

    @property
    def has_springs(self) -> bool:
        """True when any foundation spring (diagonal or block) is present."""
        return self.springs is not None or self.spring_blocks is not None

    def spring_force(self, u: np.ndarray) -> np.ndarray:
        """``S u``: the springs' (unconstrained) restoring force on a nodal field, a new
        nodal array (kernel force; zero without springs)."""
        u = np.asarray(u, dtype=np.float64).reshape(self.shape)
        out = np.zeros(self.shape) if self.springs is None else self.springs * u
        if self.spring_blocks is not None:
            nodes, blocks = self.spring_blocks
            _k.node_blocks_add(np.ascontiguousarray(u).reshape(-1, 3), nodes, blocks,
                               out.reshape(-1, 3))
        return out

    # ----------------------------------------------------------------- apply
    def apply(self, x: np.ndarray, out: np.ndarray | None = None, *,
              constrained: bool = True, masked: bool = False) -> np.ndarray:
        """``out = W (K + S) W x`` (or the unconstrained ``K + S`` on active DOFs).

        ``masked=True`` promises that ``x`` is already zero outside the free DOFs
        (true for every vector inside CG and multigrid) and skips masking the input.
        """
        x = np.asarray(x, dtype=np.float64).reshape(self.shape)
        if out is None:
            out = np.empty(self.shape)
        w = self.free if constrained else self.active_dofs
        if not masked:
            x = x * w
        rows, cols, vals = self._modal
        # W (K x) in one kernel (the mask inside its parallel region); x = W x, so the
        # diagonal springs need no mask and the block springs mask the rows they write
        run_kernel(_k.hex8_apply_w, out.size, x, self.E, rows, cols, vals, w, out)
        if self.springs is not None:  # S x without a temporary per product (CG hot path)
            if getattr(self, "_sx", None) is None:
                self._sx = np.empty(self.shape)
            np.multiply(self.springs, x, out=self._sx)
            out += self._sx
        if self.spring_blocks is not None:
            nodes, blocks = self.spring_blocks
            xv = np.ascontiguousarray(x).reshape(-1, 3)
            wv = w.reshape(-1, 3)
            if out.flags.c_contiguous:
                _k.node_blocks_add_w(xv, nodes, blocks, wv, out.reshape(-1, 3))
            else:  # pragma: no cover - every caller inside voxlung passes contiguous arrays
                out += _k.node_blocks_add_w(xv, nodes, blocks, wv, np.zeros_like(xv)).reshape(
                    self.shape)
        return out

    def apply_masked(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``out = W (K + S) W x`` for ``x`` already in the free subspace (no temporaries)."""
        return self.apply(x, out, masked=True)

    __call__ = apply

    @property
    def in_place_residual(self) -> bool:
        """True: :meth:`apply_sub` updates a residual in place (the multigrid smoother then
        keeps no vector for ``A d`` on this level: one nodal vector less per box level)."""
        return True

    def apply_sub(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``out = W (out − (K + S) x)`` in place, for ``x`` in the free subspace: the
        residual update ``r −= A d`` with no vector for ``A d``. Equals
        ``out − apply_masked(x)`` (to rounding) for an ``out`` that is zero on the removed
        DOFs, as every residual of CG and the multigrid is; the removed DOFs come out 0."""
        rows, cols, vals = self._modal
        run_kernel(_k.hex8_apply_sub_w, out.size, x, self.E, rows, cols, vals, self.free, out)
        if self.springs is not None or self.spring_blocks is not None:
            s = (self.springs.reshape(-1, 3) if self.springs is not None
                 else np.zeros((0, 3)))
            nodes, blocks = self.spring_blocks if self.spring_blocks is not None else (
                np.zeros(0, np.int64), np.zeros((0, 3, 3)))
            _ag.springs_sub_w(s, x.reshape(-1, 3), self.free.reshape(-1, 3), nodes, blocks,
                              out.reshape(-1, 3))
        return out

    def diagonal(self, *, keep: bool = True) -> np.ndarray:
        """Diagonal of the constrained operator (0 on removed DOFs), nodal shape.

        Kept for later calls; ``keep=False`` computes it without keeping it (the multigrid
        keeps only its inverse, in float32). A diagonal already kept is returned either way.
        """
        if self._diag is not None:
            return self._diag
        d = np.empty(self.shape)
        _k.hex8_diagonal(self.E, self.free, np.ascontiguousarray(np.diag(self.K_ref)), d)
        if self.springs is not None:
            d += self.springs * self.free
        if self.spring_blocks is not None:
            nodes, blocks = self.spring_blocks
            dv = d.reshape(-1, 3)
            dv[nodes] += np.diagonal(blocks, axis1=1, axis2=2) * self.free.reshape(-1, 3)[nodes]
        if keep:
            self._diag = d
        return d

    def energy(self, u: np.ndarray) -> float:
        """Strain (plus spring) energy ``½ uᵀ A u`` of the unconstrained operator."""
        return 0.5 * float(np.vdot(u, self.apply(u, constrained=False)))

    # -------------------------------------------------------------- assembly
    def stencil(self) -> np.ndarray:
        """27-point block stencil of ``K + S``: shape ``(27, nz+1, ny+1, nx+1, 3, 3)``.

        ``stencil[o][n]`` couples node ``n`` to node ``n + offset(o)`` with
        ``offset(o) = (o // 9 - 1, o // 3 % 3 - 1, o % 3 - 1)`` in (k, j, i).
        Unconstrained (no ``W``). Memory: 648 bytes per DOF; for small/medium
        problems, AMG setup and tests.
        """
        nz, ny, nx = self.E.shape
        S = np.zeros((27,) + self.node_shape + (3, 3))
        off = node_offsets()
        K = self.K_ref
        for a in range(8):
            ia, ja, ka = off[a]
            for b in range(8):
                ib, jb, kb = off[b]
                o = (kb - ka + 1) * 9 + (jb - ja + 1) * 3 + (ib - ia + 1)
                S[o, ka:ka + nz, ja:ja + ny, ia:ia + nx] += (
                    self.E[..., None, None] * K[3 * a:3 * a + 3, 3 * b:3 * b + 3])
        if self.springs is not None:
            S[13][..., [0, 1, 2], [0, 1, 2]] += self.springs
        if self.spring_blocks is not None:
            nodes, blocks = self.spring_blocks
            S[13].reshape(-1, 3, 3)[nodes] += blocks
        return S

    def assemble(self, *, compress: bool = True) -> tuple[sp.bsr_matrix, np.ndarray]:
        """Assembled constrained system as a BSR matrix with 3 × 3 blocks.

        Removed DOFs of active nodes keep an identity row/column so the block
        structure survives (pyamg's rigid-body aggregation needs it); with
        ``compress`` nodes untouched by any voxel are dropped.

        Returns
        -------
        A : scipy.sparse.bsr_matrix, shape (3 m, 3 m)
        nodes : ndarray of int
            Flat indices (into ``nz+1, ny+1, nx+1``) of the m nodes kept.
        """
        S = self.stencil()
        nn = int(np.prod(self.node_shape))
        keep = self.active.ravel() if compress else np.ones(nn, dtype=bool)
        nodes = np.flatnonzero(keep)
        new = -np.ones(nn, dtype=np.int64)
        new[nodes] = np.arange(nodes.size)
        w = self.free.reshape(nn, 3).astype(np.float64)
        Nk, Nj, Ni = self.node_shape
        k, j, i = np.unravel_index(nodes, self.node_shape)
        rows, cols, blocks = [], [], []
        for o in range(27):
            dk, dj, di = o // 9 - 1, o // 3 % 3 - 1, o % 3 - 1
            kk, jj, ii = k + dk, j + dj, i + di
            ok = (kk >= 0) & (kk < Nk) & (jj >= 0) & (jj < Nj) & (ii >= 0) & (ii < Ni)
            src = nodes[ok]
            dst = np.ravel_multi_index((kk[ok], jj[ok], ii[ok]), self.node_shape)
            good = keep[dst]
            src, dst = src[good], dst[good]
            blk = S[o].reshape(nn, 3, 3)[src] * w[src][:, :, None] * w[dst][:, None, :]
            nz_ = np.abs(blk).reshape(-1, 9).max(1) > 0
            if o == 13:
                nz_[:] = True
                blk[:, [0, 1, 2], [0, 1, 2]] += 1.0 - w[src]
            rows.append(new[src[nz_]])
            cols.append(new[dst[nz_]])
            blocks.append(blk[nz_])
        rows = np.concatenate(rows)
        cols = np.concatenate(cols)
        blocks = np.concatenate(blocks)
        order = np.lexsort((cols, rows))
        rows, cols, blocks = rows[order], cols[order], blocks[order]
        indptr = np.zeros(nodes.size + 1, dtype=np.int64)
        np.add.at(indptr, rows + 1, 1)
        indptr = np.cumsum(indptr)
        A = sp.bsr_matrix((blocks, cols, indptr), shape=(3 * nodes.size, 3 * nodes.size))
        return A, nodes

    def rigid_body_modes(self) -> np.ndarray:
        """Rigid-body modes on this lattice, ``(n_nodes * 3, 6)`` (see module function)."""
        return rigid_body_modes(self.node_shape, self.spacing)

    #: Layout of this operator's vectors (see :data:`STORAGES`).
    storage = "box"

    def compact(self) -> CompactElasticityOperator:
        """The same operator stored over active voxels and nodes only (see
        :class:`CompactElasticityOperator`); equal to this one on every active DOF."""
        return CompactElasticityOperator.from_box(self)



def piece_mesh_diagonal(conn, E, K_ref, free, springs=None, blocks=None) -> np.ndarray:
    """Diagonal of a constrained operator on an element list (compact fine level or a
    multigrid piece mesh), ``(n_nodes, 3)``: element diagonals, axis springs and the diagonal
    of 3×3 spring blocks ``(nodes, blocks)``, all zero on removed DOFs (``free`` = 0)."""
    d = np.empty(free.shape)
    _ag.piece_diagonal(conn, E, np.ascontiguousarray(np.diag(K_ref)), free, d)
    if springs is not None:
        d += springs * free
    if blocks is not None:
        nodes, B = blocks
        d[nodes] += np.diagonal(B, axis1=1, axis2=2) * free[nodes]
    return d


def piece_mesh_assemble(conn, E, K_ref, free, springs=None, blocks=None
                        ) -> tuple[sp.bsr_matrix, np.ndarray]:
    """Assembled constrained operator on an element list (compact fine level or a
    multigrid piece mesh): ``A = W (Σ_e E_e P_eᵀ K_ref P_e + S) W + (I − W)`` as a BSR
    matrix with 3 × 3 blocks, ``3 n × 3 n`` for ``n = free.shape[0]`` nodes, and the node
    indices ``arange(n)``.

    Parameters
    ----------
    conn : ndarray of int, shape (n_elements, 8)
        Each element's 8 nodes (local node ``a = di + 2 dj + 4 dk``).
    E : ndarray, shape (n_elements,)
        Modulus per element (kernel stress units).
    K_ref : ndarray, shape (24, 24)
        Element stiffness at unit modulus.
    free : ndarray of uint8, shape (n, 3)
        1 on the unknowns, 0 on removed DOFs (identity rows there).
    springs : ndarray, shape (n, 3), optional
        Diagonal springs per DOF.
    blocks : tuple (nodes, blocks), optional
        3 × 3 spring blocks ``(m,) int``, ``(m, 3, 3)`` on the listed nodes.
    """
    n = free.shape[0]
    dof = (3 * conn.astype(np.int64)[:, :, None] + np.arange(3)).reshape(-1, 24)
    vals = E[:, None, None] * K_ref[None]
    rows = np.broadcast_to(dof[:, :, None], vals.shape).ravel()
    cols = np.broadcast_to(dof[:, None, :], vals.shape).ravel()
    A = sp.coo_matrix((vals.ravel(), (rows, cols)), shape=(3 * n, 3 * n)).tocsr()
    if springs is not None:
        A = A + sp.diags(springs.ravel())
    if blocks is not None:
        bn, B = blocks
        r3 = 3 * bn[:, None] + np.arange(3)
        A = A + sp.coo_matrix((B.ravel(), (np.repeat(r3, 3, axis=1).ravel(),
                                           np.tile(r3, (1, 3)).ravel())),
                              shape=A.shape).tocsr()
    w = free.ravel().astype(np.float64)
    A = sp.diags(w) @ A @ sp.diags(w) + sp.diags(1.0 - w)
    return sp.bsr_matrix(A, blocksize=(3, 3)), np.arange(n)


class CompactElasticityOperator(ElasticityOperator):
    """``W (K(E) + S) W`` stored over the active voxels and nodes only (no bounding box).

    The same operator as :class:`ElasticityOperator` (build it with
    :meth:`ElasticityOperator.compact`), with every array compressed: vectors, masks and
    springs are ``(n_nodes, 3)`` over the active nodes (``nodes``: their flat indices into the
    node lattice ``node_shape``, ascending), moduli ``(n_voxels,)`` over the active voxels
    (``voxels``: flat indices into the voxel lattice, ascending), and the voxels' 8 corner
    nodes ``conn`` (int32 ``(n_voxels, 8)``, local node ``a = di + 2 dj + 4 dk``). The product
    runs the piece-mesh kernel :func:`voxlung.kernels.agglomerate.piece_apply` over active
    voxels only (``prange`` over voxel layers of equal parity).

    Memory per active node (≈ 3 DOFs): 24 B per vector, 3 B of mask, 4 B of node index;
    per active voxel 8 B of E and 32 B of connectivity (int32 node indices while the box has
    < 2³¹ nodes, int64 beyond; the voxel indices are derived, not stored) — against 24 B per
    *box* node per vector (plus masks and E over the box) in box storage; lungs fill only
    part of their bounding box.

    Use :meth:`compress` / :meth:`expand` to move nodal fields between the two layouts.
    """

    storage = "compact"

    def __init__(self, conn, E, layer_ptr, voxels, nodes, voxel_shape, spacing, nu, *,
                 fixed, springs=None, spring_blocks=None, integration: str = "sri"):
        self.conn = np.ascontiguousarray(conn, dtype=np.int32)
        self.E = np.ascontiguousarray(E, dtype=np.float64)
        self.layer_ptr = np.ascontiguousarray(layer_ptr, dtype=np.int64)
        self.voxel_shape = tuple(int(n) for n in voxel_shape)
        self.node_shape = tuple(n + 1 for n in self.voxel_shape)
        # flat box indices: int32 while the box allows (half the memory of int64)
        idx = np.int32 if int(np.prod(self.node_shape)) < 2**31 else np.int64
        self.nodes = np.ascontiguousarray(np.asarray(nodes).reshape(-1), dtype=idx)
        if voxels is not None and np.size(voxels) != self.conn.shape[0]:
            raise ValueError(f"{np.size(voxels)} voxel indices for {self.conn.shape[0]} "
                             "voxels of conn")
        # the voxel indices are not stored: corner 0 of each voxel is the voxel (``voxels``)
        self._set_element(spacing, nu, integration)
        n = self.nodes.size
        # every node is active: ``fixed`` and ``active_dofs`` derive from ``free`` on demand
        self.free = (~np.asarray(fixed, dtype=bool).reshape(n, 3)).astype(np.uint8)
        self.springs = None if springs is None else np.ascontiguousarray(
            springs, np.float64).reshape(n, 3)
        self.spring_blocks = _check_blocks(spring_blocks, n)
        self._diag = None
        self._sx = None
        self._held = None

    @classmethod
    def from_box(cls, op: ElasticityOperator) -> CompactElasticityOperator:
        """Compress a bounding-box operator (temporaries: one int32 index over the box
        nodes and a few arrays over the active voxels)."""
        vshape = op.E.shape
        voxels = np.flatnonzero(op.E.ravel() > 0)
        nodes = np.flatnonzero(op.active.ravel())
        index = np.full(int(np.prod(op.node_shape)), -1, dtype=np.int32)
        index[nodes] = np.arange(nodes.size, dtype=np.int32)
        k, j, i = np.unravel_index(voxels, vshape)
        Ny, Nx = op.node_shape[1], op.node_shape[2]
        base = (k * Ny + j) * Nx + i
        del j, i
        conn = np.empty((voxels.size, 8), dtype=np.int32)
        for a in range(8):
            conn[:, a] = index[base + ((a >> 2) & 1) * Ny * Nx + ((a >> 1) & 1) * Nx + (a & 1)]
        del base
        layer_ptr = np.searchsorted(k, np.arange(vshape[0] + 1))
        del k
        blocks = None
        if op.spring_blocks is not None:  # blocks on inactive nodes act on no free DOF
            bn, B = op.spring_blocks
            keep = index[bn] >= 0
            blocks = (index[bn[keep]].astype(np.int64), B[keep])
        del index
        springs = None if op.springs is None else op.springs.reshape(-1, 3)[nodes]
        return cls(conn, op.E.ravel()[voxels], layer_ptr, voxels, nodes, vshape, op.spacing,
                   op.nu, fixed=op.fixed.reshape(-1, 3)[nodes], springs=springs,
                   spring_blocks=blocks, integration=op.integration)

    # ----------------------------------------------------------------- layouts
    @property
    def shape(self) -> tuple[int, int]:
        """Shape of compact nodal vectors ``(n_nodes, 3)``."""
        return (self.nodes.size, 3)

    @property
    def box_shape(self) -> tuple[int, int, int, int]:
        """Shape of the same vectors in box storage ``(nz+1, ny+1, nx+1, 3)``."""
        return self.node_shape + (3,)

    @property
    def active(self) -> np.ndarray:
        """Boolean nodal mask over the box (a new array, for callers that need the box)."""
        out = np.zeros(int(np.prod(self.node_shape)), dtype=bool)
        out[self.nodes] = True
        return out.reshape(self.node_shape)

    @property
    def n_active_voxels(self) -> int:
        return int(np.count_nonzero(self.E))

    @property
    def voxels(self) -> np.ndarray:
        """Flat indices of the active voxels into ``voxel_shape``, ascending (a new array,
        derived from the corner-0 node of each voxel: not stored)."""
        f = self.nodes[self.conn[:, 0]]  # in the index dtype: every value < box size
        Ny, Nx = self.node_shape[1], self.node_shape[2]
        k, rem = np.divmod(f, Ny * Nx)
        j, i = np.divmod(rem, Nx)
        ny, nx = self.voxel_shape[1], self.voxel_shape[2]
        k *= ny
        k += j
        k *= nx
        k += i
        return k

    @property
    def fixed(self) -> np.ndarray:
        """Dirichlet DOFs ``(n_nodes, 3)`` bool (a new array: ``free == 0``)."""
        return self.free == 0

    @property
    def active_dofs(self) -> np.ndarray:
        """All ones ``(n_nodes, 3)`` uint8 (a new array: every stored node is active)."""
        return np.ones(self.shape, dtype=np.uint8)

    def compress(self, v: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """A box nodal field ``(nz+1, ny+1, nx+1, 3)`` on the active nodes: ``(n_nodes, 3)``."""
        v = np.asarray(v).reshape(-1, 3)
        if out is None:
            return v[self.nodes]
        np.take(v, self.nodes, axis=0, out=out)
        return out

    def expand(self, v: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """A compact nodal field on the box (zero on inactive nodes), ``box_shape``."""
        if out is None:
            out = np.zeros(self.box_shape, dtype=np.asarray(v).dtype)
        else:
            out[...] = 0
        out.reshape(-1, 3)[self.nodes] = np.asarray(v).reshape(-1, 3)
        return out

    def expand_E(self, E: np.ndarray | None = None) -> np.ndarray:
        """Moduli over the voxel box (0 outside the active voxels), ``voxel_shape``."""
        E = self.E if E is None else E
        out = np.zeros(int(np.prod(self.voxel_shape)))
        out[self.voxels] = E
        return out.reshape(self.voxel_shape)

    def with_E(self, E) -> CompactElasticityOperator:
        """Same voxels, constraints and springs with other moduli: ``(n_voxels,)`` over the
        active voxels, or a box field ``voxel_shape`` (read on the active voxels)."""
        E = np.asarray(E, dtype=np.float64)
        if E.shape == self.voxel_shape:
            E = E.ravel()[self.voxels]
        if E.shape != self.E.shape:
            raise ValueError(f"with_E: E has shape {E.shape}, expected {self.E.shape} (active "
                             f"voxels) or {self.voxel_shape}")
        return CompactElasticityOperator(
            self.conn, E, self.layer_ptr, None, self.nodes, self.voxel_shape,
            self.spacing, self.nu, fixed=self.fixed, springs=self.springs,
            spring_blocks=self.spring_blocks, integration=self.integration)

    def compact(self) -> CompactElasticityOperator:
        return self

    # ----------------------------------------------------------------- apply
    def apply(self, x: np.ndarray, out: np.ndarray | None = None, *,
              constrained: bool = True, masked: bool = False) -> np.ndarray:
        """``out = W (K + S) W x`` on compact vectors (or the unconstrained ``K + S``)."""
        x = np.asarray(x, dtype=np.float64).reshape(self.shape)
        if out is None:
            out = np.empty(self.shape)
        w = self.free if constrained else self.active_dofs
        if not masked and constrained:
            x = x * w
        rows, cols, vals = self._modal
        run_kernel(_ag.piece_apply, out.size, x, self.conn, self.E, self.layer_ptr,
                   rows, cols, vals, out)
        if self.springs is not None:
            if self._sx is None:
                self._sx = np.empty(self.shape)
            np.multiply(self.springs, x, out=self._sx)
            out += self._sx
        if self.spring_blocks is not None:
            nodes, blocks = self.spring_blocks
            _k.node_blocks_add(x, nodes, blocks, out)
        if constrained:  # W on the output: only the removed entries change (no full pass)
            out.reshape(-1)[self.held] = 0.0
        return out

    __call__ = apply

    @property
    def held(self) -> np.ndarray:
        """Flat indices (int64) of the removed DOFs (``free == 0``) of compact vectors, made
        once (8 B per removed DOF): the mask of the products, applied by its zeros."""
        if getattr(self, "_held", None) is None:
            self._held = _ag.held_entries(self.free)
        return self._held

    #: :meth:`apply_sub` runs in place (no vector for ``A x``; the multigrid smoother uses it)
    in_place_residual = True

    def apply_sub(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``out −= W (K + S) W x`` in place, for ``x`` already in the free subspace: the
        residual update ``r −= A d`` with no vector for ``A d`` (the multigrid smoother's
        finest level keeps one nodal vector less). Equals ``out − apply_masked(x)`` to
        rounding."""
        rows, cols, vals = self._modal
        run_kernel(_ag.piece_apply_sub_held, out.size, x, self.conn, self.E,
                   self.layer_ptr, rows, cols, vals, self.held, out)
        if self.springs is not None or self.spring_blocks is not None:
            s = self.springs if self.springs is not None else np.zeros((0, 3))
            nodes, blocks = self.spring_blocks if self.spring_blocks is not None else (
                np.zeros(0, np.int64), np.zeros((0, 3, 3)))
            _ag.springs_sub_w(s, x, self.free, nodes, blocks, out)
        return out

    def spring_force(self, u: np.ndarray) -> np.ndarray:
        u = np.ascontiguousarray(u, dtype=np.float64).reshape(self.shape)
        out = np.zeros(self.shape) if self.springs is None else self.springs * u
        if self.spring_blocks is not None:
            _k.node_blocks_add(u, self.spring_blocks[0], self.spring_blocks[1], out)
        return out

    def diagonal(self, *, keep: bool = True) -> np.ndarray:
        """Diagonal of the constrained operator (0 on removed DOFs), ``(n_nodes, 3)``; kept
        unless ``keep=False`` (as :meth:`ElasticityOperator.diagonal`)."""
        if self._diag is not None:
            return self._diag
        d = piece_mesh_diagonal(self.conn, self.E, self.K_ref, self.free, self.springs,
                                self.spring_blocks)
        if keep:
            self._diag = d
        return d

    def stencil(self):  # pragma: no cover - box-only helper
        raise NotImplementedError("stencil() needs box storage: use assemble()")

    def assemble(self, *, compress: bool = True) -> tuple[sp.bsr_matrix, np.ndarray]:
        """Assembled constrained system (BSR, 3 × 3 blocks; identity rows on removed DOFs)
        over the active nodes; ``nodes = arange(n_nodes)`` (compact row indices)."""
        return piece_mesh_assemble(self.conn, self.E, self.K_ref, self.free, self.springs,
                                   self.spring_blocks)

    def rigid_body_modes(self) -> np.ndarray:
        """Rigid-body modes on the active nodes, ``(n_nodes * 3, 6)``."""
        B = rigid_body_modes(self.node_shape, self.spacing).reshape(-1, 3, 6)
        return np.ascontiguousarray(B[self.nodes].reshape(-1, 6))
