"""Synthetic breathing on the POPI CT (:mod:`voxlung.phantom.breath`) and its example scene
(``scenes/popi_synthetic_breath.toml``, ``[volume.synthetic_motion]``): the scene parses and
names bad keys; the factory's pair has the declared motion, its segmented volume change
agrees with the truth's, its landmarks and inverse truth are consistent; the chain runs
through the scene on a toy lattice. POPI-dependent tests skip without the sample data.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from voxlung.scene import SceneError, load_scene, loads_scene

ROOT = Path(__file__).resolve().parent.parent
SCENE = ROOT / "scenes" / "popi_synthetic_breath.toml"

_BASE = '''
[volume]
source = "ct"
ct = "data:popi-4dct-phase00-2mm.nii.gz"
[volume.synthetic_motion]
{synth}
[material]
E = "hu-rule"
density = "hu"
[loading]
calibrate = "phases"
[registration]
preset = "fast"
'''


def _scene(synth: str = "", extra: str = ""):
    return loads_scene(_BASE.format(synth=synth) + extra, base_dir=ROOT)


def test_example_scene_parses():
    sc = load_scene(SCENE)
    v = sc.volume
    sm = v.synthetic_motion
    assert v.source == "ct" and v.two_phases
    assert (v.reference_phase, v.inhale_phase) == (1, 0)  # synthetic exhale → the CT
    assert sm.model == "analytic" and sm.base_motion_mm == 15.0 and sm.density_change
    assert sm.coarsen == 2 and sm.landmarks == 300
    assert sc.loading.calibrate == "phases"
    assert sc.chain is not None and sc.chain.inverse
    assert "SYNTHETIC" in SCENE.read_text(encoding="utf-8")  # the header says what it is
    # defaults of the table
    d = _scene().volume.synthetic_motion
    assert (d.model, d.base_motion_mm, d.noise_hu, d.coarsen) == ("analytic", 15.0, 15.0, 2)


@pytest.mark.parametrize("synth, extra, match", [
    ("modle = 'large'", "", r"unknown key 'volume\.synthetic_motion\.modle'.*allowed in "
                            r"\[volume\.synthetic_motion\].*base_motion_mm"),
    ("model = 'mechanical'", "", r"volume\.synthetic_motion\.model = 'mechanical'.*own "
                                 r"mechanics.*'analytic', 'large'"),
    ("model = 'random'", "", r"model = 'random'.*volume-neutral.*allowed: 'analytic', "
                             r"'large'"),
    ("model = 'sinus'", "", r"volume\.synthetic_motion\.model = 'sinus': allowed: "
                            r"'analytic', 'large'"),
    ("base_motion_mm = -3", "", r"volume\.synthetic_motion\.base_motion_mm = -3\.0: allowed"),
    ("base_motion_mm = '15'", "", r"base_motion_mm = '15': expected a number in mm"),
    ("density_change = 1", "", r"density_change = 1: expected true or false"),
    ("landmarks = 3", "", r"volume\.synthetic_motion\.landmarks = 3: allowed: 10 ≤ value"),
    ("coarsen = 2.5", "", r"coarsen = 2\.5: expected an integer"),
    ("", "[labels]\nsource = 'file'\nfile = 'x.nii.gz'\n", r"labels\.source = \"file\".*"
                                                           r"synthetic_motion"),
])
def test_bad_synthetic_keys_are_named(synth, extra, match):
    with pytest.raises(SceneError, match=match):
        _scene(synth, extra)


def test_synthetic_table_needs_a_ct_and_fixes_the_phases():
    with pytest.raises(SceneError, match=r"synthetic_motion.*needs volume\.source = \"ct\""):
        loads_scene("[volume]\nsource = 'phantom'\n[volume.synthetic_motion]\n")
    text = _BASE.format(synth="").replace("[volume.synthetic_motion]",
                                          "reference_phase = 0\n[volume.synthetic_motion]")
    with pytest.raises(SceneError, match=r"reference_phase = 0.*phase 0 \(end-inhale\)"):
        loads_scene(text, base_dir=ROOT)
    # without the table a single CT still has one phase
    one = _BASE.replace("[volume.synthetic_motion]\n{synth}\n", "")
    with pytest.raises(SceneError, match=r"calibrate = \"phases\": needs two phases"):
        loads_scene(one, base_dir=ROOT)
    with pytest.raises(SceneError, match=r"chain registers two phases.*synthetic_motion"):
        loads_scene(one.replace('calibrate = "phases"', "target_volume_ml = 400"),
                    base_dir=ROOT)


@pytest.fixture(scope="module")
def small_source(popi_2mm):
    """The POPI 2 mm CT prepared on a heavily reduced lattice: a 3.9 mm warp source, the pair
    on 7.8 × 7.8 × 8 mm (35 × 37 × 46)."""
    from voxlung.io import read_image
    from voxlung.phantom.breath import breath_source

    ct, g = read_image(popi_2mm)
    return breath_source(ct, g, source_factor=2, factor=2)


@pytest.fixture(scope="module")
def small_pair(small_source):
    from voxlung.phantom.breath import breath_pair

    return breath_pair(small_source, "analytic", amplitude_mm=12.0, seed=0)


def test_synthetic_pair_has_the_declared_motion(small_pair):
    """The base rises by the declared excursion (12 mm; the fitted model gives the right
    dome 12 (1 ± 0.05) mm, the left 0.85 of it) and the segmented lungs of the two phases
    shrink by what the truth field says, ∫ (det(I + ∇U_L) − 1) dV. Measured: max |u_z|
    12.1 mm, base (lowest 15 %) 95th percentile 11.0 mm, segmented −397 mL vs truth −396 mL
    (0.5 %); 15 mm: −519 vs −492 mL (5 %). Bound: 10 %."""
    import warnings

    from voxlung.segment import segment_lungs

    p = small_pair
    u = p.truth[p.lungs]
    z = p.grid.voxel_centres()[..., 2][p.lungs]
    base = z <= z.min() + 0.15 * (z.max() - z.min())
    assert 0.92 * 12.0 < np.abs(u[:, 2]).max() < 1.07 * 12.0
    assert np.percentile(np.abs(u[base, 2]), 95) > 0.8 * 12.0
    assert np.median(u[base, 2]) > 0.5 * 12.0  # exhale: the base rises (+z superior)
    assert np.median(np.abs(u[z >= z.max() - 0.15 * (z.max() - z.min()), 2])) < 3.0  # apex
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        vf = segment_lungs(p.fixed, p.grid).volumes_ml["lungs"]
        vm = segment_lungs(p.moving, p.grid).volumes_ml["lungs"]
    dv = p.volume_change_ml()
    assert dv < -300.0
    assert vm - vf == pytest.approx(dv, rel=0.10)
    # the density change makes the exhaled (contracted) lung denser
    assert np.median(p.moving[p.lungs]) > np.median(p.fixed[p.lungs])


def test_landmarks_and_inverse_truth_agree(small_pair):
    """Landmarks move by the lung field exactly, and the moving → fixed truth brings them
    back (trilinear on 7.8 mm voxels; measured max 0.30 mm, mean 0.012 mm)."""
    from voxlung.phantom.breath import _field_fn
    from voxlung.registration.diagnostics import sample_field

    p = small_pair
    Xf, Xm = p.landmarks(100, seed=0)
    assert Xf.shape == Xm.shape == (100, 3)
    np.testing.assert_allclose(Xm - Xf, _field_fn(p.motion.lung_field, p.grid)(Xf), atol=1e-9)
    assert np.linalg.norm(Xm - Xf, axis=1).mean() > 3.0
    v = p.inverse_truth()
    back = Xm + sample_field(v.astype(np.float32), p.grid, Xm)
    err = np.linalg.norm(back - Xf, axis=1)
    assert err.max() < 1.0 and err.mean() < 0.1
    np.testing.assert_array_equal(p.landmarks(100, seed=0)[0], Xf)  # seeded


@pytest.mark.slow
def test_chain_runs_through_the_synthetic_scene(tmp_path, popi_2mm, capsys):
    """`voxlung run` on the example scene's code path at toy size (a 3.9 mm warp source,
    7.8 mm phases, 40 landmarks, fast registration, no gravity, a 2-iteration regional
    inverse on a 15.6 mm lattice): the chain's files are written, the landmark tables hold
    every field against the synthetic truth, and the report claims no E error (there is no
    truth E). Measured: about 30 s CPU (170 s wall on the shared, heavily loaded cores)."""
    import json

    from voxlung.cli import main
    from voxlung.report.chain import CHAIN_FILES

    text = SCENE.read_text(encoding="utf-8")
    for a, b in (("landmarks = 300", "landmarks = 40\nsource_coarsen = 2"),
                 ('preset = "default"', 'preset = "fast"'),
                 ('stages = ["regions", "blocks"]', 'stages = ["regions"]'),
                 ("maxiter = 20", "maxiter = 2"), ("dt_s = 0.1", "dt_s = 1.0"),
                 ("gravity = true", "gravity = false")):
        assert a in text, a
        text = text.replace(a, b)
    scene = tmp_path / "toy.toml"
    scene.write_text(text, encoding="utf-8")
    out = tmp_path / "run"
    assert main(["run", str(scene), "--out", str(out), "--no-progress"]) == 0
    files = json.loads((out / "run.json").read_text(encoding="utf-8"))["files"]
    want = set(CHAIN_FILES)
    missing = want - set(files)
    assert not missing, missing
    rep = json.loads((out / "report.json").read_text(encoding="utf-8"))
    ch = rep["chain"]
    assert ch["inverse"]["E_error_vs_truth"] is None
    assert ch["calibration"]["segmented_volume_change_ml"] > 200.0
    errs = ch["landmark_error_mm"]
    assert {"registration", "model E0 (homogeneous)", "fused", "model E*"} <= set(errs)
    md = (out / "report.md").read_text(encoding="utf-8")
    assert "truth E" not in md and "relative error" not in md
    assert "landmark" in capsys.readouterr().out
