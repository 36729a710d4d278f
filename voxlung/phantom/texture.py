"""Registration pairs with known truth on real CT texture (:func:`real_texture_pair`).

A real chest CT is the *fixed* image; the phantom's analytic breathing model
(:mod:`voxlung.phantom.motion`), fitted to the CT's own lungs, moves it into a *moving* image:
diaphragm-driven SI motion fading to the apex, rib-driven LR/AP expansion, sliding of the lungs
along the chest wall, the abdomen following the diaphragm, mass-preserving lung intensities
(``HU_moving + 1000 = (HU_fixed + 1000) / J``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.lattice import nearest_fill
from voxlung.lattice import smoothstep as _smoothstep
from voxlung.phantom.motion import AnalyticMotion

__all__ = ["real_texture_pair", "FittedMotion"]


@dataclass(frozen=True)
class FittedMotion(AnalyticMotion):
    """The analytic motion fitted to a CT's lungs; the wall motion uses a diaphragm height map
    ``zd`` (mm) and footprint ``foot`` (0..1) measured on the CT's lattice columns."""

    grid: VoxelGrid | None = None
    zd_map: np.ndarray | None = None
    foot_map: np.ndarray | None = None

    def _columns(self, X):
        idx = self.grid.index_from_world(X)
        coords = [idx[..., 1].ravel(), idx[..., 0].ravel()]
        zd = ndimage.map_coordinates(self.zd_map, coords, order=1, mode="nearest")
        m = ndimage.map_coordinates(self.foot_map, coords, order=1, mode="nearest")
        return zd.reshape(X.shape[:-1]), m.reshape(X.shape[:-1])

    def wall_field(self, p) -> np.ndarray:
        p = np.asarray(p, dtype=np.float64)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        zd, m = self._columns(p)
        fd = self._t(zd) ** 1.6
        s = z - zd
        g = np.where(s < 0.0, np.exp(np.minimum(s, 0.0) / 70.0),
                     np.exp(-np.maximum(s, 0.0) / 60.0))
        ux, uy = self._rib_xy(x, y, self._t(z) ** 1.6)
        return np.stack([ux, uy, -self._D(x) * fd * m * g], axis=-1)


def fit_motion(grid: VoxelGrid, lungs: np.ndarray, P: np.ndarray, amplitude_mm: float,
                rng: np.random.Generator) -> FittedMotion:
    if abs(grid.direction[2, 2]) < 0.9:
        raise InputError("real_texture_pair needs axial slices (lattice k along the patient's "
                         "SI axis); resample the CT first")
    pl = P[lungs]
    lo, hi = pl.min(0), pl.max(0)
    # diaphragm height per lattice column: the lowest lung voxel, smoothed, with a footprint
    z = np.where(lungs, P[..., 2], np.inf)
    zmin = z.min(axis=0)
    has = np.isfinite(zmin)
    sig = 10.0 / grid.spacing[:2][::-1]
    w = ndimage.gaussian_filter(has.astype(float), sig)
    zs = ndimage.gaussian_filter(np.where(has, zmin, 0.0), sig) / np.maximum(w, 1e-6)
    zs = np.where(w > 1e-3, zs, lo[2])
    foot = _smoothstep(0.2, 0.8, w)
    r = rng.uniform(-1.0, 1.0, size=2)
    D = float(amplitude_mm)
    return FittedMotion(D_right=D * (1 + 0.05 * r[0]), D_left=0.85 * D * (1 + 0.05 * r[1]),
                        A_lr=0.27 * D, A_ap=0.3 * D, z_apex=float(hi[2]), z_base=float(lo[2]),
                        x_mid=float(0.5 * (lo[0] + hi[0])), x_half=float(0.5 * (hi[0] - lo[0])),
                        y_post=float(hi[1] + 20.0), y_depth=float(hi[1] - lo[1] + 40.0),
                        grid=grid, zd_map=zs, foot_map=foot)


def real_texture_pair(ct: np.ndarray, grid: VoxelGrid, *, seed: int = 0,
                      amplitude_mm: float = 15.0, lung_mask: np.ndarray | None = None):
    """Make a registration pair with known truth from a real CT.

    Parameters
    ----------
    ct : ndarray, shape ``grid.shape``
        Chest CT in HU (used as the fixed image).
    grid : VoxelGrid
        Its geometry (axial slices: lattice k along SI).
    seed : int
        Varies the motion amplitudes by ±5 %.
    amplitude_mm : float
        Diaphragm (SI) motion at the base of the right lung, mm (left: 85 %); rib-driven
        expansion is 0.27–0.3 × that at the chest wall.
    lung_mask : bool ndarray, optional
        The lungs; segmented with :func:`voxlung.segment.segment_lungs` when omitted.

    Returns
    -------
    fixed : float32 ``grid.shape``, HU — the CT itself
    moving : float32 ``grid.shape``, HU — the CT after the motion
    truth_u : float64 ``grid.shape + (3,)``, mm, LPS — maps fixed ``X`` to ``X + u(X)`` in the
        moving image (lung motion inside the lungs, wall motion outside: sliding at the pleura)
    lung_mask : bool ``grid.shape`` — the lungs of the fixed image
    """
    from voxlung.phantom.phantom import warp_clean

    ct = np.asarray(ct)
    if ct.shape != grid.shape:
        raise InputError(f"CT shape {ct.shape} does not match the grid {grid.shape}")
    if not (np.isfinite(amplitude_mm) and 0.0 < amplitude_mm <= 40.0):
        raise InputError(f"amplitude_mm must be in (0, 40] mm, got {amplitude_mm}")
    if lung_mask is None:
        from voxlung.segment import segment_lungs

        lung_mask = segment_lungs(ct, grid).masks["lungs"]
    lungs = np.asarray(lung_mask, dtype=bool)
    if lungs.shape != grid.shape or not lungs.any():
        raise InputError("lung_mask must be a non-empty boolean mask on the CT grid")
    P = grid.voxel_centres()
    rng = np.random.default_rng([int(seed), 7])
    model = fit_motion(grid, lungs, P, amplitude_mm, rng)
    U = np.where(lungs[..., None], model.lung_field(P), model.wall_field(P))
    hu = ct.astype(np.float32)
    lungs_f = lungs.astype(np.float32)

    def inside(X):
        idx = grid.index_from_world(X)
        v = ndimage.map_coordinates(lungs_f, [idx[..., 2].ravel(), idx[..., 1].ravel(),
                                              idx[..., 0].ravel()], order=1, mode="nearest")
        return v.reshape(X.shape[:-1]) >= 0.5

    d_out = ndimage.distance_transform_edt(~lungs, sampling=grid.spacing_zyx)
    d_in = ndimage.distance_transform_edt(lungs, sampling=grid.spacing_zyx)
    reach = float(np.sqrt(np.max(np.sum(U * U, axis=-1)))) + 2.0 * float(grid.spacing.max())
    moving, _ = warp_clean(grid, P, hu, lungs, nearest_fill(hu, lungs), nearest_fill(hu, ~lungs),
                            model.lung_field, model.wall_field, inside, 1.0, d_out, d_in, reach)
    return hu, moving.astype(np.float32), U, lungs
