"""Real-texture registration pairs: the moving image is the fixed one moved by the truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from voxlung.errors import InputError
from voxlung.phantom import make_phantom, real_texture_pair


@pytest.fixture(scope="module")
def pair():
    ph = make_phantom("quick", seed=3, noise_hu=0.0)
    ct = ph.ct[ph.reference_phase]
    return ph.grid, real_texture_pair(ct, ph.grid, seed=0, amplitude_mm=15.0,
                                      lung_mask=ph.masks["lungs"])


def _pullback_error(g, fixed, moving, u, lungs):
    """Median |moving(X + u(X)) · J(X) − fixed(X)| (HU + 1000, mass preserving) in the lungs,
    with cubic interpolation and the residual smoothed over one voxel: the interpolation
    noise of the rough texture is high frequency (13 HU with linear interpolation and no
    smoothing, the floor that let a 10 % wrong truth pass), a wrong field is not."""
    X = g.voxel_centres() + u
    idx = g.index_from_world(X)
    back = ndimage.map_coordinates(moving, [idx[..., 2], idx[..., 1], idx[..., 0]], order=3)
    G = np.stack([np.stack(np.gradient(u[..., c], *g.spacing_zyx)[::-1], axis=-1)
                  for c in range(3)], axis=-2)
    J = np.linalg.det(np.eye(3) + G)
    r = ndimage.gaussian_filter((back + 1000.0) * J - 1000.0 - fixed, 1.0)
    inner = ndimage.binary_erosion(lungs, iterations=3)
    return float(np.median(np.abs(r[inner])))


_SHIFT_SI = np.array([0.0, 0.0, 1.0])  # mm


def _assert_is_the_truth(g, fixed, moving, v, lungs):
    """``v`` aligns the pair 10× better than no motion and 1.5× better than itself scaled by
    ±10 % or shifted by ±1 mm SI (measured for the real truth: 16.5×; 1.9×, 2.3×, 1.9×, 1.9×)."""
    err = _pullback_error(g, fixed, moving, v, lungs)
    assert err < 0.1 * _pullback_error(g, fixed, moving, 0.0 * v, lungs)
    for other in (0.9 * v, 1.1 * v, v + _SHIFT_SI, v - _SHIFT_SI):
        assert 1.5 * err < _pullback_error(g, fixed, moving, other, lungs)


def test_truth_pulls_the_moving_image_back_onto_the_fixed_one(pair):
    g, (fixed, moving, u, lungs) = pair
    _assert_is_the_truth(g, fixed, moving, u, lungs)


@pytest.mark.parametrize("wrong", ["amplitude_minus_5_percent", "amplitude_plus_10_percent",
                                   "shift_1mm_SI", "LR_sign_flipped"])
def test_a_noticeably_wrong_truth_fails_the_same_check(pair, wrong):
    """The check above is not vacuous: fields a few percent or a millimetre off fail it (a
    10 % wrong amplitude passed the former check)."""
    g, (fixed, moving, u, lungs) = pair
    v = {"amplitude_minus_5_percent": lambda: 0.95 * u,
         "amplitude_plus_10_percent": lambda: 1.1 * u,
         "shift_1mm_SI": lambda: u + _SHIFT_SI,
         "LR_sign_flipped": lambda: u * np.array([-1.0, 1.0, 1.0])}[wrong]()
    with pytest.raises(AssertionError):
        _assert_is_the_truth(g, fixed, moving, v, lungs)


def test_motion_sizes_and_sliding(pair):
    g, (fixed, moving, u, lungs) = pair
    assert 12.0 < -u[..., 2][lungs].min() < 17.0
    assert np.all(np.isfinite(u)) and moving.dtype == np.float32 and fixed.shape == g.shape
    assert (moving[lungs] < fixed[lungs]).mean() > 0.6  # inflated lung is darker


def test_bad_arguments(pair):
    g, (fixed, *_rest) = pair
    with pytest.raises(InputError, match="amplitude"):
        real_texture_pair(fixed, g, amplitude_mm=-1.0, lung_mask=_rest[-1])
    with pytest.raises(InputError, match="shape"):
        real_texture_pair(fixed[0], g)
