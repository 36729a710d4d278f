"""Darcy / Biot-coupling kernels agree with their NumPy twins and with the hex8 element."""

from __future__ import annotations

import numpy as np

from voxlung.kernels import darcy as kd
from voxlung.mechanics.element import element_B


def _fields(rng, shape=(4, 5, 6)):
    nz, ny, nx = shape
    p = rng.standard_normal(shape)
    tx = rng.random((nz, ny, nx - 1))
    ty = rng.random((nz, ny - 1, nx))
    tz = rng.random((nz - 1, ny, nx))
    diag = rng.random(shape)
    u = rng.standard_normal((nz + 1, ny + 1, nx + 1, 3))
    return p, tx, ty, tz, diag, u


def test_tpfa_apply_matches_numpy_twin_and_is_symmetric(rng):
    p, tx, ty, tz, diag, _ = _fields(rng)
    out = np.empty_like(p)
    kd.tpfa_apply(p, tx, ty, tz, diag, out)
    ref = kd.tpfa_apply_ref(p, tx, ty, tz, diag)
    assert np.max(np.abs(out - ref)) <= 1e-13 * np.max(np.abs(ref))
    q = rng.standard_normal(p.shape)
    Tq = kd.tpfa_apply_ref(q, tx, ty, tz, diag)
    assert abs(np.vdot(q, out) - np.vdot(p, Tq)) <= 1e-12 * abs(np.vdot(q, out))
    # constants are in the null space of the flux part
    assert np.max(np.abs(kd.tpfa_apply_ref(np.ones_like(p), tx, ty, tz, 0 * diag))) < 1e-13


def test_divergence_matches_twin_element_row_and_transpose(rng):
    _, _, _, _, _, u = _fields(rng)
    h = (1.0, 1.3, 2.5)
    nz, ny, nx = (n - 1 for n in u.shape[:3])
    out = np.empty((nz, ny, nx))
    kd.voxel_divergence(u, *h, out)
    ref = kd.voxel_divergence_ref(u, h)
    assert np.max(np.abs(out - ref)) <= 1e-13 * np.max(np.abs(ref))
    # the hex8 B-matrix divergence row at the centre, on voxel (1, 2, 3)
    m = np.array([1.0, 1, 1, 0, 0, 0])
    row = m @ element_B(np.zeros(3), h)
    ue = np.concatenate([u[1 + (a >> 2 & 1), 2 + (a >> 1 & 1), 3 + (a & 1)] for a in range(8)])
    assert abs(row @ ue - out[1, 2, 3]) < 1e-13
    # transpose
    q = rng.standard_normal(out.shape)
    Dt = np.empty_like(u)
    kd.divergence_transpose(q, *h, Dt)
    assert np.max(np.abs(Dt - kd.divergence_transpose_ref(q, h))) < 1e-13
    assert abs(np.vdot(q, out) - np.vdot(Dt, u)) <= 1e-12 * np.abs(q).sum() * np.abs(out).max()
    # a linear field has the exact divergence
    idx = np.stack(np.meshgrid(*(np.arange(n) for n in u.shape[:3]), indexing="ij"), -1)
    X = idx[..., ::-1] * np.array(h)
    G = rng.standard_normal((3, 3))
    kd.voxel_divergence(np.ascontiguousarray(X @ G.T), *h, out)
    assert np.max(np.abs(out - np.trace(G))) < 1e-12
