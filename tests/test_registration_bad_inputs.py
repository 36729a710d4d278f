"""``register`` refuses inputs it cannot register meaningfully and never hands back a folded
or non-finite field silently (issue 7 §2)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from voxlung.cases.registration import smooth_field_pair, textured_volume
from voxlung.errors import ConvergenceError, InputError
from voxlung.io.jsonio import to_json
from voxlung.registration import (
    FoldingWarning,
    intensity_convention,
    normalize_intensities,
    register,
)
from voxlung.registration import _register as R
from voxlung.registration.diagnostics import landmark_error

FAST = {"levels": 2, "warps": 2, "iterations": 10}


def _ct_pair(shape=(24, 24, 24), seed=0):
    """A smooth-field pair on a CT-like HU scale (1st percentile ≈ −1000, max +250)."""
    p = smooth_field_pair(shape, seed=seed, amplitude_vox=1.0)
    return (p.fixed * 1500.0 - 1250.0, p.moving * 1500.0 - 1250.0, p)


def test_phase_without_rescale_intercept_is_refused():
    """HU + 1024 (stored values, intercept dropped) against HU: 48 % folding before; now an
    error that names the likely cause, before any work."""
    F, M, p = _ct_pair()
    with pytest.raises(InputError, match=r"fixed image looks like CT in HU .* moving image does "
                       r"not .*rescale intercept"):
        register(F, M + 1024.0, grid=p.grid, **FAST)
    with pytest.raises(InputError, match=r"moving image looks like CT"):
        register(F + 1024.0, M, grid=p.grid, **FAST)


def test_ct_pair_and_synthetic_pair_still_register():
    """The convention rule keeps both CT-like pairs and synthetic [0, 1] pairs working."""
    F, M, p = _ct_pair()
    assert intensity_convention(F) == intensity_convention(M) == "ct"
    assert intensity_convention(p.fixed) == "other"
    for f, m in ((F, M), (p.fixed, p.moving)):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no warning either
            r = register(f, m, grid=p.grid, **FAST)
        assert r.diagnostics["warnings"] == []
        assert np.all(np.isfinite(r.displacement))


def test_hu_normalisation_requires_plausible_hu():
    _, _, p = _ct_pair()
    with pytest.raises(InputError, match="normalize='hu' but fixed image does not look like "
                       "a CT in HU"):
        register(p.fixed, p.moving, grid=p.grid, normalize="hu", **FAST)


@pytest.mark.parametrize("which", ["fixed", "moving"])
@pytest.mark.parametrize("bad", ["constant", "all_nan", "one_inf"])
def test_images_without_information_or_with_non_finite_voxels_are_refused(which, bad):
    F, M, p = _ct_pair((16, 16, 16))
    img = F.copy() if which == "fixed" else M.copy()
    if bad == "constant":
        img[:] = -700.0
        match = rf"{which} image is constant .*carries no information"
    elif bad == "all_nan":
        img[:] = np.nan
        match = rf"{which} image: 4096 non-finite voxels \(4096 NaN\)"
    else:
        img[3, 4, 5] = np.inf
        match = rf"{which} image: 1 non-finite voxels \(1 \+inf\) in the index box z 3\.\.3"
    args = (img, M) if which == "fixed" else (F, img)
    with pytest.raises(InputError, match=match):
        register(*args, grid=p.grid, **FAST)


def test_plus_inf_never_becomes_bone_after_normalisation():
    """``+inf`` used to be clipped to 1.2 (bone) in HU normalisation, contrary to the doc."""
    F, M, _ = _ct_pair((16, 16, 16))
    F[2, 2, 2] = np.inf
    with pytest.raises(InputError, match=r"\+inf"):
        normalize_intensities(F, M)


def test_folding_above_one_percent_warns_and_is_in_the_report():
    """Unrelated noise images with almost no smoothness fold badly: a FoldingWarning and a
    string in diagnostics['warnings'] that the JSON report carries."""
    rng = np.random.default_rng(0)
    F = rng.random((16, 16, 16)).astype(np.float32)
    M = rng.random((16, 16, 16)).astype(np.float32)
    with pytest.warns(FoldingWarning, match=r"folds \(det J <= 0\) in \d+\.\d+ %"):
        r = register(F, M, alpha=1e-5, levels=1, warps=3, iterations=30)
    assert r.diagnostics["jacobian"]["folding_fraction"] > 0.01
    assert any("folds" in w for w in r.diagnostics["warnings"])
    assert "folds" in to_json(r.report())


def test_small_folding_does_not_warn():
    p = smooth_field_pair((24, 24, 24), seed=1, amplitude_vox=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", FoldingWarning)
        r = register(p.fixed, p.moving, grid=p.grid, **FAST)
    assert r.diagnostics["jacobian"]["folding_fraction"] <= 0.01


def test_non_finite_flow_raises_before_it_is_warped(monkeypatch):
    """A level that returns NaN used to be warped again (out-of-range indices) and replaced
    by zeros at the end with only a diagnostics entry; now it is a ConvergenceError at that
    level."""
    calls = []

    def broken(F, M, grid, u, labels, **kw):
        calls.append(grid.shape)
        u[...] = np.nan
        return u

    monkeypatch.setattr(R, "solve_level", broken)
    img = textured_volume((16, 16, 16))
    with pytest.raises(ConvergenceError, match=r"diverged: the flow of pyramid level "
                       r"\(8, 8, 8\) has 512 voxels with a non-finite displacement"):
        register(img, img.copy(), levels=2)
    assert calls == [(8, 8, 8)]  # the finer level never saw the NaN flow


@pytest.mark.parametrize("which", ["fixed_landmarks", "moving_landmarks"])
def test_non_finite_landmarks_are_refused_with_the_row(which):
    p = smooth_field_pair((16, 16, 16), seed=2, amplitude_vox=1.0)
    X = p.grid.world_from_index(np.array([[4.0, 5.0, 6.0], [8.0, 8.0, 8.0], [9.0, 7.0, 6.0]]))
    bad = X.copy()
    bad[1, 2] = np.nan
    kw = {"fixed_landmarks": X, "moving_landmarks": X}
    kw[which] = bad
    with pytest.raises(InputError, match=rf"{which}: 1 landmarks are not finite \(first: row 2"):
        register(p.fixed, p.moving, grid=p.grid, **FAST, **kw)
    with pytest.raises(InputError, match="row 2"):
        landmark_error(p.truth, p.grid, X, bad)


def test_implausible_hu_warns_and_is_reported():
    """CT-like (air and tissue) but no air near −1000: check_hu's reason as a warning and
    in diagnostics['warnings']."""
    p = smooth_field_pair((16, 16, 16), seed=3, amplitude_vox=1.0)
    F, M = p.fixed * 1100.0 - 1000.0, p.moving * 1100.0 - 1000.0
    with pytest.warns(UserWarning, match="(fixed|moving) image does not look like a CT in HU"):
        r = register(F, M, grid=p.grid, **FAST)
    assert any("1st percentile" in w for w in r.diagnostics["warnings"])
