"""The chain knows when its model cannot explain the motion (issue 26, item 3): the misfit of
the model with E* to the registered field against the registration's expected error (the
discrepancy ratio), the rule, and what the reports and the warnings say. Tiny toy lungs (6 mm
voxels) with the registration replaced by a known field: a motion the chain's own forward
model made (heterogeneous E, the scene's anchors), and an analytic one (each lung stretched
about its centre, which no anchored pressure-loaded lung does)."""

from __future__ import annotations

import dataclasses
import warnings
from types import SimpleNamespace

import numpy as np
import pytest

from voxlung.errors import InputError
from voxlung.pipeline.chain import (
    MODEL_CHECK_THRESHOLD,
    ModelMisfitWarning,
    explains_motion,
    misfit_regions,
    model_check,
    model_check_message,
    run_chain,
)
from voxlung.pipeline.cycle import ellipsoid_lungs
from voxlung.pipeline.problems import constraint_terms, pressure_problem
from voxlung.scene import loads_scene

SCENE = ("[material]\nE = 1000.0\nnu = 0.35\ndensity = 250.0\n[effects]\ngravity = false\n"
         "chest_wall = false\nnonlinear_geometry = false\nporoelastic = false\n"
         "inertia = false\n[registration]\n[fusion]\nnoise_mm = 0.2\n[inverse]\ncoarsen = 1\n"
         "stages = ['regions']\nmaxiter = 15\n")


# ------------------------------------------------------------------------------- the rule
def test_the_rule_on_synthetic_numbers():
    assert MODEL_CHECK_THRESHOLD == 2.0
    assert explains_motion(0.3) and explains_motion(1.0) and explains_motion(2.0)
    assert not explains_motion(2.01) and not explains_motion(6.6)  # issue 26: 1.32 / 0.2 mm
    assert explains_motion(2.5, threshold=3.0) and not explains_motion(1.5, threshold=1.0)


def test_the_ratio_on_a_known_misfit_and_where_it_lives():
    """A misfit of 1 mm in one half of the lungs and 3 mm in the other: RMS √5 mm; with σ =
    0.5 mm per component the expected error is √3 · 0.5 mm; the shares of the squared misfit
    are 1/10 and 9/10 and the worst region is the 3 mm half."""
    shape = (6, 5, 8)
    lungs = np.zeros(shape, bool)
    lungs[1:5, 1:4, 1:7] = True
    lower = lungs.copy()
    lower[3:] = False
    upper = lungs & ~lower
    u_reg = np.random.default_rng(0).normal(size=shape + (3,))
    u_mod = u_reg.copy()
    u_mod[lower, 0] += 1.0
    u_mod[upper, 1] -= 3.0
    c = model_check(u_mod, u_reg, lungs, 0.5, regions={"lower": lower, "upper": upper,
                                                       "none": np.zeros(shape, bool)})
    assert c["misfit_rms_mm"] == pytest.approx(np.sqrt(5.0))
    assert c["noise_mm"] == pytest.approx(np.sqrt(3.0) * 0.5)
    assert c["noise_per_component_mm"] == 0.5
    assert c["ratio"] == pytest.approx(np.sqrt(5.0) / (np.sqrt(3.0) * 0.5))
    assert c["threshold"] == MODEL_CHECK_THRESHOLD and c["explains_motion"] is False
    assert set(c["by_region"]) == {"lower", "upper"}  # an empty region is left out
    assert c["by_region"]["lower"]["misfit_rms_mm"] == pytest.approx(1.0)
    assert c["by_region"]["upper"]["share"] == pytest.approx(0.9)
    assert c["by_region"]["lower"]["voxels"] == int(lower.sum())
    assert c["worst_region"] == "upper"
    text = model_check_message(c)
    assert "cannot explain the motion" in text and "not a material property" in text
    assert "upper" in text and "chain_misfit.nii.gz" in text
    # the same misfit against a registration ten times noisier: explained
    ok = model_check(u_mod, u_reg, lungs, 5.0)
    assert ok["explains_motion"] and ok["worst_region"] is None
    assert "explains the motion" in model_check_message(ok)
    with pytest.raises(InputError, match="noise level"):
        model_check(u_mod, u_reg, lungs, 0.0)
    with pytest.raises(InputError, match="mask is empty"):
        model_check(u_mod, u_reg, np.zeros(shape, bool), 0.5)


def test_regions_are_each_lung_and_three_thirds_of_the_height():
    m = ellipsoid_lungs((16, 14, 18), (6.0, 6.0, 6.0))
    r = misfit_regions(m)
    assert list(r) == ["left lung", "right lung", "base", "middle", "apex"]
    assert ((r["left lung"] | r["right lung"]) == m.lungs).all()
    thirds = r["base"].astype(int) + r["middle"] + r["apex"]
    assert (thirds[m.lungs] == 1).all() and not thirds[~m.lungs].any()
    z = m.grid.voxel_centres()[..., 2]
    assert z[r["apex"]].min() > z[r["base"]].max()


# ---------------------------------------------------------------------- the chain's verdict
def _toy():
    m = ellipsoid_lungs((16, 14, 18), (6.0, 6.0, 6.0))
    return dataclasses.replace(m, ct_inhale=m.ct.copy())


def _registered(monkeypatch, m, u):
    import voxlung.registration

    monkeypatch.setattr(voxlung.registration, "register", lambda *a, **k: SimpleNamespace(
        displacement=u, confidence=np.ones(m.grid.shape), diagnostics={}))


def _run(scene, m):
    with warnings.catch_warnings(record=True) as caught:  # as `voxlung run` / `demo` do
        warnings.simplefilter("always")
        ch = run_chain(scene, m)
    return ch, [w for w in caught if issubclass(w.category, ModelMisfitWarning)]


def test_a_motion_the_model_made_is_explained(monkeypatch):
    """The registered field is the chain's own forward model's (E 1.6 kPa below mid height,
    0.8 kPa above, the scene's anchors, Δp −600 Pa), extended over the box as a
    registration's field is: the model with E* misses it by far less than the registration's
    error (measured ratio 0.29), and nothing warns."""
    from scipy import ndimage

    m = _toy()
    scene = loads_scene(SCENE)
    z = m.grid.voxel_centres()[..., 2]
    E = np.where(m.lungs, np.where(z < np.median(z[m.lungs]), 1600.0, 800.0), 0.0)
    terms = constraint_terms(scene, m.anchors(scene.constraints.anchors), chest_wall=False)
    u = pressure_problem(m.grid, m.lungs, E, terms, pressure_Pa=-600.0).solve().displacement
    idx = ndimage.distance_transform_edt(~m.lungs, return_distances=False, return_indices=True)
    _registered(monkeypatch, m, u[tuple(idx)])
    ch, misfit_warnings = _run(scene, m)
    c = ch.model_check
    assert c["explains_motion"] and c["ratio"] < 1.0, c
    assert not misfit_warnings
    assert ch.summary()["model_check"] == c
    from voxlung.report.chain import chain_markdown
    from voxlung.report.headline import headline_lines

    md = chain_markdown(ch)
    assert "## Model check" in md and "The model explains the motion." in md
    assert "not a material property" not in md
    assert "does not explain" not in headline_lines(None, ch)[3]


def test_an_analytic_motion_fires_the_rule_and_every_report_says_so(monkeypatch, tmp_path):
    """Each lung stretched by 10 % about its centre (the apex moves up, which no lung held
    at apex and hilum and pulled by the pleura does): the ratio is far above 2 (measured
    4.95), a ModelMisfitWarning is raised inside the chain (so `voxlung run` and `voxlung
    demo` record it with their other warnings), and the chain's record, headline and
    report.md say that E* is not a material property here and where the misfit lives."""
    m = _toy()
    X = m.grid.voxel_centres()
    u = np.zeros(m.grid.shape + (3,))
    for name in ("lung_left", "lung_right"):
        c = X[m.masks[name]].mean(axis=0)
        side = X[..., 0] > 0 if c[0] > 0 else X[..., 0] <= 0
        u[side] = 0.1 * (X[side] - c)
    _registered(monkeypatch, m, u)
    ch, misfit_warnings = _run(loads_scene(SCENE), m)
    c = ch.model_check
    assert not c["explains_motion"] and c["ratio"] > 2 * MODEL_CHECK_THRESHOLD, c
    assert c["worst_region"] == "apex"
    assert len(misfit_warnings) == 1
    assert "not a material property" in str(misfit_warnings[0].message)
    assert ch.summary()["model_check"]["explains_motion"] is False
    from voxlung.report.chain import chain_markdown, write_chain
    from voxlung.report.headline import chain_headline, headline_lines

    assert chain_headline(ch)["model_check"]["ratio"] == pytest.approx(c["ratio"])
    head = headline_lines(None, ch)
    assert len(head) == 5 and "the model does not explain the motion" in head[3]
    assert "E* is not a material property here" in head[3]
    md = chain_markdown(ch)
    assert "**The model does not explain the motion: E* is not a material property" in md
    assert "| apex |" in md and "| left lung |" in md
    files = write_chain(ch, tmp_path)
    assert "chain_misfit.nii.gz" in files
    from voxlung.io.images import read_image

    mis, _ = read_image(tmp_path / "chain_misfit.nii.gz")
    assert np.sqrt(np.mean(mis[m.lungs] ** 2)) == pytest.approx(c["misfit_rms_mm"], rel=1e-5)
    assert "## Model check" in (tmp_path / "report.md").read_text(encoding="utf-8")
