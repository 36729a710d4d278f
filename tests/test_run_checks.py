"""Checks that need no computation come before any computation, a run's size is estimated
and refused above the limits before it starts, an automatic switch to large deformation is
said with its cost, long cycles say their progress, and every warning a run prints is in its
outputs (issue 25: "Checks after the work", "Hangs", "Warnings that vanish")."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from voxlung.cli import main
from voxlung.errors import InputError, OutputPathError
from voxlung.pipeline.cycle import ellipsoid_lungs, solve_cycle
from voxlung.scene import SceneError, parse_scene

_TINY = '[volume]\nsource = "phantom"\nsize = "tiny"\n'


class ComputationStarted(Exception):
    pass


def _no_computation(*a, **k):
    raise ComputationStarted("computation started")


@pytest.fixture()
def no_solve(monkeypatch):
    """The first solver entry point of the cycle raises: a check that comes after it fails."""
    import voxlung.pipeline.cycle as cycle

    monkeypatch.setattr(cycle, "solve_patterns", _no_computation)


@pytest.fixture()
def no_phantom(monkeypatch):
    """Building the phantom (the first work of a phantom scene) raises."""
    import voxlung.phantom as vp

    monkeypatch.setattr(vp, "make_phantom", _no_computation)


def _limits():
    from voxlung.scene.cost import LIMITS, RunCostError

    return LIMITS, RunCostError


def _run(tmp_path, text: str, *extra) -> tuple[int, str, object]:
    scene = tmp_path / "s.toml"
    scene.write_text(text, encoding="utf-8")
    out = tmp_path / "run"
    return main(["run", str(scene), "--out", str(out), "--no-progress", *extra]), scene, out


# ----------------------------------------------------------------- checks before the work
def test_a_broken_waveform_csv_is_refused_before_the_phantom_is_built(tmp_path, no_phantom,
                                                                      capsys):
    """A scene's waveform CSV was read only after the solves."""
    (tmp_path / "w.csv").write_text("time_s,pressure_Pa\n0,0\n1,-50\n2,abc\n", encoding="utf-8")
    rc, _, out = _run(tmp_path, _TINY + '[loading]\nwaveform = "csv"\nwaveform_csv = "w.csv"\n')
    err = capsys.readouterr().err
    assert rc == 2 and "line 4" in err and "Traceback" not in err
    assert not out.exists()


def test_a_missing_waveform_csv_is_refused_before_the_phantom_is_built(tmp_path, no_phantom,
                                                                       capsys):
    rc, _, out = _run(tmp_path, _TINY + '[loading]\nwaveform = "csv"\nwaveform_csv = "no.csv"\n')
    err = capsys.readouterr().err
    assert rc == 2 and "loading.waveform_csv" in err and "no such file" in err
    assert not out.exists()


def test_a_missing_E_map_is_refused_before_the_phantom_is_built(tmp_path, no_phantom, capsys):
    rc, _, _ = _run(tmp_path, _TINY + '[material]\nE = "map"\nE_map = "E.nii.gz"\n')
    err = capsys.readouterr().err
    assert rc == 2 and "material.E_map" in err and "no such file" in err


def test_scene_check_checks_the_files_without_building(tmp_path, no_phantom, capsys):
    scene = tmp_path / "s.toml"
    scene.write_text(_TINY + '[loading]\nwaveform = "csv"\nwaveform_csv = "w.csv"\n',
                     encoding="utf-8")
    assert main(["scene", "check", str(scene)]) == 2
    assert "loading.waveform_csv" in capsys.readouterr().err
    (tmp_path / "w.csv").write_text("0,0\n2,-50\n5,0\n", encoding="utf-8")
    assert main(["scene", "check", str(scene)]) == 0
    assert "is valid; files: loading.waveform_csv" in capsys.readouterr().out


def test_solve_cycle_reads_the_waveform_before_any_solve(tmp_path, no_solve):
    """The Python API too: the CSV's error, not the solve, comes first."""
    (tmp_path / "flat.csv").write_text("0,5\n1,5\n5,5\n", encoding="utf-8")
    sc = parse_scene({"volume": {"source": "phantom"},
                      "material": {"E": 1000.0, "density": 250.0},
                      "loading": {"waveform": "csv", "waveform_csv": "flat.csv",
                                  "target_volume_ml": 15.0},
                      "effects": {"gravity": False, "chest_wall": False,
                                  "nonlinear_geometry": False}}, base_dir=tmp_path)
    toy = ellipsoid_lungs(shape_zyx=(8, 6, 8), spacing_mm=(10.0, 10.0, 10.0))
    with pytest.raises(SceneError, match="never changes"):
        solve_cycle(sc, toy)


@pytest.mark.parametrize("argv, what", [
    (["register", "{f}", "{f}", "-o", "{d}/u.txt"], "-o/--output"),
    (["register", "{f}", "{f}", "-o", "{d}/u.nii.gz", "--warped", "{d}/w.png"], "--warped"),
    (["register", "{f}", "{f}", "-o", "{d}/u.nii.gz", "--confidence", "{d}/c"], "--confidence"),
    (["estimate-modulus", "--mask", "{f}", "--displacement", "{f}", "--anchors", "{f}",
      "--pleural-pressure", "-100", "-o", "{d}/E.txt"], "-o/--output"),
])
def test_an_image_output_without_an_image_ending_is_refused_before_reading(tmp_path, capsys,
                                                                           monkeypatch, argv,
                                                                           what):
    """`register -o u.txt` and `estimate-modulus -o E.txt` were refused by the writer, after
    the registration or the estimate."""
    import voxlung.io as vio

    monkeypatch.setattr(vio, "read_image", _no_computation)
    f = tmp_path / "in.nii.gz"
    f.write_bytes(b"")
    args = [a.format(f=f, d=tmp_path) for a in argv]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert what in err and "image file ending" in err and "Traceback" not in err


def test_check_image_names_names_the_option():
    from voxlung.cli.common import check_image_names

    check_image_names({"-o": "u.nii.gz", "--warped": None, "--x": "A.MHA"})
    with pytest.raises(OutputPathError, match="--json-ish u.json"):
        check_image_names({"--json-ish": "u.json"})


# ------------------------------------------------------------------- size and duration
def test_a_run_with_50001_output_times_is_refused_before_it_starts(tmp_path, no_solve, capsys):
    """`time.dt_s = 0.0001` ran for minutes and filled a 760 MB staging folder."""
    LIMITS, RunCostError = _limits()
    rc, _, out = _run(tmp_path, _TINY + "[time]\ndt_s = 0.0001\n[effects]\n"
                      "nonlinear_geometry = false\n")
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert f"output times 50001 > {LIMITS['output_times']}" in err and "--force" in err
    assert "estimate: 50001 output times" in err
    assert not out.exists() or not any(out.iterdir())


def test_force_lets_the_large_run_start(tmp_path, no_solve):
    with pytest.raises(ComputationStarted):
        _run(tmp_path, _TINY + "[time]\ndt_s = 0.0001\n[effects]\nnonlinear_geometry = false\n",
             "--force")


def test_the_newmark_steps_are_estimated_and_refused_above_the_limit(monkeypatch, no_solve):
    LIMITS, RunCostError = _limits()
    from voxlung.pipeline.cycle import estimate_cycle

    toy = ellipsoid_lungs(shape_zyx=(12, 10, 14), spacing_mm=(10.0, 10.0, 10.0))
    sc = parse_scene({"volume": {"source": "phantom"},
                      "material": {"E": 1000.0, "density": 250.0},
                      "time": {"period_s": 0.5, "inhale_s": 0.2, "dt_s": 0.05},
                      "effects": {"gravity": False, "chest_wall": False, "inertia": True,
                                  "nonlinear_geometry": False}})
    est = estimate_cycle(sc, toy)
    assert est.newmark_steps >= 10 and est.output_times == 11 and est.linear_solves == 1
    monkeypatch.setitem(LIMITS, "newmark_steps", est.newmark_steps - 1)
    with pytest.raises(RunCostError, match="newmark steps") as e:
        solve_cycle(sc, toy)
    assert "effects.inertia = false" in str(e.value)
    assert issubclass(RunCostError, InputError)
    with pytest.raises(ComputationStarted):
        solve_cycle(sc, toy, force=True)


@pytest.fixture(scope="module")
def toy():
    return ellipsoid_lungs(shape_zyx=(12, 10, 14), spacing_mm=(10.0, 10.0, 10.0))


def _toy_scene(**sections):
    d = {"scene": {"name": "toy"}, "volume": {"source": "phantom"},
         "material": {"E": 1000.0, "density": 250.0},
         "loading": {"calibrate": "volume", "target_volume_ml": 15.0},
         "time": {"dt_s": 1.0}, "solver": {"rtol": 1e-10},
         "effects": {"gravity": False, "chest_wall": False, "inertia": False}}
    for k, v in sections.items():
        d.setdefault(k, {}).update(v)
    return parse_scene(d)


def _switching_scene(toy):
    """Predicted strain ΔV/(3V) below 0.1, measured peak above it: "auto" switches."""
    return _toy_scene(loading={"target_volume_ml": 0.25 * toy.lung_volume_ml})


def test_an_automatic_switch_to_large_deformation_is_said_with_its_cost(toy):
    """The template scene switched itself to the large-deformation cycle and printed nothing
    for 9.5 minutes."""
    said = []
    res = solve_cycle(_switching_scene(toy), toy, say=said.append)
    d = res.decisions["nonlinear_geometry"]
    assert d.requested == "auto" and d.enabled
    text = "\n".join(said)
    assert said[0].startswith("estimate: 6 output times")
    assert "Newton iterations should the measured strain turn large deformation on" in said[0]
    switch = [s for s in said if s.startswith("large deformation switched on")]
    assert len(switch) == 1 and "measured peak principal strain" in switch[0]
    assert "Newton iterations, estimated" in switch[0] and " s (4–15 × " in switch[0]
    # progress per output time, with load steps and Newton iterations
    notes = [s for s in said if s.startswith("large deformation: output ")]
    assert len(notes) == 6 and "Newton iterations" in notes[-1] and "output 6/6" in notes[-1]
    assert text.index("switched on") < text.index("large deformation: output 1/6")
    e = res.stats["estimate"]
    assert e["switched"] == "nonlinear_geometry" and e["newton_iterations"] > 0
    assert len(e["nonlinear_seconds_estimate"]) == 2


def test_an_automatic_switch_above_the_limit_is_refused_before_the_nonlinear_cycle(
        toy, monkeypatch):
    LIMITS, RunCostError = _limits()
    import voxlung.mechanics.nonlinear.path as nl

    monkeypatch.setattr(nl, "solve_nonlinear_path", _no_computation)
    monkeypatch.setitem(LIMITS, "newton_iterations", 1)
    with pytest.raises(RunCostError, match="switched on by nonlinear_geometry") as e:
        solve_cycle(_switching_scene(toy), toy)
    assert "nonlinear_geometry = false" in str(e.value)
    with pytest.raises(ComputationStarted):
        solve_cycle(_switching_scene(toy), toy, force=True)


def test_the_newmark_cycle_says_its_progress(toy):
    said = []
    sc = _toy_scene(time={"period_s": 0.5, "inhale_s": 0.2, "dt_s": 0.05},
                    effects={"inertia": True, "nonlinear_geometry": False})
    solve_cycle(sc, toy, say=said.append)
    steps = [s for s in said if s.startswith("Newmark, pressure pattern: step ")]
    assert 5 <= len(steps) <= 11 and " s left" in steps[-1]
    n = steps[-1].split("step ")[1].split(",")[0]
    assert n.split("/")[0] == n.split("/")[1]  # the last note is the last step


# ------------------------------------------------------------------------ the warnings
_STRAIN = (_TINY + "[effects]\nnonlinear_geometry = false\n[output]\nfields = false\n"
           "movie = false\n")


def test_every_warning_of_a_run_is_in_its_records(tmp_path, capsys, monkeypatch):
    """The large-strain warning was printed on the terminal only; a warning raised while the
    model was built (segmentation: a CT not in HU) fell outside the recording."""
    import warnings

    import voxlung.pipeline.cycle as cycle

    real = cycle.build_model

    def warn_then_build(*a, **k):
        warnings.warn("the model's own warning", UserWarning, stacklevel=2)
        return real(*a, **k)

    monkeypatch.setattr(cycle, "build_model", warn_then_build)
    rc, _, out = _run(tmp_path, _STRAIN)
    assert rc == 0
    err = capsys.readouterr().err
    assert "warning: peak principal strain" in err
    rec = json.loads((out / "run.json").read_text(encoding="utf-8"))
    assert any("small-strain threshold" in w for w in rec["summary"]["warnings"])
    assert "the model's own warning" in rec["summary"]["warnings"]
    rep = json.loads((out / "report.json").read_text(encoding="utf-8"))
    assert any("small-strain threshold" in w for w in rep["warnings"])
    md = (out / "summary.md").read_text(encoding="utf-8")
    assert "## Warnings" in md and "small-strain threshold" in md
    assert "the model's own warning" in md
    # the estimate is recorded too
    LIMITS, _ = _limits()
    assert rec["summary"]["estimate"]["output_times"] == 51
    assert rep["estimate"]["limits"] == LIMITS
    assert "estimated before the start: 51 output times" in md


def test_the_demo_records_its_warnings(tmp_path, monkeypatch):
    """`demo --help` and the README say the report warns: run.json, summary.md and the
    returned summary hold the large-strain warning (the chain left out, the tiny phantom)."""
    import voxlung.cli.demo as demo
    from voxlung.scene.demo import demo_scene

    def tiny(size, **k):
        sc = demo_scene("quick", **k)
        return dataclasses.replace(
            sc, chain=None, volume=dataclasses.replace(sc.volume, size="tiny"),
            output=dataclasses.replace(sc.output, fields=False, movie=False))

    monkeypatch.setattr(demo, "demo_scene", tiny)
    monkeypatch.setattr(demo, "run_chain", lambda *a, **k: None)
    out = tmp_path / "demo"
    s = demo.run_demo(out, progress=False, quiet=True)
    assert any("small-strain threshold" in w for w in s["warnings"])
    rec = json.loads((out / "run.json").read_text(encoding="utf-8"))
    assert rec["summary"]["warnings"] == s["warnings"]
    assert "small-strain threshold" in (out / "summary.md").read_text(encoding="utf-8")


def test_report_md_lists_every_warning(monkeypatch):
    """The chain's report.md showed the first warning in its headline only."""
    from types import SimpleNamespace

    import voxlung.report.chain as rc

    for name in ("_steps_md", "_modulus_md", "_landmarks_md"):
        monkeypatch.setattr(rc, name, lambda ch: [])
    ch = SimpleNamespace(scene=SimpleNamespace(name="x", description=""))
    text = rc.chain_markdown(ch, headline=["- a", "- b", "- c", "- d", "- e"],
                             warnings=["first one", "second one"])
    assert "## Warnings" in text and "- first one" in text and "- second one" in text


def test_estimate_counts():
    from voxlung.scene.cost import estimate_run, newmark_substeps

    sc = parse_scene({"volume": {"source": "phantom"}, "time": {"dt_s": 0.1}})
    e = estimate_run(sc, box_voxels=1000, patterns=2, inertia=False, nonlinear=False,
                     nonlinear_auto=True)
    assert (e.output_times, e.field_MB, e.movie_frames) == (51, round(51 * 1000 * 12 / 1e6, 1),
                                                            51)
    assert e.newmark_steps == 0 and e.newton_iterations == 0
    assert e.newton_iterations_if_switched == 17 * 4 and not e.exceeded()
    # ω₁Δt ≤ √0.12: ω₁ = 10 rad/s, Δt_max 0.0346 s, 0.1 s outputs → 3 substeps
    assert newmark_substeps(0.1, 10.0) == 3 and newmark_substeps(0.1, float("nan")) == 1
    assert np.isclose(np.sqrt(0.12) / 10.0, 0.034641, atol=1e-6)


def test_a_chain_scene_on_one_phase_is_refused_before_the_cycle(toy):
    """The chain's two-phase refusal came after the breathing cycle (run_chain)."""
    from voxlung.pipeline.chain import check_chain_scene

    sc = _toy_scene(registration={"preset": "fast"})
    assert sc.chain is not None and toy.ct_inhale is None
    with pytest.raises(SceneError, match="two phases"):
        check_chain_scene(sc, toy)


def test_the_nonlinear_sequence_reports_every_load_step_tried():
    """The large-deformation cycle printed nothing for 9.5 minutes: its sequence now calls
    ``progress(k, n, t, step)`` for every load step tried, cut-backs included."""
    from voxlung.mechanics import Dirichlet, MechanicsProblem, Pressure
    from voxlung.mechanics.analytic import box_grid
    from voxlung.mechanics.nonlinear import solve_nonlinear_sequence

    shape = (4, 3, 3)
    prob = MechanicsProblem(box_grid(shape, (1.0, 1.0, 1.0)), np.ones(shape, bool), 1000.0,
                            nu=0.3, fixed_nodes=(Dirichlet.clamp("-z"),),
                            pressure=Pressure(1.0, on="+z"))
    calls, its = [], []
    seq = solve_nonlinear_sequence({"p": prob.discretise()}, {"p": np.array([0.0, -40.0, -80.0])},
                                   rtol=1e-10, progress=lambda *a: calls.append(a),
                                   newton_progress=lambda *a: its.append(a))
    assert len(its) == seq.newton_iterations > 0 and {a[0] for a in its} == {1, 2}
    tried = sum(len(a) for a in seq.attempts)
    assert len(calls) == tried and {c[1] for c in calls} == {3}
    reached = [c for c in calls if c[3].converged and c[2] >= 1.0]
    assert [c[0] for c in reached] == [0, 1, 2]
    assert sum(c[3].newton_iterations for c in calls) == seq.newton_iterations
