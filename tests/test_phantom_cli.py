"""`voxlung phantom` writes a complete, readable truth folder; `voxlung segment` labels a CT."""

from __future__ import annotations

import json

import numpy as np
import SimpleITK as sitk

from voxlung.cli import main
from voxlung.io import read_image, read_labels, read_landmarks


def test_phantom_then_segment_round_trip(tmp_path, capsys):
    out = tmp_path / "ph"
    assert main(["phantom", "--out", str(out), "--seed", "2"]) == 0
    meta = json.loads((out / "phantom.json").read_text(encoding="utf-8"))
    assert meta["reference_phase"] == 5 and meta["seed"] == 2 and meta["size"] == "quick"
    ct0, g = read_image(out / "ct_phase00.nii.gz")
    assert ct0.dtype == np.int16 and g.shape == tuple(meta["grid"]["shape_zyx"])
    labels = read_labels(out / "labels.nii.gz")
    assert {"lung_left", "lung_right", "tumour", "vessel", "airway"} <= set(labels.names)
    assert set(read_labels(out / "regions.nii.gz").names) == {"apex", "hilum"}
    u, gu = read_image(out / "truth_u_phase00.nii.gz")
    assert u.shape == g.shape + (3,) and gu.same_as(g)
    lm0 = read_landmarks(out / "landmarks_phase00.csv", grid=g, expected_count=300)
    lm5 = read_landmarks(out / "landmarks_phase05.mrk.json", grid=g, expected_count=300)
    # the written field moves the written reference landmarks onto the phase-0 landmarks
    T = sitk.DisplacementFieldTransform(sitk.ReadImage(str(out / "truth_u_phase00.nii.gz")))
    moved = np.array([T.TransformPoint(tuple(p)) for p in lm5[:20]])
    np.testing.assert_allclose(moved, lm0[:20], atol=0.05)

    seg = tmp_path / "seg" / "lungs.nii.gz"
    assert main(["segment", str(out / "ct_phase05.nii.gz"), "--out", str(seg)]) == 0
    lab = read_labels(seg)
    truth = labels.mask("lung_left", "lung_right", "vessel", "tumour")  # airways left out
    got = lab.mask("lung_left", "lung_right") & ~labels.mask("airway")
    assert 2 * (got & truth).sum() / (got.sum() + truth.sum()) > 0.97
    assert (tmp_path / "seg" / "lungs_regions.nii.gz").is_file()
    assert "lungs" in capsys.readouterr().out

    # a second run into the same folder refuses, and changes nothing
    before = sorted(p.name for p in out.iterdir())
    assert main(["phantom", "--out", str(out)]) == 2
    assert sorted(p.name for p in out.iterdir()) == before


def test_segment_rejects_a_2d_image_and_writes_nothing(tmp_path, capsys):
    flat = tmp_path / "flat.nii.gz"
    sitk.WriteImage(sitk.Image(16, 16, sitk.sitkInt16), str(flat))
    assert main(["segment", str(flat), "--out", str(tmp_path / "o" / "l.nii.gz")]) == 2
    assert "2D" in capsys.readouterr().err
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())
