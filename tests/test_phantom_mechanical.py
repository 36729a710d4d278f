"""Mechanical-truth mode: the motion comes from voxlung's forward solve on the phantom lungs."""

from __future__ import annotations

import numpy as np

from voxlung.grid import VoxelGrid
from voxlung.phantom import lung_shape_masks
from voxlung.phantom.mechanical import mechanical_motion, refined_grid


def test_refined_grid_covers_the_same_box():
    g = VoxelGrid((4, 5, 6), (2.0, 2.0, 3.0), origin=(1.0, 2.0, 3.0))
    f = refined_grid(g, 2)
    assert f.shape == (8, 10, 12)
    lo_c, hi_c = g.world_from_index([-0.5] * 3), g.world_from_index([5.5, 4.5, 3.5])
    np.testing.assert_allclose(f.world_from_index([-0.5] * 3), lo_c)
    np.testing.assert_allclose(f.world_from_index([11.5, 9.5, 7.5]), hi_c)


def test_pleural_pressure_drop_inflates_the_lungs_with_the_requested_peak():
    """A coarse (6.5 mm) phantom-shaped problem: zero motion outside the lungs and at the hilum
    anchors, the requested peak, an inflating (det J > 1 on average) one-to-one map."""
    g = VoxelGrid((30, 29, 40), 6.5, origin=(-126.75, -91.0, -97.5))
    m = lung_shape_masks(g)
    E = np.where(m["lungs"], 800.0, 1e4)
    truth = mechanical_motion(g, E, refine=1, peak_mm=12.0)
    U = truth.U
    assert U.shape == g.shape + (3,) and np.all(np.isfinite(U))
    assert np.max(np.abs(U[~m["lungs"]])) == 0.0
    mag = np.linalg.norm(U, axis=-1)
    assert abs(mag.max() - 12.0) < 1e-9
    assert np.median(mag[m["hilum"]]) < 0.2 * np.median(mag[m["lungs"]])
    assert truth.pleural_pressure_pa < 0.0
    lungs = m["lungs"]
    G = np.stack([np.stack(np.gradient(U[..., c], *g.spacing_zyx)[::-1], axis=-1)
                  for c in range(3)], axis=-2)
    J = np.linalg.det(np.eye(3) + G)[lungs & np.roll(lungs, 1, 0) & np.roll(lungs, -1, 0)
                                      & np.roll(lungs, 1, 2) & np.roll(lungs, -1, 2)
                                      & np.roll(lungs, 1, 1) & np.roll(lungs, -1, 1)]
    assert J.min() > 0.0 and J.mean() > 1.0
