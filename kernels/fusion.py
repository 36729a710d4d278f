"""Elementwise passes of the constant-τ spectral fusion (numba + NumPy twins).

The fused field of the τ-constant problem is ``f = u_model + IDCT(T · DCT(u_dir − u_model))``
(``voxlung.fusion``). The two DCTs run in FFTW on one component-first buffer
``(3, nz, ny, nx)``; these kernels do the rest in single passes over memory:

* :func:`difference_cf`: ``out[c] = u_dir[..., c] − u_model[..., c]`` (component-last fields
  in, the component-first transform buffer out): both inputs are read once, instead of once
  per component by three strided NumPy subtractions.
* :func:`add_back`: ``out[..., c] = u_model[..., c] + g[c]`` (the fused field, component last).
* :func:`mode_power`: ``P = w · Σ_c ĝ_c²`` with the separable Parseval weight
  ``w = w_z w_y w_x`` (the power spectrum of the difference, float64).
* :func:`curve_sums`: for one α the three sums of the α curve over all modes,
  ``Σ P (1 − h)²``, ``Σ P (1 + βλ) h²`` and ``Σ h`` with ``h = a / (1 + a + βλ)`` and
  ``λ = λ_z + λ_y + λ_x`` built per mode from the 1-D eigenvalues (no 3-D λ array is read).
  The sums are taken per ``z`` slab and the slabs added in order, so the result does not
  depend on the number of threads; within a slab they may be reassociated (SIMD; the sums
  agree to rounding).

Each ``*_ref`` is the readable NumPy twin (``tests/test_fusion.py`` checks that they agree).
Arrays are C-contiguous; dtypes follow the inputs (float32 buffers get float64 arithmetic
rounded on store, as NumPy's ``out=`` does).
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["difference_cf", "add_back", "mode_power", "curve_sums",
           "difference_cf_ref", "add_back_ref", "mode_power_ref", "curve_sums_ref"]


@nb.njit(cache=True, parallel=True)
def difference_cf(u_dir, u_model, out):
    """``out[c, k, j, i] = u_dir[k, j, i, c] − u_model[k, j, i, c]`` (out: ``(3,) + shape``)."""
    nz, ny, nx, _ = u_dir.shape
    for k in nb.prange(nz):
        for j in range(ny):
            # one output row at a time: the three output streams lie a whole field apart
            # (same cache sets), interleaving their stores per voxel is much slower
            for c in range(3):
                for i in range(nx):
                    out[c, k, j, i] = u_dir[k, j, i, c] - u_model[k, j, i, c]
    return out


@nb.njit(cache=True, parallel=True)
def add_back(u_model, g, out):
    """``out[k, j, i, c] = u_model[k, j, i, c] + g[c, k, j, i]`` (out: ``shape + (3,)``)."""
    nz, ny, nx, _ = u_model.shape
    for k in nb.prange(nz):
        for j in range(ny):
            for i in range(nx):
                for c in range(3):
                    out[k, j, i, c] = u_model[k, j, i, c] + g[c, k, j, i]
    return out


@nb.njit(cache=True, parallel=True)
def mode_power(ghat, wz, wy, wx, out):
    """``out[k, j, i] = (w_z[k] w_y[j]) w_x[i] · Σ_c ĝ[c, k, j, i]²`` in float64."""
    _, nz, ny, nx = ghat.shape
    for k in nb.prange(nz):
        for j in range(ny):
            wzy = wz[k] * wy[j]
            for i in range(nx):
                a = np.float64(ghat[0, k, j, i])
                b = np.float64(ghat[1, k, j, i])
                c = np.float64(ghat[2, k, j, i])
                out[k, j, i] = (wzy * wx[i]) * (a * a + b * b + c * c)
    return out


def curve_sums(power, ez, ey, ex, a, beta, round32):
    """``[Σ P (1 − h)², Σ P (1 + βλ) h², Σ h]`` over all modes, ``h = a / (1 + a + βλ)``.

    ``λ = (λ_z[k] + λ_y[j]) + λ_x[i]`` (mm⁻²), rounded to float32 first when ``round32``
    (the λ of a float32 basis). Dispatches to one of two kernels (a run-time flag inside the
    loop keeps it from vectorising).
    """
    kernel = _curve_sums32 if round32 else _curve_sums64
    return kernel(power, ez, ey, ex, float(a), float(beta))


@nb.njit(cache=True, parallel=True, fastmath={"reassoc", "nsz"})
def _curve_sums64(power, ez, ey, ex, a, beta):
    nz, ny, nx = power.shape
    part = np.zeros((nz, 3))
    one_a = 1.0 + a
    for k in nb.prange(nz):
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for j in range(ny):
            ezy = ez[k] + ey[j]
            for i in range(nx):
                bl = beta * (ezy + ex[i])
                h = a / (one_a + bl)
                p = power[k, j, i]
                s0 += p * ((1.0 - h) * (1.0 - h))
                s1 += (p * (1.0 + bl)) * (h * h)
                s2 += h
        part[k, 0] = s0
        part[k, 1] = s1
        part[k, 2] = s2
    return _ordered_sum(part)


@nb.njit(cache=True, parallel=True, fastmath={"reassoc", "nsz"})
def _curve_sums32(power, ez, ey, ex, a, beta):
    nz, ny, nx = power.shape
    part = np.zeros((nz, 3))
    one_a = 1.0 + a
    for k in nb.prange(nz):
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for j in range(ny):
            ezy = ez[k] + ey[j]
            for i in range(nx):
                bl = beta * np.float64(np.float32(ezy + ex[i]))
                h = a / (one_a + bl)
                p = power[k, j, i]
                s0 += p * ((1.0 - h) * (1.0 - h))
                s1 += (p * (1.0 + bl)) * (h * h)
                s2 += h
        part[k, 0] = s0
        part[k, 1] = s1
        part[k, 2] = s2
    return _ordered_sum(part)


@nb.njit(cache=True)
def _ordered_sum(part):
    """Column sums of the per-slab partial sums, slab by slab (thread-count independent)."""
    out = np.zeros(3)
    for k in range(part.shape[0]):
        out[0] += part[k, 0]
        out[1] += part[k, 1]
        out[2] += part[k, 2]
    return out


# ----------------------------------------------------------------------------- NumPy twins
def difference_cf_ref(u_dir, u_model, out):
    """NumPy twin of :func:`difference_cf`."""
    for c in range(3):
        np.subtract(u_dir[..., c], u_model[..., c], out=out[c])
    return out


def add_back_ref(u_model, g, out):
    """NumPy twin of :func:`add_back`."""
    for c in range(3):
        np.add(u_model[..., c], g[c], out=out[..., c])
    return out


def mode_power_ref(ghat, wz, wy, wx, out):
    """NumPy twin of :func:`mode_power`."""
    w = wz[:, None, None] * wy[None, :, None] * wx[None, None, :]
    out[...] = w * sum(g.astype(np.float64) ** 2 for g in ghat)
    return out


def curve_sums_ref(power, ez, ey, ex, a, beta, round32):
    """NumPy twin of :func:`curve_sums`."""
    lam = ez[:, None, None] + ey[None, :, None] + ex[None, None, :]
    if round32:
        lam = lam.astype(np.float32).astype(np.float64)
    h = a / (1.0 + a + beta * lam)
    return np.array([np.sum(power * (1.0 - h) ** 2), np.sum(power * (1.0 + beta * lam) * h**2),
                     np.sum(h)])
