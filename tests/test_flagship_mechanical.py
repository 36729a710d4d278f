"""The flagship where the model is right (issue 26, item 4): a phantom whose motion voxlung's
forward model made with a known heterogeneous E (a gradient, stiff and soft inclusions the CT
does not show), the mechanical demo scene that declares that physics, and the inclusion
contrast table of the chain's report.

Checked: the inclusions truth (E = contrast × background inside each ball, the CT the same
inside and around them, the tumour clear of them); its motion is exactly the chain's forward
model with the true E under the scene's constraints (same anchors, pressure, no springs); the
contrast table gives a known contrast exactly and its files; the scene parses, is the file
under scenes/, and refuses the phantom's keys elsewhere; and the model check on the phantoms'
true motions: silent on the mechanical one, firing on the analytic one. The full measurement
with the registration (both demos, E* against the truth) is ``voxlung bench demo-scenes``.
"""

from __future__ import annotations

import csv
import dataclasses
import warnings
from pathlib import Path

import numpy as np
import pytest

from voxlung.grid import VoxelGrid
from voxlung.phantom import anatomy as A
from voxlung.phantom import make_phantom
from voxlung.phantom.inclusions import E_GRADIENT_PA, INCLUSIONS
from voxlung.phantom.phantom import E_APEX, E_BASE
from voxlung.report.inclusions import (
    inclusion_contrasts,
    scale_free_error,
    write_inclusions,
)
from voxlung.scene import SceneError, loads_scene
from voxlung.scene.demo import MECHANICAL_SCENE_TOML, demo_scene


def _height_fraction(X: np.ndarray, side: str) -> np.ndarray:
    """0 at the lung's top, 1 at the diaphragm under the point (the phantom's E profile)."""
    top = A.LUNG_PARAMS[side]["z_top"]
    zd = A.diaphragm_z(X[:, 0], X[:, 1])
    return np.clip((top - X[:, 2]) / (top - zd), 0.0, 1.0)


@pytest.fixture(scope="module")
def inc_tiny():
    """The tiny inclusions phantom (analytic motion: its E without the minutes of phases a
    mechanical motion costs)."""
    return make_phantom("tiny", E_truth="inclusions")


@pytest.fixture(scope="module")
def mech_U(inc_tiny):
    """The inclusions phantom's mechanical motion solved on its own lattice (refine 1: the
    chain's lattice), as ``make_phantom(motion="mechanical", E_truth="inclusions")`` asks
    for it (:data:`SCENE_PHYSICS`)."""
    from voxlung.phantom.mechanical import SCENE_PHYSICS, mechanical_motion

    return mechanical_motion(inc_tiny.grid, inc_tiny.E, refine=1, **SCENE_PHYSICS)


# ------------------------------------------------------------------ the inclusions truth
def test_inclusions_truth_is_contrast_times_background_and_invisible_in_the_ct(inc_tiny):
    ph = inc_tiny
    default = make_phantom("tiny")  # analytic, default E
    X = ph.grid.voxel_centres()
    lungs = ph.masks["lungs"]
    assert len(ph.inclusions) == len(INCLUSIONS) == 4
    assert {r["kind"] for r in ph.inclusions} == {"stiff", "soft"}
    balls = np.zeros(ph.grid.shape, bool)
    balls_all = np.zeros(ph.grid.shape, bool)
    for inc in INCLUSIONS:
        balls_all |= np.linalg.norm(X - np.array(inc.centre_mm), axis=-1) <= inc.radius_mm
    e_a, e_b = E_GRADIENT_PA
    for inc, rec in zip(INCLUSIONS, ph.inclusions, strict=True):
        d = np.linalg.norm(X - np.array(inc.centre_mm), axis=-1)
        inside = (d <= inc.radius_mm) & ph.masks[f"lung_{inc.lung}"]
        assert rec["voxels"] == int((inside & ~ph.masks["tumour"]).sum()) > 100
        assert not (inside & ph.masks["tumour"]).any()  # the tumour keeps clear
        balls |= d <= inc.radius_mm
        # the background is the default E's texture on the milder gradient:
        # log(E / E_default) = log(e_a / E_A) + t log((e_b / e_a) / (E_B / E_A)) [+ log c]
        # with t the height fraction (0 at the lung's top, 1 at the diaphragm under it)
        shell = lungs & (d > inc.radius_mm) & (d <= inc.radius_mm + 5.0)
        for sel, c in ((inside, inc.contrast), (shell & ~balls_all, 1.0)):
            sel = sel & ~ph.masks["tumour"] & ~default.masks["tumour"]
            t = _height_fraction(X[sel], inc.lung)
            want = (e_a / E_APEX) * ((e_b / e_a) / (E_BASE / E_APEX)) ** t * c
            np.testing.assert_allclose(ph.E[sel] / default.E[sel], want, rtol=1e-9)
    # the CT does not show them: the clean end-exhale HU are the default phantom's, voxel
    # for voxel, wherever neither phantom has its tumour (which moved clear of the balls)
    same = ~ph.masks["tumour"] & ~default.masks["tumour"]
    assert (balls & lungs).sum() > 700
    assert np.array_equal(ph.hu_clean[same], default.hu_clean[same])
    # the default phantom has no inclusions
    assert default.inclusions == [] and default.E_truth == "default"
    assert ph.mechanical is None  # analytic motion


class _Asked(Exception):
    pass


def test_the_mechanical_inclusions_phantom_asks_for_the_scene_physics(monkeypatch):
    """make_phantom(motion="mechanical", E_truth="inclusions") solves with SCENE_PHYSICS (apex
    and hilum anchors, no springs, ν 0.35); the default E keeps the hilum anchor and
    springs of before."""
    import voxlung.phantom.mechanical as mech

    asked = []

    def record(grid, E, **kw):
        asked.append(kw)
        raise _Asked

    monkeypatch.setattr(mech, "mechanical_motion", record)
    for E_truth in ("inclusions", "default"):
        with pytest.raises(_Asked):
            make_phantom("tiny", motion="mechanical", E_truth=E_truth, mechanical_refine=1)
    assert asked[0] == {"refine": 1, **mech.SCENE_PHYSICS}
    assert mech.SCENE_PHYSICS == {"anchors": ("apex", "hilum"), "support_stiffness": None,
                                  "nu": 0.35}
    assert asked[1] == {"refine": 1}


def test_the_motion_is_the_chains_forward_model_with_the_true_E(inc_tiny, mech_U):
    """With the solve on the phantom's own lattice, the phantom's end-inhale motion is what the
    chain's pressure problem gives with the true E, the mechanical scene's constraints (apex
    and hilum anchors, no chest-wall springs, ν 0.35) and the recorded pleural pressure: the
    physics the scene declares is the physics that made the motion (solver tolerances 1e-6
    and 1e-10: agreement to 1e-4 of the peak)."""
    from voxlung.pipeline.problems import constraint_terms, pressure_problem

    ph, truth = inc_tiny, mech_U
    scene = demo_scene(None, scene="mechanical")
    assert scene.material.nu == 0.35 and scene.effects.chest_wall is False
    lungs = ph.masks["lungs"]
    anchors = (ph.masks["apex"] | ph.masks["hilum"]) & lungs
    terms = constraint_terms(scene, anchors, chest_wall=False)
    assert "support_stiffness" not in terms
    u = pressure_problem(ph.grid, lungs, np.where(lungs, ph.E, 0.0), terms,
                         pressure_Pa=truth.pleural_pressure_pa).solve(
        rtol=1e-10).displacement
    U = truth.U
    assert truth.info["anchors"] == ["apex", "hilum"] and truth.pleural_pressure_pa < 0
    assert truth.info["support_stiffness_pa_per_mm"] is None
    peak = np.linalg.norm(U, axis=-1).max()
    assert peak == pytest.approx(15.0, rel=1e-9)
    assert np.abs(u[lungs] - U[lungs]).max() < 1e-4 * peak
    assert np.abs(U[anchors]).max() == 0.0


# --------------------------------------------------------------------- the contrast table
def _two_balls():
    g = VoxelGrid((24, 20, 30), (2.0, 2.0, 2.0), origin=(-29.0, -19.0, -23.0))
    X = g.voxel_centres()
    lungs = np.ones(g.shape, bool)
    lungs[:, :, :2] = False
    incs = [{"name": "a", "centre_mm": (-10.0, 0.0, 0.0), "radius_mm": 6.0, "contrast": 4.0,
             "kind": "stiff", "lung": "right"},
            {"name": "b", "centre_mm": (12.0, 0.0, 0.0), "radius_mm": 6.0, "contrast": 0.25,
             "kind": "soft", "lung": "left"}]
    E = np.full(g.shape, 800.0)
    for inc in incs:
        E[np.linalg.norm(X - np.array(inc["centre_mm"]), axis=-1) <= 6.0] *= inc["contrast"]
    return g, lungs, E, incs


def test_a_known_contrast_is_recovered_exactly_and_a_flat_map_has_none(tmp_path):
    """E 800 Pa with one ball 4× and one 1/4×, 8 mm apart at their surfaces (inside each
    other's 10 mm shell, which must leave the other ball out): contrasts 4 and 1/4 exactly;
    E* = half the truth has the same contrasts (recovered / true = 1) and a scale of 2; a
    constant E* has contrast 1."""
    g, lungs, E, incs = _two_balls()
    rows = inclusion_contrasts(0.5 * E, E, g, lungs, incs)
    assert [r["true_contrast"] for r in rows] == pytest.approx([4.0, 0.25], rel=1e-12)
    assert [r["recovered_over_true"] for r in rows] == pytest.approx([1.0, 1.0], rel=1e-12)
    assert [r["fraction_recovered"] for r in rows] == pytest.approx([1.0, 1.0], rel=1e-12)
    assert rows[0]["E_true_inside_Pa"] == pytest.approx(3200.0)
    assert rows[0]["E_true_outside_Pa"] == pytest.approx(800.0)
    assert rows[0]["voxels_inside"] > 0 and rows[0]["voxels_outside"] > 0
    flat = inclusion_contrasts(np.full(g.shape, 500.0), E, g, lungs, incs)
    assert [r["recovered_contrast"] for r in flat] == pytest.approx([1.0, 1.0])
    assert [r["fraction_recovered"] for r in flat] == pytest.approx([0.0, 0.0], abs=1e-12)
    # half the log-contrast: E* = 800 · c^½ inside, 800 around
    half = np.where(E != 800.0, 800.0 * np.sqrt(E / 800.0), 800.0)
    part = inclusion_contrasts(half, E, g, lungs, incs)
    assert [r["fraction_recovered"] for r in part] == pytest.approx([0.5, 0.5], rel=1e-12)
    sf = scale_free_error(0.5 * E, E, lungs)
    assert sf["scale"] == pytest.approx(2.0) and sf["median_relative_error"] == pytest.approx(0)
    files, rows2 = write_inclusions(tmp_path, 0.5 * E, E, g, lungs, incs)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(files) == [
        "E_inclusions.png", "inclusions.csv"]
    with open(tmp_path / "inclusions.csv", encoding="utf-8", newline="") as f:
        read = list(csv.DictReader(f))
    assert [float(r["true_contrast"]) for r in read] == pytest.approx([4.0, 0.25])
    assert rows2 == rows


def test_the_contrast_refuses_a_bad_shell():
    from voxlung.errors import InputError

    g, lungs, E, incs = _two_balls()
    with pytest.raises(InputError, match="shell_mm"):
        inclusion_contrasts(E, E, g, lungs, incs, shell_mm=0.0)


# ---------------------------------------------------------------------------- the scene
def test_mechanical_demo_scene_is_the_example_scene_and_declares_the_truths_physics():
    from voxlung.phantom.mechanical import SCENE_PHYSICS
    from voxlung.scene import load_scene

    p = Path(__file__).resolve().parent.parent / "scenes" / "mechanical_inclusions.toml"
    assert p.read_text(encoding="utf-8") == MECHANICAL_SCENE_TOML
    s = load_scene(p)
    sc = demo_scene(None, scene="mechanical")
    assert dataclasses.replace(sc, base_dir=s.base_dir) == s
    assert (s.volume.motion, s.volume.E_truth, s.volume.size) == (
        "mechanical", "inclusions", "quick")
    assert s.chain.inverse_coarsen == 2  # E* on 5 mm voxels
    assert s.constraints.anchors == SCENE_PHYSICS["anchors"]
    assert s.material.nu == SCENE_PHYSICS["nu"]
    assert s.effects.chest_wall is False and s.effects.gravity is False
    # the analytic demo keeps its phantom and its sizes
    a = demo_scene()
    assert (a.volume.motion, a.volume.E_truth, a.volume.size) == ("analytic", "default",
                                                                  "quick")
    with pytest.raises(SceneError, match="allowed 'quick', 'full'"):
        demo_scene("tiny")
    with pytest.raises(SceneError, match="allowed 'quick', 'tiny'"):
        demo_scene("full", scene="mechanical")
    assert demo_scene("tiny", scene="mechanical").chain.inverse_coarsen == 1  # 5 mm lattice
    with pytest.raises(SceneError, match="demo scene 'nope'"):
        demo_scene(scene="nope")


def test_the_phantom_keys_are_checked():
    with pytest.raises(SceneError, match="volume.motion"):
        loads_scene('[volume]\nmotion = "mechanic"\n')
    with pytest.raises(SceneError, match="volume.E_truth"):
        loads_scene('[volume]\nE_truth = "balls"\n')
    with pytest.raises(SceneError, match='options of the phantom'):
        loads_scene('[volume]\nsource = "ct"\nct = "x.nii.gz"\nmotion = "mechanical"\n')


# --------------------------------------------------------- the model check on both truths
def _chain_on_truth(monkeypatch, scene, ph, u=None):
    """The chain of ``scene`` on phantom ``ph`` with its registration replaced by the true
    reference → inhale motion (what a perfect registration would give), or by ``u``
    continued outside the lungs by its nearest lung value, as a registration's field is."""
    from types import SimpleNamespace

    from scipy import ndimage

    import voxlung.phantom
    import voxlung.registration
    from voxlung.pipeline.chain import ModelMisfitWarning, run_chain
    from voxlung.pipeline.cycle import build_model

    monkeypatch.setattr(voxlung.phantom, "make_phantom", lambda *a, **k: ph)
    model = build_model(scene)
    if u is None:
        u = model.truth_displacement
    else:
        idx = ndimage.distance_transform_edt(~model.lungs, return_distances=False,
                                             return_indices=True)
        u = u[tuple(idx)]
    monkeypatch.setattr(voxlung.registration, "register", lambda *a, **k: SimpleNamespace(
        displacement=u, confidence=np.ones(model.grid.shape), diagnostics={}))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ch = run_chain(scene, model)
    return ch, [w for w in caught if issubclass(w.category, ModelMisfitWarning)]


def _small(scene):
    """The scene at the tiny size with a short inverse (10 mm lattice, regions then 20 mm
    blocks, 10 iterations each)."""
    return dataclasses.replace(
        scene, volume=dataclasses.replace(scene.volume, size="tiny"),
        chain=dataclasses.replace(scene.chain, inverse_coarsen=2,
                                  inverse_stages=("regions", "blocks"), inverse_block=2,
                                  inverse_maxiter=10))


def test_the_model_check_is_silent_on_the_mechanical_truth(monkeypatch, inc_tiny, mech_U,
                                                          tmp_path):
    """The mechanical scene's chain on its phantom's true motion (solved on the CT lattice):
    the model with E* explains it (ratio under 1, no ModelMisfitWarning) and the report
    carries the inclusion table beside the truth."""
    from voxlung.report.chain import chain_markdown, write_chain

    scene = _small(demo_scene(None, scene="mechanical"))
    ph = dataclasses.replace(inc_tiny, motion="mechanical")
    ch, fired = _chain_on_truth(monkeypatch, scene, ph, u=mech_U.U)
    c = ch.model_check
    assert c["explains_motion"] and c["ratio"] < 1.0, c
    assert not fired
    assert len(ch.model.truth_inclusions) == 4
    md = chain_markdown(ch)
    assert "## Inclusions" in md and "| left lower, stiff |" in md
    assert "made by voxlung's forward model" in md and "analytic model" not in md
    files = write_chain(ch, tmp_path)
    assert "inclusions.csv" in files and "E_inclusions.png" in files


def test_the_model_check_fires_on_the_analytic_truth(monkeypatch):
    """The analytic demo scene's chain on its phantom's true (analytic) motion, at the tiny
    size: the model with E* cannot explain it (ratio above 2), a ModelMisfitWarning says so,
    and the report has no inclusion table."""
    from voxlung.report.chain import chain_markdown

    scene = _small(demo_scene())
    ph = make_phantom("tiny")
    ch, fired = _chain_on_truth(monkeypatch, scene, ph)
    c = ch.model_check
    assert not c["explains_motion"] and c["ratio"] > 2.0, c
    assert len(fired) == 1
    md = chain_markdown(ch)
    assert "## Inclusions" not in md and "analytic model" in md


def test_a_run_folder_with_the_inclusion_files_is_a_run_folder(tmp_path):
    """`demo --scene mechanical --overwrite` must accept its own earlier folder: the
    inclusion files are run files (they were listed nowhere, so a second run refused the
    first one's folder as holding other files), and a stranger file is still refused."""
    from voxlung.errors import OutputPathError
    from voxlung.report.runfolder import check_run_folder

    d = tmp_path / "run"
    d.mkdir()
    for name in ("run.json", "report.md", "inclusions.csv", "E_inclusions.png"):
        (d / name).write_text("x", encoding="utf-8")
    assert check_run_folder(d, overwrite=True) == d
    e = tmp_path / "other"
    e.mkdir()
    (e / "inclusions.csv").write_text("x", encoding="utf-8")
    (e / "notes.txt").write_text("x", encoding="utf-8")
    with pytest.raises(OutputPathError):
        check_run_folder(e, overwrite=True)


def test_the_demo_scenes_benchmark_is_registered():
    """`voxlung bench demo-scenes` loads its module (the measurement itself takes minutes:
    both demos end to end, see the module docstring)."""
    from voxlung.cli.bench import BENCHMARKS, load_benchmark

    assert BENCHMARKS["demo-scenes"] == "bench_demo_scenes.py"
    mod = load_benchmark("demo-scenes")
    assert callable(mod.run_benchmark) and callable(mod.main)
    assert [t["title"] for t in mod.TABLES][0].startswith("Demo scenes")
