"""Every registration numba kernel agrees with its NumPy twin (kernels/registration.py).

Random inputs on small odd-sized lattices (so that red-black parity, borders and
anisotropic spacing are all exercised), both float32 and float64.
"""

from __future__ import annotations

import numpy as np
import pytest

from voxlung.kernels import registration as K

SHAPE = (5, 6, 7)
SP = (0.9, 1.3, 2.1)  # sx, sy, sz


def _tol(dtype):
    return 2e-5 if dtype == np.float32 else 1e-11


@pytest.fixture(params=[np.float32, np.float64], ids=["f32", "f64"])
def dtype(request):
    return request.param


def test_warp_trilinear_matches_twin(rng, dtype):
    src = rng.random(SHAPE).astype(dtype)
    flow = (rng.standard_normal(SHAPE + (3,)) * 2.5).astype(dtype)  # some points fall outside
    out = np.empty(SHAPE, dtype)
    valid = np.empty(SHAPE, np.uint8)
    K.warp_trilinear(src, flow, *SP, out, valid)
    ref, vref = K.warp_trilinear_ref(src, flow, *SP)
    assert np.max(np.abs(out - ref)) < _tol(dtype)
    assert np.array_equal(valid, vref)
    assert 0 < valid.sum() < valid.size


def test_warp_zero_flow_is_identity(rng, dtype):
    src = rng.random(SHAPE).astype(dtype)
    out = np.empty(SHAPE, dtype)
    valid = np.empty(SHAPE, np.uint8)
    K.warp_trilinear(src, np.zeros(SHAPE + (3,), dtype), *SP, out, valid)
    assert np.array_equal(out, src) and valid.all()


def test_resample_separable_matches_twin(rng, dtype):
    src = rng.random((3, 4, 5, 3)).astype(dtype)
    zc, yc, xc = (np.linspace(-0.7, n - 0.2, m) for n, m in ((3, 6), (4, 7), (5, 9)))
    out = np.empty((6, 7, 9, 3), dtype)
    K.resample_separable(src, zc, yc, xc, out)
    assert np.max(np.abs(out - K.resample_separable_ref(src, zc, yc, xc))) < _tol(dtype)


def test_data_terms_match_twin(rng, dtype):
    F = rng.random(SHAPE).astype(dtype)
    Mw = rng.random(SHAPE).astype(dtype)
    valid = (rng.random(SHAPE) > 0.2).astype(np.uint8)
    u = rng.standard_normal(SHAPE + (3,)).astype(dtype)
    g = np.empty(SHAPE + (3,), dtype)
    b = np.empty(SHAPE, dtype)
    K.data_terms(F, Mw, valid, u, *SP, g, b)
    gr, br = K.data_terms_ref(F, Mw, valid, u, *SP)
    assert np.max(np.abs(g - gr)) < 10 * _tol(dtype)
    assert np.max(np.abs(b - br)) < 10 * _tol(dtype)


@pytest.mark.parametrize("use_diff", [False, True], ids=["quadratic", "tv"])
def test_sor_flow_matches_twin(rng, dtype, use_diff):
    u = rng.standard_normal(SHAPE + (3,)).astype(dtype)
    g = rng.standard_normal(SHAPE + (3,)).astype(dtype)
    b = rng.standard_normal(SHAPE).astype(dtype)
    wd = rng.random(SHAPE).astype(dtype)
    wd[0, 0, :3] = 0.0  # voxels without data
    labels = (rng.random(SHAPE) > 0.6).astype(np.uint8)
    diff = (rng.random(SHAPE) + 0.1).astype(dtype)
    args = (g, b, wd, labels, diff, use_diff, 0.3, 0.2, 0.1, 0.25, 1.7, 4)
    ref = K.sor_flow_ref(u, *args)
    K.sor_flow(u, *args)
    assert np.max(np.abs(u - ref)) < 50 * _tol(dtype) * max(1.0, np.abs(ref).max())


def test_sor_flow_isolated_voxel_takes_normal_flow(dtype):
    """With slide = 0 a single voxel of its own label has no smoothing neighbour: it must take
    the normal flow ``u = -b g / |g|²`` (data residual zero), not divide by zero."""
    shape = (3, 3, 3)
    u = np.zeros(shape + (3,), dtype)
    g = np.zeros(shape + (3,), dtype)
    g[1, 1, 1] = (1.0, 2.0, 2.0)
    b = np.zeros(shape, dtype)
    b[1, 1, 1] = -0.9
    labels = np.zeros(shape, np.uint8)
    labels[1, 1, 1] = 1
    K.sor_flow(u, g, b, np.ones(shape, dtype), labels, np.ones((1, 1, 1), dtype), False,
               1.0, 1.0, 1.0, 0.0, 1.0, 3)
    assert np.allclose(u[1, 1, 1], [0.1, 0.2, 0.2], atol=1e-6)
    assert np.all(np.isfinite(u))


def test_robust_weights_match_twin(rng, dtype):
    g = rng.standard_normal(SHAPE + (3,)).astype(dtype)
    b = rng.standard_normal(SHAPE).astype(dtype)
    u = rng.standard_normal(SHAPE + (3,)).astype(dtype)
    valid = (rng.random(SHAPE) > 0.3).astype(np.uint8)
    out = np.empty(SHAPE, dtype)
    K.robust_data_weights(g, b, u, valid, 0.05, out)
    assert np.max(np.abs(out - K.robust_data_weights_ref(g, b, u, valid, 0.05))) < _tol(dtype)


def test_tv_diffusivity_matches_twin(rng, dtype):
    u = rng.standard_normal(SHAPE + (3,)).astype(dtype)
    out = np.empty(SHAPE, dtype)
    K.tv_diffusivity(u, *SP, 0.1, out)
    assert np.max(np.abs(out - K.tv_diffusivity_ref(u, *SP, 0.1))) < _tol(dtype)


def test_jacobian_matches_twin_and_affine_exact(rng, dtype):
    u = (0.3 * rng.standard_normal(SHAPE + (3,))).astype(dtype)
    out = np.empty(SHAPE, dtype)
    K.jacobian_det(u, *SP, out)
    assert np.max(np.abs(out - K.jacobian_det_ref(u, *SP))) < 20 * _tol(dtype)
    # an affine field u = A x has det(I + A) everywhere, borders included
    A = np.array([[0.1, 0.05, 0.0], [-0.02, -0.1, 0.03], [0.0, 0.04, 0.2]])
    k, j, i = np.meshgrid(*(np.arange(n) for n in SHAPE), indexing="ij")
    x = np.stack([i * SP[0], j * SP[1], k * SP[2]], axis=-1)
    ua = (x @ A.T).astype(dtype)
    K.jacobian_det(ua, *SP, out)
    assert np.max(np.abs(out - np.linalg.det(np.eye(3) + A))) < 20 * _tol(dtype)


def _nan_flow(rng, dtype):
    flow = (rng.standard_normal(SHAPE + (3,)) * 2.5).astype(dtype)
    flow[1, 2, 3, 0] = np.nan
    flow[4, 5, 6, 2] = np.nan
    flow[0, 0, 0, 1] = np.inf
    return flow


def test_warp_with_nan_flow_stays_in_range_and_agrees_with_twin(rng, dtype):
    """A NaN coordinate used to become int(floor(nan)), an index far out of range; now it
    samples cell 0 with a NaN weight: the voxel comes out NaN and invalid, nothing else
    changes, and kernel and twin agree."""
    src = rng.random(SHAPE).astype(dtype)
    flow = _nan_flow(rng, dtype)
    out = np.empty(SHAPE, dtype)
    valid = np.empty(SHAPE, np.uint8)
    K.warp_trilinear(src, flow, *SP, out, valid)
    ref, vref = K.warp_trilinear_ref(src, flow, *SP)
    np.testing.assert_allclose(out, ref, atol=_tol(dtype), equal_nan=True)
    assert np.array_equal(valid, vref)
    assert np.isnan(out[1, 2, 3]) and np.isnan(out[4, 5, 6]) and not valid[1, 2, 3]
    assert np.isfinite(np.delete(out.ravel(), [np.ravel_multi_index(i, SHAPE)
                                               for i in ((1, 2, 3), (4, 5, 6))])).all()
    zc = np.array([0.0, np.nan, 2.5])
    yc = np.array([np.nan, 1.0])
    xc = np.array([0.5, 3.0, np.nan])
    src4 = rng.random((4, 5, 6, 3)).astype(dtype)
    out4 = np.empty((3, 2, 3, 3), dtype)
    K.resample_separable(src4, zc, yc, xc, out4)
    np.testing.assert_allclose(out4, K.resample_separable_ref(src4, zc, yc, xc),
                               atol=_tol(dtype), equal_nan=True)


def test_nan_coordinates_never_index_out_of_range_with_bounds_checking(tmp_path):
    """The kernels compiled with numba's bounds checking (fresh cache): a NaN flow must not
    raise IndexError (it did before the guard in ``_cell``)."""
    import os
    import subprocess
    import sys

    code = ("import numpy as np\n"
            "from voxlung.kernels import registration as K\n"
            "src = np.random.default_rng(0).random((5, 6, 7))\n"
            "flow = np.zeros((5, 6, 7, 3)); flow[1, 2, 3] = np.nan\n"
            "out = np.empty((5, 6, 7)); valid = np.empty((5, 6, 7), np.uint8)\n"
            "K.warp_trilinear(src, flow, 1.0, 1.0, 1.0, out, valid)\n"
            "o4 = np.empty((2, 2, 2, 3))\n"
            "K.resample_separable(flow, np.array([0.0, np.nan]), np.array([np.nan, 1.0]),"
            " np.array([1.0, np.nan]), o4)\n"
            "assert np.isnan(out[1, 2, 3]) and valid[1, 2, 3] == 0\n"
            "print('ok')\n")
    env = dict(os.environ, NUMBA_BOUNDSCHECK="1", NUMBA_CACHE_DIR=str(tmp_path),
               NUMBA_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-2000:]


def test_median_flow_matches_twin(rng, dtype):
    """Compartment-wise 3³ median (the outlier guard): kernel and twin agree, and a lone
    outlier is removed while a jump across a label boundary survives."""
    u = rng.standard_normal(SHAPE + (3,)).astype(dtype)
    labels = (rng.random(SHAPE) > 0.5).astype(np.uint8)
    out = np.empty_like(u)
    K.median_flow(u, labels, out)
    assert np.max(np.abs(out - K.median_flow_ref(u, labels))) < _tol(dtype)
    # many ties (a few distinct values: the quickselect's pivot equals its neighbours)
    w = rng.integers(0, 3, SHAPE + (3,)).astype(dtype)
    K.median_flow(w, labels, out)
    assert np.array_equal(out, K.median_flow_ref(w, labels))
    v = np.zeros(SHAPE + (3,), dtype)
    v[2, 3, 3, 2] = 40.0  # a 40 mm jump of one voxel
    lab = np.zeros(SHAPE, np.uint8)
    lab[:, :, 4:] = 1
    v[:, :, 4:, 0] = 5.0  # sliding: the other compartment moves 5 mm along x
    K.median_flow(v, lab, out)
    assert out[2, 3, 3, 2] == 0.0
    assert np.all(out[:, :, 4:, 0] == 5.0) and np.all(out[:, :, :4, 0] == 0.0)


def test_median_flow_fast_path_matches_twin(rng, dtype):
    """The sorted-plane fast path (interior voxels whose whole 3³ block has one label) and the
    quickselect fallback beside it give the twin's median exactly: a lattice large enough that
    most voxels take the fast path, one label slab (fallback along its faces), smooth values
    (the flow the guard sees), random values and many ties."""
    shape = (9, 10, 12)
    labels = np.zeros(shape, np.uint8)
    labels[:, 4:7, 5:] = 1
    k, j, i = np.meshgrid(*(np.arange(n) for n in shape), indexing="ij")
    smooth = np.stack([0.3 * i + 0.1 * j * k, np.sin(0.4 * j) + 0.2 * k, 0.05 * i * j], -1)
    out = np.empty(shape + (3,), dtype)
    for u in (smooth + 0.05 * rng.standard_normal(shape + (3,)),
              rng.standard_normal(shape + (3,)),
              rng.integers(0, 3, shape + (3,))):
        u = u.astype(dtype)
        K.median_flow(u, labels, out)
        assert np.array_equal(out, K.median_flow_ref(u, labels))


def test_closed_form_min_eigenvalue_agrees_with_eigvalsh():
    """The structure-tensor eigenvalue of the confidence map: closed form vs LAPACK, on
    random symmetric, positive semi-definite (rank 1: λ_min = 0) and diagonal (repeated
    eigenvalues: p = 0) matrices."""
    from voxlung.registration.diagnostics import min_eigenvalue_sym3

    rng = np.random.default_rng(3)
    A = rng.normal(size=(2000, 3, 3))
    sym = A + np.swapaxes(A, 1, 2)
    v = rng.normal(size=(500, 3))
    rank1 = v[:, :, None] * v[:, None, :]
    diag = np.zeros((3, 3, 3))
    diag[0] = np.eye(3) * 2.0
    diag[1] = np.diag([1.0, 1.0, 5.0])
    for M in (sym, rank1, diag):
        got = min_eigenvalue_sym3(M[:, 0, 0], M[:, 0, 1], M[:, 0, 2], M[:, 1, 1], M[:, 1, 2],
                                  M[:, 2, 2])
        ref = np.linalg.eigvalsh(M)[:, 0]
        scale = np.abs(np.linalg.eigvalsh(M)).max(axis=1)
        # arccos near r = ±1 (two equal eigenvalues) limits it to ~sqrt(eps)
        assert np.max(np.abs(got - ref) / np.maximum(scale, 1e-300)) < 1e-7
