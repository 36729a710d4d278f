"""No user input ends in a traceback (issue 25, Deliver 6).

A table-driven sweep of bad and edge inputs across every command and its options —
missing, empty, corrupt or wrongly formatted files, a folder where a file is expected,
images on another grid, 2-D and 4-D images, NaN / inf / negative / zero / huge numbers,
malformed scene TOML in every section, landmark files with bad rows — and across the Python
API a notebook user calls with their own arrays. Each command case asserts exit status 2,
one ``voxlung CMD: error: ...`` line (argparse's own ``error:`` line for option types) and
no ``Traceback``; each API case a named error (:class:`voxlung.errors.VoxlungError`).

The cases run in-process through :func:`voxlung.cli.main`: an exception that escapes it is
the traceback a user would see. Every case fails before any computation.
"""

from __future__ import annotations

import gzip
import traceback
from pathlib import Path

import numpy as np
import pytest

from voxlung.errors import VoxlungError

# ------------------------------------------------------------------ inputs, built once


def _write_sitk(path: Path, array: np.ndarray, spacing=None, vector=False) -> None:
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(array, isVector=vector)
    if spacing is not None:
        img.SetSpacing(spacing)
    sitk.WriteImage(img, str(path))


@pytest.fixture(scope="module")
def d(tmp_path_factory) -> Path:
    """A folder of inputs: the tiny phantom's files (``ph/``), images on other grids, 2-D and
    4-D images, corrupt files, landmark and scene files with faults."""
    from voxlung.cli.phantom import write_phantom
    from voxlung.grid import LabelMap
    from voxlung.io import read_image, write_image, write_labels
    from voxlung.phantom import make_phantom

    root = tmp_path_factory.mktemp("bad_inputs")
    ph = root / "ph"
    write_phantom(make_phantom("tiny"), ph)
    ct, g = read_image(ph / "ct_phase05.nii.gz")
    lab, _ = read_image(ph / "labels.nii.gz")
    E, _ = read_image(ph / "E.nii.gz")
    u, _ = read_image(ph / "truth_u_phase00.nii.gz")

    # the same images on other grids: a crop (shape), another spacing, another origin
    crop = g.crop((0, 0, 0), (g.shape[0] - 2, g.shape[1], g.shape[2]))
    write_image(root / "ct_crop.nii.gz", ct[:-2], crop)
    write_image(root / "labels_crop.nii.gz", lab[:-2], crop)
    write_image(root / "E_crop.nii.gz", E[:-2], crop)
    write_image(root / "u_crop.nii.gz", u[:-2], crop)
    sp = g.with_spacing_origin(spacing=(4.0, 4.0, 4.0))
    write_image(root / "ct_spacing.nii.gz", ct, sp)
    write_image(root / "labels_spacing.nii.gz", lab, sp)
    write_labels(root / "labels_shifted.nii.gz",
                 LabelMap(lab.astype(np.uint8), g.with_spacing_origin(origin=(0.0, 0.0, 0.0)),
                          {"lung_left": 5, "lung_right": 4}))
    # dimensions and components
    _write_sitk(root / "img2d.nii.gz", np.zeros((8, 9), np.int16))
    _write_sitk(root / "img4d.nii.gz", np.zeros((3, 4, 5, 6), np.int16))
    _write_sitk(root / "img2comp.nii.gz", np.zeros((4, 5, 6, 2), np.float32), vector=True)
    _write_sitk(root / "slice.nii.gz", np.zeros((1, 8, 9), np.int16))
    # values
    nan = ct.astype(np.float32)
    nan[3, 4, 5] = np.nan
    _write_sitk(root / "ct_nan.nii", nan)
    write_image(root / "zeros.nii.gz", np.zeros(g.shape, np.uint8), g)
    write_image(root / "labels_float.nii.gz", lab.astype(np.float32) + 0.5, g)
    write_image(root / "E_negative.nii.gz", -np.abs(E).astype(np.float32) - 1, g)
    write_image(root / "E_zero.nii.gz", np.zeros(g.shape, np.float32), g)
    # broken files
    (root / "empty.nii.gz").write_bytes(b"")
    (root / "garbage.nii.gz").write_bytes(np.random.default_rng(0).bytes(4000))
    (root / "text.nii").write_text("this is no image\n", encoding="utf-8")
    (root / "notgzip.nii.gz").write_bytes(b"\x1f\x8b" + b"\0" * 100)
    raw = gzip.decompress((ph / "ct_phase05.nii.gz").read_bytes())
    (root / "truncated.nii.gz").write_bytes(gzip.compress(raw[: len(raw) // 2]))
    (root / "cut.nii.gz").write_bytes((ph / "ct_phase05.nii.gz").read_bytes()[:3000])
    (root / "picture.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 64)
    (root / "noext").write_bytes(b"\0" * 64)
    (root / "adir").mkdir()
    (root / "notdicom").mkdir()
    (root / "notdicom" / "a.txt").write_text("x", encoding="utf-8")
    # landmark files
    lm = {
        "lm_empty.csv": "",
        "lm_header.csv": "label,x_mm,y_mm,z_mm\n",
        "lm_badrow.csv": "label,x_mm,y_mm,z_mm\nL-1,1,2,3\nL-2,a,b,c\n",
        "lm_short.csv": "label,x_mm,y_mm,z_mm\nL-1,1,2\n",
        "lm_nan.csv": "label,x_mm,y_mm,z_mm\nL-1,nan,2,3\n",
        "lm_inf.csv": "label,x_mm,y_mm,z_mm\nL-1,inf,2,3\n",
        "lm_nocols.csv": "a,b\n1,2\n",
        "lm_far.csv": "label,x_mm,y_mm,z_mm\nL-1,1e6,0,0\n",
        "lm_one.csv": "label,x_mm,y_mm,z_mm\nL-1,0,0,0\n",
        "lm_bad.txt": "1 2\n3 4 5\n",
        "lm_text.txt": "a b c\n",
        "lm_empty.txt": "",
        "lm_outside.txt": "1000 1000 1000\n",
        "lm_neg.txt": "-5 -5 -5\n",
        "lm_bad.mrk.json": "{not json",
        "lm_nopoints.mrk.json": '{"markups": [{"controlPoints": []}]}',
        "lm_list.mrk.json": "[1, 2, 3]",
        "lm_badpos.mrk.json": '{"markups": [{"controlPoints": [{"position": [1, "a"]}]}]}',
        "lm_bad.fcsv": "# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n"
                       "# columns = id,x,y,z\n1,a,b,c\n",
        "lm_empty.fcsv": "",
        "lm.xyz": "1 2 3\n",
    }
    for name, text in lm.items():
        (root / name).write_text(text, encoding="utf-8")
    (root / "lm_binary.csv").write_bytes(b"\xff\xfe\x00\x81" * 10)
    # waveforms
    (root / "wave_bad.csv").write_text("time_s,pressure_Pa\n0,a\n", encoding="utf-8")
    return root


# ------------------------------------------------------------------ the command sweep


class _Reached(BaseException):
    """A command reached its computation: the input was accepted (or checked too late)."""


#: the computations of the commands, replaced by :class:`_Reached` in the command sweep
_WORK = ("voxlung.registration.register", "voxlung.inverse.estimate_modulus",
         "voxlung.segment.segment_lungs", "voxlung.pipeline.cycle.solve_cycle",
         "voxlung.cli.demo.demo_model", "voxlung.pipeline.compare.compare_effect",
         "voxlung.cli.bench.load_benchmark")


@pytest.fixture()
def no_work(monkeypatch):
    """Every command's computation raises :class:`_Reached` (``make_phantom`` too, for
    ``voxlung phantom``: call ``no_work("phantom")``)."""
    import importlib

    def reached(*a, **k):
        raise _Reached("the command reached its computation")

    def patch(*extra):
        for target in _WORK + extra:
            mod, name = target.rsplit(".", 1)
            monkeypatch.setattr(importlib.import_module(mod), name, reached)

    return patch


def _cli(argv: list[str], capsys) -> tuple[int, str]:
    """``voxlung ARGV`` in-process: (exit status, stderr); an escaping exception fails."""
    from voxlung.cli import main

    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    except _Reached:
        pytest.fail("voxlung " + " ".join(argv) + " accepted its input: it reached the "
                    "computation")
    except BaseException:  # the traceback a user would see
        pytest.fail("voxlung " + " ".join(argv) + " ended in a traceback:\n"
                    + traceback.format_exc())
    return code, capsys.readouterr().err


def _assert_one_line_error(code, err: str, argv) -> None:
    assert "Traceback" not in err, err
    assert code == 2, f"voxlung {' '.join(argv)}: exit {code}, stderr:\n{err}"
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1, err
    assert lines[0].startswith("voxlung"), err


def _phantom_scene(extra: str) -> str:
    return f'[volume]\nsource = "phantom"\nsize = "tiny"\n{extra}\n'


def _ct_scene(extra: str, *, labels: str = "ph/labels.nii.gz") -> str:
    return (f'[volume]\nsource = "ct"\nct = "ph/ct_phase05.nii.gz"\n'
            f'[labels]\nsource = "file"\nfile = "{labels}"\nlung_values = [4, 5]\n'
            f'regions_file = "ph/regions.nii.gz"\n'
            '[material]\nE = 3000\ndensity = 300\n' + extra + "\n")


#: scene files (name → TOML text), each wrong in one way; run through `voxlung effects`
SCENES = {
    # not TOML / wrong types at the top
    "not_toml": "[volume\nsource = ",
    "binary": "\udcff",
    "section_is_value": "volume = 3\n",
    "unknown_section": "[volumes]\nsource = 'phantom'\n",
    "unknown_key": _phantom_scene("colour = 'red'"),
    "scene_name_number": "[scene]\nname = 3\n" + _phantom_scene(""),
    "scene_unknown": "[scene]\nnam = 'x'\n" + _phantom_scene(""),
    # [volume]
    "volume_source": "[volume]\nsource = 'mri'\n",
    "volume_size": "[volume]\nsource = 'phantom'\nsize = 'huge'\n",
    "volume_size_number": "[volume]\nsource = 'phantom'\nsize = 3\n",
    "volume_seed_negative": "[volume]\nsource = 'phantom'\nseed = -1\n",
    "volume_seed_float": "[volume]\nsource = 'phantom'\nseed = 1.5\n",
    "volume_seed_string": "[volume]\nsource = 'phantom'\nseed = 'one'\n",
    "volume_ref_phase": "[volume]\nsource = 'phantom'\nreference_phase = 10\n",
    "volume_ref_negative": "[volume]\nsource = 'phantom'\nreference_phase = -1\n",
    "volume_inhale_phase": "[volume]\nsource = 'phantom'\ninhale_phase = 99\n",
    "volume_ct_missing_key": "[volume]\nsource = 'ct'\n",
    "volume_ct_number": "[volume]\nsource = 'ct'\nct = 5\n",
    "volume_ct_nofile": "[volume]\nsource = 'ct'\nct = 'nothere.nii.gz'\n[material]\nE = 3000\n",
    "volume_ct_dir": "[volume]\nsource = 'ct'\nct = 'adir'\n[material]\nE = 3000\n",
    "volume_ct_notdicom": "[volume]\nsource = 'ct'\nct = 'notdicom'\n[material]\nE = 3000\n",
    "volume_ct_empty": "[volume]\nsource = 'ct'\nct = 'empty.nii.gz'\n[material]\nE = 3000\n",
    "volume_ct_garbage": "[volume]\nsource = 'ct'\nct = 'garbage.nii.gz'\n",
    "volume_ct_truncated": "[volume]\nsource = 'ct'\nct = 'truncated.nii.gz'\n",
    "volume_ct_2d": "[volume]\nsource = 'ct'\nct = 'img2d.nii.gz'\n",
    "volume_ct_4d": "[volume]\nsource = 'ct'\nct = 'img4d.nii.gz'\n",
    "volume_ct_vector": "[volume]\nsource = 'ct'\nct = 'ph/truth_u_phase00.nii.gz'\n",
    "volume_ct_nan": "[volume]\nsource = 'ct'\nct = 'ct_nan.nii'\n",
    "volume_ct_png": "[volume]\nsource = 'ct'\nct = 'picture.png'\n",
    "volume_ct_data": "[volume]\nsource = 'ct'\nct = 'data:no_such_sample.nii.gz'\n",
    "volume_phases_one": "[volume]\nsource = '4dct'\nphases = ['ph/ct_phase00.nii.gz']\n",
    "volume_phases_string": "[volume]\nsource = '4dct'\nphases = 'ph/ct_phase00.nii.gz'\n",
    "volume_phases_numbers": "[volume]\nsource = '4dct'\nphases = [1, 2]\n",
    "volume_phases_ref": "[volume]\nsource = '4dct'\nphases = ['a', 'b']\nreference_phase = 2\n",
    "volume_phases_other_grid": (
        "[volume]\nsource = '4dct'\nphases = ['ct_crop.nii.gz', 'ph/ct_phase05.nii.gz']\n"
        "reference_phase = 1\ninhale_phase = 0\n[loading]\ncalibrate = 'phases'\n"
        "[material]\nE = 3000\n"),
    "volume_phases_other_spacing": (
        "[volume]\nsource = '4dct'\nphases = ['ct_spacing.nii.gz', 'ph/ct_phase05.nii.gz']\n"
        "reference_phase = 1\ninhale_phase = 0\n[loading]\ncalibrate = 'phases'\n"
        "[material]\nE = 3000\n"),
    "volume_phases_missing": (
        "[volume]\nsource = '4dct'\nphases = ['nothere.nii.gz', 'ph/ct_phase05.nii.gz']\n"
        "reference_phase = 1\ninhale_phase = 0\n[loading]\ncalibrate = 'phases'\n"
        "[material]\nE = 3000\n"),
    "synthetic_on_phantom": "[volume]\nsource = 'phantom'\n[volume.synthetic_motion]\n",
    "synthetic_model": ("[volume]\nsource = 'ct'\nct = 'x.nii'\n[volume.synthetic_motion]\n"
                        "model = 'mechanical'\n"),
    "synthetic_not_table": "[volume]\nsource = 'ct'\nct = 'x.nii'\nsynthetic_motion = 3\n",
    "synthetic_motion_mm": ("[volume]\nsource = 'ct'\nct = 'x.nii'\n[volume.synthetic_motion]\n"
                            "base_motion_mm = 1e9\n"),
    "synthetic_coarsen": ("[volume]\nsource = 'ct'\nct = 'x.nii'\n[volume.synthetic_motion]\n"
                          "coarsen = 0\n"),
    "synthetic_landmarks": ("[volume]\nsource = 'ct'\nct = 'x.nii'\n"
                            "[volume.synthetic_motion]\nlandmarks = -5\n"),
    "synthetic_unknown": ("[volume]\nsource = 'ct'\nct = 'x.nii'\n[volume.synthetic_motion]\n"
                          "speed = 1\n"),
    # [labels]
    "labels_source": _phantom_scene("[labels]\nsource = 'manual'\n"),
    "labels_file_missing_key": _phantom_scene("[labels]\nsource = 'file'\n"),
    "labels_values_string": _phantom_scene("[labels]\nlung_values = 'lungs'\n"),
    "labels_values_floats": _phantom_scene("[labels]\nlung_values = [1.5, 2]\n"),
    "labels_other_grid": _ct_scene("", labels="labels_crop.nii.gz"),
    "labels_other_spacing": _ct_scene("", labels="labels_spacing.nii.gz"),
    "labels_other_origin": _ct_scene("", labels="labels_shifted.nii.gz"),
    "labels_missing": _ct_scene("", labels="nothere.nii.gz"),
    "labels_empty_file": _ct_scene("", labels="empty.nii.gz"),
    "labels_zeros": _ct_scene("", labels="zeros.nii.gz"),
    "labels_float": _ct_scene("", labels="labels_float.nii.gz"),
    "labels_vector": _ct_scene("", labels="ph/truth_u_phase00.nii.gz"),
    "labels_4d": _ct_scene("", labels="img4d.nii.gz"),
    "labels_dir": _ct_scene("", labels="adir"),
    "labels_values_absent": (
        "[volume]\nsource = 'ct'\nct = 'ph/ct_phase05.nii.gz'\n[labels]\nsource = 'file'\n"
        "file = 'ph/labels.nii.gz'\nlung_values = [77]\nregions_file = 'ph/regions.nii.gz'\n"
        "[material]\nE = 3000\ndensity = 300\n"),
    "regions_other_grid": (
        "[volume]\nsource = 'ct'\nct = 'ph/ct_phase05.nii.gz'\n[labels]\nsource = 'file'\n"
        "file = 'ph/labels.nii.gz'\nlung_values = [4, 5]\nregions_file = 'labels_crop.nii.gz'\n"
        "[material]\nE = 3000\ndensity = 300\n"),
    "regions_vector": (
        "[volume]\nsource = 'ct'\nct = 'ph/ct_phase05.nii.gz'\n[labels]\nsource = 'file'\n"
        "file = 'ph/labels.nii.gz'\nlung_values = [4, 5]\n"
        "regions_file = 'ph/truth_u_phase00.nii.gz'\n[material]\nE = 3000\ndensity = 300\n"),
    # [material]
    "material_E_zero": _phantom_scene("[material]\nE = 0\n"),
    "material_E_negative": _phantom_scene("[material]\nE = -5\n"),
    "material_E_nan": _phantom_scene("[material]\nE = nan\n"),
    "material_E_inf": _phantom_scene("[material]\nE = inf\n"),
    "material_E_word": _phantom_scene("[material]\nE = 'stiff'\n"),
    "material_E_bool": _phantom_scene("[material]\nE = true\n"),
    "material_E_list": _phantom_scene("[material]\nE = [1, 2]\n"),
    "material_E_map_no_file": _phantom_scene("[material]\nE = 'map'\n"),
    "material_preset": _phantom_scene("[material]\nE = 'hu-rule'\nE_preset = 'magic'\n"),
    "material_nu_half": _phantom_scene("[material]\nnu = 0.5\n"),
    "material_nu_minus_one": _phantom_scene("[material]\nnu = -1\n"),
    "material_nu_nan": _phantom_scene("[material]\nnu = nan\n"),
    "material_nu_string": _phantom_scene("[material]\nnu = '0.3'\n"),
    "material_density_zero": _phantom_scene("[material]\ndensity = 0\n"),
    "material_density_word": _phantom_scene("[material]\ndensity = 'heavy'\n"),
    "material_permeability": _phantom_scene("[material]\npermeability_m2 = -1\n"),
    "material_viscosity": _phantom_scene("[material]\nair_viscosity_Pa_s = 0\n"),
    "material_porosity_one": _phantom_scene("[material]\nporosity = 1\n"),
    "material_porosity_inf": _phantom_scene("[material]\nporosity = inf\n"),
    "material_air_density": _phantom_scene("[material]\nair_density_kg_m3 = -1\n"),
    "material_phantom_on_ct": "[volume]\nsource = 'ct'\nct = 'x.nii'\n[material]\nE = 'phantom'\n",
    "material_E_map_other_grid": _ct_scene("").replace(
        "E = 3000", "E = 'map'\nE_map = 'E_crop.nii.gz'"),
    "material_E_map_missing": _ct_scene("").replace(
        "E = 3000", "E = 'map'\nE_map = 'nothere.nii.gz'"),
    "material_E_map_negative": _ct_scene("").replace(
        "E = 3000", "E = 'map'\nE_map = 'E_negative.nii.gz'"),
    "material_E_map_zero": _ct_scene("").replace(
        "E = 3000", "E = 'map'\nE_map = 'E_zero.nii.gz'"),
    "material_E_map_vector": _ct_scene("").replace(
        "E = 3000", "E = 'map'\nE_map = 'ph/truth_u_phase00.nii.gz'"),
    "material_E_map_2d": _ct_scene("").replace(
        "E = 3000", "E = 'map'\nE_map = 'img2d.nii.gz'"),
    "material_E_map_nan": _ct_scene("").replace(
        "E = 3000", "E = 'map'\nE_map = 'ct_nan.nii'"),
    # [loading]
    "loading_waveform": _phantom_scene("[loading]\nwaveform = 'square'\n"),
    "loading_csv_no_file": _phantom_scene("[loading]\nwaveform = 'csv'\n"),
    "loading_amplitude_zero": _phantom_scene("[loading]\ncalibrate = 'none'\namplitude_Pa = 0\n"),
    "loading_amplitude_nan": _phantom_scene("[loading]\ncalibrate = 'none'\n"
                                            "amplitude_Pa = nan\n"),
    "loading_amplitude_string": _phantom_scene("[loading]\ncalibrate = 'none'\n"
                                               "amplitude_Pa = '-100'\n"),
    "loading_amplitude_and_calibrate": _phantom_scene("[loading]\ncalibrate = 'volume'\n"
                                                      "amplitude_Pa = -100\n"),
    "loading_no_amplitude": _phantom_scene("[loading]\ncalibrate = 'none'\n"),
    "loading_calibrate": _phantom_scene("[loading]\ncalibrate = 'pressure'\n"),
    "loading_target_zero": _phantom_scene("[loading]\ntarget_volume_ml = 0\n"),
    "loading_target_negative": _phantom_scene("[loading]\ntarget_volume_ml = -400\n"),
    "loading_target_inf": _phantom_scene("[loading]\ntarget_volume_ml = inf\n"),
    "loading_gravity_two": _phantom_scene("[loading]\ngravity_m_s2 = [0, 9.8]\n"),
    "loading_gravity_nan": _phantom_scene("[loading]\ngravity_m_s2 = [0, nan, 0]\n"),
    "loading_gravity_string": _phantom_scene("[loading]\ngravity_m_s2 = 'down'\n"),
    "loading_ramp_negative": _phantom_scene("[loading]\ngravity_ramp_s = -1\n"),
    "loading_phases_on_ct": ("[volume]\nsource = 'ct'\nct = 'x.nii'\n[loading]\n"
                             "calibrate = 'phases'\n"),
    # [constraints]
    "constraints_anchor": _phantom_scene("[constraints]\nanchors = ['diaphragm']\n"),
    "constraints_anchor_number": _phantom_scene("[constraints]\nanchors = [1]\n"),
    "constraints_stiffness_zero": _phantom_scene("[constraints]\n"
                                                 "chest_wall_stiffness_Pa_per_mm = 0\n"),
    "constraints_faces": _phantom_scene("[constraints]\nchest_wall_faces = 'front'\n"),
    "constraints_springs": _phantom_scene("[constraints]\nchest_wall_springs = 'rubber'\n"),
    # [effects]
    "effects_value": _phantom_scene("[effects]\ngravity = 'maybe'\n"),
    "effects_number": _phantom_scene("[effects]\ninertia = 1\n"),
    "effects_unknown": _phantom_scene("[effects]\nmagnetism = true\n"),
    # [time]
    "time_period_zero": _phantom_scene("[time]\nperiod_s = 0\n"),
    "time_period_nan": _phantom_scene("[time]\nperiod_s = nan\n"),
    "time_period_string": _phantom_scene("[time]\nperiod_s = 'five'\n"),
    "time_inhale_too_long": _phantom_scene("[time]\nperiod_s = 5\ninhale_s = 5\n"),
    "time_dt_zero": _phantom_scene("[time]\ndt_s = 0\n"),
    "time_dt_negative": _phantom_scene("[time]\ndt_s = -0.1\n"),
    "time_dt_not_divisor": _phantom_scene("[time]\ndt_s = 0.3\n"),
    "time_dt_longer": _phantom_scene("[time]\ndt_s = 10\n"),
    "time_cycles_zero": _phantom_scene("[time]\ncycles = 0\n"),
    "time_cycles_huge": _phantom_scene("[time]\ncycles = 1000000\n"),
    "time_cycles_float": _phantom_scene("[time]\ncycles = 1.5\n"),
    "time_outputs_decreasing": _phantom_scene("[time]\noutput_times_s = [2.0, 1.0]\n"),
    "time_outputs_outside": _phantom_scene("[time]\noutput_times_s = [0.0, 50.0]\n"),
    "time_outputs_negative": _phantom_scene("[time]\noutput_times_s = [-1.0, 1.0]\n"),
    "time_outputs_strings": _phantom_scene("[time]\noutput_times_s = ['a']\n"),
    "time_outputs_scalar": _phantom_scene("[time]\noutput_times_s = 3.0\n"),
    # [solver]
    "solver_method": _phantom_scene("[solver]\nmethod = 'magic'\n"),
    "solver_rtol_zero": _phantom_scene("[solver]\nrtol = 0\n"),
    "solver_rtol_one": _phantom_scene("[solver]\nrtol = 1\n"),
    "solver_rtol_nan": _phantom_scene("[solver]\nrtol = nan\n"),
    "solver_rtol_string": _phantom_scene("[solver]\nrtol = '1e-8'\n"),
    "solver_maxiter_zero": _phantom_scene("[solver]\nmaxiter = 0\n"),
    "solver_maxiter_float": _phantom_scene("[solver]\nmaxiter = 10.5\n"),
    "solver_newton_rtol": _phantom_scene("[solver]\nnewton_rtol = -1\n"),
    "solver_inverse_ftol": _phantom_scene("[solver]\ninverse_ftol = inf\n"),
    "solver_fusion_maxiter": _phantom_scene("[solver]\nfusion_maxiter = -3\n"),
    "solver_calibration_rtol": _phantom_scene("[solver]\ncalibration_rtol = 0.5\n"),
    "solver_unknown": _phantom_scene("[solver]\ntolerance = 1e-6\n"),
    # [output]
    "output_fields": _phantom_scene("[output]\nfields = 'yes'\n"),
    "output_movie_number": _phantom_scene("[output]\nmovie = 1\n"),
    "output_unknown": _phantom_scene("[output]\nvtk = true\n"),
    # the chain
    "chain_on_ct": "[volume]\nsource = 'ct'\nct = 'x.nii'\n[registration]\n",
    "registration_preset": _phantom_scene("[registration]\npreset = 'ultra'\n"),
    "registration_sliding": _phantom_scene("[registration]\nsliding = 'yes'\n"),
    "registration_unknown": _phantom_scene("[registration]\nlevels = 3\n"),
    "fusion_alpha_negative": _phantom_scene("[fusion]\nalpha = -1\n"),
    "fusion_alpha_word": _phantom_scene("[fusion]\nalpha = 'big'\n"),
    "fusion_rule": _phantom_scene("[fusion]\nalpha_rule = 'guess'\n"),
    "fusion_noise_zero": _phantom_scene("[fusion]\nnoise_mm = 0\n"),
    "fusion_beta_nan": _phantom_scene("[fusion]\nbeta_mm2 = nan\n"),
    "fusion_confidence": _phantom_scene("[fusion]\nconfidence = 2\n"),
    "inverse_enabled": _phantom_scene("[inverse]\nenabled = 'no'\n"),
    "inverse_coarsen": _phantom_scene("[inverse]\ncoarsen = 0\n"),
    "inverse_stages_empty": _phantom_scene("[inverse]\nstages = []\n"),
    "inverse_stages_bad": _phantom_scene("[inverse]\nstages = ['lobes']\n"),
    "inverse_block": _phantom_scene("[inverse]\nblock = 1\n"),
    "inverse_maxiter": _phantom_scene("[inverse]\nmaxiter = 0\n"),
    "inverse_regularisation": _phantom_scene("[inverse]\nregularisation = 'l2'\n"),
    "inverse_reg_weight": _phantom_scene("[inverse]\nreg_weight = -1\n"),
    "validation_layers": _phantom_scene("[validation]\nsi_layers = 0\n"),
    "validation_unknown": _phantom_scene("[validation]\nlayers = 5\n"),
    "chain_section_value": _phantom_scene("registration = 'fast'\n"),
    "array_of_tables": "[[volume]]\nsource = 'phantom'\n",
    "scene_description_number": "[scene]\ndescription = 5\n" + _phantom_scene(""),
    "volume_ct_empty_string": "[volume]\nsource = 'ct'\nct = ''\n",
    "volume_ct_folder_of_niftis": "[volume]\nsource = 'ct'\nct = 'ph'\n[material]\nE = 3000\n",
    "volume_ct_text": "[volume]\nsource = 'ct'\nct = 'text.nii'\n[material]\nE = 3000\n",
    "volume_ct_slice": "[volume]\nsource = 'ct'\nct = 'slice.nii.gz'\n[material]\nE = 3000\n",
    "volume_seed_float_huge": "[volume]\nsource = 'phantom'\nseed = 1e30\n",
    "volume_phases_vector": (
        "[volume]\nsource = '4dct'\n"
        "phases = ['ph/truth_u_phase00.nii.gz', 'ph/ct_phase05.nii.gz']\n"
        "reference_phase = 1\ninhale_phase = 0\n[loading]\ncalibrate = 'phases'\n"
        "[material]\nE = 3000\n"),
    "volume_phases_ref_vector": (
        "[volume]\nsource = '4dct'\n"
        "phases = ['ph/ct_phase00.nii.gz', 'ph/truth_u_phase00.nii.gz']\n"
        "reference_phase = 1\ninhale_phase = 0\n[material]\nE = 3000\n"),
    "volume_phases_dir": (
        "[volume]\nsource = '4dct'\nphases = ['adir', 'ph/ct_phase05.nii.gz']\n"
        "reference_phase = 1\ninhale_phase = 0\n[loading]\ncalibrate = 'phases'\n"
        "[material]\nE = 3000\n"),
    "labels_values_empty": _ct_scene("").replace("lung_values = [4, 5]", "lung_values = []"),
    "labels_garbage": _ct_scene("", labels="garbage.nii.gz"),
    "labels_2d": _ct_scene("", labels="img2d.nii.gz"),
    "labels_nan": _ct_scene("", labels="ct_nan.nii"),
    "material_E_map_garbage": _ct_scene("").replace(
        "E = 3000", "E = 'map'\nE_map = 'garbage.nii.gz'"),
    "material_E_map_dir": _ct_scene("").replace("E = 3000", "E = 'map'\nE_map = 'adir'"),
    "material_hu_rule_without_ct": _phantom_scene("[material]\nE = 'hu-rule'\n"
                                                  "E_preset = 3\n"),
    "loading_waveform_csv_number": _phantom_scene("[loading]\nwaveform = 'csv'\n"
                                                  "waveform_csv = 3\n"),
    "time_inhale_zero": _phantom_scene("[time]\ninhale_s = 0\n"),
    "time_dt_huge": _phantom_scene("[time]\ndt_s = 1e300\n"),
    "time_period_huge": _phantom_scene("[time]\nperiod_s = 1e400\n"),
    "solver_maxiter_huge_float": _phantom_scene("[solver]\nmaxiter = 1e300\n"),
}


@pytest.fixture(scope="module")
def scenes(d) -> Path:
    """Each scene of :data:`SCENES` written beside the inputs it names."""
    for name, text in SCENES.items():
        if name == "binary":
            (d / f"scene_{name}.toml").write_bytes(b"\xff\xfe[volume]\x00")
        else:
            (d / f"scene_{name}.toml").write_text(text, encoding="utf-8")
    (d / "scene_ok.toml").write_text(_phantom_scene(""), encoding="utf-8")
    return d


@pytest.mark.parametrize("name", sorted(SCENES))
@pytest.mark.parametrize("command", ["effects"])
def test_a_bad_scene_is_one_line_error(scenes, capsys, no_work, name, command):
    no_work()
    argv = [command, str(scenes / f"scene_{name}.toml")]
    code, err = _cli(argv, capsys)
    _assert_one_line_error(code, err, argv)


@pytest.mark.parametrize("name", ["not_toml", "unknown_key", "time_dt_zero", "labels_other_grid",
                                  "material_E_map_other_grid", "volume_ct_nofile"])
@pytest.mark.parametrize("command", ["run", "compare"])
def test_a_bad_scene_is_refused_by_every_scene_command(scenes, tmp_path, capsys, no_work,
                                                       name, command):
    no_work()
    out = tmp_path / "out"
    argv = [command, str(scenes / f"scene_{name}.toml"), "--out", str(out)]
    if command == "compare":
        argv += ["--toggle", "gravity"]
    code, err = _cli(argv, capsys)
    _assert_one_line_error(code, err, argv)
    assert not out.exists()


def _missing_scene_cases():
    return [["effects", "{d}/nothere.toml"], ["effects", "{d}/adir"],
            ["effects", "{d}/garbage.nii.gz"], ["run", "{d}/nothere.toml", "--out", "{out}"],
            ["compare", "{d}/nothere.toml", "--toggle", "gravity", "--out", "{out}"],
            ["compare", "{d}/scene_ok.toml", "--toggle", "magnetism", "--out", "{out}"],
            ["compare", "{d}/scene_ok.toml", "--toggle", "gravity", "--out",
             "{d}/ph/labels.nii.gz"],
            ["run", "{d}/scene_ok.toml", "--out", "{d}/ph/labels.nii.gz"],
            ["run", "{d}/scene_ok.toml", "--out", "{d}/ph"],
            ["scene", "init", "{d}/adir"],
            ["scene", "init", "{d}/scene_ok.toml"],
            ["scene", "init", "{d}/ph/labels.nii.gz/x.toml"],
            ["scene"],
            ]


# each command: (argv, …) with {d} the inputs folder and {out} a fresh output path
_REG = ["register", "{d}/ph/ct_phase05.nii.gz", "{d}/ph/ct_phase00.nii.gz", "-o", "{out}.nii.gz"]
_EST = ["estimate-modulus", "--mask", "{d}/ph/labels.nii.gz", "--displacement",
        "{d}/ph/truth_u_phase00.nii.gz", "--anchors", "{d}/ph/regions.nii.gz",
        "--pleural-pressure", "-100", "-o", "{out}.nii.gz"]


def _swap(argv, i, value):
    a = list(argv)
    a[i] = value
    return a


def _opt(argv, option, value):
    """``argv`` with ``option``'s value replaced (or the option added)."""
    a = list(argv)
    if option in a:
        a[a.index(option) + 1] = value
        return a
    return a + [option, value]


_BAD_IMAGES = ["nothere.nii.gz", "adir", "notdicom", "empty.nii.gz", "garbage.nii.gz",
               "text.nii", "notgzip.nii.gz", "truncated.nii.gz", "cut.nii.gz", "picture.png",
               "noext", "img2d.nii.gz", "img4d.nii.gz", "img2comp.nii.gz", "slice.nii.gz",
               "ct_nan.nii"]

#: the images every other image option meets (the reader is the same; what differs is the
#: option's own check)
_SOME_BAD_IMAGES = ["nothere.nii.gz", "adir", "garbage.nii.gz", "img2d.nii.gz", "img4d.nii.gz",
                    "ct_nan.nii"]

CLI_CASES = {}
#: estimate-modulus inputs that are values, not errors (a mask of every voxel is the
#: plausibility check of another slice of issue 25)
_ACCEPTED = {("--weight", "zeros.nii.gz"), ("--ct", "zeros.nii.gz"),
             ("--weight", "labels_float.nii.gz"), ("--ct", "labels_float.nii.gz"),
             ("--mask", "labels_float.nii.gz")}
# --- segment
for img in _BAD_IMAGES + ["ph/truth_u_phase00.nii.gz"]:
    CLI_CASES[f"segment-ct-{img}"] = ["segment", "{d}/" + img, "--out", "{out}.nii.gz"]
for v in ("nan", "inf", "-inf", "1e300", "abc"):
    CLI_CASES[f"segment-threshold-{v}"] = ["segment", "{d}/ph/ct_phase05.nii.gz", "--out",
                                           "{out}.nii.gz", "--threshold", v]
CLI_CASES["segment-out-ext"] = ["segment", "{d}/ph/ct_phase05.nii.gz", "--out", "{out}.png"]
CLI_CASES["segment-out-noext"] = ["segment", "{d}/ph/ct_phase05.nii.gz", "--out", "{out}"]
CLI_CASES["segment-out-dir"] = ["segment", "{d}/ph/ct_phase05.nii.gz", "--out", "{d}/adir"]
CLI_CASES["segment-out-in-file"] = ["segment", "{d}/ph/ct_phase05.nii.gz", "--out",
                                    "{d}/ph/labels.nii.gz/x.nii.gz"]
# --- register
for i, what in ((1, "fixed"), (2, "moving")):
    for img in (_BAD_IMAGES if what == "fixed" else _SOME_BAD_IMAGES) + [
            "ph/truth_u_phase00.nii.gz", "ct_crop.nii.gz", "ct_spacing.nii.gz"]:
        CLI_CASES[f"register-{what}-{img}"] = _swap(_REG, i, "{d}/" + img)
for img in ["nothere.nii.gz", "adir", "empty.nii.gz", "img4d.nii.gz", "labels_crop.nii.gz",
            "labels_spacing.nii.gz", "labels_shifted.nii.gz", "zeros.nii.gz",
            "ph/truth_u_phase00.nii.gz"]:
    CLI_CASES[f"register-mask-{img}"] = _REG + ["--mask", "{d}/" + img]
for lm in ["lm_empty.csv", "lm_header.csv", "lm_badrow.csv", "lm_short.csv", "lm_nan.csv",
           "lm_inf.csv", "lm_nocols.csv", "lm_far.csv", "lm_bad.txt", "lm_text.txt",
           "lm_empty.txt", "lm_outside.txt", "lm_neg.txt", "lm_bad.mrk.json",
           "lm_nopoints.mrk.json", "lm_list.mrk.json", "lm_badpos.mrk.json", "lm_bad.fcsv",
           "lm_empty.fcsv", "lm.xyz", "lm_binary.csv", "nothere.csv", "adir"]:
    CLI_CASES[f"register-landmarks-{lm}"] = _REG + [
        "--fixed-landmarks", "{d}/" + lm, "--moving-landmarks", "{d}/ph/landmarks_phase00.csv"]
CLI_CASES["register-landmarks-count"] = _REG + [
    "--fixed-landmarks", "{d}/lm_one.csv", "--moving-landmarks", "{d}/ph/landmarks_phase00.csv"]
CLI_CASES["register-landmarks-one-side"] = _REG + ["--fixed-landmarks",
                                                   "{d}/ph/landmarks_phase05.csv"]
for opt, values in (("--alpha", ("nan", "inf", "-1", "0", "abc")),
                    ("--levels", ("0", "-1", "1.5", "abc")),
                    ("--warps", ("0", "-2")), ("--iterations", ("0", "-1", "x")),
                    ("--preset", ("ultra",)), ("--model", ("l1",))):
    for v in values:
        CLI_CASES[f"register{opt}-{v}"] = _REG + [opt, v]
for opt in ("--confidence", "--warped", "--json"):
    CLI_CASES[f"register{opt}-dir"] = _REG + [opt, "{d}/adir"]
    CLI_CASES[f"register{opt}-is-input"] = _REG + [opt, "{d}/ph/ct_phase05.nii.gz"]
CLI_CASES["register-confidence-ext"] = _REG + ["--confidence", "{out}.png"]
CLI_CASES["register-warped-ext"] = _REG + ["--warped", "{out}_w.txt"]
CLI_CASES["register-output-ext"] = _swap(_REG, 4, "{out}.png")
CLI_CASES["register-output-dir"] = _swap(_REG, 4, "{d}/adir")
CLI_CASES["register-same-output"] = _REG + ["--warped", "{out}.nii.gz"]
# --- estimate-modulus
for opt, values in (("--pleural-pressure", ("nan", "inf", "abc", "0")),
                    ("--nu", ("0.5", "-1", "nan", "2")),
                    ("--density", ("0", "-1", "nan", "inf")),
                    ("--chest-wall", ("-1", "nan")),
                    ("--relative-weight", ("0", "-1", "nan")),
                    ("--init", ("0", "-5", "nan", "inf", "1e400")),
                    ("--block", ("0", "-1", "2.5")),
                    ("--reg-weight", ("-1", "nan", "abc")),
                    ("--maxiter", ("0", "-1")),
                    ("--rtol", ("0", "1", "nan", "-1")),
                    ("--threads", ("0", "-1", "x")),
                    ("--stages", ("", "lobes", "regions,,x")),
                    ("--regularisation", ("l2",)), ("--kinematics", ("quadratic",))):
    for v in values:
        CLI_CASES[f"estimate{opt}-{v}"] = _opt(_EST, opt, v)
for lo, hi in (("5", "1"), ("0", "10"), ("nan", "10"), ("1", "inf"), ("-1", "10")):
    CLI_CASES[f"estimate--bounds-{lo}-{hi}"] = _EST + ["--bounds", lo, hi]
CLI_CASES["estimate-gravity-no-density"] = _EST + ["--gravity"]
CLI_CASES["estimate-density-and-ct"] = _EST + ["--density", "300", "--ct",
                                               "{d}/ph/ct_phase05.nii.gz"]
for opt in ("--mask", "--displacement", "--anchors", "--regions", "--weight", "--ct"):
    imgs = (_BAD_IMAGES if opt in ("--mask", "--displacement") else _SOME_BAD_IMAGES) + [
        "labels_crop.nii.gz", "labels_spacing.nii.gz", "labels_shifted.nii.gz", "zeros.nii.gz",
        "labels_float.nii.gz"]
    if opt != "--displacement":
        imgs = imgs + ["ph/truth_u_phase00.nii.gz"]
    else:
        imgs = imgs + ["u_crop.nii.gz", "ph/labels.nii.gz", "img2comp.nii.gz"]
    for img in imgs:
        if (opt, img) in _ACCEPTED:
            continue
        CLI_CASES[f"estimate{opt}-{img}"] = _opt(_EST, opt, "{d}/" + img)
CLI_CASES["estimate-weight-negative"] = _opt(_EST, "--weight", "{d}/E_negative.nii.gz")
CLI_CASES["estimate-output-is-input"] = _opt(_EST, "-o", "{d}/ph/labels.nii.gz")
CLI_CASES["estimate-output-ext"] = _opt(_EST, "-o", "{out}.png")
CLI_CASES["estimate-output-dir"] = _opt(_EST, "-o", "{d}/adir")
CLI_CASES["estimate-json-dir"] = _opt(_EST, "--json", "{d}/adir")
CLI_CASES["estimate-json-same-as-output"] = _opt(_EST, "--json", "{out}.nii.gz")
CLI_CASES["estimate-missing-required"] = ["estimate-modulus", "--mask", "{d}/ph/labels.nii.gz"]
# --- phantom, demo, bench
for v in ("-1", "1.5", "abc", ""):
    CLI_CASES[f"phantom--seed-{v}"] = ["phantom", "--out", "{out}", "--seed", v]
    CLI_CASES[f"demo--seed-{v}"] = ["demo", "--out", "{out}", "--seed", v]
CLI_CASES["phantom-size"] = ["phantom", "--out", "{out}", "--size", "small"]
CLI_CASES["phantom-motion"] = ["phantom", "--out", "{out}", "--motion", "random"]
CLI_CASES["phantom-out-file"] = ["phantom", "--out", "{d}/ph/labels.nii.gz"]
CLI_CASES["phantom-out-nonempty"] = ["phantom", "--out", "{d}/ph"]
CLI_CASES["phantom-out-under-file"] = ["phantom", "--out", "{d}/ph/labels.nii.gz/sub"]
CLI_CASES["phantom-no-out"] = ["phantom"]
for v in ("0", "-1", "nan", "inf", "abc", "1e400"):
    CLI_CASES[f"demo--rtol-{v}"] = ["demo", "--out", "{out}", "--rtol", v]
CLI_CASES["demo-size"] = ["demo", "--out", "{out}", "--size", "tiny"]
CLI_CASES["demo-method"] = ["demo", "--out", "{out}", "--method", "lu"]
CLI_CASES["demo-out-file"] = ["demo", "--out", "{d}/ph/labels.nii.gz"]
CLI_CASES["demo-out-nonempty"] = ["demo", "--out", "{d}/ph"]
CLI_CASES["bench-name"] = ["bench", "speed", "--json", "{out}.json"]
CLI_CASES["bench-json-dir"] = ["bench", "solver", "--json", "{d}/adir"]
CLI_CASES["bench-no-json"] = ["bench", "solver"]
for name, argv in {"segment-out": ["segment", "{d}/ph/ct_phase05.nii.gz", "--out", ""],
                   "segment-ct": ["segment", "", "--out", "{out}.nii.gz"],
                   "register-output": _swap(_REG, 4, ""),
                   "register-fixed": _swap(_REG, 1, ""),
                   "register-json": _REG + ["--json", ""],
                   "estimate-output": _opt(_EST, "-o", ""),
                   "estimate-mask": _opt(_EST, "--mask", ""),
                   "phantom-out": ["phantom", "--out", ""],
                   "run-out": ["run", "{d}/scene_ok.toml", "--out", ""],
                   "run-scene": ["run", "", "--out", "{out}"],
                   "effects-scene": ["effects", ""],
                   "compare-out": ["compare", "{d}/scene_ok.toml", "--toggle", "gravity",
                                   "--out", ""],
                   "scene-init": ["scene", "init", ""],
                   "bench-json": ["bench", "solver", "--json", ""]}.items():
    CLI_CASES[f"empty-string-{name}"] = argv
for opt in ("--fixed", "--mask"):
    for f in ("ph/landmarks_phase00.csv", "ph/phantom.json", "ph/landmarks_phase00.mrk.json"):
        CLI_CASES[f"register{opt}-{f}"] = (_swap(_REG, 1, "{d}/" + f) if opt == "--fixed"
                                           else _REG + ["--mask", "{d}/" + f])
for lm in ["lm_badrow.csv", "lm_nan.csv", "lm_bad.txt", "lm_outside.txt", "lm_bad.mrk.json"]:
    CLI_CASES[f"register-moving-landmarks-{lm}"] = _REG + [
        "--fixed-landmarks", "{d}/ph/landmarks_phase05.csv", "--moving-landmarks", "{d}/" + lm]
CLI_CASES["unknown-command"] = ["simulate"]
CLI_CASES["unknown-option"] = ["segment", "{d}/ph/ct_phase05.nii.gz", "--out", "{out}.nii.gz",
                               "--fast"]
for i, argv in enumerate(_missing_scene_cases()):
    CLI_CASES[f"scene-commands-{i}-{argv[0]}"] = argv


@pytest.mark.parametrize("case", sorted(CLI_CASES))
def test_a_bad_input_is_one_line_error(d, scenes, tmp_path, capsys, no_work, case):
    out = tmp_path / "out"
    argv = [a.format(d=d, out=out) for a in CLI_CASES[case]]
    no_work(*(("voxlung.phantom.make_phantom",) if argv[0] == "phantom" else ()))
    code, err = _cli(argv, capsys)
    _assert_one_line_error(code, err, argv)
    assert not list(tmp_path.iterdir()), "a refused command wrote something"


def test_the_command_in_its_own_process_prints_one_line(d, scenes, tmp_path):
    """The same through ``python -m voxlung.cli`` in its own process: what a terminal shows
    (a displacement field given as the label image ended in a broadcasting ValueError)."""
    import os
    import subprocess
    import sys

    argv = ["effects", str(d / "scene_labels_vector.toml")]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(Path(__file__).resolve().parents[1])]
        + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    r = subprocess.run([sys.executable, "-m", "voxlung.cli", *argv], capture_output=True,
                       text=True, encoding="utf-8", env=env, timeout=300)
    _assert_one_line_error(r.returncode, r.stderr, argv)
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------ the Python API


@pytest.fixture(scope="module")
def api():
    """Small arrays a notebook user might pass: a 10 × 9 × 8 grid, a box mask, E, a field."""
    from types import SimpleNamespace

    from voxlung.grid import VoxelGrid

    g = VoxelGrid((8, 9, 10), (2.0, 2.0, 2.0))
    mask = np.zeros(g.shape, bool)
    mask[2:6, 2:7, 2:8] = True
    anchors = np.zeros(g.shape, bool)
    anchors[2, 2:7, 2:8] = True
    rng = np.random.default_rng(0)
    ct = rng.normal(-800.0, 50.0, g.shape).astype(np.float32)
    ct[0] = -1000.0
    ct[-1] = 40.0
    u = np.zeros(g.shape + (3,))
    return SimpleNamespace(g=g, other=VoxelGrid((8, 9, 11), (2.0, 2.0, 2.0)),
                           spacing=VoxelGrid((8, 9, 10), (2.0, 2.0, 3.0)), mask=mask,
                           anchors=anchors, E=np.where(mask, 3000.0, 0.0), ct=ct, u=u)


def _nan(a, where=(3, 3, 3)):
    b = np.array(a, dtype=np.float64, copy=True)
    b[where] = np.nan
    return b


#: (name, call(a, tmp)) — each must raise a named error before any computation
API_CASES = {
    # the grid and label map
    "VoxelGrid-spacing-negative": lambda a, t: __import__("voxlung").VoxelGrid((4, 4, 4),
                                                                               (-1, 1, 1)),
    "VoxelGrid-spacing-zero": lambda a, t: __import__("voxlung").VoxelGrid((4, 4, 4),
                                                                           (0, 1, 1)),
    "VoxelGrid-spacing-nan": lambda a, t: __import__("voxlung").VoxelGrid(
        (4, 4, 4), (np.nan, 1, 1)),
    "VoxelGrid-spacing-two": lambda a, t: __import__("voxlung").VoxelGrid((4, 4, 4), (1, 1)),
    "VoxelGrid-spacing-word": lambda a, t: __import__("voxlung").VoxelGrid((4, 4, 4), "1mm"),
    "VoxelGrid-origin-inf": lambda a, t: __import__("voxlung").VoxelGrid(
        (4, 4, 4), (1, 1, 1), origin=(np.inf, 0, 0)),
    "VoxelGrid-direction-shape": lambda a, t: __import__("voxlung").VoxelGrid(
        (4, 4, 4), (1, 1, 1), direction=np.eye(2)),
    "VoxelGrid-direction-skew": lambda a, t: __import__("voxlung").VoxelGrid(
        (4, 4, 4), (1, 1, 1), direction=[[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]),
    "VoxelGrid-shape-negative": lambda a, t: __import__("voxlung").VoxelGrid((4, -4, 4),
                                                                             (1, 1, 1)),
    "LabelMap-float": lambda a, t: __import__("voxlung").LabelMap(
        np.zeros(a.g.shape), a.g, {"lung": 1}),
    "LabelMap-shape": lambda a, t: __import__("voxlung").LabelMap(
        np.zeros((2, 2, 2), np.uint8), a.g, {"lung": 1}),
    "LabelMap-mask-unknown": lambda a, t: __import__("voxlung").LabelMap(
        np.zeros(a.g.shape, np.uint8), a.g, {"lung": 1}).mask("lungs"),
    "check_array": lambda a, t: a.g.check_array(np.zeros((2, 2, 2))),
    "bounding_box-empty": lambda a, t: a.g.bounding_box_mm(np.zeros(a.g.shape, bool)),
    "crop-outside": lambda a, t: a.g.crop((0, 0, 0), (99, 99, 99)),
    "downsample-zero": lambda a, t: a.g.downsample(0),
    # images
    "read_image-missing": lambda a, t: _io().read_image(t / "nothere.nii.gz"),
    "read_image-dir": lambda a, t: _io().read_image(t),
    "read_image-non_finite-option": lambda a, t: _io().read_image(t / "x.nii",
                                                                 non_finite="zero"),
    "write_image-shape": lambda a, t: _io().write_image(t / "x.nii.gz", np.zeros((2, 2, 2)),
                                                        a.g),
    "write_image-nan": lambda a, t: _io().write_image(t / "x.nii.gz", _nan(a.E), a.g),
    "write_image-ext": lambda a, t: _io().write_image(t / "x.png", a.E, a.g),
    "write_image-objects": lambda a, t: _io().write_image(
        t / "x.nii.gz", np.full(a.g.shape, "a", object), a.g),
    "read_labels-missing": lambda a, t: _io().read_labels(t / "nothere.nii.gz"),
    "write_labels-not-labelmap": lambda a, t: _io().write_labels(t / "x.nii.gz", a.mask),
    "read_landmarks-missing": lambda a, t: _io().read_landmarks(t / "nothere.csv"),
    "read_landmarks-ext": lambda a, t: _io().read_landmarks(t / "nothere.xyz"),
    "write_landmarks-shape": lambda a, t: _io().write_landmarks(t / "x.csv", np.zeros((4, 2))),
    "write_landmarks-nan": lambda a, t: _io().write_landmarks(t / "x.csv",
                                                              np.full((4, 3), np.nan)),
    "save_results-nan": lambda a, t: _io().save_results(t / "x.h5", {"u": _nan(a.E)},
                                                        grid=a.g),
    "load_results-missing": lambda a, t: _io().load_results(t / "nothere.h5"),
    # the phantom
    "make_phantom-size": lambda a, t: _vx().make_phantom("small"),
    "make_phantom-seed": lambda a, t: _vx().make_phantom("tiny", seed=-1),
    "make_phantom-seed-float": lambda a, t: _vx().make_phantom("tiny", seed=1.5),
    "make_phantom-motion": lambda a, t: _vx().make_phantom("tiny", motion="random-walk"),
    "make_phantom-noise": lambda a, t: _vx().make_phantom("tiny", noise_hu=-5),
    "make_phantom-noise-nan": lambda a, t: _vx().make_phantom("tiny", noise_hu=np.nan),
    # segmentation
    "segment-shape": lambda a, t: _seg().segment_lungs(a.ct[:-1], a.g),
    "segment-nan": lambda a, t: _seg().segment_lungs(_nan(a.ct), a.g),
    "segment-2d": lambda a, t: _seg().segment_lungs(a.ct[0], a.g),
    "segment-threshold-nan": lambda a, t: _seg().segment_lungs(a.ct, a.g,
                                                               threshold_hu=np.nan),
    "segment-threshold-huge": lambda a, t: _seg().segment_lungs(a.ct, a.g, threshold_hu=1e9),
    "segment-min-lung": lambda a, t: _seg().segment_lungs(a.ct, a.g, min_lung_ml=-1),
    "segment-no-grid": lambda a, t: _seg().segment_lungs(a.ct, None),
    # mechanics
    "solve_static-mask-shape": lambda a, t: _vx().solve_static(a.g, a.mask[:-1], 3000.0,
                                                               anchors=a.anchors),
    "solve_static-mask-other-grid": lambda a, t: _vx().solve_static(
        a.other, a.mask, 3000.0, anchors=a.anchors),
    "solve_static-E-shape": lambda a, t: _vx().solve_static(a.g, a.mask, a.E[:-1],
                                                            anchors=a.anchors),
    "solve_static-E-nan": lambda a, t: _vx().solve_static(a.g, a.mask, _nan(a.E),
                                                          anchors=a.anchors),
    "solve_static-E-zero": lambda a, t: _vx().solve_static(a.g, a.mask, 0.0,
                                                           anchors=a.anchors),
    "solve_static-E-negative": lambda a, t: _vx().solve_static(a.g, a.mask, -3000.0,
                                                               anchors=a.anchors),
    "solve_static-E-string": lambda a, t: _vx().solve_static(a.g, a.mask, "soft",
                                                             anchors=a.anchors),
    "solve_static-nu": lambda a, t: _vx().solve_static(a.g, a.mask, 3000.0, nu=0.5,
                                                       anchors=a.anchors),
    "solve_static-nu-nan": lambda a, t: _vx().solve_static(a.g, a.mask, 3000.0, nu=np.nan,
                                                           anchors=a.anchors),
    "solve_static-anchors-shape": lambda a, t: _vx().solve_static(a.g, a.mask, 3000.0,
                                                                  anchors=a.anchors[:-1]),
    "solve_static-anchors-outside": lambda a, t: _vx().solve_static(
        a.g, a.mask, 3000.0, anchors=~a.mask),
    "solve_static-no-anchor": lambda a, t: _vx().solve_static(
        a.g, a.mask, 3000.0, pleural_pressure=-100.0),
    "solve_static-mask-empty": lambda a, t: _vx().solve_static(
        a.g, np.zeros(a.g.shape, bool), 3000.0, anchors=a.anchors),
    "solve_static-mask-nan": lambda a, t: _vx().solve_static(
        a.g, _nan(a.mask), 3000.0, anchors=a.anchors),
    "solve_static-mask-labels": lambda a, t: _vx().solve_static(
        a.g, a.mask * 5, 3000.0, anchors=a.anchors),
    "solve_static-pressure-nan": lambda a, t: _vx().solve_static(
        a.g, a.mask, 3000.0, anchors=a.anchors, pleural_pressure=np.nan),
    "solve_static-gravity-two": lambda a, t: _vx().solve_static(
        a.g, a.mask, 3000.0, anchors=a.anchors, density=300.0, gravity=(0, 9.8)),
    "solve_static-gravity-nan": lambda a, t: _vx().solve_static(
        a.g, a.mask, 3000.0, anchors=a.anchors, density=300.0, gravity=(0, np.nan, 0)),
    "solve_static-density-negative": lambda a, t: _vx().solve_static(
        a.g, a.mask, 3000.0, anchors=a.anchors, density=-300.0, gravity=(0, 9.8, 0)),
    "solve_static-density-shape": lambda a, t: _vx().solve_static(
        a.g, a.mask, 3000.0, anchors=a.anchors, density=np.ones((2, 2, 2)),
        gravity=(0, 9.8, 0)),
    "solve_static-support-negative": lambda a, t: _vx().solve_static(
        a.g, a.mask, 3000.0, anchors=a.anchors, pleural_pressure=-10.0,
        support_stiffness=-1.0),
    "solve_static-method": lambda a, t: _vx().solve_static(a.g, a.mask, 3000.0,
                                                           anchors=a.anchors, method="lu"),
    "solve_static-rtol": lambda a, t: _vx().solve_static(a.g, a.mask, 3000.0,
                                                         anchors=a.anchors, rtol=-1),
    "solve_static-rtol-nan": lambda a, t: _vx().solve_static(a.g, a.mask, 3000.0,
                                                             anchors=a.anchors, rtol=np.nan),
    "solve_static-maxiter": lambda a, t: _vx().solve_static(a.g, a.mask, 3000.0,
                                                            anchors=a.anchors, maxiter=0),
    "solve_static-x0-shape": lambda a, t: _vx().solve_static(
        a.g, a.mask, 3000.0, anchors=a.anchors, pleural_pressure=-10.0, x0=np.zeros(5)),
    "solve_static-grid-not-grid": lambda a, t: _vx().solve_static(
        (8, 9, 10), a.mask, 3000.0, anchors=a.anchors),
    # registration
    "register-shape": lambda a, t: _vx().register(a.ct, a.ct[:-1], grid=a.g),
    "register-grids": lambda a, t: _vx().register(a.ct, a.ct, grid=a.g, moving_grid=a.spacing),
    "register-nan": lambda a, t: _vx().register(_nan(a.ct), a.ct, grid=a.g),
    "register-2d": lambda a, t: _vx().register(a.ct[0], a.ct[0]),
    "register-4d": lambda a, t: _vx().register(a.u, a.u, grid=a.g),
    "register-mask-shape": lambda a, t: _vx().register(a.ct, a.ct, grid=a.g,
                                                       mask=a.mask[:-1]),
    "register-mask-vector": lambda a, t: _vx().register(a.ct, a.ct, grid=a.g,
                                                        mask=a.u > 0),
    "register-landmarks-shape": lambda a, t: _vx().register(
        a.ct, a.ct, grid=a.g, fixed_landmarks=np.zeros((3, 2)),
        moving_landmarks=np.zeros((3, 2))),
    "register-landmarks-nan": lambda a, t: _vx().register(
        a.ct, a.ct, grid=a.g, fixed_landmarks=np.full((3, 3), np.nan),
        moving_landmarks=np.zeros((3, 3))),
    "register-alpha": lambda a, t: _vx().register(a.ct, a.ct, grid=a.g, alpha=-1),
    "register-unknown-option": lambda a, t: _vx().register(a.ct, a.ct, grid=a.g, speed=3),
    "register-preset": lambda a, t: _vx().register(a.ct, a.ct, grid=a.g, options="ultra"),
    "register-string-image": lambda a, t: _vx().register("fixed.nii", "moving.nii"),
    # fusion
    "fuse-shape": lambda a, t: _vx().fuse(a.u, a.u[:-1], grid=a.g),
    "fuse-scalar": lambda a, t: _vx().fuse(a.E, a.E, grid=a.g),
    "fuse-nan": lambda a, t: _vx().fuse(_nan(a.u, (1, 1, 1, 0)), a.u, grid=a.g),
    "fuse-grids": lambda a, t: _vx().fuse(a.u, a.u, grid=a.g, dir_grid=a.spacing),
    "fuse-alpha": lambda a, t: _vx().fuse(a.u, a.u, grid=a.g, alpha=-1.0),
    "fuse-alpha-nan": lambda a, t: _vx().fuse(a.u, a.u, grid=a.g, alpha=np.nan),
    "fuse-alpha-word": lambda a, t: _vx().fuse(a.u, a.u, grid=a.g, alpha="big"),
    "fuse-beta": lambda a, t: _vx().fuse(a.u, a.u, grid=a.g, alpha=1.0, beta=-1.0),
    "fuse-tau-range": lambda a, t: _vx().fuse(a.u, a.u, grid=a.g, alpha=1.0,
                                              tau=np.full(a.g.shape, 2.0)),
    "fuse-tau-shape": lambda a, t: _vx().fuse(a.u, a.u, grid=a.g, alpha=1.0,
                                              tau=np.ones((2, 2, 2))),
    "fuse-mask-shape": lambda a, t: _vx().fuse(a.u, a.u, grid=a.g, alpha=1.0,
                                               mask=a.mask[:-1]),
    "fuse-rule": lambda a, t: _vx().fuse(a.u, a.u, grid=a.g, alpha_rule="guess"),
    "fuse-method": lambda a, t: _vx().fuse(a.u, a.u, grid=a.g, alpha=1.0, method="fft"),
    "fuse-noise": lambda a, t: _vx().fuse(a.u, a.u, grid=a.g, noise_mm=-1.0),
    "fuse-dtype": lambda a, t: _vx().fuse(a.u, a.u, grid=a.g, alpha=1.0, dtype=np.int32),
    "fuse-alphas": lambda a, t: _vx().fuse(a.u, a.u, grid=a.g, alphas=[-1.0, np.nan]),
    # the inverse
    "estimate-u-shape": lambda a, t: _est(a, a.u[:-1]),
    "estimate-u-scalar": lambda a, t: _est(a, a.E),
    "estimate-u-nan": lambda a, t: _est(a, _nan(a.u, (3, 3, 3, 0))),
    "estimate-weight-negative": lambda a, t: _est(a, a.u, weight=-np.ones(a.g.shape)),
    "estimate-weight-shape": lambda a, t: _est(a, a.u, weight=np.ones((2, 2, 2))),
    "estimate-weight-nan": lambda a, t: _est(a, a.u, weight=_nan(np.ones(a.g.shape))),
    "estimate-regions-shape": lambda a, t: _est(a, a.u, regions=np.ones((2, 2, 2), int)),
    "estimate-regions-float": lambda a, t: _est(a, a.u, regions=np.full(a.g.shape, 0.5)),
    "estimate-stages": lambda a, t: _est(a, a.u, stages=("lobes",)),
    "estimate-stages-empty": lambda a, t: _est(a, a.u, stages=()),
    "estimate-block": lambda a, t: _est(a, a.u, block=0),
    "estimate-bounds": lambda a, t: _est(a, a.u, bounds_pa=(10.0, 1.0)),
    "estimate-bounds-nan": lambda a, t: _est(a, a.u, bounds_pa=(np.nan, 1.0)),
    "estimate-init": lambda a, t: _est(a, a.u, init=-5.0),
    "estimate-init-shape": lambda a, t: _est(a, a.u, init=np.ones((2, 2, 2))),
    "estimate-regularisation": lambda a, t: _est(a, a.u, regularisation="l2"),
    "estimate-reg-weight": lambda a, t: _est(a, a.u, reg_weight=-1.0),
    "estimate-reg-weight-word": lambda a, t: _est(a, a.u, reg_weight="big"),
    "estimate-maxiter": lambda a, t: _est(a, a.u, maxiter=0),
    "estimate-rtol": lambda a, t: _est(a, a.u, rtol=np.nan),
    "estimate-kinematics": lambda a, t: _est(a, a.u, kinematics="quadratic"),
    "estimate-pressure": lambda a, t: _est(a, a.u, kinematics="nonlinear", pressure="wind"),
    "estimate-method": lambda a, t: _est(a, a.u, method="lu"),
    "estimate-problem": lambda a, t: _inverse().estimate_modulus("problem", a.u),
    # validation
    "landmark_errors-field-shape": lambda a, t: _val(a, {"u": a.u[:-1]}),
    "landmark_errors-field-nan": lambda a, t: _val(a, {"u": _nan(a.u, (3, 3, 3, 0))}),
    "landmark_errors-points-shape": lambda a, t: _val(a, {"u": a.u}, X=np.zeros((4, 2))),
    "landmark_errors-points-nan": lambda a, t: _val(a, {"u": a.u}, X=np.full((4, 3), np.nan)),
    "landmark_errors-points-count": lambda a, t: _val(a, {"u": a.u}, Y=np.zeros((3, 3))),
    "landmark_errors-lungs-shape": lambda a, t: _val(a, {"u": a.u},
                                                     lungs={"left": a.mask[:-1]}),
    "landmark_errors-lungs-empty": lambda a, t: _val(
        a, {"u": a.u}, lungs={"left": np.zeros(a.g.shape, bool)}),
    "landmark_errors-layers": lambda a, t: _val(a, {"u": a.u}, n_layers=0),
    "ValidationTable-stats-unknown": lambda a, t: _val(a, {"u": a.u}).stats("v", "all"),
    # scenes
    "load_scene-binary": lambda a, t: _vx().load_scene(_bytes(t / "b.toml", b"\xff\xfe\x00")),
    "load_scene-missing": lambda a, t: _vx().load_scene(t / "nothere.toml"),
    "load_scene-dir": lambda a, t: _vx().load_scene(t),
    "loads_scene-bad": lambda a, t: _scene().loads_scene("[volume\n"),
    "loads_scene-unknown": lambda a, t: _scene().loads_scene("[volume]\ncolour = 1\n"),
    "parse_scene-not-mapping": lambda a, t: _scene().parse_scene([1, 2]),
    "parse_scene-section-list": lambda a, t: _scene().parse_scene({"volume": [1]}),
    "with_effects-unknown": lambda a, t: _scene().Scene().with_effects(magnetism=True),
    "SolverSpec-rtol": lambda a, t: _scene().SolverSpec(rtol=2.0),
    "SolverSpec-maxiter": lambda a, t: _scene().SolverSpec(maxiter=0),
    "scene-path-data": lambda a, t: _scene().Scene().path("data:no_such_file.nii"),
}


def _est(a, u, **kw):
    from voxlung.mechanics import MechanicsProblem

    p = MechanicsProblem(a.g, a.mask, 3000.0, anchors=a.anchors, pleural_pressure=-10.0)
    return _inverse().estimate_modulus(p, u, **kw)


def _val(a, fields, X=None, Y=None, **kw):
    from voxlung.validation import landmark_errors

    inside = a.g.world_from_index(np.array([[3.0, 3.0, 3.0], [4.0, 4.0, 4.0], [5.0, 4.0, 3.0],
                                            [6.0, 5.0, 4.0]]))
    kw.setdefault("lungs", {"left": a.mask})
    return landmark_errors(fields, a.g, inside if X is None else X, inside if Y is None else Y,
                           **kw)


def _inverse():
    import voxlung.inverse

    return voxlung.inverse


def _bytes(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _vx():
    import voxlung

    return voxlung


def _io():
    import voxlung.io

    return voxlung.io


def _seg():
    import voxlung.segment

    return voxlung.segment


def _scene():
    import voxlung.scene

    return voxlung.scene


@pytest.mark.parametrize("case", sorted(API_CASES))
def test_a_bad_argument_to_the_api_is_a_named_error(api, tmp_path, case):
    (tmp_path / "x.nii").write_text("no image", encoding="utf-8")
    try:
        API_CASES[case](api, tmp_path)
    except VoxlungError as exc:
        assert str(exc).strip(), "a named error without a message"
        assert "\n" not in str(exc).strip() or len(str(exc)) < 2000
        return
    except Exception:
        pytest.fail(f"{case}: not a named error:\n{traceback.format_exc()}")
    pytest.fail(f"{case}: accepted")
