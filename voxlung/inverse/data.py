"""What the target displacement says: its noise level, and a misfit weight relative to its size."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from voxlung.errors import InputError

__all__ = ["noise_level", "relative_weight"]


def noise_level(u, mask) -> float:
    """Noise level of a displacement field (mm): the robust spread of its discrete Laplacian.

    White noise of standard deviation σ per component gives a 7-point Laplacian of standard
    deviation ``√42 σ``; a smooth field contributes little. Returns
    ``1.4826 · MAD(Δu) / √42`` over the voxels whose 6 neighbours are all in ``mask``, pooled
    over the components (0 when no voxel qualifies).
    """
    u = np.asarray(u, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    inner = ndimage.binary_erosion(m, border_value=0)
    if not inner.any():
        return 0.0
    lap = -6.0 * u
    for ax in range(3):
        lap = lap + np.roll(u, 1, axis=ax) + np.roll(u, -1, axis=ax)
    v = lap[inner].ravel()
    mad = np.median(np.abs(v - np.median(v)))
    return float(1.4826 * mad / np.sqrt(42.0))


def relative_weight(u_target, weight, *, floor_mm: float = 1.0) -> np.ndarray:
    """A misfit weight that fits every voxel's motion relative to its size:
    ``weight / max(|d|, floor_mm)``.

    The plain misfit is dominated by the voxels that move most (the soft apex moves far
    more than the stiff base under a pleural pressure); dividing by ``|d|`` makes the small
    motions of stiff tissue count too. ``floor_mm`` (mm) keeps nearly still voxels, whose
    ``|d|`` is mostly noise, from taking over: use at least twice the displacement noise.

    Parameters
    ----------
    u_target : ndarray ``grid.shape + (3,)``, mm
    weight : ndarray ``grid.shape`` (bool or float), e.g. the mask or a confidence map
    floor_mm : float
        > 0, mm.
    """
    if not (np.isfinite(floor_mm) and floor_mm > 0):
        raise InputError(f"floor_mm must be > 0 mm, got {floor_mm!r}")
    mag = np.linalg.norm(np.nan_to_num(np.asarray(u_target, dtype=np.float64)), axis=-1)
    return np.asarray(weight, dtype=np.float64) / np.maximum(mag, float(floor_mm))
