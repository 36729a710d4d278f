"""VoxelGrid: index ↔ world in LPS mm, with anisotropic spacing and oblique directions."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk

from voxlung.grid import LabelMap, VoxelGrid


def _oblique():
    a = 0.3
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return VoxelGrid((7, 8, 9), (0.97, 0.97, 2.5), (-250.0, -164.0, -164.5), R)


def test_index_world_round_trip():
    g = _oblique()
    idx = np.random.default_rng(0).uniform(0, 8, (50, 3))
    assert np.allclose(g.index_from_world(g.world_from_index(idx)), idx)


def test_world_from_index_matches_itk():
    g = _oblique()
    img = sitk.Image(9, 8, 7, sitk.sitkFloat32)
    g.apply_to_sitk(img)
    for idx in ([0, 0, 0], [3, 5, 6], [8, 7, 1]):
        assert np.allclose(g.world_from_index(idx), img.TransformIndexToPhysicalPoint(idx))
    assert VoxelGrid.from_sitk(img) == g


def test_vectors_rotate_with_direction():
    g = _oblique()
    v = np.array([1.0, 2.0, 3.0])
    assert np.allclose(g.vector_to_lattice(g.vector_to_world(v)), v)
    assert np.isclose(np.linalg.norm(g.vector_to_world(v)), np.linalg.norm(v))


def test_node_grid_and_crop_keep_world_positions():
    g = _oblique()
    ng = g.node_grid()
    assert ng.shape == (8, 9, 10)
    assert np.allclose(ng.world_from_index([0.5, 0.5, 0.5]), g.world_from_index([0, 0, 0]))
    c = g.crop((1, 2, 3), (5, 6, 7))
    assert np.allclose(c.world_from_index([0, 0, 0]), g.world_from_index([3, 2, 1]))


def test_downsample_covers_same_box():
    g = VoxelGrid((8, 8, 8), (1.0, 1.0, 2.0), (0.0, 0.0, 0.0))
    d = g.downsample(2)
    assert d.shape == (4, 4, 4) and np.allclose(d.spacing, (2.0, 2.0, 4.0))
    assert np.allclose(d.world_from_index([-0.5, -0.5, -0.5]), g.world_from_index([-0.5] * 3))


@pytest.mark.parametrize("kw, match", [
    (dict(shape=(0, 2, 2), spacing=1.0), "shape"),
    (dict(shape=(2, 2, 2), spacing=(1.0, -1.0, 1.0)), "spacing"),
    (dict(shape=(2, 2, 2), spacing=1.0, direction=np.ones((3, 3))), "orthonormal"),
    (dict(shape=(2, 2, 2), spacing=(1.0, np.nan, 1.0)), "finite"),
])
def test_bad_grids_raise(kw, match):
    with pytest.raises(ValueError, match=match):
        VoxelGrid(**kw)


def test_check_same_names_the_difference():
    g = _oblique()
    h = g.with_spacing_origin(spacing=(1.0, 1.0, 2.5))
    with pytest.raises(ValueError, match="spacing"):
        g.check_same(h, "moving image")


def test_label_map_masks_and_volume():
    g = VoxelGrid((4, 4, 4), (1.0, 2.0, 5.0))
    arr = np.zeros(g.shape, np.int16)
    arr[:2] = 1
    arr[2:, :1] = 2
    lm = LabelMap(arr, g, {"lung_left": 1, "lung_right": 2})
    assert lm.mask("lung_left").sum() == 32
    assert np.isclose(lm.volume_ml("lung_left", "lung_right"), (32 + 8) * 10 / 1000)
    with pytest.raises(KeyError, match="known labels"):
        lm.mask("tumour")


def test_equal_grids_hash_equal():
    """Equality is tolerant (origin within 1e-4 mm, spacing within rtol 1e-6): grids that
    compare equal must land in the same hash bucket, or sets and dict keys disagree with ==."""
    a = VoxelGrid((4, 5, 6), (0.97, 0.97, 2.5), (10.0, -3.0, 7.0))
    # just either side of the 6th decimal of the origin and the 9th of the spacing
    b = VoxelGrid((4, 5, 6), (0.97 + 4e-10, 0.97, 2.5), (10.0 + 4e-5, -3.0 + 6e-7, 7.0 - 5e-5))
    assert a == b
    assert hash(a) == hash(b)
    assert len({a, b}) == 1 and {a: 1}[b] == 1
    assert a != VoxelGrid((4, 5, 6), (0.97, 0.97, 2.5), (10.0, -3.0, 7.1))
