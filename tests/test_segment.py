"""Lung segmentation from HU: the phantom's truth is recovered; the POPI CT has ~5 L of lung."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.phantom import make_phantom
from voxlung.phantom.anatomy import hilum_point
from voxlung.segment import NotHUWarning, check_hu, dice, segment_lungs


@pytest.fixture(scope="module")
def ph():
    return make_phantom("quick", seed=0)


@pytest.fixture(scope="module")
def seg(ph):
    return segment_lungs(ph.ct[ph.reference_phase], ph.grid)


def test_dice_against_phantom_truth(ph, seg):
    assert dice(seg.masks["lungs"], ph.masks["lungs"]) >= 0.97
    for side in ("lung_left", "lung_right"):
        assert dice(seg.masks[side], ph.masks[side]) >= 0.95, side


def test_inhale_phase_segments_as_well(ph):
    s = segment_lungs(ph.ct[0], ph.grid)
    assert dice(s.masks["lungs"], ph.lung_masks_phase[0]) >= 0.97


def test_regions_are_inside_their_lungs_and_near_the_truth(ph, seg):
    m = seg.masks
    assert np.all(m["apex"] <= m["lungs"]) and np.all(m["hilum"] <= m["lungs"])
    assert dice(m["apex"], ph.masks["apex"]) > 0.8
    for side in ("left", "right"):
        assert np.linalg.norm(seg.hilum_points[side] - hilum_point(side)) < 20.0, side
        assert np.any(m["hilum"] & m[f"lung_{side}"])
    assert m["airway"].sum() > 0 and not np.any(m["airway"] & m["lungs"])
    assert seg.labels.names == {"lung_left": 1, "lung_right": 2, "airway": 3}


def test_no_lung_and_bad_shapes_are_named_errors():
    g = VoxelGrid((20, 30, 30), 2.0)
    water = np.zeros(g.shape, np.float32)
    water[:, :2] = -1000.0  # some outside air, no lung
    with pytest.raises(InputError, match="no lung found"):
        segment_lungs(water, g)
    with pytest.raises(InputError, match="shape"):
        segment_lungs(water[0], g)


def test_image_not_in_hu_warns_and_says_why(ph):
    with pytest.warns(NotHUWarning, match="rescale intercept"):
        assert not check_hu(ph.ct[5] + 1024.0)
    with pytest.warns(NotHUWarning):
        with pytest.raises(InputError):
            segment_lungs(np.full((10, 12, 14), 500.0), VoxelGrid((10, 12, 14), 2.0))
    assert check_hu(ph.ct[5])


def test_popi_lungs_are_about_five_litres(popi_2mm):
    from voxlung.io import read_image

    ct, g = read_image(popi_2mm)
    s = segment_lungs(ct, g, name=popi_2mm.name)
    v = s.volumes_ml
    assert 4500.0 < v["lungs"] < 6000.0
    assert 0.6 < v["lung_left"] / v["lung_right"] < 1.0  # the right lung is the larger
    for side in ("lung_left", "lung_right"):
        assert ndimage.label(s.masks[side])[1] == 1
    X = g.voxel_centres()[..., 0]
    assert X[s.masks["lung_left"]].mean() > X[s.masks["lung_right"]].mean()  # LPS +x = left
    assert 10.0 < s.masks["airway"].sum() * g.voxel_volume / 1000.0 < 300.0
    assert s.masks["apex"].any() and s.masks["hilum"].any()


def test_nan_voxels_are_a_named_error_not_an_inner_helper_failure(ph):
    """Used to leak 'cannot convert float NaN to integer' from the airway growth."""
    ct = ph.ct[5].astype(np.float32).copy()
    ct[3:5, 10, 10:13] = np.nan
    with pytest.raises(InputError, match=r"CT: 6 non-finite voxels \(6 NaN\) in the index box "
                       r"z 3\.\.4, y 10\.\.10, x 10\.\.12"):
        segment_lungs(ct, ph.grid)


def test_segment_command_checks_its_outputs_before_reading(tmp_path, capsys):
    """An unwritable output fails at once (exit 2, one line) — here before the CT is even
    read (it does not exist), so no work is lost and nothing is written."""
    from voxlung.cli import main

    folder = tmp_path / "lungs.nii.gz"
    folder.mkdir()
    assert main(["segment", str(tmp_path / "no_ct.nii.gz"), "--out", str(folder)]) == 2
    err = capsys.readouterr().err
    assert "lungs.nii.gz is a folder" in err and "Traceback" not in err
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["segment", str(tmp_path / "no_ct.nii.gz"), "--out",
                 str(blocker / "l.nii.gz")]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "lungs.nii.gz"]


def test_segment_cli_lives_in_its_own_module():
    from voxlung.cli import phantom as phantom_cli
    from voxlung.cli import segment as segment_cli

    assert hasattr(segment_cli, "run_segment") and not hasattr(phantom_cli, "run_segment")
