"""Repository hygiene: no large tracked file; benchmarks write nowhere but their output.

A 110 MB elastix deformation field once entered git at the repository root: transformix
writes ``deformationField.nii`` into the current folder, and a benchmark run there. The
benchmarks now run every method in a temporary working folder; the full quick runs are
checked from an empty working folder in ``test_benchmarks.py``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
MAX_BYTES = 2 * 2**20


def _tracked_files() -> list[str]:
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    proc = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True)
    if proc.returncode != 0:
        pytest.skip("not a git checkout (an sdist or a copied tree)")
    return [f for f in proc.stdout.decode("utf-8", "surrogateescape").split("\0") if f]


def test_no_tracked_file_exceeds_2_mb():
    files = _tracked_files()
    assert files, "git lists no tracked file"
    big = {f: os.path.getsize(ROOT / f) for f in files
           if (ROOT / f).is_file() and os.path.getsize(ROOT / f) > MAX_BYTES}
    assert not big, (f"tracked files over {MAX_BYTES // 2**20} MB (outputs belong in a "
                     f"temporary or git-ignored folder): {big}")


def _writes_into_cwd(case):
    """A peer like transformix: writes its result file into the current folder."""
    Path("deformationField.nii").write_bytes(b"\0" * 64)
    os.makedirs("elastix-log", exist_ok=True)
    return np.zeros(3, np.float32)


def test_a_method_writing_into_the_current_folder_writes_into_a_temporary_one(
        tmp_path, monkeypatch):
    # the benchmark picks numba's threading layer for itself: keep that out of this process
    import numba

    from voxlung.cli.bench import load_benchmark

    monkeypatch.delenv("NUMBA_THREADING_LAYER", raising=False)
    monkeypatch.setattr(numba.config, "THREADING_LAYER", numba.config.THREADING_LAYER)
    monkeypatch.setattr(sys, "path", list(sys.path))
    bench = load_benchmark("registration")
    monkeypatch.chdir(tmp_path)
    out = bench.run_isolated(_writes_into_cwd, {}, repeat=1, warmup=0)
    assert "error" not in out, out
    assert os.listdir(tmp_path) == []
    assert Path.cwd() == tmp_path  # the child's change of folder stays in the child
