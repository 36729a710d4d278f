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
    """Median |moving(X + u(X)) · J(X) − fixed(X)| (HU + 1000, mass preserving) in the lungs."""
    X = g.voxel_centres() + u
    idx = g.index_from_world(X)
    back = ndimage.map_coordinates(moving, [idx[..., 2], idx[..., 1], idx[..., 0]], order=1)
    G = np.stack([np.stack(np.gradient(u[..., c], *g.spacing_zyx)[::-1], axis=-1)
                  for c in range(3)], axis=-2)
    J = np.linalg.det(np.eye(3) + G)
    inner = ndimage.binary_erosion(lungs, iterations=3)
    return float(np.median(np.abs((back + 1000.0) * J - 1000.0 - fixed)[inner]))


def test_truth_pulls_the_moving_image_back_onto_the_fixed_one(pair):
    """The truth field aligns the pair better than no motion or a 30 % wrong amplitude (the
    rest is the interpolation of a rough texture)."""
    g, (fixed, moving, u, lungs) = pair
    err = _pullback_error(g, fixed, moving, u, lungs)
    assert err < 0.6 * _pullback_error(g, fixed, moving, 0.0 * u, lungs)
    assert err < _pullback_error(g, fixed, moving, 0.7 * u, lungs)
    assert err < _pullback_error(g, fixed, moving, 1.3 * u, lungs)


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
