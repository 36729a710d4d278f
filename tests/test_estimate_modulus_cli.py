"""``voxlung estimate-modulus``: the inverse from plain images, and its refusals.

The case is :func:`voxlung.cases.inverse.make_inverse_case` on a tiny lattice (two ellipsoid lungs,
hilum anchors, 1 kPa above / 3 kPa below in each lung, the case's pleural-pressure drop,
chest-wall springs 0.5 Pa/mm), written to NIfTI. With ``refine=1`` the data come from the same
lattice, so the regions stage must recover E almost exactly: a check of the command's wiring
(units, load sign, anchors, support), not of the inverse's accuracy (tests/test_inverse.py
does that).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from voxlung.cases.inverse import make_inverse_case
from voxlung.cli import main
from voxlung.grid import VoxelGrid
from voxlung.io import read_image, write_image


def _write_case(c, d) -> dict:
    """The case's mask, target, anchors and regions as NIfTI files in folder ``d``."""
    g = c.problem.grid
    files = {"mask": d / "mask.nii.gz", "u": d / "u.nii.gz", "anchors": d / "anchors.nii.gz",
             "regions": d / "regions.nii.gz", "case": c}
    write_image(files["mask"], c.mask.astype(np.uint8), g)
    write_image(files["u"], c.u_target, g)
    write_image(files["anchors"], c.problem.anchors.astype(np.uint8), g)
    write_image(files["regions"], c.regions.astype(np.int16), g)
    return files


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    c = make_inverse_case("two-regions", shape=(10, 8, 12), spacing_mm=8.0, refine=1)
    return c, _write_case(c, tmp_path_factory.mktemp("estimate_modulus"))


def _pressure(c) -> float:
    """The case's pleural pressure, Pa (the factory may scale it to a chosen peak motion)."""
    return float(c.problem.pleural_pressure)


def _args(files, out, **over):
    opts = {"--mask": files["mask"], "--displacement": files["u"],
            "--anchors": files["anchors"], "--pleural-pressure": repr(_pressure(files["case"])),
            "--nu": "0.3",
            "--chest-wall": "0.5", "--regions": files["regions"], "--stages": "regions",
            "-o": out}
    opts.update(over)
    argv = ["estimate-modulus", "--no-progress"]
    assert _pressure(files["case"]) < 0  # the cases inflate
    for k, v in opts.items():
        if v is None:
            continue
        argv += [k] if v is True else [k, str(v)]
    return argv


def test_estimates_the_modulus_and_reports_the_loads(case, tmp_path, capsys):
    c, files = case
    out, rep = tmp_path / "E.nii.gz", tmp_path / "report.json"
    assert main(_args(files, out, **{"--json": rep, "--threads": "1"})) == 0
    E, grid = read_image(out)
    assert grid == c.problem.grid and E.shape == c.mask.shape
    assert np.all(E[~c.mask] == 0)
    assert np.median(c.relative_error(E)) < 0.01  # same-lattice data: almost exact
    r = json.loads(rep.read_text(encoding="utf-8"))
    loads = r["estimate"]["loads"]
    assert loads["pleural_pressure_Pa"] == _pressure(c)
    assert loads["support_stiffness_Pa_per_mm"] == 0.5
    assert r["anchored_voxels"] == int(c.problem.anchors.sum())
    assert r["options"]["gravity_m_s2"] is None
    assert "loads assumed" in capsys.readouterr().out


def test_gravity_from_a_ct(case, tmp_path):
    """--ct implies gravity (supine +y) with ρ = HU + 1000; the report says so."""
    c, files = case
    ct = tmp_path / "ct.nii.gz"
    write_image(ct, np.where(c.mask, -750, -1000).astype(np.int16), c.problem.grid)
    out, rep = tmp_path / "E.nii.gz", tmp_path / "r.json"
    assert main(_args(files, out, **{"--ct": ct, "--json": rep, "--maxiter": "3",
                                     "--allow-unconverged": True})) == 0
    loads = json.loads(rep.read_text(encoding="utf-8"))["estimate"]["loads"]
    assert loads["gravity_m_s2"] == [0.0, 9.80665, 0.0]
    assert abs(loads["density_kg_m3_mean"] - 250.0) < 1e-9


def _bad(kind, case, tmp_path):
    c, files = case
    g = c.problem.grid
    over = {}
    if kind == "grid":
        other = VoxelGrid(g.shape, g.spacing, g.origin + 3.0)
        write_image(tmp_path / "u2.nii.gz", c.u_target, other)
        over["--displacement"] = tmp_path / "u2.nii.gz"
    elif kind == "nan":
        u = c.u_target.copy()
        u[5, 4, 6, 0] = np.nan
        import SimpleITK as sitk  # write_image refuses NaN: write the bad file by hand

        img = sitk.GetImageFromArray(u, isVector=True)
        g.apply_to_sitk(img)
        sitk.WriteImage(img, str(tmp_path / "u2.nii.gz"))
        over["--displacement"] = tmp_path / "u2.nii.gz"
    elif kind == "scalar":
        write_image(tmp_path / "u2.nii.gz", c.u_target[..., 0], g)
        over["--displacement"] = tmp_path / "u2.nii.gz"
    elif kind == "anchors_outside":
        write_image(tmp_path / "a2.nii.gz", (~c.mask).astype(np.uint8) * 2, g)
        over["--anchors"] = tmp_path / "a2.nii.gz"
    elif kind == "anchors_empty":
        write_image(tmp_path / "a2.nii.gz", np.zeros(g.shape, np.uint8), g)
        over["--anchors"] = tmp_path / "a2.nii.gz"
    elif kind == "mask_empty":
        write_image(tmp_path / "m2.nii.gz", np.zeros(g.shape, np.uint8), g)
        over["--mask"] = tmp_path / "m2.nii.gz"
    elif kind == "no_load":
        over["--pleural-pressure"] = "0"
    elif kind == "nu":
        over["--nu"] = "0.5"
    elif kind == "gravity_no_density":
        over["--gravity"] = True
    elif kind == "density":
        over["--density"] = "-3"
    elif kind == "relative_weight":
        over["--relative-weight"] = "0"
    elif kind == "threads":
        over["--threads"] = "0"
    elif kind == "stages":
        over["--stages"] = "regions,lobes"
    elif kind == "output_is_input":
        return _args(files, files["u"], **over)
    return _args(files, tmp_path / "E.nii.gz", **over)


@pytest.mark.parametrize("kind, match", [
    ("grid", "origin"),
    ("nan", "NaN"),
    ("scalar", "not a vector image"),
    ("anchors_outside", "outside the mask"),
    ("anchors_empty", "empty"),
    ("mask_empty", "empty"),
    ("no_load", "no load"),
    ("nu", "--nu"),
    ("gravity_no_density", "density"),
    ("density", "--density"),
    ("stages", "--stages"),
    ("threads", "--threads"),
    ("relative_weight", "--relative-weight"),
    ("output_is_input", "never overwrites an input"),
])
def test_bad_input_exits_2_and_writes_nothing(kind, match, case, tmp_path, capsys):
    argv = _bad(kind, case, tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "voxlung estimate-modulus: error:" in err and match in err
    assert "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no E, no report


def test_default_stages_with_weight_on_finer_data(tmp_path):
    """All three stages (regions → blocks → voxels), a --weight image made relative to the
    motion (--relative-weight), on data from a twice finer lattice (no inverse crime): a
    sensible E (median relative error ≤ 25 %)."""
    c = make_inverse_case("two-regions", shape=(10, 8, 12), spacing_mm=8.0, refine=2)
    g = c.problem.grid
    files = _write_case(c, tmp_path)
    write_image(tmp_path / "w.nii.gz", c.weight, g)
    out, rep = tmp_path / "E.nii.gz", tmp_path / "r.json"
    argv = _args(files, out, **{"--stages": "regions,blocks,voxels", "--json": rep,
                                "--weight": tmp_path / "w.nii.gz", "--relative-weight": "1"})
    assert main(argv) == 0
    E, _ = read_image(out)
    assert np.median(c.relative_error(E)) <= 0.25
    report = json.loads(rep.read_text(encoding="utf-8"))
    kinds = [p["kind"] for p in report["estimate"]["parameterisation"]]
    assert kinds == ["regions", "blocks", "voxels"]


def test_anchors_partly_outside_the_mask_are_ignored_with_a_note(case, tmp_path, capsys):
    c, files = case
    g = c.problem.grid
    a = c.problem.anchors | ~c.mask
    write_image(tmp_path / "a.nii.gz", a.astype(np.uint8), g)
    out, rep = tmp_path / "E.nii.gz", tmp_path / "r.json"
    assert main(_args(files, out, **{"--anchors": tmp_path / "a.nii.gz", "--json": rep,
                                     "--maxiter": "2", "--allow-unconverged": True})) == 0
    assert "outside the mask and are ignored" in capsys.readouterr().err
    report = json.loads(rep.read_text(encoding="utf-8"))
    assert report["anchored_voxels"] == int(c.problem.anchors.sum())


def _report_of(path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


def test_pressure_sign_against_the_motion_is_refused_before_the_fit(case, tmp_path, capsys):
    """The case's field inflates the lungs; a positive pressure (which deflates) does negative
    work on it: exit 3 before any fit, no map, the report says why (issue 25: E = 1e6 Pa
    everywhere with exit 0)."""
    c, files = case
    out, rep = tmp_path / "E.nii.gz", tmp_path / "r.json"
    argv = _args(files, out, **{"--json": rep})
    argv[argv.index("--pleural-pressure") + 1] = repr(-_pressure(c))
    assert main(argv) == 3
    err = capsys.readouterr().err
    assert "did you mean" in err and "negative work" in err and "no fit made" in err
    assert not out.exists()
    r = _report_of(rep)
    assert [w["code"] for w in r["warnings"]] == ["load_inconsistent"]
    assert r["estimate"] is None and r["exit_status"] == 3
    # the right sign passes the check
    assert main(_args(files, out)) == 0
    assert "did you mean" not in capsys.readouterr().err


def test_zero_displacement_is_refused_unless_allowed(case, tmp_path, capsys):
    """An all-zero field: exit 3, no fit, no map; --allow-unconverged fits (E runs to the
    upper bound, also reported) and exits 0 with both warnings recorded."""
    c, files = case
    zero = tmp_path / "zero.nii.gz"
    write_image(zero, np.zeros_like(c.u_target), c.problem.grid)
    out, rep = tmp_path / "E.nii.gz", tmp_path / "r.json"
    assert main(_args(files, out, **{"--displacement": zero, "--json": rep})) == 3
    assert "negligible" in capsys.readouterr().err
    assert not out.exists()
    assert [w["code"] for w in _report_of(rep)["warnings"]] == ["negligible_displacement"]
    assert main(_args(files, out, **{"--displacement": zero, "--json": rep,
                                     "--allow-unconverged": True})) == 0
    err = capsys.readouterr().err
    assert "negligible" in err and "at a bound" in err
    r = _report_of(rep)
    assert [w["code"] for w in r["warnings"]] == ["negligible_displacement", "at_bounds"]
    assert r["estimate"]["warnings"] == r["warnings"] and r["exit_status"] == 0
    assert out.exists()


def test_iteration_limit_exits_3_with_the_map_and_the_warning(case, tmp_path, capsys):
    """--maxiter 1: the fit stops at its limit; the map and the report are written, the
    warning printed and recorded, exit 3 (0 with --allow-unconverged)."""
    c, files = case
    out, rep = tmp_path / "E.nii.gz", tmp_path / "r.json"
    assert main(_args(files, out, **{"--maxiter": "1", "--json": rep})) == 3
    err = capsys.readouterr().err
    assert "iteration limit" in err and "--allow-unconverged" in err
    assert out.exists()
    r = _report_of(rep)
    assert [w["code"] for w in r["warnings"]] == ["iteration_limit"]
    assert r["estimate"]["converged"] is False and r["exit_status"] == 3
    out.unlink()
    assert main(_args(files, out, **{"--maxiter": "1", "--json": rep,
                                     "--allow-unconverged": True})) == 0
    assert "iteration limit" in capsys.readouterr().err
    assert _report_of(rep)["warnings"][0]["code"] == "iteration_limit"


def test_modulus_at_its_bounds_exits_3(case, tmp_path, capsys):
    """Bounds that cut off the stiff half of the case (true 1 and 3 kPa, upper bound
    1.5 kPa): E sits at the bound on a large part of the mask."""
    c, files = case
    out, rep = tmp_path / "E.nii.gz", tmp_path / "r.json"
    assert main(_args(files, out, **{"--json": rep}) + ["--bounds", "1", "1500"]) == 3
    assert "at a bound" in capsys.readouterr().err
    r = _report_of(rep)
    assert "at_bounds" in [w["code"] for w in r["warnings"]]
    assert r["estimate"]["checks"]["at_upper_fraction"] > 0.1


def test_lbfgs_not_converged_is_reported(case, tmp_path, capsys, monkeypatch):
    """L-BFGS-B ending abnormally (scipy status 2, e.g. a failed line search; forced here):
    its message is printed and recorded, exit 3."""
    from scipy import optimize

    real = optimize.minimize

    def abnormal(*a, **k):
        res = real(*a, **k)
        res.status, res.success, res.message = 2, False, "ABNORMAL_TERMINATION_IN_LNSRCH"
        return res

    monkeypatch.setattr(optimize, "minimize", abnormal)
    c, files = case
    out, rep = tmp_path / "E.nii.gz", tmp_path / "r.json"
    assert main(_args(files, out, **{"--json": rep})) == 3
    assert "ABNORMAL_TERMINATION_IN_LNSRCH" in capsys.readouterr().err
    assert [w["code"] for w in _report_of(rep)["warnings"]] == ["not_converged"]


def test_help_documents_the_exit_status(capsys):
    with pytest.raises(SystemExit):
        main(["estimate-modulus", "--help"])
    text = capsys.readouterr().out
    assert "Exit status" in text and "--allow-unconverged" in text and "3 an estimate" in text


def test_nonlinear_kinematics_recover_same_lattice_nonlinear_data(tmp_path):
    """``--kinematics nonlinear`` on data from the same lattice's large-deformation solve
    (follower pleural pressure): the regions stage recovers E almost exactly (< 1 %; a wiring
    check — tests/test_inverse_nonlinear.py tests the accuracy), and the report names the
    model."""
    c = make_inverse_case("two-regions", shape=(10, 8, 12), spacing_mm=8.0, refine=1,
                          kinematics="nonlinear")
    files = _write_case(c, tmp_path)
    out, rep = tmp_path / "E.nii.gz", tmp_path / "nonlinear.json"
    assert main(_args(files, out, **{"--json": rep, "--kinematics": "nonlinear"})) == 0
    assert float(np.median(c.relative_error(read_image(out)[0]))) < 0.01
    r = json.loads(rep.read_text(encoding="utf-8"))
    assert r["options"]["kinematics"] == "nonlinear"
    assert r["estimate"]["loads"]["kinematics"] == "nonlinear"
