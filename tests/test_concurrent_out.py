"""Two commands aimed at one output folder cannot both succeed, and ``--overwrite`` replaces a
folder as a whole (issue 25).

Before: two ``voxlung run`` into one ``--out`` started within half a second both exited 0,
and one run's results were gone (the folder was checked before the work, not at the swap);
``--overwrite`` kept files of the earlier run. Now the folder is claimed with a lock beside
it before any work (the second command is refused at once, naming the first), written into
a staging folder, and swapped in whole. The model is a small stand-in (ellipsoid lungs):
what is tested is the folder.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from voxlung.cli import main
from voxlung.errors import OutputPathError, OutputWriteError
from voxlung.io import atomic
from voxlung.io.atomic import LOCK_SUFFIX, lock_path, staged_folder

ROOT = Path(__file__).resolve().parents[1]

_SCENE = ('[volume]\nsource = "phantom"\nsize = "tiny"\n[effects]\nnonlinear_geometry = false\n'
          '[output]\nmovie = false\nfields = false\n')

#: ``voxlung run SCENE --out OUT`` on the ellipsoid lungs; with a third argument, the solve
#: waits (holding the folder) until that file exists
_RUN_SCRIPT = r"""
import sys, time, warnings
from pathlib import Path
import voxlung.pipeline.cycle as cyc
from voxlung.cli import main

model = cyc.ellipsoid_lungs((12, 10, 14), (10.0, 10.0, 10.0))
real = cyc.solve_cycle
cyc.build_model = lambda *a, **k: model

def solve(*a, **k):
    if len(sys.argv) > 3:
        go = Path(sys.argv[3])
        t0 = time.time()
        while not go.exists() and time.time() - t0 < 120:
            time.sleep(0.05)
    return real(*a, **k)

cyc.solve_cycle = solve
sys.exit(main(["run", sys.argv[1], "--out", sys.argv[2], "--no-progress"]
              + (["--overwrite"] if "--overwrite" in sys.argv else [])))
"""

#: hold the lock of a folder until killed
_HOLD_SCRIPT = r"""
import sys, time
from voxlung.io.atomic import lock_folder
lock_folder(sys.argv[1], what="test folder")
print("locked", flush=True)
time.sleep(120)
"""


def _env():
    return dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]),
        MPLBACKEND="Agg")


def _wait_for(path: Path, proc, timeout: float = 120.0) -> None:
    t0 = time.time()
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(proc.communicate()[1][-2000:])
        if time.time() - t0 > timeout:
            raise AssertionError(f"{path} never appeared")
        time.sleep(0.05)


@pytest.fixture
def scene(tmp_path, monkeypatch):
    """The scene file; in this process its model is the ellipsoid lungs."""
    import voxlung.pipeline.cycle as cyc

    model = cyc.ellipsoid_lungs((12, 10, 14), (10.0, 10.0, 10.0))
    monkeypatch.setattr(cyc, "build_model", lambda *a, **k: model)
    p = tmp_path / "scene.toml"
    p.write_text(_SCENE, encoding="utf-8")
    return p


def _complete(out: Path) -> dict:
    rec = json.loads((out / "run.json").read_text(encoding="utf-8"))
    assert rec["status"] == "complete"
    assert sorted(os.listdir(out)) == sorted(rec["files"])  # this run's files, only them
    return rec


def test_two_runs_into_one_folder_one_wins_the_other_is_refused(tmp_path, scene):
    """The first run holds the folder while it computes; the second, started meanwhile, is
    refused at once with a named error naming the first; the folder holds one complete run."""
    out, go = tmp_path / "run", tmp_path / "go"
    a = subprocess.Popen([sys.executable, "-c", _RUN_SCRIPT, str(scene), str(out), str(go)],
                         env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, encoding="utf-8")
    try:
        _wait_for(lock_path(out), a)
        b = subprocess.run([sys.executable, "-c", _RUN_SCRIPT, str(scene), str(out)],
                           env=_env(), capture_output=True, text=True, encoding="utf-8",
                           timeout=300)
        go.touch()
        a_out, a_err = a.communicate(timeout=300)
    finally:
        if a.poll() is None:
            a.kill()
    assert a.returncode == 0, a_err[-2000:]
    assert b.returncode == 2, b.stderr[-2000:]
    assert "Traceback" not in b.stderr
    assert "is being written by another voxlung command" in b.stderr
    assert f"pid {a.pid}" in b.stderr
    _complete(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["go", "run", "scene.toml"]


def test_overwrite_does_not_break_into_a_folder_being_written(tmp_path, scene, capsys):
    out = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", _HOLD_SCRIPT, str(out)], env=_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, encoding="utf-8")
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert main(["run", str(scene), "--out", str(out), "--no-progress",
                     "--overwrite"]) == 2
        err = capsys.readouterr().err
        assert f"pid {holder.pid}" in err and "Traceback" not in err
        assert not out.exists()
    finally:
        holder.kill()
        holder.wait()
    # the holder is gone (killed: its lock file stays, its lock does not): taken over
    assert lock_path(out).exists()
    assert main(["run", str(scene), "--out", str(out), "--no-progress"]) == 0
    _complete(out)
    assert not lock_path(out).exists()


def test_the_swap_step_refuses_a_folder_filled_meanwhile(tmp_path):
    """Checked again at the swap: a folder that another program filled while this one
    worked is not replaced (without overwrite), and nothing is left."""
    out = tmp_path / "out"
    with pytest.raises(OutputPathError, match="not empty"):
        with staged_folder(out, what="test folder") as tmp:
            (tmp / "a.txt").write_text("mine", encoding="utf-8")
            out.mkdir()
            (out / "theirs.txt").write_text("theirs", encoding="utf-8")
    assert os.listdir(out) == ["theirs.txt"]
    assert sorted(os.listdir(tmp_path)) == ["out"]


def test_the_swap_itself_never_replaces_a_folder_filled_after_the_last_check(tmp_path,
                                                                           monkeypatch):
    """Between the last check and the rename a program that takes no lock may still fill
    the folder: the rename is then refused atomically, its files are kept."""
    out = tmp_path / "out"
    real = atomic.check_folder
    calls = []

    def check_then_fill(*a, **k):
        real(*a, **k)
        calls.append(1)
        if len(calls) == 2:  # the check just before the swap
            out.mkdir()
            (out / "theirs.txt").write_text("theirs", encoding="utf-8")
    monkeypatch.setattr(atomic, "check_folder", check_then_fill)
    with pytest.raises(OutputPathError, match="filled by another program"):
        with staged_folder(out, what="test folder") as tmp:
            (tmp / "a.txt").write_text("mine", encoding="utf-8")
    assert os.listdir(out) == ["theirs.txt"]
    assert sorted(os.listdir(tmp_path)) == ["out"]


def test_a_second_claim_in_one_process_is_no_conflict_and_release_removes_the_lock(tmp_path):
    out = tmp_path / "out"
    atomic.lock_folder(out)
    atomic.lock_folder(tmp_path / "." / "out")  # the same folder by another spelling
    with staged_folder(out) as tmp:
        (tmp / "x").write_text("1", encoding="utf-8")
    assert os.listdir(out) == ["x"]
    assert not any(n.endswith(LOCK_SUFFIX) for n in os.listdir(tmp_path))


# ------------------------------------------------------------------ --overwrite as a whole
def test_overwrite_replaces_the_folder_as_a_whole(tmp_path):
    out = tmp_path / "out"
    with staged_folder(out) as tmp:
        (tmp / "old.txt").write_text("old", encoding="utf-8")
        (tmp / "both.txt").write_text("old", encoding="utf-8")
    with staged_folder(out, overwrite=True) as tmp:
        (tmp / "both.txt").write_text("new", encoding="utf-8")
    assert os.listdir(out) == ["both.txt"]
    assert (out / "both.txt").read_text(encoding="utf-8") == "new"
    assert sorted(os.listdir(tmp_path)) == ["out"]


@pytest.mark.parametrize("exchange", [True, False])
def test_an_interrupted_overwrite_leaves_the_old_complete_folder(tmp_path, monkeypatch,
                                                                 exchange):
    """A failure in the swap itself (here the rename of the new folder into place, with and
    without the atomic exchange) puts the old folder back, complete."""
    out = tmp_path / "out"
    with staged_folder(out) as tmp:
        (tmp / "a.txt").write_text("old", encoding="utf-8")
    real = os.rename
    if exchange:
        def refuse(a, b):
            raise OSError(28, "No space left on device", str(b))
        monkeypatch.setattr(atomic, "_exchange", refuse)
    else:
        monkeypatch.setattr(atomic, "_exchange", lambda a, b: False)

        def rename(a, b):
            if Path(b) == out and ".old." not in str(a):
                raise OSError(28, "No space left on device", str(b))
            return real(a, b)
        monkeypatch.setattr(atomic.os, "rename", rename)
    with pytest.raises(OutputWriteError, match="nothing partial was kept"):
        with staged_folder(out, overwrite=True) as tmp:
            (tmp / "b.txt").write_text("new", encoding="utf-8")
    assert os.listdir(out) == ["a.txt"]
    assert (out / "a.txt").read_text(encoding="utf-8") == "old"
    assert sorted(os.listdir(tmp_path)) == ["out"]


def test_overwrite_refuses_a_folder_of_other_files(tmp_path, scene, capsys):
    """--overwrite replaces the folder as a whole, so a folder that holds files voxlung did
    not write is refused, not emptied."""
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me", encoding="utf-8")
    (out / "summary.md").write_text("also mine", encoding="utf-8")
    assert main(["run", str(scene), "--out", str(out), "--overwrite", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "notes.txt" in err and "voxlung did not write" in err
    assert sorted(os.listdir(out)) == ["notes.txt", "summary.md"]
    assert sorted(os.listdir(tmp_path)) == ["mine", "scene.toml"]


def test_a_new_folder_gets_the_usual_permissions(tmp_path):
    """The staging folder is private (0700) while written; the folder swapped in is not."""
    out = tmp_path / "out"
    umask = os.umask(0o022)
    try:
        with staged_folder(out) as tmp:
            (tmp / "x").write_text("1", encoding="utf-8")
    finally:
        os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o755


# ------------------------------------------------------------------ signals while HDF5 writes
_SIGNAL_SCRIPT = r"""
import os, signal, sys
import voxlung.pipeline.cycle as cyc
from voxlung.cli import main

model = cyc.ellipsoid_lungs((12, 10, 14), (10.0, 10.0, 10.0))
cyc.build_model = lambda *a, **k: model
real = os.pwrite
calls = []

def pwrite(fd, data, offset):      # called from inside HDF5 (its file driver)
    calls.append(1)
    if len(calls) == 5:
        os.kill(os.getpid(), getattr(signal, sys.argv[3]))
    return real(fd, data, offset)

os.pwrite = pwrite
sys.exit(main(["run", sys.argv[1], "--out", sys.argv[2], "--no-progress"]))
"""


@pytest.mark.parametrize("sig, code", [("SIGTERM", 143), ("SIGINT", 130)])
def test_a_signal_inside_the_hdf5_write_stops_the_run_and_leaves_nothing(tmp_path, scene,
                                                                        sig, code):
    """Ctrl-C while HDF5 wrote was swallowed (the run finished with exit 0); a signal must
    stop the run with its exit status, no crash, and nothing left."""
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-c", _SIGNAL_SCRIPT, str(scene), str(out), sig],
                       env=_env(), capture_output=True, text=True, encoding="utf-8",
                           timeout=300)
    assert r.returncode == code, r.stderr[-2000:]
    assert "no partial output was kept" in r.stderr and "Traceback" not in r.stderr
    assert sorted(os.listdir(tmp_path)) == ["scene.toml"]


_NIFTI_SIGNAL_SCRIPT = r"""
import os, signal, sys, threading
import voxlung.io.images as images
import voxlung.phantom as vp
from voxlung.cli import main

real = images.sitk.WriteImage
calls = []

def write(*a, **k):                # the signal lands while ITK writes the third image
    calls.append(1)
    if len(calls) == 3:
        threading.Timer(0.01, os.kill, (os.getpid(), getattr(signal, sys.argv[2]))).start()
    return real(*a, **k)

images.sitk.WriteImage = write
make = vp.make_phantom
vp.make_phantom = lambda size, **k: make("tiny", **k)
sys.exit(main(["phantom", "--out", sys.argv[1]]))
"""


@pytest.mark.parametrize("sig, code", [("SIGTERM", 143), ("SIGHUP", 129)])
def test_a_signal_while_itk_writes_a_nifti_leaves_nothing(tmp_path, sig, code):
    out = tmp_path / "ph"
    r = subprocess.run([sys.executable, "-c", _NIFTI_SIGNAL_SCRIPT, str(out), sig],
                       env=_env(), capture_output=True, text=True, encoding="utf-8",
                           timeout=300)
    assert r.returncode == code, r.stderr[-2000:]
    assert "no partial output was kept" in r.stderr and "Traceback" not in r.stderr
    assert os.listdir(tmp_path) == []
