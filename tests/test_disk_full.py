"""A full disk at any write, in every command that writes, ends as one named error (exit 2)
with nothing left behind (issue 25): no half-written output, no staging folder, no lock file,
the inputs untouched.

Each command runs twice: on a real, nearly full file system (a small tmpfs, where the test
process may mount one: root and ``mount``), and with a patched low-level writer that raises
``OSError(ENOSPC)`` (or, for ITK, writes a file cut short and says nothing, as ITK's NIfTI
writer does), so the test never degrades to a skip. Before these fixes ``voxlung run`` on a
full disk died in a segmentation fault inside HDF5 (exit -11), and ``register`` and
``segment`` left their first output file behind.

The heavy parts are replaced by small stand-ins (ellipsoid lungs, the tiny phantom made
once, a 16³ CT pair): what is tested is the writing.
"""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from voxlung.cli import main

MODES = ("tmpfs", "patched")

_SCENE = ('[volume]\nsource = "phantom"\nsize = "tiny"\n[effects]\nnonlinear_geometry = false\n'
          '[output]\nmovie = false\n')


# ------------------------------------------------------------------ helpers
def _tree(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` (hidden ones included) -> its SHA-1."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(folder))] = hashlib.sha1(p.read_bytes()).hexdigest()
        elif p.is_dir():
            out[str(p.relative_to(folder)) + "/"] = ""
    return out


def _mount_tmpfs(folder: Path, size_kb: int) -> bool:
    if sys.platform != "linux" or os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(folder)],
                       capture_output=True)
    return r.returncode == 0


def _fill(folder: Path, leave_bytes: int) -> None:
    """Fill the file system of ``folder`` until about ``leave_bytes`` are free (a hidden
    filler file, part of what the folder held before the command)."""
    n = max(shutil.disk_usage(folder).free - leave_bytes, 0)
    with open(folder / ".filler", "wb") as f:
        f.write(b"\0" * n)


@pytest.fixture
def place(tmp_path, request):
    """``(dest_parent, mode)``: where a command writes: a nearly full tmpfs (mode "tmpfs";
    skipped only where no tmpfs can be mounted, the patched run still runs) or a plain
    folder whose writes the test patches (mode "patched")."""
    mode = request.param
    d = tmp_path / "dest"
    d.mkdir()
    if mode == "tmpfs":
        if not _mount_tmpfs(d, 512):
            pytest.skip("no tmpfs can be mounted here (not root); the patched variant ran")
        request.addfinalizer(lambda: subprocess.run(["umount", "-l", str(d)],
                                                    capture_output=True))
    return d, mode


def _clean(dest: Path, before: dict, inputs: dict, capsys, code: int,
           reason: tuple[str, ...] = ("No space left", "file system is full")) -> str:
    """The command failed as it should (one line naming the ``reason``), and left nothing."""
    err = capsys.readouterr().err
    assert code == 2, err[-2000:]
    assert _tree(dest) == before, "a partial output, staging folder or lock file was left"
    for path, digest in inputs.items():
        assert hashlib.sha1(Path(path).read_bytes()).hexdigest() == digest, path
    assert "Traceback" not in err
    msg = [line for line in err.splitlines() if ": error: " in line]
    assert len(msg) == 1, err[-2000:]
    assert any(r in msg[0] for r in reason), msg[0]
    assert "nothing partial was kept" in msg[0]
    return msg[0]


def _digests(*paths) -> dict:
    return {p: hashlib.sha1(Path(p).read_bytes()).hexdigest() for p in paths}


def _prepare(dest: Path, mode: str, leave_bytes: int) -> dict:
    if mode == "tmpfs":
        _fill(dest, leave_bytes)
    return _tree(dest)


def _pwrite_fails_after(monkeypatch, limit: int):
    """``os.pwrite`` (HDF5's writes through :func:`voxlung.io.hdf5.create_h5`) refuses once
    ``limit`` bytes were written."""
    real = os.pwrite
    state = {"n": 0}

    def pwrite(fd, data, offset):
        state["n"] += len(data)
        if state["n"] > limit:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd, data, offset)
    monkeypatch.setattr(os, "pwrite", pwrite)


def _nth_call_fails(monkeypatch, module, name: str, n: int, *, truncate: bool = False):
    """``module.name`` works ``n - 1`` times, then (``truncate``) writes its file cut short
    without a word, as ITK does on a full disk, or raises ENOSPC."""
    real = getattr(module, name)
    calls = []

    def wrapper(*a, **k):
        calls.append(1)
        if len(calls) < n:
            return real(*a, **k)
        if truncate:
            real(*a, **k)
            target = Path(str(a[1]))
            target.write_bytes(target.read_bytes()[: max(target.stat().st_size // 3, 1)])
            return None
        raise OSError(errno.ENOSPC, "No space left on device", str(a[0]))
    monkeypatch.setattr(module, name, wrapper)


# ------------------------------------------------------------------ stand-ins
@pytest.fixture(scope="module")
def small_model():
    from voxlung.pipeline.cycle import ellipsoid_lungs

    return ellipsoid_lungs((12, 10, 14), (10.0, 10.0, 10.0))


@pytest.fixture(scope="module")
def solved(small_model):
    """One solved cycle on the ellipsoid lungs (shared: the tests write, not solve)."""
    import warnings

    from voxlung.pipeline.cycle import solve_cycle
    from voxlung.scene import loads_scene

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return solve_cycle(loads_scene(_SCENE), small_model, progress=False)


@pytest.fixture
def fast_scene(tmp_path, monkeypatch, small_model, solved):
    """A scene file whose model is the ellipsoid lungs and whose cycle is ``solved``."""
    import voxlung.pipeline.compare
    import voxlung.pipeline.cycle

    monkeypatch.setattr(voxlung.pipeline.cycle, "build_model", lambda *a, **k: small_model)
    monkeypatch.setattr(voxlung.pipeline.cycle, "solve_cycle", lambda *a, **k: solved)
    monkeypatch.setattr(voxlung.pipeline.compare, "solve_cycle", lambda *a, **k: solved)
    scene = tmp_path / "scene.toml"
    scene.write_text(_SCENE, encoding="utf-8")
    return scene


@pytest.fixture(scope="module")
def tiny_phantom():
    from voxlung.phantom import make_phantom

    return make_phantom("tiny")


@pytest.fixture(scope="module")
def ct_pair(tmp_path_factory):
    """A 16³ CT pair (a bright ball moved by one voxel) and its mask."""
    from voxlung.grid import VoxelGrid
    from voxlung.io import write_image

    d = tmp_path_factory.mktemp("ct_pair")
    g = VoxelGrid((16, 16, 16), (4.0, 4.0, 4.0))
    z, y, x = np.mgrid[:16, :16, :16]
    rng = np.random.default_rng(0)
    files = {}
    for name, shift in (("fixed", 0.0), ("moving", 1.0)):
        ball = ((z - 8 - shift) ** 2 + (y - 8) ** 2 + (x - 8) ** 2) < 25
        img = np.where(ball, -800.0, 40.0) + rng.normal(0, 20, g.shape)
        files[name] = d / f"{name}.nii.gz"
        write_image(files[name], img.astype(np.float32), g)
    return files


# ------------------------------------------------------------------ the commands
@pytest.mark.parametrize("place", MODES, indirect=True)
def test_run_on_a_full_disk(place, fast_scene, monkeypatch, capsys):
    dest, mode = place
    before = _prepare(dest, mode, 96 * 1024)  # cycle.h5 alone is ~200 kB
    if mode == "patched":
        _pwrite_fails_after(monkeypatch, 64 * 1024)
    inputs = _digests(fast_scene)
    code = main(["run", str(fast_scene), "--out", str(dest / "run"), "--no-progress"])
    msg = _clean(dest, before, inputs, capsys, code)
    assert "run folder" in msg and str(dest / "run") in msg


@pytest.mark.parametrize("place", MODES, indirect=True)
def test_an_overwrite_on_a_full_disk_keeps_the_earlier_run(place, fast_scene, solved,
                                                         monkeypatch, capsys):
    """--overwrite stages the whole new folder first: the earlier complete run stays."""
    from voxlung.report.runfolder import write_cycle

    dest, mode = place
    write_cycle(solved, dest / "run")
    before = _prepare(dest, mode, 96 * 1024)
    if mode == "patched":
        _pwrite_fails_after(monkeypatch, 64 * 1024)
    code = main(["run", str(fast_scene), "--out", str(dest / "run"), "--no-progress",
                 "--overwrite"])
    _clean(dest, before, _digests(fast_scene), capsys, code)
    assert (dest / "run" / "run.json").is_file()


@pytest.mark.parametrize("place", MODES, indirect=True)
def test_demo_on_a_full_disk(place, small_model, solved, monkeypatch, capsys):
    import voxlung.cli.demo

    dest, mode = place
    monkeypatch.setattr(voxlung.cli.demo, "demo_model", lambda scene: small_model)
    monkeypatch.setattr(voxlung.cli.demo, "solve_cycle", lambda *a, **k: solved)
    monkeypatch.setattr(voxlung.cli.demo, "run_chain", lambda *a, **k: None)
    before = _prepare(dest, mode, 96 * 1024)
    if mode == "patched":
        _pwrite_fails_after(monkeypatch, 64 * 1024)
    code = main(["demo", "--out", str(dest / "demo"), "--no-progress"])
    _clean(dest, before, {}, capsys, code)


@pytest.mark.parametrize("place", MODES, indirect=True)
def test_compare_on_a_full_disk(place, fast_scene, monkeypatch, capsys):
    import matplotlib.figure

    dest, mode = place
    before = _prepare(dest, mode, 8 * 1024)  # layers.png is ~25 kB
    if mode == "patched":
        def half_written(self, fname, *a, **k):
            with open(fname, "wb") as f:
                f.write(b"\x89PNG half")
            raise OSError(errno.ENOSPC, "No space left on device", str(fname))
        monkeypatch.setattr(matplotlib.figure.Figure, "savefig", half_written)
    code = main(["compare", str(fast_scene), "--toggle", "gravity", "--out",
                 str(dest / "cmp"), "--no-progress"])
    _clean(dest, before, _digests(fast_scene), capsys, code)


@pytest.mark.parametrize("place", MODES, indirect=True)
def test_phantom_on_a_full_disk(place, tiny_phantom, monkeypatch, capsys):
    import voxlung.io.images
    import voxlung.phantom

    dest, mode = place
    monkeypatch.setattr(voxlung.phantom, "make_phantom", lambda *a, **k: tiny_phantom)
    before = _prepare(dest, mode, 64 * 1024)
    if mode == "patched":  # the third image is cut short, and ITK says nothing
        _nth_call_fails(monkeypatch, voxlung.io.images.sitk, "WriteImage", 3, truncate=True)
    code = main(["phantom", "--out", str(dest / "ph")])
    msg = _clean(dest, before, {}, capsys, code,
                 reason=("file system is full",) if mode == "tmpfs" else ("incomplete",))
    assert str(dest / "ph") in msg and ".tmp" not in msg  # named as asked, not as staged


@pytest.mark.parametrize("place", MODES, indirect=True)
def test_register_on_a_full_disk_leaves_no_first_file(place, ct_pair, monkeypatch, capsys):
    """register wrote the displacement field, then failed on the next file and left it."""
    import voxlung.io

    dest, mode = place
    before = _prepare(dest, mode, 20 * 1024)
    if mode == "patched":
        _nth_call_fails(monkeypatch, voxlung.io, "write_image", 2)
    inputs = _digests(ct_pair["fixed"], ct_pair["moving"])
    code = main(["register", str(ct_pair["fixed"]), str(ct_pair["moving"]), "-o",
                 str(dest / "u.nii.gz"), "--confidence", str(dest / "tau.nii.gz"),
                 "--warped", str(dest / "warped.nii.gz"), "--json", str(dest / "r.json"),
                 "--preset", "fast"])
    msg = _clean(dest, before, inputs, capsys, code)
    # the output's name, not its staging folder's (".u.nii.gz.<random>.tmp")
    assert ".tmp" not in msg and "/.u.nii.gz." not in msg
    if mode == "patched":
        assert str(dest / "tau.nii.gz") in msg


@pytest.mark.parametrize("place", MODES, indirect=True)
def test_segment_on_a_full_disk_leaves_no_first_file(place, tiny_phantom, tmp_path,
                                                    monkeypatch, capsys):
    """segment wrote the labels, then failed on the regions and left the labels."""
    import voxlung.io.images
    from voxlung.io import write_image

    dest, mode = place
    ct = tmp_path / "ct.nii.gz"
    write_image(ct, tiny_phantom.ct[tiny_phantom.reference_phase].astype(np.float32),
                tiny_phantom.grid)
    before = _prepare(dest, mode, 6 * 1024)
    if mode == "patched":
        _nth_call_fails(monkeypatch, voxlung.io.images, "write_image", 2)
    code = main(["segment", str(ct), "--out", str(dest / "lungs.nii.gz")])
    _clean(dest, before, _digests(ct), capsys, code)


@pytest.fixture(scope="module")
def inverse_files(tmp_path_factory):
    from voxlung.cases.inverse import make_inverse_case
    from voxlung.io import write_image

    c = make_inverse_case("two-regions", shape=(10, 8, 12), spacing_mm=8.0, refine=1)
    d = tmp_path_factory.mktemp("inverse")
    g = c.problem.grid
    files = {"mask": d / "mask.nii.gz", "u": d / "u.nii.gz", "anchors": d / "anchors.nii.gz",
             "regions": d / "regions.nii.gz"}
    write_image(files["regions"], c.regions.astype(np.int16), g)
    write_image(files["mask"], c.mask.astype(np.uint8), g)
    write_image(files["u"], c.u_target, g)
    write_image(files["anchors"], c.problem.anchors.astype(np.uint8), g)
    return files, float(c.problem.pleural_pressure)


@pytest.mark.parametrize("place", MODES, indirect=True)
def test_estimate_modulus_on_a_full_disk(place, inverse_files, monkeypatch, capsys):
    import voxlung.io.jsonio

    files, p = inverse_files
    dest, mode = place
    before = _prepare(dest, mode, 2 * 1024)
    if mode == "patched":  # the map is written, the report is refused: neither may stay
        monkeypatch.setattr(voxlung.io.jsonio, "write_json", _raise_enospc)
    code = main(["estimate-modulus", "--no-progress", "--mask", str(files["mask"]),
                 "--displacement", str(files["u"]), "--anchors", str(files["anchors"]),
                 "--pleural-pressure", repr(p), "--nu", "0.3", "--chest-wall", "0.5",
                 "--regions", str(files["regions"]), "--stages", "regions",
                 "-o", str(dest / "E.nii.gz"), "--json", str(dest / "E.json")])
    _clean(dest, before, _digests(*files.values()), capsys, code)


def _raise_enospc(path, *a, **k):
    raise OSError(errno.ENOSPC, "No space left on device", str(path))


@pytest.mark.parametrize("place", MODES, indirect=True)
def test_scene_init_on_a_full_disk(place, monkeypatch, capsys):
    import voxlung.io.atomic

    dest, mode = place
    before = _prepare(dest, mode, 0)
    if mode == "patched":  # a quota may refuse only when the data reach the device
        monkeypatch.setattr(voxlung.io.atomic.os, "fsync", lambda fd: _raise_enospc(fd))
    code = main(["scene", "init", str(dest / "s.toml")])
    _clean(dest, before, {}, capsys, code)


@pytest.mark.parametrize("place", MODES, indirect=True)
def test_the_movie_on_a_full_disk(place, monkeypatch):
    """OpenCV drops the frames it cannot write without a word (or cannot open the file and
    blames the codec): the movie is checked after writing, and nothing is left."""
    import cv2

    from voxlung.errors import OutputWriteError
    from voxlung.grid import VoxelGrid
    from voxlung.report.movie import movie_codec, write_slice_movie

    dest, mode = place
    if movie_codec() is None:
        pytest.skip("this OpenCV build writes no MP4")
    g = VoxelGrid((20, 20, 20), (2.0, 2.0, 2.0))
    mask = np.zeros(g.shape, bool)
    mask[4:16, 4:16, 4:16] = True
    before = _prepare(dest, mode, 0)
    if mode == "patched":  # every frame dropped, as on a full disk
        class Dropping:
            def __init__(self, *a, **k):
                pass

            def isOpened(self):
                return True

            def write(self, frame):
                pass

            def release(self):
                pass
        monkeypatch.setattr(cv2, "VideoWriter", Dropping)
    rng = np.random.default_rng(0)
    with pytest.raises(OutputWriteError, match="nothing partial was kept"):
        write_slice_movie(dest / "m.mp4", lambda k: rng.random(g.shape) * (k + 1), 12, g, mask)
    assert _tree(dest) == before
