"""Benchmark problems without closed-form answers: one factory each.

* :func:`random_modulus_cube`: the solver benchmark — an ``n³`` cube of voxels
  with log-uniform random E (seeded), clamped bottom and an axial compression
  of the top (the micro-FE "axial test"), as used by ParOSol-type solvers.
* :func:`ct_lung_problem`: a real lung geometry from a chest CT (both lungs
  segmented), apex and hilum anchored, pleural pressure, for iteration counts
  and timing at realistic size.
* :func:`lung_pair_problem`: two ellipsoidal "lungs" in a small box — two
  components, a curved boundary, heterogeneous E — the cheap stand-in of the lung
  cases in tests and the benchmarks' quick mode.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from voxlung.grid import VoxelGrid
from voxlung.mechanics.analytic import box_grid
from voxlung.mechanics.constraints import Dirichlet
from voxlung.mechanics.problem import MechanicsProblem

__all__ = ["random_modulus_cube", "ct_lung_problem", "lung_pair_problem"]


def random_modulus_cube(n: int, *, seed: int = 0, E_min: float = 200.0, E_max: float = 80e3,
                        nu: float = 0.35, spacing=(1.0, 1.0, 1.0), strain: float = -0.01
                        ) -> MechanicsProblem:
    """``n³`` voxels, E log-uniform in ``[E_min, E_max]`` Pa (seeded), axial test.

    Parameters
    ----------
    n : int
        Voxels per edge.
    spacing : (hx, hy, hz), mm
    strain : float
        Prescribed axial strain of the top face (negative = compression).

    Bottom nodes (z = 0) clamped; top nodes (z = H) displaced by ``strain · H`` along z and
    held laterally — the constrained axial test of ParOSol-type micro-FE solvers, so both
    solve the same problem.
    """
    rng = np.random.default_rng(seed)
    shape = (n, n, n)
    E = np.exp(rng.uniform(np.log(E_min), np.log(E_max), shape))
    H = n * float(np.asarray(spacing, dtype=np.float64).reshape(-1)[-1])
    return MechanicsProblem(box_grid(shape, spacing), np.ones(shape, bool), E, nu=nu,
                            fixed_nodes=(Dirichlet.clamp("-z"),
                                         Dirichlet("+z", "xyz", (0.0, 0.0, strain * H))))


def ct_lung_problem(path: str | Path, *, seed: int = 0, E_min: float = 200.0,
                    E_max: float = 80e3, nu: float = 0.35, pleural_pressure: float = -100.0,
                    downsample: int = 1) -> tuple[MechanicsProblem, VoxelGrid]:
    """Lungs of a chest CT (:func:`voxlung.segment.segment_lungs`: airways removed, vessels
    filled), anchored at the apex and hilum regions, log-uniform random E (as the cube
    benchmark), pleural pressure (Pa). ``downsample`` > 1 block-averages the CT first."""
    from voxlung.io import read_image
    from voxlung.segment import segment_lungs

    hu, grid = read_image(path)
    if downsample > 1:
        f = int(downsample)
        shape = tuple(n // f for n in hu.shape)
        hu = hu[:shape[0] * f, :shape[1] * f, :shape[2] * f].reshape(
            shape[0], f, shape[1], f, shape[2], f).mean(axis=(1, 3, 5))
        g = grid.downsample(f)
        grid = VoxelGrid(shape, g.spacing, g.origin, g.direction)
    seg = segment_lungs(hu, grid)
    mask = seg.masks["lungs"]
    anchors = (seg.masks["apex"] | seg.masks["hilum"]) & mask
    rng = np.random.default_rng(seed)
    E = np.where(mask, np.exp(rng.uniform(np.log(E_min), np.log(E_max), mask.shape)), 0.0)
    return MechanicsProblem(grid, mask, E, nu=nu, anchors=anchors,
                            pleural_pressure=pleural_pressure), grid


def lung_pair_problem(shape=(16, 20, 28), *, spacing=(2.0, 2.0, 2.0), z_semi: float = 0.45,
                      anchor_slices: int = 1, E_min: float = 300.0, E_max: float = 30e3,
                      seed: int = 0, nu: float = 0.35, pleural_pressure: float = -100.0,
                      **problem_options) -> MechanicsProblem:
    """Two ellipsoids side by side along x in a box of ``shape`` voxels (z, y, x), anchored
    on their top ``anchor_slices`` slices, E log-uniform in ``[E_min, E_max]`` Pa per voxel
    (seeded), pleural pressure (Pa).

    The ellipsoids are centred at x = 0.27 and 0.73 of the box, with semi-axes 0.22, 0.42
    and ``z_semi`` of its extent (about 30 % of the box active at the default size).
    ``spacing`` ``(hx, hy, hz)`` mm (anisotropic voxels: e.g. ``(1, 1, 2)``);
    ``problem_options``: further :class:`MechanicsProblem` fields (chest-wall springs...).
    """
    nz, ny, nx = (int(n) for n in shape)
    z, y, x = np.meshgrid((np.arange(nz) + 0.5) / nz, (np.arange(ny) + 0.5) / ny,
                          (np.arange(nx) + 0.5) / nx, indexing="ij")
    mask = np.zeros((nz, ny, nx), bool)
    for cx in (0.27, 0.73):
        mask |= ((x - cx) / 0.22) ** 2 + ((y - 0.5) / 0.42) ** 2 + ((z - 0.5) / z_semi) ** 2 <= 1
    top = np.nonzero(mask.any(axis=(1, 2)))[0].max()
    anchors = np.zeros_like(mask)
    lo = top + 1 - int(anchor_slices)
    anchors[lo:top + 1] = mask[lo:top + 1]
    rng = np.random.default_rng(seed)
    E = np.where(mask, np.exp(rng.uniform(np.log(E_min), np.log(E_max), mask.shape)), 0.0)
    return MechanicsProblem(box_grid(mask.shape, spacing), mask, E, nu=nu, anchors=anchors,
                            pleural_pressure=pleural_pressure, **problem_options)
