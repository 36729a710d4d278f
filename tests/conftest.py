"""Shared pytest fixtures. Problem factories live in the library, not here."""

from __future__ import annotations

import os

import matplotlib
import pytest

matplotlib.use("Agg")
os.environ.setdefault("VOXLUNG_SMALL", "1")


def _popi_path(resolution: str, what: str):
    from voxlung.io.datasets import popi_ct

    path = popi_ct(resolution)
    if path is None:
        pytest.skip(f"{what} not found (shared/data); the test needs it")
    return path


@pytest.fixture(scope="session")
def popi_2mm():
    """Path of the POPI 2 mm CT; skips the test when the sample data are absent."""
    return _popi_path("2mm", "POPI sample CT")


@pytest.fixture(scope="session")
def popi_full():
    """Path of the full-resolution POPI CT (0.98 × 0.98 × 2 mm); skips when absent."""
    return _popi_path("full", "full-resolution POPI CT")


@pytest.fixture()
def rng():
    import numpy as np

    return np.random.default_rng(12345)
