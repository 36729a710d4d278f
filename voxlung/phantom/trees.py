"""Space-filling branching trees (airways, vessels) and their rasterisation as tubes.

A tree grows from a root (the hilum) into a cloud of random points that fill the lung, in the
spirit of Tawhai's volume-filling algorithm: each branch runs a fraction of the way towards
the centroid of the points it supplies; the cloud is then split in two by the plane through
its centroid normal to its longest principal axis, and each half gets a child branch. Radii
shrink by Murray's ratio 2^(-1/3) ≈ 0.79 per generation. The tree's *bifurcation points*
are where a branch splits (landmark candidates).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from voxlung.grid import VoxelGrid

__all__ = ["Tree", "grow_tree", "sample_points", "tube_signed_distance"]


@dataclass
class Tree:
    """Segments ``(M, 2, 3)`` (start, end) in mm, radii ``(M,)`` in mm, generation ``(M,)``,
    and bifurcation points ``(B, 3)`` in mm."""

    segments: np.ndarray
    radii: np.ndarray
    generation: np.ndarray
    bifurcations: np.ndarray


def sample_points(inside, lo, hi, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` uniform random points (mm) of the box ``[lo, hi]`` where ``inside(points)``."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    out = []
    count = 0
    for _ in range(200):
        cand = rng.uniform(lo, hi, size=(max(4 * n, 256), 3))
        keep = cand[inside(cand)]
        out.append(keep)
        count += len(keep)
        if count >= n:
            break
    pts = np.concatenate(out)
    if len(pts) < n:
        raise ValueError("the region is (nearly) empty: cannot place tree points in it")
    return pts[:n]


def grow_tree(root, points: np.ndarray, *, r0: float, max_gen: int, min_points: int = 6,
              frac0: float = 0.4, frac: float = 0.5, ratio: float = 0.79) -> Tree:
    """Grow a volume-filling tree from ``root`` into the point cloud ``points`` (mm)."""
    segs, radii, gens, bifs = [], [], [], []
    stack = [(np.asarray(root, float), points, 0, r0, frac0)]
    while stack:
        start, pts, gen, r, fr = stack.pop()
        c = pts.mean(axis=0)
        end = start + fr * (c - start)
        segs.append((start, end))
        radii.append(r)
        gens.append(gen)
        if gen >= max_gen or len(pts) < 2 * min_points:
            continue
        centred = pts - c
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        side = centred @ vt[0] > 0.0
        halves = [pts[side], pts[~side]]
        if min(len(h) for h in halves) < min_points:
            continue
        bifs.append(end)
        for h in halves:
            stack.append((end, h, gen + 1, r * ratio, frac))
    return Tree(np.array(segs), np.array(radii), np.array(gens),
                np.array(bifs).reshape(-1, 3))


def tube_signed_distance(grid: VoxelGrid, points: np.ndarray, segments: np.ndarray,
                         radii: np.ndarray, *, out: np.ndarray | None = None,
                         reach: float | None = None) -> np.ndarray:
    """Signed distance (mm) from voxel centres to the union of capsules (negative inside).

    Parameters
    ----------
    grid : VoxelGrid
    points : ndarray, shape ``grid.shape + (3,)``
        World positions of the voxel centres (``grid.voxel_centres()``).
    segments : ndarray, shape (M, 2, 3)
        Capsule axes (mm, world).
    radii : ndarray, shape (M,)
    out : ndarray, optional
        Running minimum to update in place (initialised to ``+inf`` when omitted).
    reach : float, optional
        Only voxels within ``reach`` mm of a capsule surface get a finite value (default: two
        voxels).
    """
    if out is None:
        out = np.full(grid.shape, np.inf)
    reach = 2.0 * float(grid.spacing.max()) if reach is None else reach
    hi_idx = np.array(grid.shape[::-1]) - 1
    for (a, b), r in zip(segments, radii, strict=True):
        pad = r + reach
        corners = np.array([[a[0] + sx * pad, a[1] + sy * pad, a[2] + sz * pad]
                            for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
                           + [[b[0] + sx * pad, b[1] + sy * pad, b[2] + sz * pad]
                              for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        idx = grid.index_from_world(corners)
        lo = np.clip(np.floor(idx.min(0)).astype(int), 0, hi_idx)
        hi = np.clip(np.ceil(idx.max(0)).astype(int), 0, hi_idx)
        if np.any(idx.max(0) < 0) or np.any(idx.min(0) > hi_idx):
            continue
        sl = (slice(lo[2], hi[2] + 1), slice(lo[1], hi[1] + 1), slice(lo[0], hi[0] + 1))
        p = points[sl]
        ab = b - a
        L2 = float(ab @ ab)
        if L2 > 0:
            t = np.clip(((p - a) @ ab) / L2, 0.0, 1.0)
        else:
            t = np.zeros(p.shape[:-1])
        d = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1) - r
        d = np.where(d <= reach, d, np.inf)
        np.minimum(out[sl], d, out=out[sl])
    return out
