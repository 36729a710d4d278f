"""The V-cycle: smoothing down the levels, the coarsest solve, corrections back up.

:func:`vcycle` applies one symmetric V-cycle for ``A x = b`` from ``x = 0`` (pre-smoothing,
residual, restriction, the coarser cycle, prolongation, post-smoothing: a valid CG
preconditioner); :func:`vcycle_pair` does the same on two columns at once, each operator,
transfer, smoother and coarse solve treating both in one pass (:mod:`voxlung.kernels.pair`),
with :func:`pair_product` the level operators' two-column product.

Each level runs under :func:`voxlung.threads.level_threads`: on the caller's numba thread
count, or on one thread below :data:`~voxlung.threads.PARALLEL_MIN_DOFS` unknowns (waking the
thread team costs more than a small level's work).
"""

from __future__ import annotations

import numpy as np

from voxlung.kernels import pair as _pair
from voxlung.mechanics.multigrid.levels import AssembledOperator, CoarsestSolve
from voxlung.mechanics.multigrid.smoothers import Chebyshev, Level
from voxlung.threads import level_threads

__all__ = ["vcycle", "vcycle_pair", "pair_product", "pair_vectors"]


def _level_size(L: Level) -> int:
    return L.op.shape[0] * int(np.prod(L.op.shape[1:]))


def vcycle(levels: list[Level], coarsest: CoarsestSolve, smoother: Chebyshev,
           b: np.ndarray, out: np.ndarray | None, level: int, threads: int) -> np.ndarray:
    """One V-cycle for ``A x = b`` from ``x = 0`` at ``level`` (``out``: where ``x`` goes;
    ``None`` on the coarse levels, whose own vector holds it). ``threads``: the numba thread
    count of the large levels."""
    if level == len(levels):
        if out is None:
            out = np.empty(coarsest.shape)
        coarsest.solve(b, out)
        return out
    L = levels[level]
    x = L.x if out is None else out
    finest = level == 0
    with level_threads(_level_size(L), threads):
        smoother.smooth(L, x, b, zero_guess=True, finest=finest)
        bc = (levels[level + 1].b if level + 1 < len(levels) else np.empty(coarsest.shape))
        if L.t is None:  # r = b − A x in place
            np.copyto(L.r, b)
            L.op.apply_sub(x, L.r)
        else:
            L.op.apply_masked(x, L.t)
            np.subtract(b, L.t, out=L.r)
        L.transfer.restrict(L.r, bc)
        xc = vcycle(levels, coarsest, smoother, bc, None, level + 1, threads)
        L.transfer.prolong_add(xc, x)
        smoother.smooth(L, x, b, zero_guess=False, finest=finest)
    return x


def pair_vectors(levels: list[Level]) -> list[tuple]:
    """Work vectors of :func:`vcycle_pair`: ``(r, d, t, x, b)`` pairs per level, the finest
    level's ``x`` and ``b`` ``None`` (it writes into the output and reads the input)."""
    return [tuple(np.zeros(L.op.shape + (2,)) for _ in range(3))
            + ((None, None) if i == 0 else
               (np.zeros(L.op.shape + (2,)), np.zeros(L.op.shape + (2,))))
            for i, L in enumerate(levels)]


def pair_product(op, x, out):
    """``out = W A W x`` on a pair for a level operator of the pair path: an assembled
    Galerkin level or a box :class:`~voxlung.mechanics.operator.ElasticityOperator`."""
    if isinstance(op, AssembledOperator):
        return _pair.bsr_apply2(op.indptr, op.indices, op.data, x, out)
    rows, cols, vals = op.modal
    _pair.hex8_apply_w2(x, op.E, rows, cols, vals, op.free, out)
    if op.springs is not None:
        _pair.diag_add2(op.springs.reshape(-1), x.reshape(-1, 2), out.reshape(-1, 2))
    if op.spring_blocks is not None:
        nodes, blocks = op.spring_blocks
        _pair.node_blocks_add_w2(x.reshape(-1, 3, 2), nodes, blocks,
                                 op.free.reshape(-1, 3), out.reshape(-1, 3, 2))
    return out


def vcycle_pair(levels: list[Level], vectors: list[tuple], coarsest: CoarsestSolve,
                smoother: Chebyshev, b, out, level: int, threads: int):
    """:func:`vcycle` on a pair (nodal shape + ``(2,)``), with the work ``vectors`` of
    :func:`pair_vectors`; each column equals :func:`vcycle` of it to rounding."""
    if level == len(levels):
        if out is None:
            out = np.empty(coarsest.shape + (2,))
        coarsest.solve_pair(b, out)
        return out
    L = levels[level]
    r, d, t, xb, _ = vectors[level]
    x = xb if out is None else out
    finest = level == 0
    with level_threads(_level_size(L), threads):
        smoother.smooth_pair(L, (r, d, t), x, b, True, finest, pair_product)
        bc = (vectors[level + 1][4] if level + 1 < len(levels)
              else np.empty(coarsest.shape + (2,)))
        pair_product(L.op, x, t)
        np.subtract(b, t, out=r)
        L.transfer.restrict_pair(r, bc)
        xc = vcycle_pair(levels, vectors, coarsest, smoother, bc, None, level + 1, threads)
        L.transfer.prolong_add_pair(xc, x)
        smoother.smooth_pair(L, (r, d, t), x, b, False, finest, pair_product)
    return x
