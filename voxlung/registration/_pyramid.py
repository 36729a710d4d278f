"""Gaussian pyramid that respects anisotropic spacing, and the generic coarse-to-fine driver.

A level is coarsened by 2 only along axes whose spacing is within 1.5× of the finest
spacing of that level, so a 0.98 × 0.98 × 2.0 mm CT first becomes 1.95 × 1.95 × 2.0 mm
and only then is halved along every axis. Coarse grids are made by
:meth:`VoxelGrid.downsample` (block averaging), so a coarse voxel centre is the centre of
the fine block it averages; the flow is carried between levels by trilinear resampling
at the positions the two grids give.

Flows are in **mm** along the lattice axes at every level, so moving between levels
needs no rescaling of the values.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from voxlung.grid import VoxelGrid
from voxlung.kernels import registration as _k

#: Gaussian pre-smoothing (in fine voxels) along an axis that is halved
_SIGMA_DOWN = 0.5


@dataclass
class Level:
    """One pyramid level: images, grid, smoothing compartments."""

    fixed: np.ndarray
    moving: np.ndarray
    grid: VoxelGrid
    labels: np.ndarray  # uint8, smoothing compartments (all 0 without a mask)


def coarsening_factors(grid: VoxelGrid, *, min_size: int) -> tuple[int, int, int] | None:
    """Per array axis (z, y, x) factor 1 or 2 for the next level, ``None`` if none can halve."""
    s = grid.spacing_zyx
    f = tuple(2 if (s[a] <= 1.5 * s.min() and grid.shape[a] // 2 >= min_size) else 1
              for a in range(3))
    return None if f == (1, 1, 1) else f


def _block_mean(a: np.ndarray, f: tuple[int, int, int]) -> np.ndarray:
    pad = [(0, (-n) % ff) for n, ff in zip(a.shape, f, strict=True)]
    if any(p[1] for p in pad):
        a = np.pad(a, pad, mode="edge")
    nz, ny, nx = (n // ff for n, ff in zip(a.shape, f, strict=True))
    return a.reshape(nz, f[0], ny, f[1], nx, f[2]).mean(axis=(1, 3, 5), dtype=np.float64)


def downsample_image(a: np.ndarray, f: tuple[int, int, int]) -> np.ndarray:
    """Anti-aliased 2× reduction along the axes where ``f == 2`` (Gaussian, then block mean)."""
    sigma = [_SIGMA_DOWN if ff > 1 else 0.0 for ff in f]
    sm = ndimage.gaussian_filter(a, sigma=sigma, mode="nearest")
    return _block_mean(sm, f).astype(a.dtype)


def downsample_labels(labels: np.ndarray, f: tuple[int, int, int]) -> np.ndarray:
    """Majority vote of a 0/1 label volume over each block (ties go to label 1)."""
    return (_block_mean(labels.astype(np.float32), f) >= 0.5).astype(np.uint8)


def clean_labels(labels: np.ndarray, *, min_voxels: int = 8) -> np.ndarray:
    """Give face-connected pieces smaller than ``min_voxels`` the label around them.

    A compartment of a few voxels (a speck of mask, a hole in it) has almost no smoothing
    neighbours once sliding decouples it, so its flow would rest on the data term alone.
    """
    if labels.min() == labels.max():
        return labels
    out = labels.copy()
    for value in (1, 0):
        comp, n = ndimage.label(out == value)
        if n == 0:
            continue
        sizes = np.bincount(comp.ravel())
        small = sizes < min_voxels
        small[0] = False
        if small.any():
            out[small[comp]] = 1 - value
    return out


def build_pyramid(fixed: np.ndarray, moving: np.ndarray, grid: VoxelGrid, labels: np.ndarray,
                  *, levels: int, min_size: int = 8) -> list[Level]:
    """Levels finest first: ``[0]`` is the input, each next one coarser (at most ``levels``)."""
    pyr = [Level(fixed, moving, grid, clean_labels(labels))]
    while len(pyr) < levels:
        top = pyr[-1]
        f = coarsening_factors(top.grid, min_size=min_size)
        if f is None:
            break
        pyr.append(Level(downsample_image(top.fixed, f), downsample_image(top.moving, f),
                         top.grid.downsample(f), clean_labels(downsample_labels(top.labels, f))))
    return pyr


def resample_flow(u: np.ndarray, src: VoxelGrid, dst: VoxelGrid) -> np.ndarray:
    """Carry a lattice-frame flow (mm) from grid ``src`` to the axis-aligned grid ``dst``."""
    p0 = src.index_from_world(dst.world_from_index([0.0, 0.0, 0.0]))
    p1 = src.index_from_world(dst.world_from_index([1.0, 1.0, 1.0]))
    step = p1 - p0
    xc, yc, zc = (p0[a] + step[a] * np.arange(n, dtype=np.float64)
                  for a, n in zip(range(3), dst.shape[::-1], strict=True))
    out = np.empty(dst.shape + (3,), dtype=u.dtype)
    _k.resample_separable(np.ascontiguousarray(u), zc, yc, xc, out)
    return out


def coarse_to_fine(fixed: np.ndarray, moving: np.ndarray, grid: VoxelGrid, labels: np.ndarray,
                   solver: Callable[..., np.ndarray], *, levels: int, min_size: int = 8,
                   finest_level: int = 0, u0: np.ndarray | None = None,
                   progress: Callable[[str], None] | None = None):
    """Run ``solver(F, M, grid, u, labels) -> u`` from the coarsest level to ``finest_level``.

    The flow found at a level initialises the next finer one; if ``finest_level > 0`` the
    result of that level is resampled to the input grid. Returns ``(u, info)`` where ``info``
    lists per level its shape, spacing and seconds.
    """
    pyr = build_pyramid(fixed, moving, grid, labels, levels=levels, min_size=min_size)
    finest_level = min(finest_level, len(pyr) - 1)
    u = None
    prev = None
    info = []
    for lev in range(len(pyr) - 1, finest_level - 1, -1):
        L = pyr[lev]
        t0 = time.perf_counter()
        if u is None:
            u = (np.zeros(L.grid.shape + (3,), dtype=fixed.dtype) if u0 is None
                 else resample_flow(u0, grid, L.grid))
        else:
            u = resample_flow(u, prev.grid, L.grid)
        u = solver(L.fixed, L.moving, L.grid, u, L.labels)
        dt = time.perf_counter() - t0
        info.append({"level": lev, "shape_zyx": list(L.grid.shape),
                     "spacing_xyz_mm": L.grid.spacing.tolist(), "seconds": dt})
        if progress is not None:
            progress(f"level {lev} {L.grid.shape} done in {dt:.2f} s")
        prev = L
    if finest_level > 0:
        u = resample_flow(u, prev.grid, grid)
    return u, info
