"""Loads and supports: totals equal their physical resultants."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from voxlung.mechanics.loads import (
    exposed_faces,
    foundation_springs,
    gravity_load,
    pressure_load,
)


def _blob(seed=0, shape=(10, 11, 12)):
    rng = np.random.default_rng(seed)
    return ndimage.gaussian_filter(rng.standard_normal(shape), 2.0) > 0.0


def test_uniform_pressure_on_closed_surface_has_zero_resultant():
    """∮ −p n dA = 0 for any closed surface: nodal forces sum to zero, per component."""
    mask = _blob()
    f = pressure_load(mask, (1.0, 1.3, 2.5), 7.0)
    assert np.abs(f.sum(axis=(0, 1, 2))).max() < 1e-12 * np.abs(f).max()


def test_pressure_on_box_faces_totals_p_times_area():
    mask = np.ones((3, 4, 5), bool)
    h = (1.0, 2.0, 3.0)
    f = pressure_load(mask, h, 2.0)
    top = f[-1, :, :, 2].sum()  # z = max face, outward +z: force −p A
    assert np.isclose(top, -2.0 * (5 * 1.0) * (4 * 2.0))
    # pressure pushes inward: the x = 0 face gets +x forces
    assert np.isclose(f[:, :, 0, 0].sum(), 2.0 * (4 * 2.0) * (3 * 3.0))


def test_gravity_total_is_weight():
    mask = _blob(1)
    h = np.array([1.0, 1.2, 2.0])
    f = gravity_load(mask, h, (0.0, 3.0, 0.0))
    assert np.isclose(f[..., 1].sum(), 3.0 * mask.sum() * h.prod())
    assert np.abs(f[..., [0, 2]]).max() == 0.0


def test_springs_total_is_k_times_surface_area_per_axis():
    mask = np.ones((2, 3, 4), bool)
    h = (1.0, 2.0, 3.0)
    s = foundation_springs(mask, h, 5.0)
    area_x = 2 * (3 * 2.0) * (2 * 3.0)  # two faces normal to x
    assert np.isclose(s[..., 0].sum(), 5.0 * area_x)


def test_exposed_faces_count_equals_surface_of_box():
    mask = np.zeros((5, 5, 5), bool)
    mask[1:4, 1:3, 2:4] = True
    faces = exposed_faces(mask)
    assert sum(int(v.sum()) for v in faces.values()) == 2 * (3 * 2 + 3 * 2 + 2 * 2)
    toward = np.zeros_like(mask)
    toward[4] = True
    only_top = exposed_faces(mask, toward)
    assert sum(int(v.sum()) for v in only_top.values()) == 2 * 2


def test_side_face_set_takes_only_the_bounding_box_plane():
    """On a stepped mask, "+z" loads the faces in the top plane of the mask's bounding box,
    not every upward-facing face; the total is −p × (area of that plane's faces)."""
    from voxlung.mechanics.loads import FaceSet, faces_load

    mask = np.zeros((5, 4, 6), bool)
    mask[:3] = True
    mask[3:, :, :2] = True  # a tower on the left: top plane z = 4 holds 4 × 2 faces
    vs = (slice(None),) * 3
    faces = FaceSet.side("+z").select(mask, vs)
    assert int(faces[(2, 1)].sum()) == 4 * 2 and sum(int(v.sum()) for v in faces.values()) == 8
    f = faces_load(faces, (1.0, 2.0, 3.0), 5.0)
    assert np.isclose(f[..., 2].sum(), -5.0 * 8 * (1.0 * 2.0))
    low = FaceSet.side("-x").select(mask, vs)
    assert int(low[(0, -1)].sum()) == 5 * 4  # the whole x = 0 plane of the mask
