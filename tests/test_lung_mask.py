"""A lung mask or label file must cover lung, and a label file gives its lungs by name (issue 25).

Measured before: a label file whose "lungs" are the air outside the body ran ``voxlung run``
to a mean E of 50 Pa without a word; a phantom folder's ``labels.nii.gz`` given as
``register --mask`` became a whole-body mask (every label > 0); the phantom's label numbers
differed from ``segment``'s. On the tiny phantom (5 mm), written as a folder by hand.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from voxlung.cli import main
from voxlung.grid import LabelMap
from voxlung.io import write_image, write_labels
from voxlung.phantom import LABELS, make_phantom
from voxlung.segment import (
    LUNG_MEDIAN_HU,
    SEGMENT_LABELS,
    NotLungMaskError,
    check_lung_mask,
    read_lung_mask,
)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """The tiny phantom's reference CT, its inhale phase, its labels (this version's numbers)
    and the same labels numbered as before 2026-12 (body 1 … lung_right 4, lung_left 5)."""
    ph = make_phantom("tiny", seed=0)
    d = tmp_path_factory.mktemp("phantom")
    g = ph.grid
    ref = ph.ct[ph.reference_phase]
    write_image(d / "ct_ref.nii.gz", np.rint(ref).astype(np.int16), g)
    write_image(d / "ct_in.nii.gz", np.rint(ph.ct[0]).astype(np.int16), g)
    write_labels(d / "labels.nii.gz", ph.labels)
    old = {"body": 1, "bone": 2, "heart": 3, "lung_right": 4, "lung_left": 5, "airway": 6,
           "vessel": 7, "tumour": 8}
    arr = np.zeros(g.shape, np.int16)
    for name, v in ph.labels.names.items():
        arr[ph.labels.array == v] = old[name]
    write_labels(d / "old" / "labels.nii.gz", LabelMap(arr, g, old))
    outside = ph.labels.array == 0
    write_image(d / "outside.nii.gz", outside.astype(np.uint8), g)
    return ph, d


def test_phantom_labels_are_segments_numbers():
    for name, value in SEGMENT_LABELS.items():
        assert LABELS[name] == value
    assert len(set(LABELS.values())) == len(LABELS)


def test_check_lung_mask_on_the_phantom(folder):
    ph, _ = folder
    ct = ph.ct[ph.reference_phase]
    facts = check_lung_mask(ct, ph.masks["lungs"], ph.grid)
    assert LUNG_MEDIAN_HU[0] < facts["median_hu"] < LUNG_MEDIAN_HU[1]
    assert -850 < facts["median_hu"] < -700
    with pytest.raises(NotLungMaskError, match="air, not lung"):
        check_lung_mask(ct, ph.labels.array == 0, ph.grid)
    with pytest.raises(NotLungMaskError, match="soft tissue"):
        check_lung_mask(ct, ph.labels.mask("body"), ph.grid, override="say so")


def test_read_lung_mask_takes_the_lungs_by_name(folder):
    ph, d = folder
    for path in (d / "labels.nii.gz", d / "old" / "labels.nii.gz"):
        mask, grid, used = read_lung_mask(path)
        assert set(used) == {"lung_left", "lung_right"}
        assert np.array_equal(mask, ph.labels.mask("lung_left", "lung_right"))
    _, _, used = read_lung_mask(d / "outside.nii.gz")
    assert used == {"nonzero": [1]}


def _register(d, tmp_path, mask, *extra):
    rep = tmp_path / "r.json"
    argv = ["register", str(d / "ct_ref.nii.gz"), str(d / "ct_in.nii.gz"), "-o",
            str(tmp_path / "u.nii.gz"), "--mask", str(mask), "--preset", "fast",
            "--levels", "2", "--warps", "1", "--iterations", "5", "--json", str(rep), *extra]
    return main(argv), rep


@pytest.mark.parametrize("which", ["labels.nii.gz", "old/labels.nii.gz"])
def test_register_mask_from_a_phantom_folder_uses_its_lungs(folder, tmp_path, capsys, which):
    """Both this version's and an older phantom folder's labels: the lungs by name, said."""
    ph, d = folder
    code, rep = _register(d, tmp_path, d / which)
    assert code == 0
    err = capsys.readouterr().err
    assert "the lungs are labels lung_" in err
    r = json.loads(rep.read_text(encoding="utf-8"))
    assert set(r["inputs"]["mask_labels"]) == {"lung_left", "lung_right"}
    assert LUNG_MEDIAN_HU[0] < r["inputs"]["mask_hu"]["median_hu"] < LUNG_MEDIAN_HU[1]
    assert r["inputs"]["mask_hu"]["voxels"] == int(ph.labels.mask("lung_left",
                                                                    "lung_right").sum())


def test_register_refuses_a_mask_outside_the_body(folder, tmp_path, capsys):
    _, d = folder
    code, rep = _register(d, tmp_path, d / "outside.nii.gz")
    assert code == 2
    err = capsys.readouterr().err
    assert "does not cover lung" in err and "--allow-non-lung-mask" in err
    assert not (tmp_path / "u.nii.gz").exists() and not rep.exists()
    code, rep = _register(d, tmp_path, d / "outside.nii.gz", "--allow-non-lung-mask")
    assert code == 0


def test_estimate_modulus_refuses_a_mask_outside_the_body_on_its_ct(folder, tmp_path, capsys):
    ph, d = folder
    g = ph.grid
    write_image(tmp_path / "u.nii.gz", np.zeros(g.shape + (3,)), g)
    write_image(tmp_path / "a.nii.gz", (ph.labels.array == 0).astype(np.uint8), g)
    argv = ["estimate-modulus", "--no-progress", "--mask", str(d / "outside.nii.gz"),
            "--displacement", str(tmp_path / "u.nii.gz"), "--anchors",
            str(tmp_path / "a.nii.gz"), "--pleural-pressure", "-100", "--ct",
            str(d / "ct_ref.nii.gz"), "-o", str(tmp_path / "E.nii.gz")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "does not cover lung" in err and "median HU" in err
    assert not (tmp_path / "E.nii.gz").exists()


def _scene(d, labels_file, **labels):
    from voxlung.scene import parse_scene

    doc = {"volume": {"source": "ct", "ct": str(d / "ct_ref.nii.gz")},
           "labels": {"source": "file", "file": str(labels_file), **labels},
           "material": {"E": "hu-rule", "density": "hu"}}
    return parse_scene(doc, base_dir=d)


def test_scene_labels_outside_the_body_are_refused(folder):
    """The scene -> model factory (what ``voxlung run`` builds first): a label file whose
    lungs are outside the body is refused; the key accepts it; an older phantom folder with
    the default lung_values is refused with the sidecar's numbers in the message."""
    from voxlung.pipeline.problems import build_model

    ph, d = folder
    with pytest.raises(NotLungMaskError, match="allow_non_lung_mask"):
        build_model(_scene(d, d / "outside.nii.gz", lung_values=[1]))
    model = build_model(_scene(d, d / "outside.nii.gz", lung_values=[1],
                               allow_non_lung_mask=True))
    assert model.lungs.sum() == (ph.labels.array == 0).sum()
    with pytest.raises(NotLungMaskError, match="lung_left = 5"):
        build_model(_scene(d, d / "old" / "labels.nii.gz"))
    model = build_model(_scene(d, d / "labels.nii.gz"))  # this version: the default values
    assert np.array_equal(model.lungs, ph.labels.mask("lung_left", "lung_right"))
