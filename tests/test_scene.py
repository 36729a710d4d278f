"""Scenes: the TOML language, its validation, the effects engine and the breathing cycle.

Physics checked here:
* superposition of the unit load patterns equals a direct solve with the combined load at
  every output time (linearity; 1e-8 relative);
* calibration reaches the target tidal volume (1e-9 relative) and the implied compliance is
  ΔV/|Δp|;
* a column standing on chest-wall springs under its own weight (ν = 0): the nodal solution is
  the exact ``u_z(z) = −ρgL/k − (ρg/E)(L z − z²/2)``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from voxlung.cli import main
from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.mechanics import MechanicsProblem
from voxlung.pipeline.cycle import (
    UnsupportedGravityError,
    ellipsoid_lungs,
    scene_numbers,
    solve_cycle,
)
from voxlung.scene import Scene, SceneError, load_scene, parse_scene, scene_template
from voxlung.scene.breathing import (
    CM_H2O_PA,
    csv_waveform,
    gravity_ramp,
    output_times,
    seed_waveform,
    voxel_strain,
)
from voxlung.scene.effects import decide_effects

# ------------------------------------------------------------------ small fixtures
TOY = {"scene": {"name": "toy"}, "volume": {"source": "phantom"},
       "material": {"E": 1000.0, "density": 250.0},
       "loading": {"calibrate": "volume", "target_volume_ml": 15.0},
       "time": {"dt_s": 0.5}, "solver": {"rtol": 1e-11},
       "effects": {"nonlinear_geometry": False}}


def toy_scene(**sections) -> Scene:
    d = {k: dict(v) for k, v in TOY.items()}
    for k, v in sections.items():
        d.setdefault(k, {}).update(v)
    return parse_scene(d)


@pytest.fixture(scope="module")
def toy_model():
    return ellipsoid_lungs(gradient=0.8)


# ------------------------------------------------------------------ the language
def test_template_parses_to_the_defaults(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(scene_template(), encoding="utf-8")
    s = load_scene(p)
    d = parse_scene({})
    assert dataclasses.replace(s, name=d.name, base_dir=d.base_dir) == d


@pytest.mark.parametrize("doc, fragment", [
    ({"volume": {"sourse": "phantom"}}, "unknown key 'volume.sourse'"),
    ({"colume": {}}, "unknown key 'colume'"),
    ({"volume": {"source": "mri"}}, "volume.source = 'mri'"),
    ({"material": {"nu": 0.5}}, "material.nu = 0.5"),
    ({"material": {"nu": "0.3"}}, "material.nu = '0.3': expected a number"),
    ({"material": {"E": -5.0}}, "material.E = -5.0"),
    ({"material": {"porosity": 1.0}}, "material.porosity = 1.0"),
    ({"material": {"permeability_m2": 0.0}}, "material.permeability_m2 = 0.0"),
    ({"time": {"dt_s": 0.0}}, "time.dt_s = 0.0"),
    ({"time": {"dt_s": -0.1}}, "time.dt_s = -0.1"),
    ({"time": {"period_s": float("nan")}}, "must be finite"),
    ({"time": {"dt_s": 0.3}}, "whole steps"),
    ({"time": {"output_times_s": [0.0, 3.0, 2.0]}}, "times must increase"),
    ({"time": {"output_times_s": [0.0, 6.0]}}, "within [0, 5] s"),
    ({"loading": {"target_volume_ml": -100.0}}, "loading.target_volume_ml = -100.0"),
    ({"loading": {"amplitude_Pa": -100.0, "calibrate": "volume"}}, "exclusive"),
    ({"loading": {"calibrate": "none"}}, "loading.amplitude_Pa"),
    ({"loading": {"gravity_m_s2": [0, 9.8]}}, "three finite numbers"),
    ({"effects": {"gravity": "yes"}}, 'true, false or "auto"'),
    ({"effects": {"magnetism": True}}, "unknown key 'effects.magnetism'"),
    ({"constraints": {"anchors": ["apex", "knee"]}}, "'knee' is not allowed"),
    ({"solver": {"method": "lu"}}, "solver.method = 'lu'"),
    ({"volume": {"source": "ct"}}, "volume.ct"),
    ({"volume": {"source": "4dct", "phases": ["a.nii"]}}, "at least two"),
])
def test_bad_scene_keys_name_the_key_the_value_and_what_is_allowed(doc, fragment):
    with pytest.raises(SceneError, match=None) as e:
        parse_scene(doc)
    assert fragment in str(e.value)


def test_scene_file_errors_name_the_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[volume]\nsource = \n", encoding="utf-8")
    with pytest.raises(SceneError, match="bad.toml: not a valid TOML"):
        load_scene(p)
    with pytest.raises(SceneError, match="no such scene file"):
        load_scene(tmp_path / "missing.toml")


def test_explicit_output_times():
    sc = parse_scene({"time": {"output_times_s": [0.0, 2.0, 4.5]}})
    np.testing.assert_array_equal(sc.time.times(), [0.0, 2.0, 4.5])
    assert len(parse_scene({}).time.times()) == 51


def test_waveforms_and_time_axis(tmp_path):
    w = seed_waveform(5.0, 2.0)
    assert w(0.0) == pytest.approx(0.0, abs=1e-12)
    assert w(2.0) == pytest.approx(1.0, abs=1e-6)
    assert w(5.0) == pytest.approx(0.0, abs=1e-12)
    assert w(1.0) == pytest.approx(0.5, abs=1e-3)
    t = output_times(5.0, 0.1)
    assert len(t) == 51 and t[-1] == pytest.approx(5.0)
    with pytest.raises(InputError, match="dt_s"):
        output_times(5.0, 0.0)
    with pytest.raises(InputError, match="whole steps"):
        output_times(5.0, 0.3)
    np.testing.assert_allclose(gravity_ramp([0.0, 0.5, 1.0, 3.0], 1.0), [0, 0.5, 1, 1])
    p = tmp_path / "w.csv"
    p.write_text("time_s,pressure_Pa\n0,0\n1,-100\n2,nan\n", encoding="utf-8")
    with pytest.raises(InputError, match="sample 3 is not finite"):
        csv_waveform(p)
    p.write_text("time_s,pressure_Pa\n0,0\n1,-100\n1,0\n", encoding="utf-8")
    with pytest.raises(InputError, match="strictly increase"):
        csv_waveform(p)


# ------------------------------------------------------------------ effects
def test_seed_parameters_leave_poroelasticity_and_inertia_off_with_the_reason(toy_model):
    """DESIGN §6: k = 1e-5 m², μ = 1.83e-5 Pa·s, E ≈ 1 kPa, T = 5 s → drained, quasi-static."""
    sc = toy_scene(material={"E": 1000.0, "density": 700.0})
    model = dataclasses.replace(toy_model, E=np.where(toy_model.lungs, 1000.0, 0.0),
                                density=np.where(toy_model.lungs, 700.0, 0.0))
    d = decide_effects(sc, scene_numbers(sc, model))
    assert not d["poroelastic"].enabled and "drained" in d["poroelastic"].reason
    assert d["poroelastic"].number < 1e-3
    assert not d["inertia"].enabled and "quasi-static" in d["inertia"].reason
    assert not d["heterogeneity"].enabled  # uniform E
    support = d["chest_wall"]
    assert d["gravity"].enabled and support.enabled


def test_low_permeability_short_period_calls_for_poroelasticity_and_its_time_step_rule(
        toy_model):
    """Poroelasticity is built (tests/test_poro.py runs its cycle); a step of period/2 is
    refused before any solve."""
    sc = toy_scene(material={"permeability_m2": 1e-13}, time={"period_s": 1.0, "dt_s": 0.5,
                                                               "inhale_s": 0.4},
                   effects={"inertia": False})
    d = decide_effects(sc, scene_numbers(sc, toy_model))
    assert d["poroelastic"].enabled and "cannot leave" in d["poroelastic"].reason
    with pytest.raises(InputError, match="too large for backward Euler"):
        solve_cycle(sc, toy_model)


def test_disabled_effects_never_enter_their_code(toy_model, monkeypatch):
    """Gravity off and chest wall off: the gravity load and the springs are never built."""
    import voxlung.mechanics.loads as loads

    def boom(*a, **k):
        raise AssertionError("a disabled effect's operator was built")

    monkeypatch.setattr(loads, "gravity_load", boom)
    monkeypatch.setattr(loads, "foundation_springs", boom)
    sc = toy_scene(effects={"gravity": False, "chest_wall": False})
    res = solve_cycle(sc, toy_model)
    assert set(res.patterns) == {"pressure"} and res.stats["solves"] == 1
    support = res.decisions["chest_wall"]
    assert not res.decisions["gravity"].enabled and not support.enabled
    sc_on = toy_scene(effects={"gravity": True, "chest_wall": True})
    with pytest.raises(AssertionError, match="disabled effect"):
        solve_cycle(sc_on, toy_model)


def test_gravity_with_nothing_to_carry_it_is_a_named_error_before_any_solve(toy_model,
                                                                            monkeypatch):
    import voxlung.mechanics.problem as problem

    monkeypatch.setattr(problem.MechanicsProblem, "discretise",
                        lambda self: (_ for _ in ()).throw(AssertionError("solved")))
    sc = toy_scene(material={"E": 200.0}, effects={"gravity": True, "chest_wall": False})
    with pytest.raises(UnsupportedGravityError, match="chest wall is off"):
        solve_cycle(sc, toy_model)


def test_calibration_target_larger_than_the_lung_is_refused(toy_model):
    sc = toy_scene(loading={"target_volume_ml": 1.1 * toy_model.lung_volume_ml})
    with pytest.raises(SceneError, match="larger than the lung"):
        solve_cycle(sc, toy_model)


# ------------------------------------------------------------------ the cycle
@pytest.mark.filterwarnings("ignore::voxlung.pipeline.cycle.LargeStrainWarning")
def test_superposition_equals_solving_each_time_step(toy_model):
    """u(t) = a_p(t) u_p + a_g(t) u_g against a direct solve with the combined load (gravity
    ramped onto the CT: with the default "ct" reference a_g is 0)."""
    sc = toy_scene(effects={"gravity": True, "chest_wall": True},
                   loading={"gravity_reference": "unloaded"})
    res = solve_cycle(sc, toy_model)
    assert res.stats["solves"] == 2
    E = res.patterns["pressure"].problem.E
    kw = dict(nu=sc.material.nu, anchors=toy_model.anchors(sc.constraints.anchors),
              support_stiffness=sc.constraints.chest_wall_stiffness_Pa_per_mm,
              support_faces=res.patterns["pressure"].problem.support_faces,
              support_mode=res.patterns["pressure"].problem.support_mode)
    for k in (1, 3, 6, 9):
        a_p, a_g = res.factors["pressure"][k], res.factors["gravity"][k]
        direct = MechanicsProblem(toy_model.grid, toy_model.lungs, E, pleural_pressure=a_p,
                                  density=a_g * toy_model.density,
                                  gravity=sc.loading.gravity_m_s2, **kw).solve(
            method="direct", rtol=1e-12)
        u = res.displacement(k)
        scale = np.abs(direct.displacement).max()
        assert np.abs(u - direct.displacement).max() <= 1e-8 * scale


def test_calibration_reaches_the_target_volume_and_reports_compliance(toy_model):
    sc = toy_scene(effects={"gravity": False, "chest_wall": False})
    res = solve_cycle(sc, toy_model)
    c = res.calibration
    assert c["tidal_volume_ml"] == pytest.approx(15.0, rel=1e-9)
    assert np.max(res.volume_ml) == pytest.approx(15.0, rel=1e-9)
    assert c["amplitude_Pa"] < 0  # a drop of pleural pressure inflates
    assert c["compliance_ml_per_cmh2o"] == pytest.approx(
        15.0 / (abs(c["peak_pressure_Pa"]) / CM_H2O_PA), rel=1e-12)
    # linear: twice the target, twice the pressure, the same compliance
    res2 = solve_cycle(toy_scene(effects={"gravity": False, "chest_wall": False},
                                 loading={"target_volume_ml": 30.0}), toy_model)
    assert res2.calibration["peak_pressure_Pa"] == pytest.approx(
        2 * c["peak_pressure_Pa"], rel=1e-8)
    assert res.stats["base_motion_direction"] == "inferior"


def test_column_on_springs_under_its_own_weight_is_exact():
    """ν = 0 column (1 × 1 × n voxels) on normal springs at its bottom voxel, gravity −z.

    Exact: u_z(z) = −ρgL/k − (ρg/E)(L z − z²/2) (hex8 with lumped = consistent body load is
    nodally exact for this 1D state)."""
    n, h = 12, 2.0
    grid = VoxelGrid((n, 1, 1), (h, h, h))
    mask = np.ones(grid.shape, bool)
    bottom = np.zeros_like(mask)
    bottom[0] = True
    E, rho, g, k = 500.0, 300.0, 9.80665, 40.0            # Pa, kg/m³, m/s², Pa/mm
    sol = MechanicsProblem(grid, mask, E, nu=0.0, density=rho, gravity=(0, 0, -g),
                           support_stiffness=k, support_faces=bottom).solve(
        method="direct", rtol=1e-12)
    L = n * h
    z = np.arange(n + 1) * h
    exact = -rho * g * L / 1000.0 / k - (rho * g / E) * (L * z - z ** 2 / 2) / 1000.0  # mm
    uz = sol.nodal_displacement[:, 0, 0, 2]
    assert np.abs(uz - exact).max() <= 1e-9 * np.abs(exact).max()
    assert np.abs(sol.nodal_displacement[..., :2]).max() <= 1e-9 * np.abs(exact).max()


def test_voxel_strain_of_a_homogeneous_stretch_is_exact():
    grid = VoxelGrid((3, 4, 5), (1.0, 2.0, 3.0))
    mask = np.ones(grid.shape, bool)
    F = np.array([[0.01, 0.002, 0.0], [0.002, -0.003, 0.001], [0.0, 0.001, 0.02]])
    ng = grid.node_grid()
    X = ng.voxel_centres() - ng.origin
    u = X @ F.T
    eps = voxel_strain(u, grid.spacing, mask)
    np.testing.assert_allclose(eps, np.broadcast_to(0.5 * (F + F.T), eps.shape), atol=1e-14)


def test_voxel_strain_and_principal_strains_equal_their_reference_twins():
    """The edge-difference strain equals the 8-corner sum on a random field (anisotropic
    voxels, a sparse mask); the closed-form principal strains equal LAPACK's to 1e-12 of
    the tensor's norm for distinct eigenvalues and to 1e-7 for degenerate tensors (zero,
    isotropic, two equal: the cubic's double root), and come out ascending."""
    from voxlung.scene.breathing import principal_strains, principal_strains_ref, voxel_strain_ref

    rng = np.random.default_rng(5)
    u = rng.standard_normal((7, 9, 11, 3))
    mask = rng.random((6, 8, 10)) < 0.4
    a = voxel_strain(u, (1.0, 1.3, 2.0), mask)
    b = voxel_strain_ref(u, (1.0, 1.3, 2.0), mask)
    assert a.shape == b.shape == (int(mask.sum()), 3, 3)
    assert np.abs(a - b).max() <= 1e-14 * np.abs(b).max()
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    special = np.stack([np.zeros((3, 3)), 0.02 * np.eye(3),
                        Q @ np.diag([0.01, 0.01, -0.03]) @ Q.T,
                        Q @ np.diag([1e-9, 2e-9, 2e-9]) @ Q.T])
    eps = np.concatenate([a, 1e3 * a[:5], special])
    lam, ref = principal_strains(eps), principal_strains_ref(eps)
    scale = np.maximum(np.linalg.norm(eps, axis=(1, 2)), 1e-300)
    err = np.abs(lam - ref).max(axis=1) / scale
    assert err[:-4].max() <= 1e-12  # distinct eigenvalues
    assert err[-4:].max() <= 1e-7  # a double root of the cubic: ~sqrt(machine epsilon)
    assert np.all(np.diff(lam, axis=1) >= -1e-15 * scale[:, None])
    assert np.all(lam[-4] == 0.0)


# ------------------------------------------------------------------ commands
def _template_keys():
    """(section, key, value text, comment) of every key line of the template, commented
    out or not (a ``[section]`` header, commented or not, opens a section)."""
    import re

    section, out = "", []
    for line in scene_template().splitlines():
        body = line.lstrip("# ").rstrip() if line.startswith("#") else line
        m = re.match(r"^\[([\w.]+)\]", body)
        if m:
            section = m.group(1)
            continue
        m = re.match(r"^(\w+) = (\S.*?)(?:\s+#\s?(.*))?$", body)
        if m and section and not line.startswith("# ---"):
            out.append((section, m.group(1), m.group(2), m.group(3) or ""))
    return out


#: keys that a value needs beside it (the parser refuses it alone, by design)
_COMPANIONS = {("volume", "source", "ct"): {"volume": {"ct": "phantom/ct_phase05.nii.gz"},
                                            "material": {"E": "hu-rule", "density": "hu"}},
               ("volume", "source", "4dct"): {
                   "volume": {"phases": ["phantom/ct_phase00.nii.gz",
                                         "phantom/ct_phase05.nii.gz"],
                              "reference_phase": 1, "inhale_phase": 0},
                   "material": {"E": "hu-rule", "density": "hu"}},
               ("labels", "source", "file"): {"labels": {"file": "phantom/labels.nii.gz"}},
               ("material", "E", "map"): {"material": {"E_map": "phantom/E.nii.gz"}},
               ("loading", "waveform", "csv"): {"loading": {"waveform_csv": "run/volume.csv"}},
               ("loading", "calibrate", "none"): {"loading": {"amplitude_Pa": -300.0}},
               ("loading", "amplitude_Pa", "-300"): {"loading": {"calibrate": "none"}},
               ("loading", "gravity_ramp_s", "1.0"): {"loading": {
                   "gravity_reference": "unloaded"}}}


def _doc(section, key, value, extra=None):
    try:  # Python ≥ 3.11
        import tomllib
    except ModuleNotFoundError:  # pragma: no cover - Python 3.10
        import tomli as tomllib

    d = {}
    for sec, kv in (extra or {}).items():
        d.setdefault(sec, {}).update(kv)
    parts = section.split(".")
    t = d
    for p in parts:
        t = t.setdefault(p, {})
    t[key] = tomllib.loads(f"v = {value}")["v"]
    if parts[0] in ("registration", "fusion", "inverse", "validation"):
        d.setdefault("registration", {})
    if parts == ["volume", "synthetic_motion"]:
        d["volume"].update(source="ct", ct="phantom/ct_phase05.nii.gz")
        d.setdefault("material", {}).update(E="hu-rule", density="hu")
    return d


def test_every_value_the_template_offers_is_accepted():
    """Each key's shown value, and each quoted alternative its comment offers ("a" | "b"),
    parses (with the keys that value needs beside it)."""
    import re

    keys = _template_keys()
    assert len(keys) >= 80
    for section, key, value, comment in keys:
        extra = _COMPANIONS.get((section, key, value.strip('"')))
        parse_scene(_doc(section, key, value, extra))
        offered = re.findall(r'"([\w-]+)"(?:\s*\([^)]*\))?\s*(?:\||$)', comment)
        if "|" in comment:
            for alt in offered:
                extra = _COMPANIONS.get((section, key, alt))
                parse_scene(_doc(section, key, f'"{alt}"', extra))


def test_the_template_names_only_what_the_repository_makes():
    """Files in the template are the outputs of ``voxlung phantom`` and ``voxlung run`` or
    scenes of the repository."""
    import re
    from pathlib import Path

    import voxlung.cli.phantom as phantom_cli
    from voxlung.report.runfolder import RUN_FILES

    text = scene_template()
    root = Path(__file__).resolve().parent.parent
    for name in set(re.findall(r"phantom/([\w.]+)", text)):
        assert name in phantom_cli.__doc__ or re.sub(r"\d\d", "00", name) in \
            phantom_cli.__doc__, name
    for name in set(re.findall(r"run/([\w.]+)", text)):
        assert name in RUN_FILES, name
    for name in set(re.findall(r"scenes/[\w.]+\.toml", text)):
        assert (root / name).is_file(), name
    files = set(re.findall(r'"([\w./:-]+\.(?:nii\.gz|csv|toml))"', text))
    assert files and all(f.startswith(("phantom/", "run/")) for f in files), files


def test_solver_tolerances_obey_one_rule_and_newton_follows_rtol():
    from voxlung.scene import SolverSpec
    from voxlung.scene.spec import TOLERANCE_MAX, TOLERANCES

    assert parse_scene({"solver": {"rtol": 1e-10}}).solver.newton_rtol == 1e-10
    assert parse_scene({"solver": {"rtol": 1e-10, "newton_rtol": 1e-7}}).solver.newton_rtol \
        == 1e-7
    d = parse_scene({}).solver
    assert (d.rtol, d.newton_rtol, d.inverse_rtol, d.inverse_ftol, d.fusion_rtol,
            d.fusion_maxiter, d.calibration_rtol, d.calibration_maxiter) == (
        1e-8, 1e-8, 1e-6, 1e-7, 1e-6, 500, 0.01, 6)
    for k in TOLERANCES:
        for bad in (0.0, -1e-3, 2 * TOLERANCE_MAX):
            with pytest.raises(SceneError, match=f"solver.{k} = "):
                parse_scene({"solver": {k: bad}})
            with pytest.raises(SceneError, match=f"solver.{k} = "):
                SolverSpec(**{k: bad})
        assert getattr(parse_scene({"solver": {k: TOLERANCE_MAX}}).solver, k) == TOLERANCE_MAX
    with pytest.raises(SceneError, match="solver.fusion_maxiter = 0"):
        parse_scene({"solver": {"fusion_maxiter": 0}})


def test_scene_init_writes_a_template_that_loads_and_refuses_to_overwrite(tmp_path, capsys):
    p = tmp_path / "my.toml"
    assert main(["scene", "init", str(p)]) == 0
    assert load_scene(p).volume.source == "phantom"
    assert main(["scene", "init", str(p)]) == 2
    assert "exists" in capsys.readouterr().err


def test_effects_command_lists_every_effect_with_its_reason(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text('[volume]\nsource = "phantom"\n[material]\nE = 1000.0\n', encoding="utf-8")
    assert main(["effects", str(p)]) == 0
    out = capsys.readouterr().out
    for e in ("heterogeneity", "gravity", "chest_wall", "poroelastic", "nonlinear_geometry",
              "inertia"):
        assert e in out
    assert "drained" in out and "quasi-static" in out


def test_run_command_bad_scene_writes_nothing(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text('[time]\ndt_s = -1\n', encoding="utf-8")
    out = tmp_path / "run"
    assert main(["run", str(p), "--out", str(out)]) == 2
    assert "time.dt_s = -1" in capsys.readouterr().err
    assert not out.exists()


def test_example_scenes_load():
    from pathlib import Path

    d = Path(__file__).resolve().parent.parent / "scenes"
    names = sorted(q.name for q in d.glob("*.toml"))
    assert {"seed_patient1.toml", "seed_patient2.toml", "gravity_on.toml", "gravity_off.toml",
            "popi_ct.toml", "full_pipeline.toml"} <= set(names)
    for q in d.glob("*.toml"):
        load_scene(q)


@pytest.mark.filterwarnings("ignore::voxlung.pipeline.cycle.LargeStrainWarning")
def test_4dct_scene_calibrates_to_the_volume_change_between_its_phases(tmp_path):
    """Two phantom phases written as CT files: the lungs are segmented from HU in both, and
    the breath is calibrated to their volume difference (close to the phantom's truth)."""
    from voxlung.io import write_image
    from voxlung.phantom import make_phantom
    from voxlung.pipeline.cycle import build_model

    ph = make_phantom("quick", seed=0)
    for p in (0, ph.reference_phase):
        write_image(tmp_path / f"p{p:02d}.nii.gz", np.rint(ph.ct[p]).astype(np.int16), ph.grid)
    sc = parse_scene({"volume": {"source": "4dct", "phases": ["p05.nii.gz", "p00.nii.gz"],
                                 "reference_phase": 0, "inhale_phase": 1},
                      "loading": {"calibrate": "phases"},
                      "effects": {"gravity": False, "chest_wall": False,
                                  "nonlinear_geometry": False},
                      "time": {"dt_s": 1.0}}, base_dir=tmp_path)
    model = build_model(sc)
    truth = (ph.lung_masks_phase[0].sum() - ph.lung_masks_phase[ph.reference_phase].sum()) \
        * ph.grid.voxel_volume / 1000.0
    assert model.phase_volume_change_ml == pytest.approx(truth, rel=0.15)
    res = solve_cycle(sc, model)
    assert res.calibration["tidal_volume_ml"] == pytest.approx(model.phase_volume_change_ml,
                                                               rel=1e-9)
    with pytest.raises(SceneError, match="inhale phase is not larger"):
        bad = dataclasses.replace(sc, volume=dataclasses.replace(sc.volume, reference_phase=1,
                                                                 inhale_phase=0))
        solve_cycle(bad, build_model(bad))


def test_the_scene_breathing_models_are_phantom_motion_models():
    """The scene's vocabulary of synthetic breaths is a subset of what the phantom makes."""
    from voxlung.phantom.breath import MOTION_MODELS
    from voxlung.scene.spec import BREATHING_MODELS

    assert set(BREATHING_MODELS) <= set(MOTION_MODELS)
    assert "mechanical" not in BREATHING_MODELS  # the chain would judge its own model
