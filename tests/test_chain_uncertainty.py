"""The chain's posterior of E* (issue 26, item 1): ``[inverse] uncertainty = true`` parses
and is checked before any solve, the chain computes the Laplace posterior after E*, carries
E_std and E_resolution to the CT lattice, records the summary (report.json via
``summary()``, run.json via the headline) and report.md shows the figure and where E is not
identifiable per lung and third. Tiny toy lungs (6 mm voxels) with the registration replaced
by a motion the chain's own forward model made (as tests/test_chain_model_check.py)."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from voxlung.pipeline.chain import UNCERTAINTY_OVERSAMPLING, run_chain
from voxlung.pipeline.cycle import ellipsoid_lungs
from voxlung.pipeline.problems import constraint_terms, pressure_problem
from voxlung.scene import SceneError, loads_scene

BASE = ("[material]\nE = 1000.0\nnu = 0.35\ndensity = 250.0\n[effects]\ngravity = false\n"
        "chest_wall = false\nnonlinear_geometry = false\nporoelastic = false\n"
        "inertia = false\n[registration]\n[fusion]\nnoise_mm = 0.2\n[inverse]\ncoarsen = 1\n"
        "stages = ['regions', 'blocks']\nblock = 4\nmaxiter = 15\n")
RANK = 5


def _scene(extra="uncertainty = true\nuncertainty_rank = 5\n"):
    return loads_scene(BASE + extra)


def test_the_scene_option_parses_and_is_off_by_default():
    off = loads_scene(BASE).chain
    assert off.inverse_uncertainty is False and off.inverse_uncertainty_rank == 40
    on = _scene().chain
    assert on.inverse_uncertainty is True and on.inverse_uncertainty_rank == RANK
    with pytest.raises(SceneError, match="uncertainty_rank"):
        loads_scene(BASE + "uncertainty = true\nuncertainty_rank = 0\n")
    with pytest.raises(SceneError, match="uncertainty"):
        loads_scene(BASE + "uncertainty = 'yes'\n")
    with pytest.raises(SceneError, match="needs the inverse"):
        loads_scene(BASE + "enabled = false\nuncertainty = true\n")


def _toy():
    m = ellipsoid_lungs((16, 14, 18), (6.0, 6.0, 6.0))
    return dataclasses.replace(m, ct_inhale=m.ct.copy())


def _registered(monkeypatch, m, scene):
    """The registration replaced by the chain's own forward model's motion (E 1.6 kPa below
    mid height, 0.8 kPa above, Δp −600 Pa), extended over the box."""
    from scipy import ndimage

    import voxlung.registration

    z = m.grid.voxel_centres()[..., 2]
    E = np.where(m.lungs, np.where(z < np.median(z[m.lungs]), 1600.0, 800.0), 0.0)
    terms = constraint_terms(scene, m.anchors(scene.constraints.anchors), chest_wall=False)
    u = pressure_problem(m.grid, m.lungs, E, terms, pressure_Pa=-600.0).solve().displacement
    idx = ndimage.distance_transform_edt(~m.lungs, return_distances=False, return_indices=True)
    u = u[tuple(idx)]
    monkeypatch.setattr(voxlung.registration, "register", lambda *a, **k: SimpleNamespace(
        displacement=u, confidence=np.ones(m.grid.shape), diagnostics={}))


def test_a_rank_above_the_inverse_parameters_is_refused_before_the_registration(monkeypatch):
    import voxlung.registration

    def never(*a, **k):
        raise AssertionError("the chain registered before refusing the rank")

    monkeypatch.setattr(voxlung.registration, "register", never)
    with pytest.raises(SceneError, match=r"uncertainty_rank = 400: .*rank must be an integer "
                                         r"in \[1, "):
        run_chain(_scene("uncertainty = true\nuncertainty_rank = 400\n"), _toy())


def test_the_chain_writes_and_reports_the_posterior(monkeypatch, tmp_path):
    import json

    from voxlung.io.images import read_image
    from voxlung.report.chain import UNCERTAINTY_FILES, chain_markdown, write_chain
    from voxlung.report.headline import chain_headline

    m = _toy()
    scene = _scene()
    _registered(monkeypatch, m, scene)
    ch = run_chain(scene, m)
    u = ch.uncertainty
    lungs = m.lungs
    assert u is not None and ch.timings_s["uncertainty"] > 0
    for key in ("E_std", "E_resolution"):
        assert u[key].shape == m.grid.shape and np.all(u[key][~lungs] == 0)
    assert np.all(u["E_std"][lungs] > 0)
    assert np.all((u["E_resolution"][lungs] >= 0) & (u["E_resolution"][lungs] <= 1))
    s = u["summary"]
    assert s["rank"] == RANK and s["n_hessian_products"] == 2 * (RANK
                                                                 + UNCERTAINTY_OVERSAMPLING)
    assert s["effective_parameters"] == pytest.approx(sum(v / (1 + v)
                                                          for v in s["eigenvalues"]))
    ident = s["identifiability"]
    assert set(ident["by_region"]) == {"left lung", "right lung", "base", "middle", "apex"}
    assert ident["fraction"] == pytest.approx(float(np.mean(u["not_identifiable"][lungs])))
    json.dumps(ch.summary()["uncertainty"], allow_nan=False)  # report.json
    assert chain_headline(ch)["uncertainty"]["rank"] == RANK  # run.json
    md = chain_markdown(ch, ["E_uncertainty.png"])
    assert "## Uncertainty of E*" in md and "| apex |" in md and "| left lung |" in md
    assert "not identifiable on" in md and "E_std.nii.gz" in md
    files = write_chain(ch, tmp_path)
    for name in ("E_std.nii.gz", "E_resolution.nii.gz", "E_uncertainty.png"):
        assert name in files and name in UNCERTAINTY_FILES and (tmp_path / name).is_file()
    sd, g = read_image(tmp_path / "E_std.nii.gz")
    E, gE = read_image(tmp_path / "E_star.nii.gz")
    assert g == gE and sd.shape == E.shape
    np.testing.assert_allclose(sd, u["E_std"], rtol=1e-6)
    assert "## Uncertainty of E*" in (tmp_path / "report.md").read_text(encoding="utf-8")
    # without the option (the default) the records and the report have no such part
    plain = dataclasses.replace(ch, uncertainty=None)
    assert "uncertainty" not in plain.summary() and "uncertainty" not in chain_headline(plain)
    assert "Uncertainty" not in chain_markdown(plain)


def test_the_report_says_when_the_rank_cuts_informed_directions():
    """A last kept eigenvalue ≥ 1 means the rank cut directions the data still inform:
    report.md says the sd is an upper bound and the fraction not identifiable too; below 1
    it says nothing of the kind. ``rank_captures_data`` records the same in the summary."""
    from types import SimpleNamespace

    from voxlung.report.chain import _uncertainty_md

    def md(last):
        u = {"rank": 2, "oversampling": 10, "n_hessian_products": 24, "time_s": 1.0,
             "effective_parameters": 1.5, "n_parameters": 30, "eigenvalues": [50.0, last],
             "std_logE_quantiles": {"median": 0.1},
             "identifiability": {"fraction": 0.5, "rule": "r", "unconstrained_fraction": 0.0,
                                 "unresolved_fraction": 0.5, "resolution_scale_mm": 20.0,
                                 "by_region": {}}}
        return "\n".join(_uncertainty_md(SimpleNamespace(uncertainty={"summary": u})))

    assert "rank is too low" in md(21.9) and "upper bound" in md(21.9)
    assert "rank is too low" not in md(0.3)
    assert "~20 mm" in md(0.3)


def test_the_chain_gives_each_inclusion_its_posterior_interval(monkeypatch):
    """A model whose truth has an inclusion (a 12 mm ball in the stiff lower part): the chain's
    posterior summary holds its contrast interval against its shell (the report's
    :func:`~voxlung.report.inclusions.inclusion_intervals` of the posterior) and the
    inclusions section of report.md the interval table with the bound rule's verdict."""
    from voxlung.report.inclusions import chain_inclusions_md

    m = _toy()
    scene = _scene()
    _registered(monkeypatch, m, scene)
    X = m.grid.voxel_centres()
    z = X[..., 2]
    E = np.where(m.lungs, np.where(z < np.median(z[m.lungs]), 1600.0, 800.0), 0.0)
    centre = X[tuple(np.argwhere(m.lungs & (z < np.quantile(z[m.lungs], 0.3)))[0])]
    inc = {"name": "ball", "kind": "stiff", "centre_mm": [float(c) for c in centre],
           "radius_mm": 12.0, "contrast": 1.0, "lung": "left"}
    m = dataclasses.replace(m, truth_E=E, truth_inclusions=(inc,))
    ch = run_chain(scene, m)
    (iv,) = ch.uncertainty["summary"]["inclusion_intervals"]
    assert iv["name"] == "ball" and iv["voxels_inside"] > 0 and iv["voxels_outside"] > 0
    lo, hi = iv["contrast_interval"]
    assert lo < iv["contrast"] < hi
    assert iv["bound"] in ("bounded", "bounded below only", "bounded above only")
    md = "\n".join(chain_inclusions_md(ch))
    assert "credible interval" in md and f"| {iv['bound']} |" in md
