"""Numba kernels of the optical-flow registration (DESIGN §4), each with a NumPy twin.

Kernels take raw arrays and scalars only and write into ``out`` arrays (or update
``u`` in place for the relaxation sweeps). They know nothing of voxlung objects.

Array conventions (the library converts at its boundary):

* scalar images ``(nz, ny, nx)``, indexed ``[k, j, i]``;
* vector fields ``(nz, ny, nx, 3)`` with components along the lattice axes
  ``(i, j, k)`` = ``(x, y, z)`` in **mm** (the lattice frame; the library rotates
  into LPS when the direction is oblique);
* ``sx, sy, sz`` are the voxel spacings in mm along ``i, j, k``.

The twin of kernel ``name`` is ``name_ref``: readable vectorised NumPy that
computes the same numbers (up to floating-point rounding).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = [
    "warp_trilinear", "warp_trilinear_ref",
    "resample_separable", "resample_separable_ref",
    "data_terms", "data_terms_ref",
    "sor_flow", "sor_flow_ref",
    "robust_data_weights", "robust_data_weights_ref",
    "tv_diffusivity", "tv_diffusivity_ref",
    "jacobian_det", "jacobian_det_ref",
    "median_flow", "median_flow_ref",
]


# --------------------------------------------------------------------------- warping
@njit(cache=True, inline="always")
def _cell(x, n):
    """Clamp continuous index ``x`` into ``[0, n-1]``; return (i0, i1, frac).

    A NaN index returns ``(0, 0, nan)``: the indices stay in range (no out-of-bounds read,
    which ``int(floor(nan))`` would give) and the NaN weight makes the sample NaN, so a
    non-finite flow shows in the result instead of reading arbitrary memory.
    """
    if x != x:  # NaN
        return 0, 0, x
    if x <= 0.0:
        return 0, 0, 0.0
    if x >= n - 1:
        return n - 1, n - 1, 0.0
    i0 = int(np.floor(x))
    return i0, i0 + 1, x - i0


@njit(parallel=True, cache=True)
def warp_trilinear(src, flow, sx, sy, sz, out, valid):
    """``out[k,j,i] = src(x + flow/s)``: trilinear, clamped at the border.

    Parameters
    ----------
    src : (nz, ny, nx) float array
    flow : (nz, ny, nx, 3) float array, mm along (i, j, k)
    sx, sy, sz : float, spacing in mm
    out : (nz, ny, nx) float array, written
    valid : (nz, ny, nx) uint8 array, written: 1 where the sample point lies inside
        the lattice box ``[0, n-1]`` on every axis (tolerance 1e-3 voxel), else 0.
    """
    nz, ny, nx = src.shape
    tol = 1e-3
    for k in prange(nz):
        for j in range(ny):
            for i in range(nx):
                x = i + flow[k, j, i, 0] / sx
                y = j + flow[k, j, i, 1] / sy
                z = k + flow[k, j, i, 2] / sz
                ok = (x >= -tol and x <= nx - 1 + tol and y >= -tol and y <= ny - 1 + tol
                      and z >= -tol and z <= nz - 1 + tol)
                valid[k, j, i] = 1 if ok else 0
                i0, i1, fx = _cell(x, nx)
                j0, j1, fy = _cell(y, ny)
                k0, k1, fz = _cell(z, nz)
                c00 = src[k0, j0, i0] * (1.0 - fx) + src[k0, j0, i1] * fx
                c01 = src[k0, j1, i0] * (1.0 - fx) + src[k0, j1, i1] * fx
                c10 = src[k1, j0, i0] * (1.0 - fx) + src[k1, j0, i1] * fx
                c11 = src[k1, j1, i0] * (1.0 - fx) + src[k1, j1, i1] * fx
                c0 = c00 * (1.0 - fy) + c01 * fy
                c1 = c10 * (1.0 - fy) + c11 * fy
                out[k, j, i] = c0 * (1.0 - fz) + c1 * fz


def _cell_ref(x, n):
    x = np.clip(x, 0.0, n - 1)
    nan = np.isnan(x)
    i0 = np.minimum(np.floor(np.where(nan, 0.0, x)).astype(np.int64), max(n - 2, 0))
    i1 = np.where(nan, 0, np.minimum(i0 + 1, n - 1))
    return i0, i1, x - i0  # NaN index: cell (0, 0) with a NaN weight, as the kernel


def _trilinear_ref(src, z, y, x):
    """Trilinear samples of ``src`` at continuous indices (clamped)."""
    nz, ny, nx = src.shape
    i0, i1, fx = _cell_ref(x, nx)
    j0, j1, fy = _cell_ref(y, ny)
    k0, k1, fz = _cell_ref(z, nz)
    out = 0.0
    for kk, wz in ((k0, 1 - fz), (k1, fz)):
        for jj, wy in ((j0, 1 - fy), (j1, fy)):
            for ii, wx in ((i0, 1 - fx), (i1, fx)):
                out = out + wz * wy * wx * src[kk, jj, ii]
    return out


def warp_trilinear_ref(src, flow, sx, sy, sz):
    """NumPy twin of :func:`warp_trilinear`; returns ``(out, valid)``."""
    nz, ny, nx = src.shape
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    x = i + flow[..., 0] / sx
    y = j + flow[..., 1] / sy
    z = k + flow[..., 2] / sz
    tol = 1e-3
    valid = ((x >= -tol) & (x <= nx - 1 + tol) & (y >= -tol) & (y <= ny - 1 + tol)
             & (z >= -tol) & (z <= nz - 1 + tol)).astype(np.uint8)
    return _trilinear_ref(src, z, y, x).astype(src.dtype), valid


@njit(parallel=True, cache=True)
def resample_separable(src, zc, yc, xc, out):
    """Trilinear resampling on an axis-aligned lattice: ``out[k,j,i,c] = src(zc[k], yc[j], xc[i])``.

    Used to carry a flow field from a coarse pyramid level to a finer one.

    Parameters
    ----------
    src : (mz, my, mx, C) float array
    zc, yc, xc : 1D float64 arrays of continuous source indices, one per output index
    out : (len(zc), len(yc), len(xc), C) float array, written
    """
    mz, my, mx, nc = src.shape
    for k in prange(zc.shape[0]):
        k0, k1, fz = _cell(zc[k], mz)
        for j in range(yc.shape[0]):
            j0, j1, fy = _cell(yc[j], my)
            for i in range(xc.shape[0]):
                i0, i1, fx = _cell(xc[i], mx)
                for c in range(nc):
                    c00 = src[k0, j0, i0, c] * (1.0 - fx) + src[k0, j0, i1, c] * fx
                    c01 = src[k0, j1, i0, c] * (1.0 - fx) + src[k0, j1, i1, c] * fx
                    c10 = src[k1, j0, i0, c] * (1.0 - fx) + src[k1, j0, i1, c] * fx
                    c11 = src[k1, j1, i0, c] * (1.0 - fx) + src[k1, j1, i1, c] * fx
                    c0 = c00 * (1.0 - fy) + c01 * fy
                    c1 = c10 * (1.0 - fy) + c11 * fy
                    out[k, j, i, c] = c0 * (1.0 - fz) + c1 * fz


def resample_separable_ref(src, zc, yc, xc):
    """NumPy twin of :func:`resample_separable`."""
    z, y, x = np.meshgrid(zc, yc, xc, indexing="ij")
    return np.stack([_trilinear_ref(src[..., c], z, y, x) for c in range(src.shape[-1])],
                    axis=-1).astype(src.dtype)


# ------------------------------------------------------------------ linearised data term
@njit(cache=True, inline="always")
def _d(a, k, j, i, axis, n, h):
    """Derivative of ``a`` along ``axis`` (0=i, 1=j, 2=k) at a voxel: central inside,
    one-sided at the border (as ``numpy.gradient`` with ``edge_order=1``)."""
    if n == 1:
        return 0.0
    if axis == 0:
        if i == 0:
            return (a[k, j, 1] - a[k, j, 0]) / h
        if i == n - 1:
            return (a[k, j, n - 1] - a[k, j, n - 2]) / h
        return (a[k, j, i + 1] - a[k, j, i - 1]) / (2.0 * h)
    if axis == 1:
        if j == 0:
            return (a[k, 1, i] - a[k, 0, i]) / h
        if j == n - 1:
            return (a[k, n - 1, i] - a[k, n - 2, i]) / h
        return (a[k, j + 1, i] - a[k, j - 1, i]) / (2.0 * h)
    if k == 0:
        return (a[1, j, i] - a[0, j, i]) / h
    if k == n - 1:
        return (a[n - 1, j, i] - a[n - 2, j, i]) / h
    return (a[k + 1, j, i] - a[k - 1, j, i]) / (2.0 * h)


@njit(parallel=True, cache=True)
def data_terms(F, Mw, valid, u, sx, sy, sz, g_out, b_out):
    """Linearised brightness constancy around the current flow ``u``.

    ``M(x + u + du) - F(x) ≈ Mw - F + g·du`` with ``g = (∇F + ∇Mw) / 2`` (mm⁻¹). Written as
    ``r(u') = b + g·u'`` for the *total* flow ``u' = u + du``: ``b = Mw - F - g·u``.
    Where ``valid == 0`` both ``g`` and ``b`` are set to zero (no data).

    Parameters
    ----------
    F, Mw : (nz, ny, nx) fixed image and moving image warped by ``u``
    valid : (nz, ny, nx) uint8
    u : (nz, ny, nx, 3) current flow, mm
    g_out : (nz, ny, nx, 3) written; b_out : (nz, ny, nx) written (must not alias ``Mw``)
    """
    nz, ny, nx = F.shape
    for k in prange(nz):
        for j in range(ny):
            for i in range(nx):
                if valid[k, j, i] == 0:
                    g_out[k, j, i, 0] = 0.0
                    g_out[k, j, i, 1] = 0.0
                    g_out[k, j, i, 2] = 0.0
                    b_out[k, j, i] = 0.0
                    continue
                gx = 0.5 * (_d(F, k, j, i, 0, nx, sx) + _d(Mw, k, j, i, 0, nx, sx))
                gy = 0.5 * (_d(F, k, j, i, 1, ny, sy) + _d(Mw, k, j, i, 1, ny, sy))
                gz = 0.5 * (_d(F, k, j, i, 2, nz, sz) + _d(Mw, k, j, i, 2, nz, sz))
                g_out[k, j, i, 0] = gx
                g_out[k, j, i, 1] = gy
                g_out[k, j, i, 2] = gz
                b_out[k, j, i] = (Mw[k, j, i] - F[k, j, i] - gx * u[k, j, i, 0]
                                  - gy * u[k, j, i, 1] - gz * u[k, j, i, 2])


def _grad_ref(a, sx, sy, sz):
    """Gradient ``(d/dx, d/dy, d/dz)`` as last axis (numpy.gradient, one-sided at edges)."""
    comps = []
    for axis, h in ((2, sx), (1, sy), (0, sz)):
        if a.shape[axis] == 1:
            comps.append(np.zeros_like(a))
        else:
            comps.append(np.gradient(a, h, axis=axis))
    return np.stack(comps, axis=-1)


def data_terms_ref(F, Mw, valid, u, sx, sy, sz):
    """NumPy twin of :func:`data_terms`; returns ``(g, b)``."""
    g = 0.5 * (_grad_ref(F, sx, sy, sz) + _grad_ref(Mw, sx, sy, sz))
    b = Mw - F - np.sum(g * u, axis=-1)
    v = valid.astype(bool)
    g[~v] = 0.0
    b[~v] = 0.0
    return g.astype(F.dtype), b.astype(F.dtype)


# ------------------------------------------------------------ coupled point-wise SOR
@njit(cache=True, inline="always")
def _w_edge(a, la, lb, slide, use_diff, diff, k, j, i, kn, jn, in_):
    w = a if la == lb else a * slide
    if use_diff:
        w *= 0.5 * (diff[k, j, i] + diff[kn, jn, in_])
    return w


@njit(cache=True, inline="always")
def _sor_point(u, g, b, wd, labels, diff, use_diff, ax, ay, az, slide, omega, k, j, i):
    """One coupled SOR update of voxel (k, j, i); see :func:`sor_flow`."""
    nz, ny, nx = b.shape
    la = labels[k, j, i]
    D = 0.0
    S0 = 0.0
    S1 = 0.0
    S2 = 0.0
    if i > 0:
        w = _w_edge(ax, la, labels[k, j, i - 1], slide, use_diff, diff,
                    k, j, i, k, j, i - 1)
        D += w
        S0 += w * u[k, j, i - 1, 0]
        S1 += w * u[k, j, i - 1, 1]
        S2 += w * u[k, j, i - 1, 2]
    if i < nx - 1:
        w = _w_edge(ax, la, labels[k, j, i + 1], slide, use_diff, diff,
                    k, j, i, k, j, i + 1)
        D += w
        S0 += w * u[k, j, i + 1, 0]
        S1 += w * u[k, j, i + 1, 1]
        S2 += w * u[k, j, i + 1, 2]
    if j > 0:
        w = _w_edge(ay, la, labels[k, j - 1, i], slide, use_diff, diff,
                    k, j, i, k, j - 1, i)
        D += w
        S0 += w * u[k, j - 1, i, 0]
        S1 += w * u[k, j - 1, i, 1]
        S2 += w * u[k, j - 1, i, 2]
    if j < ny - 1:
        w = _w_edge(ay, la, labels[k, j + 1, i], slide, use_diff, diff,
                    k, j, i, k, j + 1, i)
        D += w
        S0 += w * u[k, j + 1, i, 0]
        S1 += w * u[k, j + 1, i, 1]
        S2 += w * u[k, j + 1, i, 2]
    if k > 0:
        w = _w_edge(az, la, labels[k - 1, j, i], slide, use_diff, diff,
                    k, j, i, k - 1, j, i)
        D += w
        S0 += w * u[k - 1, j, i, 0]
        S1 += w * u[k - 1, j, i, 1]
        S2 += w * u[k - 1, j, i, 2]
    if k < nz - 1:
        w = _w_edge(az, la, labels[k + 1, j, i], slide, use_diff, diff,
                    k, j, i, k + 1, j, i)
        D += w
        S0 += w * u[k + 1, j, i, 0]
        S1 += w * u[k + 1, j, i, 1]
        S2 += w * u[k + 1, j, i, 2]
    wdat = wd[k, j, i]
    g0 = g[k, j, i, 0]
    g1 = g[k, j, i, 1]
    g2 = g[k, j, i, 2]
    gg = wdat * (g0 * g0 + g1 * g1 + g2 * g2)
    u0 = u[k, j, i, 0]
    u1 = u[k, j, i, 1]
    u2 = u[k, j, i, 2]
    if D > 1e-30:
        bb = wdat * b[k, j, i]
        r0 = S0 - g0 * bb
        r1 = S1 - g1 * bb
        r2 = S2 - g2 * bb
        c = wdat * (g0 * r0 + g1 * r1 + g2 * r2) / (D + gg)
        inv_d = 1.0 / D
        x0 = (r0 - c * g0) * inv_d
        x1 = (r1 - c * g1) * inv_d
        x2 = (r2 - c * g2) * inv_d
    elif gg > 1e-30:  # no smoothing neighbour: normal flow
        res = wdat * (b[k, j, i] + g0 * u0 + g1 * u1 + g2 * u2) / gg
        x0 = u0 - res * g0
        x1 = u1 - res * g1
        x2 = u2 - res * g2
    else:
        return
    u[k, j, i, 0] = u0 + omega * (x0 - u0)
    u[k, j, i, 1] = u1 + omega * (x1 - u1)
    u[k, j, i, 2] = u2 + omega * (x2 - u2)


@njit(parallel=True, cache=True)
def sor_flow(u, g, b, wd, labels, diff, use_diff, ax, ay, az, slide, omega, n_iter):
    """Red-black SOR sweeps of the Horn–Schunck Euler–Lagrange equations, in place on ``u``.

    Solves, per voxel and for the three components at once (a 3 × 3 system solved in closed
    form by Sherman–Morrison),

    ``wd (g gᵀ u + g b) - Σ_n a_n s_n φ_n (u_n - u) = 0``

    where ``a_n = α / h_n²`` along the neighbour's axis, ``s_n = 1`` between voxels of the same
    label and ``slide`` across a label boundary (sliding: 0 decouples the two sides), and
    ``φ_n`` the mean diffusivity of the two voxels when ``use_diff`` (TV / lagged diffusivity).
    Neumann boundary: missing neighbours drop out. Each half-sweep updates one colour in
    parallel over z-slices (race-free: a voxel's neighbours all have the other colour).
    On small volumes call it with one numba thread (``numba.set_num_threads``): waking the
    thread team for every half-sweep then costs more than the sweep.

    Parameters
    ----------
    u : (nz, ny, nx, 3) float, flow in mm (updated in place)
    g : (nz, ny, nx, 3) float, data gradient (mm⁻¹); b : (nz, ny, nx) float, data offset
    wd : (nz, ny, nx) float, data weight (0 where no data; robust weights for L1)
    labels : (nz, ny, nx) uint8, smoothing compartments
    diff : (nz, ny, nx) float diffusivity, read only if ``use_diff``
    ax, ay, az : float, ``α / s²`` per axis; slide : float in [0, 1]; omega : float in (0, 2)
    n_iter : int, number of red+black sweep pairs
    """
    nz, ny, nx = b.shape
    for _it in range(n_iter):
        for colour in range(2):
            for k in prange(nz):
                for j in range(ny):
                    for i in range((colour + k + j) % 2, nx, 2):
                        _sor_point(u, g, b, wd, labels, diff, use_diff, ax, ay, az, slide,
                                   omega, k, j, i)


def _edge_weights_ref(labels, diff, use_diff, axis, slide):
    """Weight of the edge between voxel n and n+1 along array ``axis`` (shape n-1 there)."""
    a = np.moveaxis(labels, axis, 0)
    same = (a[1:] == a[:-1])
    w = np.where(same, 1.0, slide)
    if use_diff:
        d = np.moveaxis(diff, axis, 0)
        w = w * 0.5 * (d[1:] + d[:-1])
    return np.moveaxis(w, 0, axis)


def sor_flow_ref(u, g, b, wd, labels, diff, use_diff, ax, ay, az, slide, omega, n_iter):
    """NumPy twin of :func:`sor_flow`; returns the updated flow (input untouched)."""
    u = u.astype(np.float64).copy()
    g = g.astype(np.float64)
    shape = b.shape
    k, j, i = np.meshgrid(*(np.arange(n) for n in shape), indexing="ij")
    parity = (k + j + i) % 2
    coef = {0: az, 1: ay, 2: ax}  # array axis -> alpha / h^2
    edges = {ax_: coef[ax_] * _edge_weights_ref(labels, diff, use_diff, ax_, slide)
             for ax_ in range(3)}
    wdat = wd.astype(np.float64)
    gg = wdat * np.sum(g * g, axis=-1)
    for _ in range(n_iter):
        for colour in (0, 1):
            D = np.zeros(shape)
            S = np.zeros(shape + (3,))
            for axis in range(3):
                w = edges[axis]
                lo = [slice(None)] * 3
                hi = [slice(None)] * 3
                lo[axis] = slice(0, -1)
                hi[axis] = slice(1, None)
                lo, hi = tuple(lo), tuple(hi)
                D[lo] += w          # neighbour at n+1 of voxel n
                S[lo] += w[..., None] * u[hi]
                D[hi] += w          # neighbour at n-1 of voxel n+1
                S[hi] += w[..., None] * u[lo]
            bb = wdat * b
            r = S - g * bb[..., None]
            with np.errstate(divide="ignore", invalid="ignore"):
                c = wdat * np.sum(g * r, axis=-1) / (D + gg)
                x_smooth = (r - c[..., None] * g) / D[..., None]
                res = wdat * (b + np.sum(g * u, axis=-1)) / gg
            x_normal = u - res[..., None] * g
            x = np.where((D > 1e-30)[..., None], x_smooth,
                         np.where((gg > 1e-30)[..., None], x_normal, u))
            sel = (parity == colour)[..., None]
            u = np.where(sel, u + omega * (x - u), u)
    return u


# ----------------------------------------------------------- robust (TV / L1) weights
@njit(parallel=True, cache=True)
def robust_data_weights(g, b, u, valid, eps, out):
    """Lagged Charbonnier data weight ``out = valid · ε / sqrt(r² + ε²)``, ``r = b + g·u``."""
    nz, ny, nx = b.shape
    for k in prange(nz):
        for j in range(ny):
            for i in range(nx):
                if valid[k, j, i] == 0:
                    out[k, j, i] = 0.0
                    continue
                r = (b[k, j, i] + g[k, j, i, 0] * u[k, j, i, 0] + g[k, j, i, 1] * u[k, j, i, 1]
                     + g[k, j, i, 2] * u[k, j, i, 2])
                out[k, j, i] = eps / np.sqrt(r * r + eps * eps)


def robust_data_weights_ref(g, b, u, valid, eps):
    """NumPy twin of :func:`robust_data_weights`."""
    r = b + np.sum(g * u, axis=-1)
    return (valid * eps / np.sqrt(r * r + eps * eps)).astype(b.dtype)


@njit(parallel=True, cache=True)
def tv_diffusivity(u, sx, sy, sz, eps, out):
    """Lagged TV diffusivity ``out = ε / sqrt(|∇u|² + ε²)`` with forward differences
    (zero past the last voxel), ``|∇u|²`` summed over the three components."""
    nz, ny, nx = out.shape
    for k in prange(nz):
        for j in range(ny):
            for i in range(nx):
                s = 0.0
                for c in range(3):
                    if i < nx - 1:
                        d = (u[k, j, i + 1, c] - u[k, j, i, c]) / sx
                        s += d * d
                    if j < ny - 1:
                        d = (u[k, j + 1, i, c] - u[k, j, i, c]) / sy
                        s += d * d
                    if k < nz - 1:
                        d = (u[k + 1, j, i, c] - u[k, j, i, c]) / sz
                        s += d * d
                out[k, j, i] = eps / np.sqrt(s + eps * eps)


def tv_diffusivity_ref(u, sx, sy, sz, eps):
    """NumPy twin of :func:`tv_diffusivity`."""
    s = np.zeros(u.shape[:3])
    for axis, h in ((2, sx), (1, sy), (0, sz)):
        d = np.diff(u, axis=axis, append=np.take(u, [-1], axis=axis)) / h
        s += np.sum(d * d, axis=-1)
    return (eps / np.sqrt(s + eps * eps)).astype(u.dtype)


# ------------------------------------------------------------------------ Jacobian
@njit(cache=True, inline="always")
def _dv(u, k, j, i, c, axis, n, h):
    if n == 1:
        return 0.0
    if axis == 0:
        if i == 0:
            return (u[k, j, 1, c] - u[k, j, 0, c]) / h
        if i == n - 1:
            return (u[k, j, n - 1, c] - u[k, j, n - 2, c]) / h
        return (u[k, j, i + 1, c] - u[k, j, i - 1, c]) / (2.0 * h)
    if axis == 1:
        if j == 0:
            return (u[k, 1, i, c] - u[k, 0, i, c]) / h
        if j == n - 1:
            return (u[k, n - 1, i, c] - u[k, n - 2, i, c]) / h
        return (u[k, j + 1, i, c] - u[k, j - 1, i, c]) / (2.0 * h)
    if k == 0:
        return (u[1, j, i, c] - u[0, j, i, c]) / h
    if k == n - 1:
        return (u[n - 1, j, i, c] - u[n - 2, j, i, c]) / h
    return (u[k + 1, j, i, c] - u[k - 1, j, i, c]) / (2.0 * h)


@njit(parallel=True, cache=True)
def jacobian_det(u, sx, sy, sz, out):
    """``out = det(I + ∇u)`` with central differences (one-sided at the border).

    ``u`` is (nz, ny, nx, 3) in mm along (i, j, k); the determinant is frame invariant.
    """
    nz, ny, nx = out.shape
    for k in prange(nz):
        for j in range(ny):
            for i in range(nx):
                a00 = 1.0 + _dv(u, k, j, i, 0, 0, nx, sx)
                a01 = _dv(u, k, j, i, 0, 1, ny, sy)
                a02 = _dv(u, k, j, i, 0, 2, nz, sz)
                a10 = _dv(u, k, j, i, 1, 0, nx, sx)
                a11 = 1.0 + _dv(u, k, j, i, 1, 1, ny, sy)
                a12 = _dv(u, k, j, i, 1, 2, nz, sz)
                a20 = _dv(u, k, j, i, 2, 0, nx, sx)
                a21 = _dv(u, k, j, i, 2, 1, ny, sy)
                a22 = 1.0 + _dv(u, k, j, i, 2, 2, nz, sz)
                out[k, j, i] = (a00 * (a11 * a22 - a12 * a21) - a01 * (a10 * a22 - a12 * a20)
                                + a02 * (a10 * a21 - a11 * a20))


def jacobian_det_ref(u, sx, sy, sz):
    """NumPy twin of :func:`jacobian_det`."""
    # A[..., c, d] = d u_c / d x_d
    A = np.stack([_grad_ref(u[..., c], sx, sy, sz) for c in range(3)], axis=-2)
    return np.linalg.det(A + np.eye(3)).astype(u.dtype)


# ------------------------------------------------------------ compartment-wise median
@njit(cache=True, inline="always")
def _select(buf, n, h):
    """Partial sort of ``buf[:n]`` in place (Hoare quickselect, middle pivot, no
    allocation): afterwards ``buf[h]`` is the ``h``-th smallest value and every ``buf[a]``,
    ``a < h``, is ``<=`` it. Replaces a full insertion sort of the ≤ 27 values (the median
    kernel is a sizeable part of a ``default`` registration's cost)."""
    lo = 0
    hi = n - 1
    while lo < hi:
        pivot = buf[(lo + hi) // 2]
        a = lo
        b = hi
        while a <= b:
            while buf[a] < pivot:
                a += 1
            while buf[b] > pivot:
                b -= 1
            if a <= b:
                t = buf[a]
                buf[a] = buf[b]
                buf[b] = t
                a += 1
                b -= 1
        if h <= b:
            hi = b
        elif h >= a:
            lo = a
        else:
            return


@njit(cache=True, inline="always")
def _ce(p, a, b):
    """Compare-exchange: afterwards ``p[a] <= p[b]`` (branch-free min / max)."""
    x = p[a]
    y = p[b]
    p[a] = min(x, y)
    p[b] = max(x, y)


@njit(cache=True, inline="always")
def _sort9(p):
    """Sort ``p[:9]`` in place by a 25-comparator sorting network (checked on all 2⁹ 0/1
    inputs, which by the 0-1 principle proves it sorts every input)."""
    _ce(p, 0, 1)
    _ce(p, 3, 4)
    _ce(p, 6, 7)
    _ce(p, 1, 2)
    _ce(p, 4, 5)
    _ce(p, 7, 8)
    _ce(p, 0, 1)
    _ce(p, 3, 4)
    _ce(p, 6, 7)
    _ce(p, 0, 3)
    _ce(p, 3, 6)
    _ce(p, 0, 3)
    _ce(p, 1, 4)
    _ce(p, 4, 7)
    _ce(p, 1, 4)
    _ce(p, 2, 5)
    _ce(p, 5, 8)
    _ce(p, 2, 5)
    _ce(p, 1, 3)
    _ce(p, 5, 7)
    _ce(p, 2, 6)
    _ce(p, 4, 6)
    _ce(p, 2, 4)
    _ce(p, 2, 3)
    _ce(p, 5, 6)


@njit(cache=True, inline="always")
def _merge_step(a, b, c, pa, pb, pc):
    """One step of a three-way merge without a branch: advance the pointer of the smallest
    head (the first of equal heads)."""
    xa = a[pa]
    xb = b[pb]
    xc = c[pc]
    sa = (xa <= xb) & (xa <= xc)
    sb = (not sa) & (xb <= xc)
    return pa + sa, pb + sb, pc + ((not sa) & (not sb))


@njit(cache=True, inline="always")
def _median27_planes(planes, i, out, k, j):
    """``out[k, j, i, :]`` = median (the 13th smallest, 0-based) of the 27 values in the
    sorted column planes ``i - 1, i, i + 1`` (each padded with ``+inf`` at index 9): walk
    the three-way merge 13 steps and take the smallest head. The three components' merges
    are interleaved (independent dependency chains)."""
    a0, b0, c0 = planes[i - 1, 0], planes[i, 0], planes[i + 1, 0]
    a1, b1, c1 = planes[i - 1, 1], planes[i, 1], planes[i + 1, 1]
    a2, b2, c2 = planes[i - 1, 2], planes[i, 2], planes[i + 1, 2]
    pa0 = pb0 = pc0 = pa1 = pb1 = pc1 = pa2 = pb2 = pc2 = 0
    for _ in range(13):
        pa0, pb0, pc0 = _merge_step(a0, b0, c0, pa0, pb0, pc0)
        pa1, pb1, pc1 = _merge_step(a1, b1, c1, pa1, pb1, pc1)
        pa2, pb2, pc2 = _merge_step(a2, b2, c2, pa2, pb2, pc2)
    out[k, j, i, 0] = min(a0[pa0], min(b0[pb0], c0[pc0]))
    out[k, j, i, 1] = min(a1[pa1], min(b1[pb1], c1[pc1]))
    out[k, j, i, 2] = min(a2[pa2], min(b2[pb2], c2[pc2]))


@njit(cache=True, inline="always")
def _median_general(u, labels, buf, k, j, i, c):
    """Median of component ``c`` over the in-lattice 3³ neighbours of (k, j, i) with its
    label (quickselect; the mean of the two middle values for an even count)."""
    nz, ny, nx = labels.shape
    la = labels[k, j, i]
    n = 0
    for dk in range(-1, 2):
        kk = k + dk
        if kk < 0 or kk >= nz:
            continue
        for dj in range(-1, 2):
            jj = j + dj
            if jj < 0 or jj >= ny:
                continue
            for di in range(-1, 2):
                ii = i + di
                if ii < 0 or ii >= nx or labels[kk, jj, ii] != la:
                    continue
                buf[n] = u[kk, jj, ii, c]
                n += 1
    h = n // 2
    _select(buf, n, h)  # buf[h] is the h-th smallest, buf[:h] <= it
    if n % 2 == 1:
        return buf[h]
    lo = buf[0]
    for a in range(1, h):
        if buf[a] > lo:
            lo = buf[a]
    return 0.5 * (lo + buf[h])


@njit(parallel=True, cache=True)
def median_flow(u, labels, out):
    """3 × 3 × 3 median of each flow component over the neighbours of the *same label*.

    The outlier guard of the warping loop ("Secrets of optical flow", Sun et al. 2010): a
    voxel whose flow disagrees with its neighbourhood (a jump of tens of mm in a textureless
    airway lumen) takes the neighbourhood's median, while a jump across a label boundary
    (sliding at the pleura) is kept because the two sides never mix. With an even count the
    mean of the two middle values is taken.

    Fast path (most voxels): where the whole 3³ block lies in the lattice and has one label,
    each 3 × 3 column plane of the block (fixed ``i``) is sorted once per row by a sorting
    network and shared by the three voxels whose blocks contain it; the median is then the
    13th step of a branch-free three-way merge. Elsewhere (borders, label boundaries) the same-label
    neighbours are gathered and quickselected. Both give the exact order statistic, so the
    result is bitwise the one of a full sort; the fast path is much cheaper than
    quickselect everywhere.

    Parameters
    ----------
    u : (nz, ny, nx, 3) float flow (read, finite)
    labels : (nz, ny, nx) uint8 compartments
    out : (nz, ny, nx, 3) float, written (must not alias ``u``)
    """
    nz, ny, nx = labels.shape
    for k in prange(nz):
        buf = np.empty(27, dtype=u.dtype)
        planes = np.empty((nx, 3, 10), dtype=u.dtype)  # sorted column planes, +inf at [9]
        uni = np.zeros(nx, dtype=np.uint8)  # 1: the plane at i is in the lattice, one label
        for j in range(ny):
            inner = 0 < k < nz - 1 and 0 < j < ny - 1
            if inner:
                for i in range(nx):
                    la = labels[k, j, i]
                    same = True
                    for dk in range(-1, 2):
                        for dj in range(-1, 2):
                            if labels[k + dk, j + dj, i] != la:
                                same = False
                    uni[i] = 1 if same else 0
                    if same:
                        for c in range(3):
                            p = planes[i, c]
                            n = 0
                            for dk in range(-1, 2):
                                for dj in range(-1, 2):
                                    p[n] = u[k + dk, j + dj, i, c]
                                    n += 1
                            _sort9(p)
                            p[9] = np.inf
            for i in range(nx):
                la = labels[k, j, i]
                if (inner and 0 < i < nx - 1 and uni[i - 1] == 1 and uni[i] == 1
                        and uni[i + 1] == 1 and labels[k, j, i - 1] == la
                        and labels[k, j, i + 1] == la):
                    _median27_planes(planes, i, out, k, j)
                else:
                    for c in range(3):
                        out[k, j, i, c] = _median_general(u, labels, buf, k, j, i, c)


def median_flow_ref(u, labels):
    """NumPy twin of :func:`median_flow` (loops over the 27 offsets, NaN for other labels)."""
    nz, ny, nx = labels.shape
    stack = np.full((27,) + u.shape, np.nan)
    lab = labels.astype(np.int64)
    pad_u = np.pad(u.astype(np.float64), ((1, 1), (1, 1), (1, 1), (0, 0)),
                   constant_values=np.nan)
    pad_l = np.pad(lab, 1, constant_values=-1)
    n = 0
    for dk in (-1, 0, 1):
        for dj in (-1, 0, 1):
            for di in (-1, 0, 1):
                sl = (slice(1 + dk, 1 + dk + nz), slice(1 + dj, 1 + dj + ny),
                      slice(1 + di, 1 + di + nx))
                same = (pad_l[sl] == lab)[..., None]
                stack[n] = np.where(same, pad_u[sl], np.nan)
                n += 1
    return np.nanmedian(stack, axis=0).astype(u.dtype)
