"""Lattice helpers shared by the stages: voxel ↔ corner nodes, faces, masks, smoothstep."""

from __future__ import annotations

import numpy as np
import pytest

from voxlung.errors import InputError
from voxlung.lattice import (
    CORNERS,
    as_mask,
    corner_mean,
    face_to_nodes,
    gather_corners,
    parse_side,
    scatter_corners,
    smoothstep,
    voxel_corner_nodes,
)


def test_scatter_and_gather_are_adjoint(rng):
    """⟨S v, n⟩ = ⟨v, G n⟩ for the corner scatter S and gather G (vector components too)."""
    v = rng.standard_normal((3, 4, 5, 2))
    n = rng.standard_normal((4, 5, 6, 2))
    assert np.isclose(np.vdot(scatter_corners(v), n), np.vdot(v, gather_corners(n)))


def test_corner_nodes_of_one_voxel_and_mean_of_a_linear_field():
    vox = np.zeros((3, 3, 3), bool)
    vox[1, 2, 0] = True
    nodes = voxel_corner_nodes(vox)
    assert nodes.sum() == 8 and all(nodes[1 + dk, 2 + dj, 0 + di] for dk, dj, di in CORNERS)
    k, j, i = np.meshgrid(*(np.arange(4.0),) * 3, indexing="ij")
    lin = 2.0 * i - 3.0 * j + 0.5 * k
    centre = corner_mean(lin)
    assert np.isclose(centre[1, 2, 0], 2.0 * 0.5 - 3.0 * 2.5 + 0.5 * 1.5)


def test_face_to_nodes_puts_a_quarter_on_each_face_node():
    face = np.zeros((2, 2, 2), bool)
    face[1, 0, 1] = True  # its +z face: node plane k = 2, nodes j 0..1, i 1..2
    out = face_to_nodes(face, 2, +1, 8.0)
    assert out.sum() == 8.0 and np.all(out[2, 0:2, 1:3] == 2.0)
    out = face_to_nodes(face, 0, -1, 4.0)  # its −x face: node plane i = 1
    assert np.all(out[1:3, 0:2, 1] == 1.0) and out.sum() == 4.0


def test_parse_side_names():
    assert parse_side("+z") == parse_side("z+") == (2, 1)
    assert parse_side("x-") == (0, -1)
    with pytest.raises(ValueError):
        parse_side("top")


def test_as_mask_rule():
    assert as_mask(np.array([0, 1, 1])).tolist() == [False, True, True]
    assert as_mask(np.array([0.0, 1.0])).dtype == bool
    with pytest.raises(InputError, match="NaN"):
        as_mask(np.array([np.nan, 1.0]))
    with pytest.raises(InputError, match="other than 0 and 1"):
        as_mask(np.array([0, 2]))
    with pytest.raises(InputError, match="other than 0 and 1"):
        as_mask(np.array([0.0, 0.7]))


def test_smoothstep():
    x = np.array([-1.0, 0.0, 0.5, 1.0, 2.0])
    assert np.allclose(smoothstep(0.0, 1.0, x), [0.0, 0.0, 0.5, 1.0, 1.0])


def test_height_thirds_split_the_mask_along_world_z():
    """The thirds partition the mask, and follow world z (superior), not the array's first
    axis: with a direction that stores z along the array's last axis (i ↔ world z), the base
    is the lowest i, the apex the highest."""
    from voxlung.grid import VoxelGrid
    from voxlung.lattice import height_thirds

    mask = np.zeros((4, 5, 9), bool)
    mask[1:3, 1:4, :] = True
    swap = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # columns: i → z
    grid = VoxelGrid(shape=mask.shape, spacing=(2.0, 2.0, 2.0), direction=swap)
    t = height_thirds(mask, grid)
    assert list(t) == ["base", "middle", "apex"]
    total = sum(r.astype(int) for r in t.values())
    np.testing.assert_array_equal(total, mask.astype(int))
    assert np.flatnonzero(t["base"].any(axis=(0, 1))).max() < \
        np.flatnonzero(t["apex"].any(axis=(0, 1))).min()
    assert height_thirds(np.zeros_like(mask), grid) == {}
