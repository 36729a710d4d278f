"""Fused vector updates of the Krylov and smoothing loops (numba) and their NumPy twins.

Each kernel does in one pass over memory what NumPy does in three to five (each NumPy
operation reads and writes whole vectors): on small and medium problems these updates, not
the operator, dominated the V-cycle. Arrays are 1D float64 views of contiguous vectors of one
length (nodal arrays ``.reshape(-1)``); updates are in place.

The kernels are deliberately serial: a fused update is one memory-bound pass, and a numba
thread team woken for it costs more than it saves whenever the cores are shared (a fused
serial pass beats both NumPy and a fused ``parallel=True`` pass there).

The same holds for the BLAS calls they replace in CG (``daxpy``, ``ddot``, ``dnrm2``): the
threaded BLAS wakes its own thread team for every call, and when the cores are shared a
single such call can cost more than the V-cycle's whole finest-level smoothing. Serial
numba passes are immune to that.
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["cheb_start", "cheb_start_ref", "cheb_step", "cheb_step_ref", "cg_step",
           "cg_step_ref", "cg_direction", "cg_direction_ref", "jacobi_residual_step",
           "jacobi_residual_step_ref", "dot", "dot_ref", "cheb_start_r", "cheb_start_r_ref",
           "cheb_step_r", "cheb_step_r_ref", "expand_in_place", "expand_in_place_ref"]


@nb.njit(cache=True)
def cheb_start(x, b, t, r, d, dinv, s, zero_guess):
    """Start of a Chebyshev smoothing pass: ``r = b − t`` (``r = b`` for a zero guess, then
    ``t`` is not read), ``d = s D⁻¹ r``, ``x += d`` (``x = d`` for a zero guess)."""
    n = x.shape[0]
    for i in range(n):
        ri = b[i] if zero_guess else b[i] - t[i]
        r[i] = ri
        di = s * dinv[i] * ri
        d[i] = di
        x[i] = di if zero_guess else x[i] + di
    return x


def cheb_start_ref(x, b, t, r, d, dinv, s, zero_guess):
    """NumPy twin of :func:`cheb_start`."""
    r[...] = b if zero_guess else b - t
    d[...] = s * dinv * r
    if zero_guess:
        x[...] = d
    else:
        x += d
    return x


@nb.njit(cache=True)
def cheb_step(x, r, d, t, dinv, a, c):
    """One Chebyshev three-term step after ``t = A d``: ``r −= t``, ``d = a d + c D⁻¹ r``,
    ``x += d``."""
    n = x.shape[0]
    for i in range(n):
        ri = r[i] - t[i]
        r[i] = ri
        di = a * d[i] + c * dinv[i] * ri
        d[i] = di
        x[i] += di
    return x


def cheb_step_ref(x, r, d, t, dinv, a, c):
    """NumPy twin of :func:`cheb_step`."""
    r -= t
    d *= a
    d += c * (dinv * r)
    x += d
    return x


@nb.njit(cache=True)
def cg_step(x, r, p, q, alpha):
    """CG update ``x += α p``, ``r −= α q``; returns ``‖r‖²`` (one pass)."""
    n = x.shape[0]
    acc = 0.0
    for i in range(n):
        x[i] += alpha * p[i]
        ri = r[i] - alpha * q[i]
        r[i] = ri
        acc += ri * ri
    return acc


def cg_step_ref(x, r, p, q, alpha):
    """NumPy twin of :func:`cg_step`."""
    x += alpha * p
    r -= alpha * q
    return float(np.vdot(r, r))


@nb.njit(cache=True)
def cg_direction(p, z, beta):
    """New CG search direction ``p = z + β p`` in place."""
    n = p.shape[0]
    for i in range(n):
        p[i] = z[i] + beta * p[i]
    return p


def cg_direction_ref(p, z, beta):
    """NumPy twin of :func:`cg_direction`."""
    p *= beta
    p += z
    return p


@nb.njit(cache=True)
def jacobi_residual_step(r, q, z, dinv, alpha):
    """Jacobi-preconditioned CG residual update ``r −= α q``, ``z = D⁻¹ r``; returns
    ``r · z`` (one pass; the Lanczos estimate of ``λ_max``)."""
    n = r.shape[0]
    acc = 0.0
    for i in range(n):
        ri = r[i] - alpha * q[i]
        r[i] = ri
        zi = dinv[i] * ri
        z[i] = zi
        acc += ri * zi
    return acc


def jacobi_residual_step_ref(r, q, z, dinv, alpha):
    """NumPy twin of :func:`jacobi_residual_step`."""
    r -= alpha * q
    np.multiply(dinv, r, out=z)
    return float(np.vdot(r, z))


@nb.njit(cache=True)
def dot(a, b):
    """``a · b`` (one serial pass; no BLAS thread team)."""
    n = a.shape[0]
    acc = 0.0
    for i in range(n):
        acc += a[i] * b[i]
    return acc


def dot_ref(a, b):
    """NumPy twin of :func:`dot`."""
    return float(np.vdot(a, b))



@nb.njit(cache=True)
def cheb_start_r(x, r, d, dinv, s, zero_guess):
    """Start of a Chebyshev pass whose residual ``r`` is already computed in place:
    ``d = s D⁻¹ r``, ``x += d`` (``x = d`` for a zero guess)."""
    n = x.shape[0]
    for i in range(n):
        di = s * dinv[i] * r[i]
        d[i] = di
        x[i] = di if zero_guess else x[i] + di
    return x


def cheb_start_r_ref(x, r, d, dinv, s, zero_guess):
    """NumPy twin of :func:`cheb_start_r`."""
    d[...] = s * (dinv * r)  # in float64 also for a float32 D⁻¹
    if zero_guess:
        x[...] = d
    else:
        x += d
    return x


@nb.njit(cache=True)
def cheb_step_r(x, r, d, dinv, a, c):
    """A Chebyshev step after ``r −= A d`` was done in place: ``d = a d + c D⁻¹ r``,
    ``x += d`` (:func:`cheb_step` without the vector ``t = A d``)."""
    n = x.shape[0]
    for i in range(n):
        di = a * d[i] + c * dinv[i] * r[i]
        d[i] = di
        x[i] += di
    return x


def cheb_step_r_ref(x, r, d, dinv, a, c):
    """NumPy twin of :func:`cheb_step_r`."""
    d *= a
    d += c * (dinv * r)
    x += d
    return x


@nb.njit(cache=True)
def expand_in_place(buf, nodes, n):
    """Scatter a compact nodal field held in ``buf[:3 n]`` to the box, in place.

    ``buf``: flat float64 box nodal array (3 entries per box node); its first ``3 n``
    entries hold the field on the ``n`` active nodes, whose box indices ``nodes`` ascend.
    Afterwards ``buf`` is the box field: node ``nodes[i]`` holds entry ``i``, every other
    node 0. Safe in place because ``nodes[i] ≥ i``: walking ``i`` downwards, each write
    lands on a node whose compact entry has already moved (or on itself), and each zeroed
    gap lies above every entry still to move."""
    hi = buf.shape[0] // 3  # box nodes at and above hi are final
    for i in range(n - 1, -1, -1):
        t = nodes[i]
        for g in range(3 * (t + 1), 3 * hi):
            buf[g] = 0.0
        v0 = buf[3 * i]
        v1 = buf[3 * i + 1]
        v2 = buf[3 * i + 2]
        buf[3 * t] = v0
        buf[3 * t + 1] = v1
        buf[3 * t + 2] = v2
        hi = t
    for g in range(3 * hi):
        buf[g] = 0.0


def expand_in_place_ref(buf, nodes, n):
    """NumPy twin of :func:`expand_in_place` (with a copy of the compact field)."""
    v = buf[:3 * n].reshape(n, 3).copy()
    buf[:] = 0.0
    buf.reshape(-1, 3)[nodes] = v
