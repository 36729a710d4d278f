"""A synthetic fusion problem with a known truth (tests, benchmarks, notebooks)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from voxlung.grid import VoxelGrid

__all__ = ["FusionCase", "make_fusion_case"]


@dataclass(frozen=True, eq=False)
class FusionCase:
    """A synthetic fusion problem with a known truth (tests, benchmarks, notebooks).

    ``u_model = truth + bias`` (a smooth model error), ``u_dir = truth + noise`` (white,
    σ = ``noise_mm`` per component); fields in mm, ``grid.shape + (3,)``.
    """

    grid: VoxelGrid
    truth: np.ndarray = field(repr=False)
    u_model: np.ndarray = field(repr=False)
    u_dir: np.ndarray = field(repr=False)
    noise_mm: float


def make_fusion_case(shape=(32, 32, 32), spacing=(1.0, 1.0, 1.0), *, noise_mm: float = 1.0,
                     bias_mm: float = 2.0, motion_mm: float = 8.0, seed: int = 0,
                     dtype=np.float64) -> FusionCase:
    """Build a :class:`FusionCase`: a smooth breathing-like truth (largest along z, SI), a
    smooth bias of amplitude ``bias_mm`` (mm) and white noise ``noise_mm`` (mm)."""
    grid = VoxelGrid(tuple(shape), spacing=spacing)
    rng = np.random.default_rng(seed)
    z, y, x = (np.linspace(0.0, 1.0, n)[s] for n, s in
               zip(grid.shape, (np.s_[:, None, None], np.s_[None, :, None],
                                np.s_[None, None, :]), strict=True))
    truth = np.empty(grid.shape + (3,), dtype=dtype)
    truth[..., 2] = motion_mm * (1 - z) ** 2 * (0.8 + 0.2 * np.cos(np.pi * x) * np.cos(np.pi * y))
    truth[..., 1] = 0.3 * motion_mm * np.sin(np.pi * y) * (0.5 + 0.5 * z)
    truth[..., 0] = 0.2 * motion_mm * np.sin(2 * np.pi * x) * np.sin(np.pi * z)
    bias = np.empty_like(truth)
    for c in range(3):
        ph = rng.uniform(0, 2 * np.pi, 3)
        bias[..., c] = bias_mm * (np.cos(np.pi * x + ph[0]) * np.cos(1.5 * np.pi * y + ph[1])
                                  * np.cos(np.pi * z + ph[2]))
    u_model = truth + bias
    u_dir = truth + rng.normal(0.0, noise_mm, truth.shape).astype(dtype)
    return FusionCase(grid=grid, truth=truth, u_model=u_model, u_dir=u_dir,
                      noise_mm=float(noise_mm))
