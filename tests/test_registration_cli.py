"""``voxlung register`` reads images and landmarks, writes an ITK displacement field that
SimpleITK reads back as a transform, and reports user errors cleanly (exit status 2)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import voxlung.io as io
from voxlung.cases.registration import translation_pair
from voxlung.cli import main
from voxlung.grid import VoxelGrid
from voxlung.registration import diagnostics as D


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


def _files(d):
    return sorted(p.name for p in d.iterdir())


def test_outputs_are_checked_before_anything_is_read(tmp_path, capsys):
    """Each output location is checked first: the inputs here do not even exist, so an
    output error proves no work was done; exit 2, one line, nothing written."""
    (tmp_path / "rep.json").mkdir()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    base = ["register", str(tmp_path / "nof.nii.gz"), str(tmp_path / "nom.nii.gz")]
    cases = [
        (["-o", str(tmp_path / "u.nii.gz"), "--json", str(tmp_path / "rep.json")],
         "--json report", "is a folder"),
        (["-o", str(blocker / "u.nii.gz")], "displacement field", "is a file, not a folder"),
        (["-o", str(tmp_path / "u.nii.gz"), "--confidence", str(blocker / "t.nii.gz")],
         "--confidence map", "is a file, not a folder"),
        (["-o", str(tmp_path / "u.nii.gz"), "--warped", str(blocker / "w.nii.gz")],
         "--warped image", "is a file, not a folder"),
        (["-o", str(tmp_path / "u.nii.gz"), "--json", str(tmp_path / "u.nii.gz")],
         "--json report", "is also the"),
    ]
    for extra, what, why in cases:
        assert main(base + extra) == 2, extra
        err = capsys.readouterr().err
        assert what in err and why in err and "Traceback" not in err, err
        assert len(err.strip().splitlines()) == 1, err
    assert _files(tmp_path) == ["file", "rep.json"]


def test_missing_input_is_named(pair_files, capsys):
    d, _, _ = pair_files
    assert main(["register", str(d / "f.nii.gz"), str(d / "nope.nii.gz"), "-o",
                 str(d / "u.nii.gz")]) == 2
    assert "nope.nii.gz: no such file" in capsys.readouterr().err
    assert not (d / "u.nii.gz").exists()


def test_phase_without_rescale_intercept_is_refused_and_nothing_written(tmp_path, capsys):
    p = translation_pair((24, 24, 24), shift_mm=(0.6, 0.0, -0.5))
    ct = (p.fixed * 1500.0 - 1250.0).astype(np.float32)
    io.write_image(tmp_path / "f.nii.gz", ct, p.grid)
    io.write_image(tmp_path / "m.nii.gz", (p.moving * 1500.0 - 1250.0 + 1024).astype(np.int16),
                   p.grid)
    before = _files(tmp_path)
    assert main(["register", str(tmp_path / "f.nii.gz"), str(tmp_path / "m.nii.gz"), "-o",
                 str(tmp_path / "u.nii.gz"), "--json", str(tmp_path / "r.json")]) == 2
    assert "rescale intercept" in capsys.readouterr().err
    assert _files(tmp_path) == before


def test_nan_landmarks_are_refused_with_file_and_row(pair_files, capsys):
    d, _, _ = pair_files
    text = (d / "lm.csv").read_text(encoding="utf-8").splitlines()
    parts = text[2].split(",")
    parts[2] = "nan"
    text[2] = ",".join(parts)
    (d / "lm.csv").write_text("\n".join(text) + "\n")
    assert main(["register", str(d / "f.nii.gz"), str(d / "m.nii.gz"), "-o",
                 str(d / "u.nii.gz"), "--fixed-landmarks", str(d / "lf.csv"),
                 "--moving-landmarks", str(d / "lm.csv"), "--json", str(d / "r.json")]) == 2
    err = capsys.readouterr().err
    assert "lm.csv:3: landmark row 2" in err and "not finite" in err
    assert not (d / "u.nii.gz").exists() and not (d / "r.json").exists()


def test_a_report_that_cannot_be_written_leaves_no_displacement(pair_files, capsys,
                                                                monkeypatch):
    """The report is serialised (strict JSON) before any file is written: a NaN in it is an
    error with exit 2 and no displacement is left without its report."""
    from voxlung.registration import _register

    real = _register.register

    def nan_diag(*a, **kw):
        r = real(*a, **kw)
        r.diagnostics["confidence"]["mean_tau"] = float("nan")
        return r

    monkeypatch.setattr("voxlung.registration.register", nan_diag)
    d, _, _ = pair_files
    before = _files(d)
    assert main(["register", str(d / "f.nii.gz"), str(d / "m.nii.gz"), "-o",
                 str(d / "u.nii.gz"), "--json", str(d / "r.json"), "--levels", "2"]) == 2
    err = capsys.readouterr().err
    assert "non-finite number at $.diagnostics.confidence.mean_tau" in err
    assert _files(d) == before


def test_folding_warning_goes_to_stderr_and_into_the_report(tmp_path, capsys):
    rng = np.random.default_rng(0)
    g = VoxelGrid((16, 16, 16), 1.0)
    io.write_image(tmp_path / "f.nii.gz", rng.random(g.shape).astype(np.float32), g)
    io.write_image(tmp_path / "m.nii.gz", rng.random(g.shape).astype(np.float32), g)
    assert main(["register", str(tmp_path / "f.nii.gz"), str(tmp_path / "m.nii.gz"), "-o",
                 str(tmp_path / "u.nii.gz"), "--json", str(tmp_path / "r.json"), "--alpha",
                 "1e-5", "--levels", "1", "--warps", "3", "--iterations", "30"]) == 0
    err = capsys.readouterr().err
    assert "voxlung register: warning: the registered field folds" in err
    rep = json.loads((tmp_path / "r.json").read_text(encoding="utf-8"))
    assert any("folds" in w for w in rep["diagnostics"]["warnings"])
