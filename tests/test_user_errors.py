"""User input that once ended in a traceback or a silently wrong result (issue 25) now ends
as a named error: one line on stderr, exit status 2, nothing written."""

from __future__ import annotations

import numpy as np
import pytest

from voxlung.errors import GridMismatchError, InputError
from voxlung.grid import VoxelGrid


@pytest.mark.parametrize("shape", [(4.5, 4, 4), (4, 4), (0, 4, 4), ("a", 4, 4)])
def test_voxel_grid_refuses_a_shape_that_is_not_three_positive_integers(shape):
    """(4.5, 4, 4) was truncated to (4, 4, 4) without a word."""
    with pytest.raises(InputError, match="3 positive integers"):
        VoxelGrid(shape, (1.0, 1.0, 1.0))
    assert VoxelGrid((4.0, np.int64(4), 4), (1.0, 1.0, 1.0)).shape == (4, 4, 4)


def test_a_grid_mismatch_is_a_named_input_error():
    a = VoxelGrid((4, 4, 4), (1.0, 1.0, 1.0))
    for b in (VoxelGrid((4, 4, 5), (1.0, 1.0, 1.0)), VoxelGrid((4, 4, 4), (1.0, 1.0, 2.0)),
              VoxelGrid((4, 4, 4), (1.0, 1.0, 1.0), origin=(0.0, 0.0, 3.0))):
        with pytest.raises(GridMismatchError, match="resample first"):
            a.check_same(b, "labels")
    assert issubclass(GridMismatchError, ValueError)  # callers catching ValueError still do


@pytest.mark.parametrize("argv, message", [
    (["compare", "{scene}", "--toggle", "gravity", "--out", "{out}", "--layer-mm", "-10"],
     "finite number > 0"),
    (["compare", "{scene}", "--toggle", "gravity", "--out", "{out}", "--layer-mm", "0"],
     "finite number > 0"),
    (["compare", "{scene}", "--toggle", "gravity", "--out", "{out}", "--layer-mm", "nan"],
     "finite number > 0"),
    (["phantom", "--out", "{out}", "--seed", "-1"], "integer >= 0"),
    (["demo", "--out", "{out}", "--rtol", "nan"], "finite number > 0"),
    (["demo", "--out", "{out}", "--seed", "-3"], "integer >= 0"),
])
def test_bad_numbers_on_the_command_line_are_one_line_errors(tmp_path, capsys, argv, message):
    """`compare --layer-mm -10` wrote an empty table with exit 0; `--layer-mm 0` or `nan`
    and `phantom --seed -1` ended in tracebacks; `demo --rtol nan` was found after the solves."""
    from voxlung.cli import main

    scene = tmp_path / "s.toml"
    scene.write_text('[volume]\nsource = "phantom"\nsize = "tiny"\n')
    out = tmp_path / "out"
    args = [a.format(scene=scene, out=out) for a in argv]
    with pytest.raises(SystemExit) as e:
        main(args)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not out.exists()


def test_compare_effect_refuses_a_bad_layer_thickness_before_solving():
    from voxlung.pipeline.compare import compare_effect

    for bad in (-10.0, 0.0, float("nan"), float("inf")):
        with pytest.raises(InputError, match="layer thickness"):
            compare_effect(None, None, "gravity", layer_mm=bad)


def test_make_phantom_refuses_a_negative_seed():
    from voxlung.phantom import make_phantom

    with pytest.raises(InputError, match="seed"):
        make_phantom("tiny", seed=-1)


def test_a_zero_pressure_amplitude_is_a_scene_error():
    """`loading.amplitude_Pa = 0` ended in a ZeroDivisionError."""
    from voxlung.scene import SceneError, loads_scene

    with pytest.raises(SceneError, match="amplitude_Pa = 0"):
        loads_scene('[volume]\nsource = "phantom"\n[loading]\ncalibrate = "none"\n'
                    'amplitude_Pa = 0\n')


def test_run_refuses_a_chain_scene_with_inertia_before_the_cycle(tmp_path, monkeypatch,
                                                                 capsys):
    """`voxlung run` on a chain scene with inertia = true ran the Newmark cycle (minutes)
    before the chain refused the effect."""
    import voxlung.pipeline.cycle as cycle
    from voxlung.cli import main

    def no_cycle(*a, **k):
        raise AssertionError("the breathing cycle ran before the refusal")
    monkeypatch.setattr(cycle, "solve_cycle", no_cycle)
    scene = tmp_path / "chain.toml"
    scene.write_text('[volume]\nsource = "phantom"\nsize = "tiny"\n[effects]\ninertia = true\n'
                     'nonlinear_geometry = false\n[registration]\n')
    out = tmp_path / "out"
    assert main(["run", str(scene), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "turns on inertia" in err and "Traceback" not in err
    assert not out.exists() or not any(out.iterdir())


_SIGNAL_SCRIPT = r"""
import os, signal, sys
import voxlung.io as vio
from voxlung.cli import main

calls = []
real = vio.write_landmarks

def write_then_signal(*a, **k):
    calls.append(1)
    if len(calls) == 3:          # in the middle of writing the folder
        os.kill(os.getpid(), getattr(signal, sys.argv[2]))
    return real(*a, **k)

vio.write_landmarks = write_then_signal
import voxlung.phantom as vp
make = vp.make_phantom
vp.make_phantom = lambda size, **k: make("tiny", **k)   # the small phantom, same writer
sys.exit(main(["phantom", "--out", sys.argv[1]]))
"""


@pytest.mark.parametrize("sig, code", [("SIGTERM", 143), ("SIGHUP", 129), ("SIGINT", 130)])
def test_a_signal_while_writing_leaves_nothing_behind(tmp_path, sig, code):
    """SIGTERM while a command wrote left its hidden staging folder beside --out forever."""
    import os
    import subprocess
    import sys

    out = tmp_path / "ph"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(__import__("pathlib").Path(__file__).resolve().parents[1])]
        + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    r = subprocess.run([sys.executable, "-c", _SIGNAL_SCRIPT, str(out), sig],
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == code, r.stderr[-2000:]
    assert "no partial output was kept" in r.stderr and "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == [], "a staging folder or a partial --out was left"


_TINY = ('[volume]\nsource = "phantom"\nsize = "tiny"\n[effects]\nnonlinear_geometry = false\n'
         '[output]\nfields = false\nmovie = {movie}\n')


def test_overwrite_leaves_no_file_of_the_earlier_run(tmp_path):
    """`--overwrite` kept the previous run's cycle.mp4 in a folder whose run.json said
    "complete" for a run that wrote no movie."""
    from voxlung.cli import main

    out = tmp_path / "run"
    for movie, extra in (("true", []), ("false", ["--overwrite"])):
        scene = tmp_path / f"movie_{movie}.toml"
        scene.write_text(_TINY.format(movie=movie))
        assert main(["run", str(scene), "--out", str(out), "--no-progress", *extra]) == 0
        assert (out / "cycle.mp4").exists() == (movie == "true")
    assert (out / "run.json").is_file()


def test_run_refuses_an_out_folder_that_holds_its_scene(tmp_path, capsys):
    """With --overwrite the folder's run files are replaced: the scene must not live there."""
    from voxlung.cli import main

    scene = tmp_path / "scene.toml"
    scene.write_text(_TINY.format(movie="false"))
    assert main(["run", str(scene), "--out", str(tmp_path), "--overwrite", "--no-progress"]) == 2
    assert "holds the scene file" in capsys.readouterr().err
    assert scene.is_file()


@pytest.mark.parametrize("amplitude, breath", [(100.0, "deflation"), (-100.0, "inflation")])
def test_a_load_that_deflates_is_reported_as_deflation(tmp_path, capsys, amplitude, breath):
    """A positive pleural-pressure amplitude deflates the lungs; summary.md and run.json
    reported a tidal volume of +737 mL and a quiet-breathing range without a word."""
    import json

    from voxlung.cli import main

    scene = tmp_path / "s.toml"
    scene.write_text('[volume]\nsource = "phantom"\nsize = "tiny"\n[loading]\ncalibrate = "none"\n'
                     f'amplitude_Pa = {amplitude}\n[effects]\nnonlinear_geometry = false\n'
                     'gravity = false\n[output]\nfields = false\nmovie = false\n')
    out = tmp_path / "run"
    assert main(["run", str(scene), "--out", str(out), "--no-progress"]) == 0
    s = json.loads((out / "run.json").read_text(encoding="utf-8"))["summary"]
    assert s["breath"] == breath
    assert (s["volume_change_ml"] < 0) == (breath == "deflation")
    assert abs(abs(s["volume_change_ml"]) - s["tidal_volume_ml"]) < 1e-6 * s["tidal_volume_ml"]
    said = " ".join(s.get("warnings", []))
    md = (out / "summary.md").read_text(encoding="utf-8")
    if breath == "deflation":
        assert "deflates the lungs" in said and "deflation" in md
        assert s["in_quiet_breathing_range"]["tidal_volume_ml"] is False
    else:
        assert "deflates" not in said and "deflation" not in md


@pytest.mark.parametrize("stop, code", [("term", 143), ("int", 130)])
def test_a_signal_inside_a_compiled_kernel_stops_cleanly(monkeypatch, capsys, stop, code):
    """SIGTERM (or Ctrl-C) whose handler raised while a numba kernel returned ended in a
    traceback, ``SystemError: CPUDispatcher(...) returned a result with an exception set``
    (seen when `timeout` stopped a run; Ctrl-C in `demo` likewise)."""
    import signal

    import voxlung.cli.phantom as cli_phantom
    from voxlung.cli import Terminated, main

    def kernel_interrupted(args):
        cause = Terminated(signal.SIGTERM) if stop == "term" else KeyboardInterrupt()
        raise SystemError("CPUDispatcher(<function k>) returned a result with an exception "
                          "set") from cause

    monkeypatch.setattr(cli_phantom, "run_phantom", kernel_interrupted)
    assert main(["phantom", "--out", "unused"]) == code
    err = capsys.readouterr().err
    assert "no partial output was kept" in err and "Traceback" not in err


def test_a_system_error_without_a_signal_keeps_its_traceback(monkeypatch):
    """Only a signal's SystemError is a stop; any other is a bug and is not hidden."""
    import voxlung.cli.phantom as cli_phantom
    from voxlung.cli import main

    def broken(args):
        raise SystemError("a real bug")

    monkeypatch.setattr(cli_phantom, "run_phantom", broken)
    with pytest.raises(SystemError, match="a real bug"):
        main(["phantom", "--out", "unused"])
