"""The user's top-level kernels/ folder installs as voxlung.kernels, never as `kernels`.

Proves it for the editable install the tests run from and for a regular
(non-editable) install built from this checkout into a temporary folder.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PROBE = (
    "import importlib.util, voxlung.kernels.hex8 as h, voxlung;"
    "print(h.__file__);"
    "print(importlib.util.find_spec('kernels') is None)"
)


def _run(args, **kw):
    return subprocess.run(args, capture_output=True, text=True, check=False, **kw)


def test_installed_package_imports_kernels(tmp_path):
    """In the test environment (editable install), voxlung.kernels maps to kernels/."""
    r = _run([sys.executable, "-c", PROBE], cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    path, no_top_level = r.stdout.split()
    assert Path(path).resolve() == (ROOT / "kernels" / "hex8.py").resolve()
    assert no_top_level == "True"


def test_regular_install_imports_kernels(tmp_path):
    """`pip install .` (non-editable) ships voxlung/kernels/ and no top-level kernels/."""
    target = tmp_path / "site"
    env = dict(os.environ, PIP_DISABLE_PIP_VERSION_CHECK="1")
    r = _run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation",
              "--no-compile", "-q", "--target", str(target), str(ROOT)], env=env,
             cwd=tmp_path)
    if r.returncode != 0 and "bdist_wheel" in (r.stderr + r.stdout):
        pytest.fail("building a wheel needs the 'wheel' package (it is in the test extra)")
    assert r.returncode == 0, r.stderr[-2000:]
    assert (target / "voxlung" / "kernels" / "hex8.py").is_file()
    assert not (target / "kernels").exists()
    env["PYTHONPATH"] = str(target)
    r = _run([sys.executable, "-c", PROBE], cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr
    path, no_top_level = r.stdout.split()
    assert Path(path).resolve().is_relative_to(target.resolve())
    assert no_top_level == "True"
