"""The phantom's "mechanical truth": motion from voxlung's own forward solve.

:func:`mechanical_motion` solves linear elasticity on the phantom lungs with the phantom's E, on a
``refine``-times finer lattice (the same analytic lung shape rasterised finer), loaded by a drop
of pleural pressure (inhalation) with the hilum anchored and an optional chest-wall support, and
block-averages the displacement back onto the phantom grid. The pressure is scaled so that the
largest displacement is ``peak_mm`` (linearity makes this exact); the scaled pressure is
returned with the field.

**Inverse-crime risk.** A motion made by the same kind of discretisation (hex8 voxels, the same
E parameterisation, the same loads) that an inverse method then inverts flatters that method:
errors of the model cancel. The finer lattice reduces, but does not remove, that risk. Use this
mode to test that an inverse method *can* recover a known E, and the independent analytic mode
(:mod:`voxlung.phantom.motion`) for accuracy claims about registration or validation.

Outside the lungs the motion is zero (a rigid chest wall; the lungs slide freely along it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.lattice import block_mean
from voxlung.phantom.anatomy import lung_shape_masks

__all__ = ["mechanical_motion", "MechanicalTruth", "refined_grid", "SCENE_PHYSICS"]

#: the physics of the inclusions truth (``make_phantom(E_truth="inclusions")``), which the
#: mechanical demo scene (:data:`voxlung.scene.demo.MECHANICAL_SCENE_TOML`) declares for its
#: chain: apex and hilum anchored, a uniform pleural pressure on every exposed lung face, no
#: chest-wall springs (``support_stiffness`` None), no gravity, Poisson's ratio 0.35
SCENE_PHYSICS = {"anchors": ("apex", "hilum"), "support_stiffness": None, "nu": 0.35}


@dataclass
class MechanicalTruth:
    """``U``: displacement at full inhale on the phantom grid (mm, LPS, ``grid.shape + (3,)``);
    ``pleural_pressure_pa``: the pressure change that produces it; ``fine_grid``; ``info``."""

    U: np.ndarray
    pleural_pressure_pa: float
    fine_grid: VoxelGrid
    info: dict


def refined_grid(grid: VoxelGrid, refine: int) -> VoxelGrid:
    """The lattice of r³ sub-voxels per voxel (``r = refine``) covering the same box."""
    r = int(refine)
    first = grid.world_from_index(np.full(3, -0.5 + 0.5 / r))
    return VoxelGrid(tuple(n * r for n in grid.shape), grid.spacing / r, first, grid.direction)


def mechanical_motion(grid: VoxelGrid, E: np.ndarray, *, refine: int = 2, peak_mm: float = 15.0,
                      nu: float = 0.3, support_stiffness: float | None = 0.5,
                      rtol: float = 1e-6,
                      anchors: tuple[str, ...] = ("hilum",)) -> MechanicalTruth:
    """Full-inhale motion of the phantom lungs from voxlung's forward solve.

    Parameters
    ----------
    grid : VoxelGrid
        The phantom grid (its lungs are :func:`lung_shape_masks` of it).
    E : ndarray, Pa
        Young's modulus on ``grid`` (repeated onto the sub-voxels).
    refine : int
        Sub-voxels per voxel and axis for the solve (2 = "2× finer").
    peak_mm : float
        Largest displacement magnitude of the result, mm.
    nu : float
        Poisson's ratio.
    support_stiffness : float or None
        Chest-wall springs on the pleural faces, Pa/mm (None: hilum anchors only).
    rtol : float
        Relative residual of the solve.
    anchors : tuple of str
        The clamped regions of :func:`lung_shape_masks` on the fine lattice (``"apex"``,
        ``"hilum"``).
    """
    from voxlung.mechanics import solve_static

    if refine < 1 or int(refine) != refine:
        raise InputError(f"refine must be a positive integer, got {refine}")
    if not (np.isfinite(peak_mm) and peak_mm > 0):
        raise InputError(f"peak_mm must be > 0 mm, got {peak_mm}")
    r = int(refine)
    fine = refined_grid(grid, r)
    m = lung_shape_masks(fine)
    lungs = m["lungs"]
    E_f = np.repeat(np.repeat(np.repeat(np.asarray(E, float), r, 0), r, 1), r, 2)
    E_f = np.where(lungs & (E_f > 0), E_f, 1.0e3)
    p0 = -100.0  # Pa: a drop of pleural pressure inflates the lungs
    unknown = [a for a in anchors if a not in ("apex", "hilum")]
    if unknown or not anchors:
        raise InputError(f"anchors must name 'apex' and/or 'hilum', got {list(anchors)!r}")
    held = np.zeros(fine.shape, dtype=bool)
    for a in anchors:
        held |= m[a]
    kwargs = {"nu": nu, "anchors": held, "pleural_pressure": p0, "rtol": rtol}
    if support_stiffness is not None:
        kwargs["support_stiffness"] = support_stiffness
    sol = solve_static(fine, lungs, E_f, **kwargs)
    u = np.asarray(sol.displacement, dtype=np.float64) * lungs[..., None]
    peak = float(np.sqrt(np.max(np.sum(u * u, axis=-1))))
    if not np.isfinite(peak) or peak == 0.0:
        raise InputError("the forward solve gave no motion; check E and the loads")
    scale = peak_mm / peak
    U = block_mean(u * scale, r)
    coarse_lungs = lung_shape_masks(grid)["lungs"]
    frac = block_mean(lungs.astype(float), r)
    U = np.where(coarse_lungs[..., None], U / np.maximum(frac, 1e-12)[..., None], 0.0)
    info = {"refine": r, "fine_shape": fine.shape, "solve_peak_mm_at_p0": peak,
            "p0_pa": p0, "support_stiffness_pa_per_mm": support_stiffness, "nu": nu,
            "anchors": list(anchors), "peak_mm": float(peak_mm),
            "pleural_pressure_pa": p0 * scale, "solver": sol.info.as_dict()}
    return MechanicalTruth(U, p0 * scale, fine, info)
