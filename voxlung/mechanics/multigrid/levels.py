"""The operators of the coarse levels and the coarsest direct solve.

Every level operator has the protocol the smoothers and the cycle use: ``shape`` (its
vectors), ``free`` (the 0/1 mask of its unknowns), ``apply_masked(x, out)``,
``diagonal(keep=...)`` and ``assemble(compress=...)``; ``level_kind`` names it in
:meth:`GeometricMultigrid.describe <voxlung.mechanics.multigrid.GeometricMultigrid.describe>`.

- :class:`GalerkinLevel` — ``W_c Pᵀ A_f P W_c`` of the box hierarchy, matrix-free through
  the finer operator (with its rediscretised twin for the next coarsening);
- :class:`PieceOperator` — hex8 on a composite piece mesh (rediscretised composite levels);
- :class:`AssembledOperator` — the exact assembled Galerkin level of the composite
  hierarchy (3 × 3 block CSR, full or upper-triangle storage);
- :class:`CoarsestSolve` — the coarsest level assembled and factorised (SuperLU).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from voxlung.kernels import agglomerate as _ag
from voxlung.kernels import hex8 as _hex8
from voxlung.kernels import transfer as _t
from voxlung.mechanics.element import modal_stiffness, reference_stiffness
from voxlung.mechanics.operator import piece_mesh_assemble, piece_mesh_diagonal

__all__ = ["GalerkinLevel", "PieceOperator", "AssembledOperator", "CoarsestSolve",
           "COARSE_SHIFT", "geometry"]

#: Relative diagonal shift of a factorised Galerkin coarsest level (see :class:`CoarsestSolve`).
COARSE_SHIFT = 1e-9


class GalerkinLevel:
    """``W_c Pᵀ A_f P W_c`` applied matrix-free through the finer operator ``fine``.

    ``redisc`` is the rediscretised operator on the same coarse lattice: its geometry (mask,
    spacing, constraints) serves the next coarsening and the coarsest factorisation."""

    level_kind = "galerkin"

    def __init__(self, fine, redisc):
        self.fine = fine
        self.redisc = redisc
        self.free = redisc.free
        self.shape = self.free.shape
        self._xf = np.empty(fine.shape)
        self._yf = np.empty(fine.shape)
        self._diag = None

    def apply(self, x, out=None):
        if out is None:
            out = np.empty(self.shape)
        self._xf[...] = 0.0
        _t.prolong_add(x, self.free, self.fine.free, self._xf)
        self.fine.apply_masked(self._xf, self._yf)
        _t.restrict(self._yf, self.fine.free, self.free, out)
        return out

    apply_masked = apply

    def diagonal(self, *, keep: bool = True):
        """The diagonal by probing (8 × 3 products); kept for later calls unless ``keep``
        is False (an already kept one is returned either way)."""
        if self._diag is not None:
            return self._diag
        d = np.zeros(self.shape)
        z = np.zeros(self.shape)
        y = np.empty(self.shape)
        for ck in range(2):
            for cj in range(2):
                for ci in range(2):
                    for c in range(3):
                        z[...] = 0.0
                        z[ck::2, cj::2, ci::2, c] = 1.0
                        self.apply(z * self.free, y)
                        d[ck::2, cj::2, ci::2, c] = y[ck::2, cj::2, ci::2, c]
        d = d * self.free
        if keep:
            self._diag = d
        return d


def geometry(op):
    """The operator that carries a level's geometry: the rediscretised twin of a
    :class:`GalerkinLevel`, else ``op`` itself."""
    return op.redisc if isinstance(op, GalerkinLevel) else op


class PieceOperator:
    """``W (K + S) W`` on a piece mesh (a composite coarse level, :mod:`.kernels.agglomerate`).

    Vectors are compressed over node copies: shape ``(n_nodes, 3)``.
    """

    level_kind = "composite-hex8"

    def __init__(self, conn, E, layer_ptr, npos, spacing, nu, fixed, springs, integration,
                 blocks=None):
        self.conn = conn
        self.E = E
        self.layer_ptr = layer_ptr
        self.npos = npos
        self.spacing = np.asarray(spacing, dtype=np.float64)
        self.nu = nu
        self.integration = integration
        self.K_ref = reference_stiffness(self.spacing, nu, integration=integration)
        self._modal = modal_stiffness(self.K_ref)
        self.fixed = fixed
        self.free = (~fixed).astype(np.uint8)
        self.springs = springs
        self.blocks = blocks
        self.shape = (npos.shape[0], 3)
        self._sx = None

    def with_E(self, E) -> PieceOperator:
        return PieceOperator(self.conn, E, self.layer_ptr, self.npos, self.spacing, self.nu,
                             self.fixed, self.springs, self.integration, self.blocks)

    def apply_masked(self, x, out):
        rows, cols, vals = self._modal
        _ag.piece_apply(x, self.conn, self.E, self.layer_ptr, rows, cols, vals, out)
        if self.springs is not None:
            if self._sx is None:
                self._sx = np.empty(self.shape)
            np.multiply(self.springs, x, out=self._sx)
            out += self._sx
        if self.blocks is not None:
            _hex8.node_blocks_add(x, self.blocks[0], self.blocks[1], out)
        out *= self.free
        return out

    apply = apply_masked

    def diagonal(self, *, keep: bool = True):
        """The diagonal (computed on every call: nothing is kept)."""
        return piece_mesh_diagonal(self.conn, self.E, self.K_ref, self.free, self.springs,
                                   self.blocks)

    def assemble(self, compress: bool = True):
        """Constrained BSR matrix (identity rows on fixed DOFs) and ``nodes = arange(n)``."""
        return piece_mesh_assemble(self.conn, self.E, self.K_ref, self.free, self.springs,
                                   self.blocks)


class AssembledOperator:
    """Assembled Galerkin level ``W_c Pᵀ A P W_c`` (block CSR, 3 × 3 blocks; identity rows on
    removed DOFs) of the composite hierarchy. Vectors ``(n_nodes, 3)``.

    ``layer_ptr`` given: the matrix is stored by its upper triangle only (``pattern`` from
    :func:`voxlung.kernels.agglomerate.bsr_upper_pattern`, half the memory) and applied by
    :func:`~voxlung.kernels.agglomerate.bsr_sym_apply` over the node copies' lattice layers
    ``layer_ptr``; otherwise every block is stored (the pair path's
    :func:`voxlung.kernels.pair.bsr_apply2` reads full storage)."""

    level_kind = "composite-galerkin"

    def __init__(self, pattern, data, free, springs=None, blocks=None, dtype=np.float64,
                 layer_ptr=None):
        self.indptr, self.indices, self.diagpos = pattern
        self.layer_ptr = layer_ptr
        self.symmetric = layer_ptr is not None
        self.free = free
        self.shape = (free.shape[0], 3)
        idx = np.arange(3)
        if springs is not None:  # lumped foundation springs on the diagonal
            data[self.diagpos[:, None], idx, idx] += springs * free
        if blocks is not None:  # lumped block springs W_c (Σ P S_f) W_c on the diagonal
            rows, B = blocks
            w = free[rows].astype(np.float64)
            data[self.diagpos[rows]] += B * w[:, :, None] * w[:, None, :]
        fixed = free == 0
        dd = data[self.diagpos]  # (n, 3, 3) copy
        dd[:, idx, idx] = np.where(fixed, 1.0, dd[:, idx, idx])
        data[self.diagpos] = dd
        self.data = data if data.dtype == dtype else data.astype(dtype)

    def apply_masked(self, x, out):
        if self.symmetric:
            _ag.bsr_sym_apply(self.indptr, self.indices, self.data, self.layer_ptr, x, out)
        else:
            _ag.bsr_apply(self.indptr, self.indices, self.data, x, out)
        return out

    apply = apply_masked

    @property
    def in_place_residual(self) -> bool:
        """True when :meth:`apply_sub` runs in place (upper-triangle storage)."""
        return self.symmetric

    def apply_sub(self, x, out):
        """``out −= A x`` (in place for upper-triangle storage: no vector for ``A x``)."""
        if self.symmetric:
            return _ag.bsr_sym_apply_acc(self.indptr, self.indices, self.data,
                                         self.layer_ptr, x, -1.0, out)
        out -= self.apply_masked(x, np.empty(self.shape))
        return out

    def diagonal(self, *, keep: bool = True):
        """The diagonal of the stored blocks (a new array on every call)."""
        idx = np.arange(3)
        return self.data[self.diagpos][:, idx, idx].astype(np.float64) * self.free

    def assemble(self, compress: bool = True):
        n = self.shape[0]
        if self.symmetric:
            return _ag.bsr_sym_full(self.indptr, self.indices, self.data), np.arange(n)
        A = sp.bsr_matrix((self.data, self.indices, self.indptr), shape=(3 * n, 3 * n))
        return A, np.arange(n)


class CoarsestSolve:
    """The coarsest level ``op`` assembled and factorised (SuperLU), solved exactly.

    A Galerkin level of the box hierarchy is factorised through its rediscretised twin
    (probing the Galerkin operator would be expensive): pass :func:`geometry` of it.
    An assembled Galerkin level is singular where ``P`` has dependent columns (a coarse
    copy fed only by fine DOFs that feed another, e.g. near anchors on a springs-supported
    mask). Its null space is ``null(P)``: the restricted residual has no component there and
    prolongation removes whatever the solve puts there, so a relative diagonal shift of
    :data:`COARSE_SHIFT` makes the factorisation regular and changes nothing else."""

    def __init__(self, op):
        A, nodes = op.assemble(compress=True)
        A = sp.csc_matrix(A, dtype=np.float64)
        if isinstance(op, AssembledOperator):
            A = (A + COARSE_SHIFT * sp.diags(A.diagonal())).tocsc()
        self.nodes = nodes
        self.free = op.free.reshape(-1, 3)[nodes].ravel().astype(bool)
        self.lu = spla.splu(A)
        #: shape of the level's vectors
        self.shape = op.shape

    def solve(self, b: np.ndarray, out: np.ndarray) -> None:
        """``out = A⁻¹ b`` on the level's vectors (zero on removed DOFs)."""
        bv = b.reshape(-1, 3)[self.nodes].ravel()
        bv = np.where(self.free, bv, 0.0).astype(np.float64, copy=False)
        xv = self.lu.solve(bv)
        xv = np.where(self.free, xv, 0.0)
        out[...] = 0.0
        out.reshape(-1, 3)[self.nodes] = xv.reshape(-1, 3)

    def solve_pair(self, b: np.ndarray, out: np.ndarray) -> None:
        """:meth:`solve` on a pair (the level's shape + ``(2,)``)."""
        nodes, free = self.nodes, self.free
        bv = b.reshape(-1, 3, 2)[nodes].reshape(-1, 2)
        bv = np.where(free[:, None], bv, 0.0)
        xv = self.lu.solve(bv)
        xv = np.where(free[:, None], xv, 0.0)
        out[...] = 0.0
        out.reshape(-1, 3, 2)[nodes] = xv.reshape(-1, 3, 2)
