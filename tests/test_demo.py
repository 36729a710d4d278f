"""`voxlung demo` runs end to end on the embedded phantom and writes a complete run folder."""

from __future__ import annotations

import json

import numpy as np

from voxlung.cli import main


def test_demo_writes_run_folder(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["demo", "--out", str(out), "--no-progress"]) == 0
    for name in ("results.h5", "displacement.nii.gz", "displacement_magnitude.png",
                 "youngs_modulus.png", "summary.md", "run.json"):
        assert (out / name).is_file(), name
    record = json.loads((out / "run.json").read_text(encoding="utf-8"))  # completion marker
    assert record["status"] == "complete" and record["options"]["size"] == "quick"
    from voxlung.io import load_results, read_image

    r = load_results(out / "results.h5")
    u = r["displacement"]
    lungs = r["masks/lungs"].astype(bool)
    anchors = r["masks/anchors"].astype(bool)
    assert r.units["displacement"] == "mm" and r.units["youngs_modulus"] == "Pa"
    assert np.all(np.isfinite(u))
    mag = np.linalg.norm(u, axis=-1)
    # a pleural-pressure drop inflates: the lungs grow, anchored voxels barely move
    assert r.attrs["summary"]["lung volume change (mL)"] > 0
    assert record["summary"]["lung volume change (mL)"] == r.attrs["summary"][
        "lung volume change (mL)"]
    assert np.median(mag[anchors]) < 0.05 * mag[lungs].max()
    assert mag[~lungs].max() == 0.0
    disp, grid = read_image(out / "displacement.nii.gz")
    assert grid.same_as(r.grid) and np.allclose(disp, u, atol=1e-4)
    text = capsys.readouterr().out
    assert "CG iterations" in text and "volume change" in text
    assert "Loads" in (out / "summary.md").read_text(encoding="utf-8")


def test_cli_reports_user_errors_cleanly(tmp_path, capsys):
    """A bad input ends with exit status 2 and one named message, not a traceback."""
    missing = tmp_path / "nope.nii.gz"
    code = main(["segment", str(missing), "--out", str(tmp_path / "labels.nii.gz")])
    err = capsys.readouterr().err
    assert code == 2
    assert "error" in err and "Traceback" not in err
