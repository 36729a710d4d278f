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


def test_harmonic_continuation_is_smooth_where_the_nearest_copy_jumps():
    """Two boxes moving apart (+5 / −5 mm): the nearest-voxel copy jumps by 10 mm across the
    plane midway between them (gradient 10 mm / 1 voxel = 2 per mm, a map that folds); the
    harmonic continuation stays between the two values (maximum principle), keeps the
    boxes' values and spreads the change over the 20 mm gap (gradient ≈ 10 / 20 = 0.5)."""
    from voxlung.lattice import nearest_fill as _extend
    from voxlung.phantom.phantom import _continue_harmonic

    shape, h = (12, 12, 40), 1.0
    mask = np.zeros(shape, bool)
    mask[3:9, 3:9, 4:10] = True
    mask[3:9, 3:9, 30:36] = True
    v = np.zeros(shape)
    v[..., :20] = 5.0
    v[..., 20:] = -5.0
    v = np.where(mask, v, 0.0)
    near = _extend(v, mask)
    smooth = _continue_harmonic(v, mask, (h, h, h), np.ones(shape, bool))
    assert np.max(np.abs(np.diff(near, axis=2))) == 10.0
    assert np.array_equal(smooth[mask], v[mask])
    assert smooth.min() >= -5.0 - 1e-9 and smooth.max() <= 5.0 + 1e-9
    g = np.max(np.abs(np.diff(smooth, axis=2)))
    assert g < 0.8, g
    # vector fields continue component by component
    both = _continue_harmonic(np.stack([v, -v], -1), mask, (h, h, h), np.ones(shape, bool))
    np.testing.assert_allclose(both[..., 0], smooth, atol=1e-9)
    np.testing.assert_allclose(both[..., 1], -smooth, atol=1e-9)


def test_mechanical_phantom_builds_and_its_inverse_map_round_trips():
    """`make_phantom(motion="mechanical")` used to fail inside AnalyticMotion.invert (164
    points of the "quick" phantom did not converge; 10 on this 5 mm one): the lung field,
    continued outside the lungs by a nearest-voxel copy, folded there, and the soft apex
    stretches (det J ≈ 2) beyond what the fixed-point iteration converges on. Built here
    at 5 mm with the solve on the same lattice; the inverse of the lung map must send every
    lung voxel's image X + U(X) back to X (an independent check: the forward map is the
    truth field at the voxel centres), and the inhaled lungs are larger and darker."""
    from voxlung.phantom import make_phantom
    from voxlung.phantom.motion import AnalyticMotion
    from voxlung.phantom.phantom import _mechanical_lung_field

    ph = make_phantom("tiny", motion="mechanical", mechanical_refine=1)
    g, lungs = ph.grid, ph.masks["lungs"]
    U = ph.displacement(0)  # end-inhale, amplitude 1
    assert abs(np.linalg.norm(U, axis=-1).max() - 15.0) < 1.5  # block-averaged 15 mm peak
    fn = _mechanical_lung_field(U, lungs, g)
    X = g.voxel_centres()[lungs]
    y = X + U[lungs]
    Xi = AnalyticMotion.invert(fn, y, 1.0)
    assert np.max(np.abs(Xi + fn(Xi) - y)) < 1e-4      # the residual the build relies on
    assert np.max(np.abs(Xi - X)) < 1e-3               # and the map is one-to-one there
    inhale, exhale = ph.lung_masks_phase[0], ph.lung_masks_phase[ph.reference_phase]
    assert inhale.sum() > 1.05 * exhale.sum()
    assert np.mean(ph.ct[0][exhale & inhale]) < np.mean(ph.ct[5][exhale & inhale]) - 10.0
