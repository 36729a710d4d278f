"""``voxlung estimate-modulus --uncertainty``: the posterior's maps beside E*, its summary in
the report, and its refusals (before any solve, nothing written).

The case is the tiny two-region case of tests/test_estimate_modulus_cli.py (10 × 8 × 12 voxels
of 8 mm, same-lattice data), fitted on regions then blocks of 3 voxels; rank 5 + oversampling
3 (16 Gauss–Newton products) keeps it fast.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from voxlung.cases.inverse import make_inverse_case
from voxlung.cli import main
from voxlung.inverse import uncertainty as unc
from voxlung.io import read_image, write_image

RANK, OVER = 5, 3
MAPS = ("E_std.nii.gz", "E_ci05.nii.gz", "E_ci95.nii.gz", "E_resolution.nii.gz")


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    c = make_inverse_case("two-regions", shape=(10, 8, 12), spacing_mm=8.0, refine=1,
                          noise_mm=0.05, seed=3)
    d = tmp_path_factory.mktemp("uncertainty_cli")
    g = c.problem.grid
    files = {"mask": d / "mask.nii.gz", "u": d / "u.nii.gz", "anchors": d / "anchors.nii.gz",
             "regions": d / "regions.nii.gz"}
    write_image(files["mask"], c.mask.astype(np.uint8), g)
    write_image(files["u"], c.u_target, g)
    write_image(files["anchors"], c.problem.anchors.astype(np.uint8), g)
    write_image(files["regions"], c.regions.astype(np.int16), g)
    return c, files


def _argv(c, files, out, *extra, rank=RANK):
    return ["estimate-modulus", "--no-progress", "--mask", str(files["mask"]),
            "--displacement", str(files["u"]), "--anchors", str(files["anchors"]),
            "--regions", str(files["regions"]),
            "--pleural-pressure", repr(float(c.problem.pleural_pressure)), "--nu", "0.3",
            "--chest-wall", "0.5", "--stages", "regions,blocks", "--block", "3",
            "--threads", "1", "--allow-unconverged", "-o", str(out),
            "--uncertainty", "--uncertainty-rank", str(rank),
            "--uncertainty-oversampling", str(OVER), *extra]


def _inside_point(c) -> str:
    vox = np.argwhere(c.mask & ~c.problem.anchors)[c.mask.sum() // 3]
    x, y, z = c.problem.grid.world_from_index(vox[::-1].astype(float))
    return f"{x:g},{y:g},{z:g}", tuple(int(v) for v in vox)


def test_writes_the_posterior_maps_and_summary(case, tmp_path):
    """Every map on E*'s grid; sd > 0 in the mask, 0 outside; E_ci05 < E* < E_ci95 (90 %, the
    sd's ±1.645 in log E); resolution in [0, 1], summing over the parameters to the report's
    trace of R; the point-spread map peaks at its point with the resolution there; the
    report's counts: 2 (rank + oversampling) Hessian products, as many tangent and adjoint
    solves."""
    c, files = case
    pt, vox = _inside_point(c)
    out, rep = tmp_path / "E.nii.gz", tmp_path / "r.json"
    assert main(_argv(c, files, out, "--json", str(rep), f"--resolution-at={pt}")) == 0
    E, g = read_image(out)
    maps = {}
    for name in (*MAPS, "E_psf_1.nii.gz"):
        maps[name], gm = read_image(tmp_path / name)
        assert gm == g and maps[name].shape == E.shape
        assert np.all(maps[name][~c.mask] == 0)
    sd = maps["E_std.nii.gz"]
    assert np.all(sd[c.mask] > 0) and np.all(np.isfinite(sd))
    lo, hi = maps["E_ci05.nii.gz"][c.mask], maps["E_ci95.nii.gz"][c.mask]
    np.testing.assert_allclose(np.log(hi / E[c.mask]), 1.6448536 * sd[c.mask], rtol=1e-4)
    np.testing.assert_allclose(np.log(E[c.mask] / lo), 1.6448536 * sd[c.mask], rtol=1e-4)
    res = maps["E_resolution.nii.gz"][c.mask]
    assert np.all(res >= 0) and np.all(res <= 1)
    r = json.loads(rep.read_text(encoding="utf-8"))["uncertainty"]
    assert r["rank"] == RANK and len(r["eigenvalues"]) == RANK
    assert r["eigenvalues"] == sorted(r["eigenvalues"], reverse=True)
    assert r["n_hessian_products"] == 2 * (RANK + OVER)
    assert r["tangent_solves"] == r["adjoint_solves"] == 2 * (RANK + OVER)
    assert r["time_s"] > 0
    # the trace of R = Σ λ/(1+λ) = the sum of the per-parameter resolution
    assert r["effective_parameters"] == pytest.approx(sum(
        lam / (1 + lam) for lam in r["eigenvalues"]), rel=1e-9)
    assert r["resolution_trace"] == pytest.approx(r["effective_parameters"], rel=1e-6)
    ident = r["identifiability"]
    assert 0 <= ident["fraction"] <= 1 and "right lung" in ident["by_region"]
    assert {"base", "middle", "apex"} <= set(ident["by_region"])
    assert r["not_identifiable_rule"].startswith(f"posterior sd of log E >= "
                                                 f"{unc.NONIDENTIFIABLE_SD_RATIO}")
    psf = maps["E_psf_1.nii.gz"]
    assert r["points"][0]["voxel_zyx"] == list(vox)
    assert psf[vox] == pytest.approx(r["points"][0]["resolution"], rel=1e-5)
    assert psf[vox] == pytest.approx(maps["E_resolution.nii.gz"][vox], rel=1e-5)
    # each region's 90 % interval of its mean E and its contrast with the rest of the mask,
    # and the bound rule's verdict: the interval holds the MAP's region mean of E*
    ri = r["region_intervals"]
    assert {"right lung", "left lung", "base", "middle", "apex"} <= set(ri)
    assert {f"label {k}" for k in np.unique(c.regions[c.mask])} <= set(ri)
    for name in ("base", "apex"):
        v = ri[name]
        assert v["bound"] in ("bounded", "bounded below only", "bounded above only")
        lo_c, hi_c = v["contrast_interval"]
        assert lo_c < v["contrast"] < hi_c
        lo_e, hi_e = v["mean_E_interval_pa"]
        assert lo_e < np.exp(v["mean_logE"]) < hi_e
        assert 0 < v["sd_ratio"] <= 1 + 1e-9
    # the count checked before the fit is the posterior's
    assert r["n_parameters"] == unc.parameter_count(c.mask, "blocks", block=3,
                                                    regions=c.regions)


def _refused(argv, tmp_path, capsys, match):
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "voxlung estimate-modulus: error:" in err and match in err, err
    assert "Traceback" not in err
    assert "Hessian products" not in err  # refused before the posterior (and the fit) began
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written


def test_rank_above_the_parameter_count_is_refused_before_any_solve(case, tmp_path, capsys):
    c, files = case
    _refused(_argv(c, files, tmp_path / "E.nii.gz", rank=10_000), tmp_path, capsys,
             "rank must be an integer in [1, ")
    _refused(_argv(c, files, tmp_path / "E.nii.gz", rank=10_000), tmp_path, capsys,
             "MiB, but only ")
    _refused(_argv(c, files, tmp_path / "E.nii.gz", rank=0), tmp_path, capsys,
             "--uncertainty-rank 0")


def test_rank_beyond_memory_says_the_memory(case, tmp_path, capsys, monkeypatch):
    c, files = case
    monkeypatch.setattr(unc, "MAX_MEMORY_BYTES", 1000)
    _refused(_argv(c, files, tmp_path / "E.nii.gz"), tmp_path, capsys, "GiB, above the limit")


@pytest.mark.parametrize("sd", ["0", "-1", "nan"])
def test_zero_or_negative_prior_variance_is_refused(case, tmp_path, capsys, sd):
    c, files = case
    _refused(_argv(c, files, tmp_path / "E.nii.gz", f"--uncertainty-prior-sd={sd}"), tmp_path,
             capsys, "prior sd of log E must be > 0")


def test_noise_sd_must_be_positive(case, tmp_path, capsys):
    c, files = case
    _refused(_argv(c, files, tmp_path / "E.nii.gz", "--uncertainty-noise=0"), tmp_path,
             capsys, "noise sd must be > 0")


def test_resolution_points_outside_the_image_or_mask_are_refused(case, tmp_path, capsys):
    """Outside the image, outside the mask and malformed: named errors saying where the mask
    is, before any solve."""
    c, files = case
    out = tmp_path / "E.nii.gz"
    _refused(_argv(c, files, out, "--resolution-at=1e4,0,0"), tmp_path, capsys,
             "outside the image")
    vox = np.argwhere(~c.mask)[0]
    x, y, z = c.problem.grid.world_from_index(vox[::-1].astype(float))
    _refused(_argv(c, files, out, f"--resolution-at={x:g},{y:g},{z:g}"), tmp_path, capsys,
             "is outside the mask")
    _refused(_argv(c, files, out, f"--resolution-at={x:g},{y:g},{z:g}"), tmp_path, capsys,
             "the mask's voxel centres span x")
    _refused(_argv(c, files, out, "--resolution-at=1,2"), tmp_path, capsys,
             "give three numbers X,Y,Z")


def test_a_failed_map_write_leaves_nothing(case, tmp_path, capsys, monkeypatch):
    """The maps, E* and the report go through one staged write: a failure on the last map
    leaves no file at all (not E*, not the report, not the maps before it)."""
    import voxlung.io as vio

    c, files = case
    real = vio.write_image

    def failing(path, *a, **k):
        if "E_resolution" in str(path) or "resolution" in str(path):
            raise OSError(28, "No space left on device")
        return real(path, *a, **k)

    monkeypatch.setattr(vio, "write_image", failing)
    before = sorted(p.name for p in tmp_path.iterdir())
    code = main(_argv(c, files, tmp_path / "E.nii.gz", "--json", str(tmp_path / "r.json")))
    assert code != 0
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_an_output_named_like_an_input_is_refused(case, tmp_path, capsys):
    """E_std.nii.gz beside -o must not be an input (here: the --mask)."""
    c, files = case
    d = tmp_path / "in"
    d.mkdir()
    mask = d / "E_std.nii.gz"
    mask.write_bytes(files["mask"].read_bytes())
    argv = _argv(c, files, d / "E.nii.gz")
    argv[argv.index("--mask") + 1] = str(mask)
    before = sorted(p.name for p in d.iterdir())
    assert main(argv) == 2
    assert "never overwrites an input" in capsys.readouterr().err
    assert sorted(p.name for p in d.iterdir()) == before


def test_a_posterior_that_fails_leaves_no_estimate_either(case, tmp_path, capsys, monkeypatch):
    """A solve of the posterior that does not converge (after E* was found): no E*, no
    report, no map — the command's outputs are written together once everything is done."""
    from voxlung.errors import ConvergenceError

    c, files = case

    def fails(*a, **k):
        raise ConvergenceError("CG did not converge in the tangent solve")

    monkeypatch.setattr(unc, "posterior", fails)
    before = sorted(p.name for p in tmp_path.iterdir())
    code = main(_argv(c, files, tmp_path / "E.nii.gz", "--json", str(tmp_path / "r.json")))
    assert code != 0
    err = capsys.readouterr().err
    assert "did not converge" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_the_default_rank_fits_a_small_case(case, tmp_path):
    """Without --uncertainty-rank the rank is 40 or the last stage's parameter count where
    that is smaller: a small case runs with the defaults (the fixed default 40 was refused
    on any case with fewer than 40 parameters), and an explicit rank above the count is
    still refused."""
    c, files = case
    argv = [a for a in _argv(c, files, tmp_path / "E.nii.gz", "--json",
                             str(tmp_path / "r.json")) if a != "--uncertainty-rank"]
    argv.remove(str(RANK))
    assert main(argv) == 0
    r = json.loads((tmp_path / "r.json").read_text(encoding="utf-8"))["uncertainty"]
    assert r["n_parameters"] < 40 and 0 < r["rank"] <= r["n_parameters"]  # (directions
    # the data do not inform at all may be dropped by the eigensolver)
    assert main(_argv(c, files, tmp_path / "F.nii.gz", rank=r["n_parameters"] + 1)) == 2
    assert not (tmp_path / "F.nii.gz").exists()
