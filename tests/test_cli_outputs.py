"""Output locations are checked before any computation; the CLI's exit statuses.

`demo`, `phantom` and `bench` check every output location first (a folder output that is a
file or a non-empty folder, a file output that is a folder, a location that cannot be
written) and end with one message and exit status 2, having computed and written nothing.
Reports are written atomically; `demo` writes its completion marker last.

CI and the development machines run as root, for whom permission bits do not make a folder
unwritable: unwritable locations are made with a parent that is a file, or by making the
write probe fail (monkeypatch); the chmod case runs only for other users.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numpy as np
import pytest

import voxlung.cli.bench
import voxlung.cli.demo
import voxlung.phantom
from voxlung.cli import main
from voxlung.errors import InputError, VoxlungError
from voxlung.grid import VoxelGrid


def _forbid(monkeypatch, module, name):
    """Replace ``module.name`` with a function that fails the test if it is called."""
    def called(*a, **k):
        raise AssertionError(f"{name} was called: the output location was not checked first")
    monkeypatch.setattr(module, name, called)


@pytest.fixture
def no_compute(monkeypatch):
    """Every command fails the test if it gets as far as computing."""
    _forbid(monkeypatch, voxlung.cli.demo, "demo_scene")
    _forbid(monkeypatch, voxlung.phantom, "make_phantom")
    _forbid(monkeypatch, voxlung.cli.bench, "load_benchmark")


def _unwritable(monkeypatch):
    """Make the write probe fail as on a read-only folder (root ignores chmod)."""
    import voxlung.io.outputs as outputs

    def refuse(*a, dir=None, **k):
        raise PermissionError(errno.EACCES, "Permission denied", dir)
    monkeypatch.setattr(outputs.tempfile, "mkstemp", refuse)


def _err(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err  # one clear message
    return err


# ------------------------------------------------------------------ checked before computing
def _commands(target):
    return {"demo": ["demo", "--out", str(target), "--no-progress"],
            "phantom": ["phantom", "--out", str(target)],
            "bench": ["bench", "phantom", "--quick", "--json", str(target)]}


@pytest.mark.parametrize("command", ["demo", "phantom"])
def test_folder_output_naming_a_file_is_refused_first(command, tmp_path, capsys, no_compute):
    f = tmp_path / "taken"
    f.write_text("keep me", encoding="utf-8")
    assert main(_commands(f)[command]) == 2
    assert "is a file" in _err(capsys)
    assert f.read_text(encoding="utf-8") == "keep me" and sorted(os.listdir(tmp_path)) == ["taken"]


def test_json_output_naming_a_folder_is_refused_first(tmp_path, capsys, no_compute):
    d = tmp_path / "a_folder"
    d.mkdir()
    assert main(_commands(d)["bench"]) == 2
    assert "is a folder" in _err(capsys)
    assert not any(d.iterdir())


@pytest.mark.parametrize("command", ["demo", "phantom", "bench"])
def test_output_under_a_file_is_refused_first(command, tmp_path, capsys, no_compute):
    (tmp_path / "file").write_text("", encoding="utf-8")
    target = tmp_path / "file" / "sub" / ("x.json" if command == "bench" else "out")
    assert main(_commands(target)[command]) == 2
    assert "is a file, not a folder" in _err(capsys)
    assert sorted(os.listdir(tmp_path)) == ["file"]


@pytest.mark.parametrize("command", ["demo", "phantom", "bench"])
def test_unwritable_location_is_refused_first(command, tmp_path, capsys, monkeypatch,
                                              no_compute):
    _unwritable(monkeypatch)
    target = tmp_path / "ro" / ("x.json" if command == "bench" else "out")
    assert main(_commands(target)[command]) == 2
    err = _err(capsys)
    assert "cannot write into" in err and str(tmp_path) in err
    assert not any(tmp_path.iterdir())


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0,
                    reason="root writes into read-only folders")
@pytest.mark.parametrize("command", ["demo", "phantom", "bench"])
def test_read_only_folder_is_refused_first(command, tmp_path, capsys, no_compute):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        target = ro / ("x.json" if command == "bench" else "out")
        assert main(_commands(target)[command]) == 2
        assert "cannot write into" in _err(capsys)
        assert not any(ro.iterdir())
    finally:
        ro.chmod(0o755)


def _root_unwritable_folder():
    """A folder even root cannot create files in (Linux sysfs), or None."""
    import tempfile

    d = Path("/sys")
    if not d.is_dir():
        return None
    try:
        fd, name = tempfile.mkstemp(dir=d)
    except OSError:
        return d
    os.close(fd)  # pragma: no cover - a writable /sys
    os.unlink(name)
    return None


@pytest.mark.parametrize("command", ["demo", "phantom", "bench"])
def test_a_folder_root_cannot_write_is_refused_first(command, capsys, no_compute):
    """The same refusal from the real file system, for any user (no monkeypatch)."""
    d = _root_unwritable_folder()
    if d is None:
        pytest.skip("no folder here that every user is refused (Linux /sys)")
    target = d / ("voxlung-x.json" if command == "bench" else "voxlung-out")
    assert main(_commands(target)[command]) == 2
    assert f"cannot write into {d}" in _err(capsys)
    assert not target.exists()


def test_demo_refuses_a_non_empty_folder_without_overwrite(tmp_path, capsys, no_compute):
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("mine", encoding="utf-8")
    assert main(["demo", "--out", str(out), "--no-progress"]) == 2
    assert "not empty" in (err := _err(capsys)) and "--overwrite" in err
    assert os.listdir(out) == ["notes.txt"]


def test_phantom_refusal_names_no_option_it_lacks(tmp_path, capsys, no_compute):
    out = tmp_path / "ph"
    out.mkdir()
    (out / "x").write_text("", encoding="utf-8")
    assert main(["phantom", "--out", str(out)]) == 2
    err = _err(capsys)
    assert "not empty" in err and "--overwrite" not in err


# ------------------------------------------------------------------ demo: marker written last
def _tiny_model(scene):
    """Two small ellipsoid lungs instead of the phantom: the demo's pipeline in seconds."""
    from voxlung.pipeline.cycle import ellipsoid_lungs

    return ellipsoid_lungs((12, 10, 14), (10.0, 10.0, 10.0))


def _tiny_demo(monkeypatch):
    """The demo's run folder on the toy lungs: no inhale phase, so the chain is left out
    (the whole chain on the phantom is test_demo's)."""
    monkeypatch.setattr(voxlung.cli.demo, "demo_model", _tiny_model)
    monkeypatch.setattr(voxlung.cli.demo, "run_chain", lambda *a, **k: None)


def _files(out):
    return sorted(n for n in os.listdir(out))


def test_demo_writes_its_marker_last_and_overwrite_replaces(tmp_path, capsys, monkeypatch):
    _tiny_demo(monkeypatch)
    out = tmp_path / "run"
    assert main(["demo", "--out", str(out), "--no-progress"]) == 0
    marker = out / voxlung.cli.demo.MARKER
    record = json.loads(marker.read_text(encoding="utf-8"))
    assert record["status"] == "complete" and record["files"][-1] == voxlung.cli.demo.MARKER
    assert _files(out) == sorted(record["files"])
    assert set(record["files"]) <= set(voxlung.cli.demo.RUN_FILES)
    last = max(os.stat(out / n).st_mtime_ns for n in record["files"][:-1])
    assert marker.stat().st_mtime_ns >= last
    # the folder is now non-empty: refused without --overwrite, replaced with it
    assert main(["demo", "--out", str(out), "--no-progress"]) == 2
    assert main(["demo", "--out", str(out), "--no-progress", "--overwrite"]) == 0
    assert _files(out) == sorted(record["files"])  # no staging left over


def test_failed_overwrite_leaves_the_earlier_complete_run(tmp_path, capsys, monkeypatch):
    """--overwrite replaces the folder as a whole (issue 25): a re-run that fails (here a
    full disk while writing a figure) exits 2 with the file named and leaves the earlier
    run's complete folder exactly as it was, no staging folder beside it."""
    import voxlung.report.figures

    _tiny_demo(monkeypatch)
    out = tmp_path / "run"
    assert main(["demo", "--out", str(out), "--no-progress"]) == 0
    capsys.readouterr()
    before = {n: (out / n).read_bytes() for n in _files(out)}

    def disk_full(path, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))
    monkeypatch.setattr(voxlung.report.figures, "orthogonal_slices_png", disk_full)
    assert main(["demo", "--out", str(out), "--no-progress", "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert "displacement_peak.png" in err and "No space left" in err
    assert {n: (out / n).read_bytes() for n in _files(out)} == before
    assert os.listdir(tmp_path) == ["run"]


def test_demo_refuses_overwriting_a_run_file_that_is_a_folder(tmp_path, capsys, no_compute):
    out = tmp_path / "run"
    (out / "summary.md").mkdir(parents=True)
    assert main(["demo", "--out", str(out), "--no-progress", "--overwrite"]) == 2
    assert "summary.md is a folder" in _err(capsys)


# ------------------------------------------------------------------ atomic report writers
def test_figure_write_failure_leaves_nothing(tmp_path, monkeypatch):
    import matplotlib.figure

    from voxlung.report.figures import orthogonal_slices_png

    def half_written(self, fname, *a, **k):
        with open(fname, "wb") as f:
            f.write(b"\x89PNG half")
        raise OSError(errno.ENOSPC, "No space left on device", str(fname))
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", half_written)
    g = VoxelGrid((4, 5, 6), 1.0)
    with pytest.raises(OSError):
        orthogonal_slices_png(tmp_path / "f.png", np.ones(g.shape), g)
    assert os.listdir(tmp_path) == []


def test_results_attribute_with_nan_is_refused_with_its_location(tmp_path):
    from voxlung.io import save_results

    g = VoxelGrid((2, 2, 2), 1.0)
    with pytest.raises(InputError, match=r"\$\.solver\.residuals\[1\]"):
        save_results(tmp_path / "r.h5", {"a": np.zeros(g.shape, np.float32)}, grid=g,
                     attrs={"summary": {"solver": {"residuals": [1.0, float("nan")]}}})
    assert os.listdir(tmp_path) == []


# ------------------------------------------------------------------ what the CLI classifies
def _raising(monkeypatch, exc):
    def run(args):
        raise exc
    monkeypatch.setattr(voxlung.cli.bench, "_run", run)
    return ["bench", "solver", "--json", "x.json"]


@pytest.mark.parametrize("bug", [ValueError("inner bug"), KeyError("inner bug")])
def test_a_bare_value_or_key_error_is_a_bug_and_keeps_its_traceback(bug, monkeypatch):
    with pytest.raises(type(bug), match="inner bug"):
        main(_raising(monkeypatch, bug))


def test_a_voxlung_error_is_one_message_and_exit_2(monkeypatch, capsys):
    assert main(_raising(monkeypatch, VoxlungError("what went wrong; what to do"))) == 2
    assert _err(capsys).startswith("voxlung bench: error: what went wrong; what to do")


def test_an_os_error_names_the_file_and_exits_2(monkeypatch, capsys):
    exc = OSError(errno.EROFS, "Read-only file system", "/results/x.json")
    assert main(_raising(monkeypatch, exc)) == 2
    err = _err(capsys)
    assert "/results/x.json" in err and "Read-only file system" in err


def test_the_probe_leaves_no_file_behind(tmp_path):
    from voxlung.io.outputs import check_output_dir, check_output_file

    check_output_file(tmp_path / "a" / "b.json")
    check_output_dir(tmp_path / "c")
    assert os.listdir(tmp_path) == []


def test_bench_checks_its_figure_location_before_running(tmp_path, capsys, monkeypatch):
    """The registration benchmark writes x_pareto.png beside x.json: a folder there is
    refused before the benchmark builds its first case."""
    import numba

    monkeypatch.delenv("NUMBA_THREADING_LAYER", raising=False)  # set by the benchmark module
    monkeypatch.setattr(numba.config, "THREADING_LAYER", numba.config.THREADING_LAYER)
    _forbid(monkeypatch, voxlung.phantom, "make_phantom")
    (tmp_path / "x_pareto.png").mkdir()
    assert main(["bench", "registration", "--quick", "--json", str(tmp_path / "x.json")]) == 2
    assert "x_pareto.png is a folder" in _err(capsys)
    assert os.listdir(tmp_path) == ["x_pareto.png"]


# ------------------------------------------------------------------ what a newcomer reads
def test_a_cold_kernel_cache_is_announced_before_the_work(tmp_path, monkeypatch, capsys):
    """The first run says that numba compiles (instead of a progress bar frozen at 0); a
    cache with the kernels' index files says nothing."""
    import voxlung.cli.common as common

    monkeypatch.setattr(common, "kernel_cache_dirs", lambda: [tmp_path])
    assert common.note_kernel_compilation(("hex8",))
    assert common.COMPILE_NOTE in capsys.readouterr().err
    (tmp_path / "hex8.apply-10.py311.nbi").write_bytes(b"")
    assert not common.note_kernel_compilation(("hex8",))
    assert capsys.readouterr().err == ""
    assert common.note_kernel_compilation(("hex8", "registration"))  # one module still cold
    # the demo says it before its first solve
    _tiny_demo(monkeypatch)
    (tmp_path / "hex8.apply-10.py311.nbi").unlink()
    assert main(["demo", "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert common.COMPILE_NOTE in err
    assert err.index(common.COMPILE_NOTE) < err.index("solving the pressure pattern")


def test_summary_opens_with_the_headline_and_rounds_its_numbers(tmp_path, capsys, monkeypatch):
    """summary.md: a title, the five headline lines (what ran, the breath, the landmark error,
    the Young's modulus, the warnings), one heading level per section, numbers rounded, the
    warnings the command printed counted and listed in report.json too."""
    import re

    _tiny_demo(monkeypatch)
    out = tmp_path / "run"
    assert main(["demo", "--out", str(out), "--no-progress"]) == 0
    md = (out / "summary.md").read_text(encoding="utf-8").splitlines()
    assert md[0].startswith("# voxlung run: ")
    bullets = [ln for ln in md if ln.startswith("- **")][:5]
    assert [b.split("**")[1] for b in bullets] == [
        "What ran", "Calibrated breath", "Landmark error of the final field",
        "Young's modulus", "Warnings"]
    assert md.index(bullets[0]) < next(i for i, ln in enumerate(md) if ln.startswith("## "))
    assert "tidal volume 400 mL" in bullets[1] and " Pa " in bullets[1]
    heads = [ln.split()[0] for ln in md if ln.startswith("#")]
    assert heads[0] == "#" and set(heads[1:]) == {"##"}
    text = "\n".join(md)
    long_decimals = re.findall(r"\S*\d\.0*[1-9]\d{3,}\S*", text)  # 0.43712891, not 0.00659
    assert long_decimals == []
    assert "principal strain" in text and " %" in text  # strain in per cent
    rep = json.loads((out / "report.json").read_text(encoding="utf-8"))
    assert rep["warnings"] and "Warnings**: 1:" in bullets[4]
