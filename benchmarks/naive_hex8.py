"""The naive node-gather hex8 operator: the baseline the fast kernel is measured against.

A plain numba loop over nodes; for each node, over its (up to) 8 voxels, and for
each, the 3 rows of the dense 24 × 24 ``K_ref`` that belong to the node, times
the voxel's 24 nodal values. Race-free and parallel over node layers, but it
re-reads each voxel's 24 values 8 times and does 576 multiply-adds per node.
Kept here (not in the library) only as the benchmark baseline.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, parallel=True)
def naive_node_gather_apply(u, E, free, K, out):
    nz, ny, nx = E.shape
    for k in nb.prange(nz + 1):
        for j in range(ny + 1):
            for i in range(nx + 1):
                for c in range(3):
                    out[k, j, i, c] = 0.0
                for a in range(8):  # local index of this node in the voxel
                    ek = k - ((a >> 2) & 1)
                    ej = j - ((a >> 1) & 1)
                    ei = i - (a & 1)
                    if ek < 0 or ej < 0 or ei < 0 or ek >= nz or ej >= ny or ei >= nx:
                        continue
                    e = E[ek, ej, ei]
                    if e == 0.0:
                        continue
                    for c in range(3):
                        s = 0.0
                        for b in range(8):
                            bk = ek + ((b >> 2) & 1)
                            bj = ej + ((b >> 1) & 1)
                            bi = ei + (b & 1)
                            for d in range(3):
                                s += K[3 * a + c, 3 * b + d] * u[bk, bj, bi, d] * free[bk, bj,
                                                                                         bi, d]
                        out[k, j, i, c] += e * s
                for c in range(3):
                    out[k, j, i, c] *= free[k, j, i, c]
    return out


def naive_apply(u, E, free, K, out=None):
    if out is None:
        out = np.empty_like(u)
    return naive_node_gather_apply(u, E, free, np.ascontiguousarray(K), out)
