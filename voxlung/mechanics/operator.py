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

import numba
import numpy as np
import scipy.sparse as sp

from voxlung.kernels import hex8 as _k
from voxlung.mechanics.element import modal_stiffness, node_offsets, reference_stiffness

__all__ = ["ElasticityOperator", "rigid_body_modes", "active_nodes", "PARALLEL_MIN_DOFS"]

#: Below this many nodal DOFs an operator product (and a multigrid level) runs on one numba
#: thread: waking the thread team for a small product costs more than the product, and on a
#: loaded machine a 2-thread team was measured up to 20× slower than one thread.
PARALLEL_MIN_DOFS = 1 << 16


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
        self.spacing = np.asarray(spacing, dtype=np.float64).reshape(3)
        self.nu = float(nu)
        self.integration = integration
        self.K_ref = reference_stiffness(self.spacing, self.nu, integration=integration)
        self._modal = modal_stiffness(self.K_ref)
        self.node_shape = tuple(n + 1 for n in self.E.shape)
        self.active = active_nodes(self.E)
        if fixed is None:
            fixed = np.zeros(self.node_shape + (3,), dtype=bool)
        self.fixed = np.asarray(fixed, dtype=bool)
        if self.fixed.shape != self.node_shape + (3,):
            raise ValueError(f"fixed has shape {self.fixed.shape}, expected "
                             f"{self.node_shape + (3,)}")
        self.free = (self.active[..., None] & ~self.fixed).astype(np.uint8)
        self.active_dofs = np.repeat(self.active[..., None], 3, axis=-1).astype(np.uint8)
        self.springs = None if springs is None else np.ascontiguousarray(springs, np.float64)
        self.spring_blocks = _check_blocks(spring_blocks, int(np.prod(self.node_shape)))
        self._diag = None

    # ----------------------------------------------------------------- sizes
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
        if out.size < PARALLEL_MIN_DOFS and numba.get_num_threads() > 1:
            threads = numba.get_num_threads()
            numba.set_num_threads(1)
            try:
                _k.hex8_apply_w(x, self.E, rows, cols, vals, w, out)
            finally:
                numba.set_num_threads(threads)
        else:
            _k.hex8_apply_w(x, self.E, rows, cols, vals, w, out)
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

    def diagonal(self) -> np.ndarray:
        """Diagonal of the constrained operator (0 on removed DOFs), nodal shape."""
        if self._diag is None:
            d = np.empty(self.shape)
            _k.hex8_diagonal(self.E, self.free, np.ascontiguousarray(np.diag(self.K_ref)), d)
            if self.springs is not None:
                d += self.springs * self.free
            if self.spring_blocks is not None:
                nodes, blocks = self.spring_blocks
                dv = d.reshape(-1, 3)
                dv[nodes] += np.diagonal(blocks, axis1=1, axis2=2) * self.free.reshape(-1, 3)[nodes]
            self._diag = d
        return self._diag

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
