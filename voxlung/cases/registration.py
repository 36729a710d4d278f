"""Registration problems with known answers (one factory each, shared by tests, benchmarks and
notebooks).

Each factory returns a :class:`SyntheticPair`: ``moving`` is a seeded texture and ``fixed`` is
that texture pulled back by the truth field, ``fixed(X) = moving(X + u(X))``, so ``u`` is
*exactly* the displacement that :func:`voxlung.register` should return (on the fixed grid,
mm, LPS, ``X ↦ X + u(X)``), without inverting any field.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from voxlung.grid import VoxelGrid
from voxlung.registration.warp import warp_image

__all__ = ["SyntheticPair", "textured_volume", "warp_image", "smooth_field_pair",
           "translation_pair", "sliding_blocks_pair"]


@dataclass
class SyntheticPair:
    """A fixed/moving pair with its truth displacement (``grid.shape + (3,)``, mm, LPS)."""

    fixed: np.ndarray
    moving: np.ndarray
    grid: VoxelGrid
    truth: np.ndarray
    mask: np.ndarray | None = None


def textured_volume(shape, *, seed: int = 0, sigma_vox: float = 1.5,
                    dtype=np.float32) -> np.ndarray:
    """Seeded band-limited random texture in [0, 1] (Gaussian-filtered white noise)."""
    rng = np.random.default_rng(seed)
    a = ndimage.gaussian_filter(rng.standard_normal(shape), sigma_vox, mode="wrap")
    a = (a - a.min()) / max(float(np.ptp(a)), 1e-12)
    return a.astype(dtype)


def smooth_field_pair(shape=(40, 40, 40), spacing=(1.0, 1.0, 1.0), *, amplitude_vox: float = 2.0,
                      seed: int = 0, dtype=np.float32) -> SyntheticPair:
    """Texture warped by a smooth sinusoidal field of peak ``amplitude_vox`` voxels per axis."""
    grid = VoxelGrid(shape, spacing)
    moving = textured_volume(shape, seed=seed, dtype=dtype)
    rng = np.random.default_rng(seed + 1)
    z, y, x = np.meshgrid(*(np.linspace(0, 1, n) for n in shape), indexing="ij")
    u = np.zeros(shape + (3,))
    for c in range(3):
        ph = rng.uniform(0, 2 * np.pi, 3)
        u[..., c] = (amplitude_vox * grid.spacing[c] * np.sin(np.pi * x + ph[0])
                     * np.sin(np.pi * y + ph[1]) * np.cos(np.pi * z + ph[2]))
    fixed = warp_image(moving, grid, u, order=3)
    return SyntheticPair(fixed, moving, grid, u.astype(dtype))


def translation_pair(shape=(32, 32, 32), spacing=(1.0, 1.0, 1.0), *, shift_mm=(0.4, -0.3, 0.25),
                     seed: int = 0, dtype=np.float32) -> SyntheticPair:
    """Texture shifted by a constant translation ``shift_mm`` (x, y, z), sub-voxel by default."""
    grid = VoxelGrid(shape, spacing)
    moving = textured_volume(shape, seed=seed, dtype=dtype)
    u = np.broadcast_to(np.asarray(shift_mm, dtype=np.float64), shape + (3,)).copy()
    fixed = warp_image(moving, grid, u, order=3)
    return SyntheticPair(fixed, moving, grid, u.astype(dtype))


def sliding_blocks_pair(shape=(32, 32, 32), spacing=(1.0, 1.0, 1.0), *, shift_vox: float = 1.5,
                        seed: int = 0, dtype=np.float32) -> SyntheticPair:
    """Two blocks sliding along each other: the half ``z < nz/2`` moves ``+shift`` along x, the
    other half ``-shift``. ``mask`` marks the first block (the interface is the plane between).
    """
    grid = VoxelGrid(shape, spacing)
    moving = textured_volume(shape, seed=seed, dtype=dtype)
    mask = np.zeros(shape, dtype=bool)
    mask[: shape[0] // 2] = True
    u = np.zeros(shape + (3,))
    u[..., 0] = np.where(mask, 1.0, -1.0) * shift_vox * grid.spacing[0]
    fixed = warp_image(moving, grid, u, order=3)
    return SyntheticPair(fixed, moving, grid, u.astype(dtype), mask)
