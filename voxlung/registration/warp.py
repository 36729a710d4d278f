"""Resampling an image through a displacement field (trilinear numba kernel)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from voxlung.grid import VoxelGrid
from voxlung.kernels import registration as _k

__all__ = ["warp_image"]


def warp_image(image: np.ndarray, grid: VoxelGrid, u: np.ndarray, *,
               order: int = 1, return_valid: bool = False):
    """``image(X + u(X))`` sampled on ``grid`` (u in mm, LPS, ``grid.shape + (3,)``).

    ``order=1`` uses the numba trilinear kernel (clamped border); ``order=3`` uses cubic
    B-splines (``scipy.ndimage.map_coordinates``, for making test data). With
    ``return_valid`` (trilinear only) also returns the uint8 map of samples inside the image.
    """
    grid.check_array(image, "image")
    grid.check_array(u, "displacement", vector=True)
    u_lat = u if np.allclose(grid.direction, np.eye(3)) else grid.vector_to_lattice(u)
    if order == 1:
        dt = np.result_type(image.dtype, np.float32)
        out = np.empty(grid.shape, dtype=dt)
        valid = np.empty(grid.shape, dtype=np.uint8)
        _k.warp_trilinear(np.ascontiguousarray(image, dtype=dt),
                          np.ascontiguousarray(u_lat, dtype=dt), *map(float, grid.spacing),
                          out, valid)
        return (out, valid) if return_valid else out
    k, j, i = np.meshgrid(*(np.arange(n, dtype=np.float64) for n in grid.shape), indexing="ij")
    sx, sy, sz = grid.spacing
    coords = np.stack([k + u_lat[..., 2] / sz, j + u_lat[..., 1] / sy, i + u_lat[..., 0] / sx])
    return ndimage.map_coordinates(image.astype(np.float64), coords, order=order,
                                   mode="nearest").astype(image.dtype)
