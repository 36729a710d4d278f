"""The synthetic 4DCT phantom: shapes, labels, materials and an exact, physical motion truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.phantom import N_LANDMARKS, lung_shape_masks, make_phantom
from voxlung.phantom.motion import breathing_amplitude


@pytest.fixture(scope="module")
def ph():
    return make_phantom("quick", seed=0)


def _interp(field, grid, X):
    """Trilinear samples of a vector field at world points (reference implementation)."""
    idx = grid.index_from_world(X)
    coords = [idx[:, 2], idx[:, 1], idx[:, 0]]
    return np.stack([ndimage.map_coordinates(field[..., c], coords, order=1)
                     for c in range(3)], axis=-1)


# ------------------------------------------------------------------ API and determinism
def test_public_attributes_have_the_documented_shapes(ph):
    g = ph.grid
    assert np.allclose(g.spacing, 2.5) and g.size < 1_000_000
    assert len(ph.ct) == 10 and all(c.shape == g.shape and c.dtype == np.float32 for c in ph.ct)
    assert ph.reference_phase == 5
    assert ph.landmarks.shape == (10, N_LANDMARKS, 3) == (10, 300, 3)
    assert ph.E.shape == ph.density.shape == g.shape
    for key in ("lungs", "lung_left", "lung_right", "apex", "hilum", "tumour", "body"):
        assert ph.masks[key].shape == g.shape and ph.masks[key].dtype == bool
    for name in ("body", "bone", "lung_left", "lung_right", "airway", "vessel", "tumour"):
        assert ph.labels.mask(name).any(), name
    assert ph.displacement(0).shape == g.shape + (3,)
    assert np.max(np.abs(ph.displacement(ph.reference_phase))) == 0.0


def test_same_seed_same_phantom_other_seed_other_phantom(ph):
    again = make_phantom("quick", seed=0)
    for a, b in zip(ph.ct, again.ct, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ph.landmarks, again.landmarks)
    np.testing.assert_array_equal(ph.E, again.E)
    np.testing.assert_array_equal(ph.displacement(0), again.displacement(0))
    other = make_phantom("quick", seed=1)
    assert not np.array_equal(other.ct[0], ph.ct[0])
    assert not np.array_equal(other.landmarks, ph.landmarks)
    assert not np.array_equal(other.masks["tumour"], ph.masks["tumour"])


def test_bad_arguments_are_named_errors(ph):
    with pytest.raises(InputError, match="size"):
        make_phantom("medium")
    with pytest.raises(InputError, match="motion"):
        make_phantom("quick", motion="random")
    with pytest.raises(InputError, match="phase"):
        ph.displacement(10)


# ------------------------------------------------------------------ anatomy and labels
def test_two_separate_lungs_right_larger_inside_the_image(ph):
    m = ph.masks
    assert not np.any(m["lung_left"] & m["lung_right"])
    np.testing.assert_array_equal(m["lungs"], m["lung_left"] | m["lung_right"])
    for side in ("lung_left", "lung_right"):
        assert ndimage.label(m[side])[1] == 1, f"{side} is not one connected piece"
    assert ndimage.label(m["lungs"])[1] == 2
    assert m["lung_right"].sum() > 1.1 * m["lung_left"].sum()
    vol_l = m["lungs"].sum() * ph.grid.voxel_volume / 1e6
    assert 1.5 < vol_l < 6.0
    border = np.ones(ph.grid.shape, bool)
    border[1:-1, 1:-1, 1:-1] = False
    assert not np.any(m["lungs"] & border)
    x = ph.grid.voxel_centres()[..., 0]
    assert np.all(x[m["lung_left"]] > 0) and np.all(x[m["lung_right"]] < 0)  # LPS: +x = left


def test_regions_and_labels_are_consistent(ph):
    m, lab = ph.masks, ph.labels
    for sub in ("apex", "hilum", "tumour", "vessel"):
        assert not np.any(m[sub] & ~m["lungs"]), f"{sub} leaves the lungs"
    for side in ("lung_left", "lung_right"):
        assert np.any(m["apex"] & m[side]) and np.any(m["hilum"] & m[side])
        assert not np.any(lab.mask(side) & ~m[side])
    inner = lab.mask("lung_left", "lung_right", "vessel", "tumour") | (lab.mask("airway")
                                                                         & m["lungs"])
    np.testing.assert_array_equal(inner, m["lungs"])
    assert np.all(lab.mask("tumour") == m["tumour"]) and m["tumour"].sum() > 50
    assert np.all(m["tumour"] <= m["lung_right"])
    z = ph.grid.voxel_centres()[..., 2]
    assert z[m["apex"]].min() > z[m["lungs"]].max() - 30.0
    np.testing.assert_array_equal(ph.regions.mask("apex"), m["apex"] & ~m["hilum"])


def test_lung_shape_masks_match_the_phantom_and_fit_any_grid(ph):
    same = lung_shape_masks(ph.grid)
    for key in ("lungs", "lung_left", "lung_right", "apex", "hilum"):
        np.testing.assert_array_equal(same[key], ph.masks[key])
    g = VoxelGrid((30, 24, 40), (3.0, 4.0, 5.0), origin=(10.0, -5.0, 100.0))
    m = lung_shape_masks(g)
    frac = ph.masks["lungs"].mean()
    assert abs(m["lungs"].mean() - frac) < 0.15 * frac
    assert ndimage.label(m["lungs"])[1] == 2
    assert np.all(m["apex"] <= m["lungs"]) and np.all(m["hilum"] <= m["lungs"])
    assert m["hilum"].any() and m["apex"].any()


def test_ct_values_are_those_of_the_tissues(ph):
    ref = ph.ct[ph.reference_phase]
    lab = ph.labels
    assert -880 < np.median(ref[lab.mask("lung_left", "lung_right")]) < -700
    assert np.median(ref[lab.mask("bone")]) > 300
    assert np.median(ref[~ph.masks["body"]]) < -950
    assert -100 < np.median(ref[lab.mask("tumour")]) < 100
    noise = ref - ph.hu_clean
    assert 10.0 < noise.std() < 20.0


# ------------------------------------------------------------------ material truth
def test_E_rises_from_apex_to_base_with_a_stiff_tumour(ph):
    m, E = ph.masks, ph.E
    paren = ph.labels.mask("lung_left", "lung_right")
    assert 500.0 <= E[m["lungs"]].mean() <= 1100.0
    assert np.median(E[m["apex"] & paren]) < 60.0
    z = ph.grid.voxel_centres()[..., 2]
    low = paren & (z < np.percentile(z[paren], 5))
    assert 1500.0 < np.median(E[low]) < 6000.0
    tum = m["tumour"]
    ring = ndimage.binary_dilation(tum, iterations=2) & ~tum & paren
    ratio = np.median(E[tum]) / np.median(E[ring])
    assert 14.0 < ratio < 28.0
    assert np.all(E[m["lungs"]] > 0) and np.all(np.isfinite(E))
    assert 150.0 < np.median(ph.density[paren]) < 300.0


# ------------------------------------------------------------------ motion truth
def test_breathing_amplitude_is_one_at_inhale_zero_at_exhale():
    a = breathing_amplitude(np.arange(10))
    assert a[0] == 1.0 and a[5] == 0.0
    assert np.all(np.diff(a[:6]) < 0) and np.all(np.diff(a[5:]) > 0)


def test_motion_sizes_are_physiological_and_the_lung_slides(ph):
    u = ph.displacement(0)
    m = ph.masks
    paren = m["lungs"]
    assert 10.0 <= -u[..., 2][paren].min() <= 20.0  # diaphragm-driven SI at the base
    assert np.abs(u[..., 2][m["apex"]]).max() < 3.0  # fading towards the apex
    lateral = np.abs(u[..., 0][paren]).max()
    anterior = -u[..., 1][paren].min()
    assert 3.0 <= lateral <= 5.5 and 3.0 <= anterior <= 5.5  # rib-driven expansion
    assert np.abs(u[..., 2][m["bone"]]).max() < 1.0  # the chest wall barely moves
    # sliding: across the lateral pleura at mid-lower height the SI motion jumps
    shell = ndimage.binary_dilation(paren, iterations=2) & ~paren & ph.labels.mask("body")
    z = ph.grid.voxel_centres()[..., 2]
    band = (z > -40) & (z < 0)
    inside = ndimage.binary_erosion(paren, iterations=1) ^ ndimage.binary_erosion(paren,
                                                                                iterations=3)
    assert np.median(-u[..., 2][inside & band]) - np.median(-u[..., 2][shell & band]) > 3.0


def test_truth_is_invertible_min_det_J_positive(ph):
    """Both pieces of the motion (lungs, outside) are one-to-one at the largest amplitude."""
    for region in ("lungs", "wall"):
        J = ph.jacobian_determinant(0, region)
        assert J.min() > 0.5, region
    J = ph.jacobian_determinant(0, "lungs")[ph.masks["lungs"]]
    assert 1.02 < J.mean() < 1.3  # the lung inflates


def test_lung_mass_is_preserved_and_volume_follows_J(ph):
    """HU + 1000 is the lung's density: its integral over the moved lungs does not change."""
    ref = ph.reference_phase
    mass_ref = np.sum(ph.ct[ref][ph.lung_masks_phase[ref]] + 1000.0, dtype=np.float64)
    vol_ref = ph.lung_masks_phase[ref].sum()
    J = ph.jacobian_determinant(0, "lungs")[ph.masks["lungs"]]
    for p in range(10):
        lp = ph.lung_masks_phase[p]
        mass = np.sum(ph.ct[p][lp] + 1000.0, dtype=np.float64)
        assert abs(mass / mass_ref - 1.0) < 0.005, p
    growth = ph.lung_masks_phase[0].sum() / vol_ref
    assert abs(growth - J.mean()) < 0.01
    paren0 = np.median(ph.ct[0][ph.lung_masks_phase[0]])
    assert paren0 < np.median(ph.ct[ref][ph.lung_masks_phase[ref]]) - 15.0  # inhale is darker


def test_landmarks_move_as_X_plus_u_of_X(ph):
    X = ph.landmarks[ph.reference_phase]
    assert ph.masks["lungs"][tuple(np.rint(ph.grid.index_from_world(X)).astype(int)[:, ::-1].T)
                             ].all()
    assert (X[:, 0] > 0).sum() >= 80 and (X[:, 0] < 0).sum() >= 80  # both lungs
    d = np.linalg.norm(X[:, None] - X[None], axis=-1) + np.eye(len(X)) * 1e9
    assert d.min() > 2.0  # spread, no duplicates
    for p in (0, 2, 8):
        moved = X + _interp(ph.displacement(p), ph.grid, X)
        np.testing.assert_allclose(moved, ph.landmarks[p], atol=0.02)
    # the first landmarks are vessel bifurcations: bright in every phase where they moved to
    for p in (0, 5):
        idx = ph.grid.index_from_world(ph.landmarks[p][:100])
        hu = ndimage.map_coordinates(ph.ct[p], [idx[:, 2], idx[:, 1], idx[:, 0]], order=1)
        assert np.median(hu) > -700.0


def test_invert_returns_converged_points_or_raises_with_count_and_residual():
    """AnalyticMotion.invert used to return unconverged points silently."""
    from voxlung.errors import ConvergenceError
    from voxlung.phantom.motion import AnalyticMotion

    m = AnalyticMotion()
    y = np.array([[10.0, 20.0, -40.0], [-50.0, 0.0, -80.0], [30.0, -10.0, 60.0]])
    X = AnalyticMotion.invert(m.lung_field, y, 1.0)
    assert np.max(np.abs(X + m.lung_field(X) - y)) < 1e-4
    with pytest.raises(ConvergenceError, match=r"3 of 3 points did not converge in 30 "
                       r"iterations \(largest residual .* mm > tol 0.0001 mm"):
        AnalyticMotion.invert(lambda p: -3.0 * p, y, 1.0)  # not a contraction: diverges
    with pytest.raises(ConvergenceError, match=r"1 of 3 points .* 1 not finite"):
        AnalyticMotion.invert(m.lung_field, np.where([[0], [1], [0]], np.nan, y), 1.0)
    with pytest.raises(ConvergenceError, match="in 1 iterations"):
        AnalyticMotion.invert(m.lung_field, y, 1.0, max_iter=1, newton_iter=0)
    # Newton finishes what one fixed-point iteration leaves
    X1 = AnalyticMotion.invert(m.lung_field, y, 1.0, max_iter=1)
    assert np.max(np.abs(X1 + m.lung_field(X1) - y)) < 1e-4


def test_invert_finishes_a_stretching_map_by_newton():
    """A field that stretches (U = 0.97 X: contraction factor 0.97, as at the mechanical
    truth's soft apex) leaves the fixed-point iteration far from converged after 30
    iterations (0.97^30 ≈ 0.4 of the start error); Newton then solves it exactly
    (X = y / 1.97). An orientation-reversing map (U = −3 X, det(I + ∇U) = −8) is refused
    although it has a linear inverse."""
    from voxlung.errors import ConvergenceError
    from voxlung.phantom.motion import AnalyticMotion

    y = np.array([[10.0, 20.0, -40.0], [-50.0, 0.0, -80.0]])
    with pytest.raises(ConvergenceError):
        AnalyticMotion.invert(lambda p: 0.97 * p, y, 1.0, newton_iter=0)
    X = AnalyticMotion.invert(lambda p: 0.97 * p, y, 1.0)
    np.testing.assert_allclose(X, y / 1.97, atol=1e-6)
    with pytest.raises(ConvergenceError, match="orientation"):
        AnalyticMotion.invert(lambda p: -3.0 * p, y, 1.0)
