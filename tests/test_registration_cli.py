"""``voxlung register`` reads images and landmarks, writes an ITK displacement field that
SimpleITK reads back as a transform, and reports user errors cleanly (exit status 2)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from voxlung.cli import main
from voxlung.grid import VoxelGrid
from voxlung.registration import diagnostics as D
from voxlung.registration.synthetic import translation_pair

io = pytest.importorskip("voxlung.io")


@pytest.fixture()
def pair_files(tmp_path):
    p = translation_pair((24, 24, 24), spacing=(1.5, 1.5, 2.0), shift_mm=(0.6, 0.0, -0.5))
    grid = VoxelGrid(p.grid.shape, p.grid.spacing, origin=(-10.0, 5.0, 30.0))
    hu = lambda a: (a * 800.0 - 900.0).astype(np.float32)  # noqa: E731 - lung-like HU
    io.write_image(tmp_path / "f.nii.gz", hu(p.fixed), grid)
    io.write_image(tmp_path / "m.nii.gz", hu(p.moving), grid)
    mask = np.zeros(grid.shape, np.uint8)
    mask[4:20, 4:20, 4:20] = 1
    io.write_image(tmp_path / "mask.nii.gz", mask, grid)
    X = grid.world_from_index(np.array([[10.0, 11.0, 12.0], [14.0, 9.0, 8.0], [6, 7, 13]]))
    Y = X + D.sample_field(p.truth, grid, X)
    io.write_landmarks(tmp_path / "lf.csv", X)
    io.write_landmarks(tmp_path / "lm.csv", Y)
    return tmp_path, grid, p.truth


def test_register_command_writes_field_and_report(pair_files, capsys):
    d, grid, truth = pair_files
    rc = main(["register", str(d / "f.nii.gz"), str(d / "m.nii.gz"), "-o", str(d / "u.nii.gz"),
               "--mask", str(d / "mask.nii.gz"), "--fixed-landmarks", str(d / "lf.csv"),
               "--moving-landmarks", str(d / "lm.csv"), "--preset", "default",
               "--json", str(d / "rep.json"), "--confidence", str(d / "tau.nii.gz")])
    assert rc == 0
    u, g = io.read_image(d / "u.nii.gz")
    assert g.same_as(grid) and u.shape == grid.shape + (3,)
    inner = (slice(4, -4),) * 3
    assert np.abs(u[inner] - truth[inner]).mean() < 0.1
    rep = json.loads((d / "rep.json").read_text(encoding="utf-8"))
    assert rep["diagnostics"]["landmarks"]["unsnapped"]["magnitude"]["mean"] < 0.3
    assert rep["options"]["sliding"] is True
    assert "landmarks" in capsys.readouterr().out
    # the file is a displacement field ITK can use as a transform
    import SimpleITK as sitk

    img = sitk.ReadImage(str(d / "u.nii.gz"), sitk.sitkVectorFloat64)
    tx = sitk.DisplacementFieldTransform(img)
    X = grid.world_from_index([12.0, 12.0, 12.0])
    moved = np.array(tx.TransformPoint(tuple(X)))
    assert np.allclose(moved - X, u[12, 12, 12], atol=1e-6)


def test_register_command_rejects_mismatched_grids(pair_files, capsys):
    d, grid, _ = pair_files
    a, _ = io.read_image(d / "m.nii.gz")
    io.write_image(d / "m2.nii.gz", a, VoxelGrid(grid.shape, (1.5, 1.5, 3.0), grid.origin))
    rc = main(["register", str(d / "f.nii.gz"), str(d / "m2.nii.gz"), "-o", str(d / "u.nii.gz")])
    assert rc == 2
    assert "spacing" in capsys.readouterr().err
    rc = main(["register", str(d / "f.nii.gz"), str(d / "m.nii.gz"), "-o", str(d / "u.nii.gz"),
               "--fixed-landmarks", str(d / "lf.csv")])
    assert rc == 2
