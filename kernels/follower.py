"""Follower pressure on bilinear voxel faces (numba) and its NumPy twins.

A loaded face ``f`` has four corner nodes ``nodes[f]`` (flat node indices, corner order
(0,0) (1,0) (0,1) (1,1) along its two tangent axes) and a signed pressure ``p_side[f]``
(pressure × the face's side ±1). With the current corners ``x_a = X_a + u_a`` and the
bilinear shape functions at the 2×2 Gauss points ``g`` (``N[g, a]``, ``d1[g, a]`` =
∂N_a/∂ξ₁, ``d2[g, a]`` = ∂N_a/∂ξ₂; unit Gauss weights) the nodal forces and their
derivative along ``du`` are

    f_a  = − Σ_g p_side N[g, a] (x,₁ × x,₂),
    df_a = − Σ_g p_side N[g, a] (dx,₁ × x,₂ + x,₁ × dx,₂),

``x,ᵢ = Σ_a dᵢ[g, a] x_a``. Arrays: ``X``, ``u``, ``du`` and ``out`` are ``(n_nodes, 3)``
float64 (nodal fields ``.reshape(-1, 3)``), ``nodes`` ``(n_faces, 4)`` int64, ``p_side``
``(n_faces,)``, ``N``, ``d1``, ``d2`` ``(4, 4)``. ``out`` is overwritten.

The kernels are serial: the faces are a surface (O(N^⅔) of the lattice), and a serial
scatter has no race. The twins ``*_ref`` are the vectorised NumPy form (``np.add.at``).
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["follower_force", "follower_force_ref", "follower_tangent",
           "follower_tangent_ref"]


@nb.njit(cache=True)
def follower_force(nodes, p_side, X, u, N, d1, d2, out):
    """``out = f(u)``, the nodal forces of the pressures on the deformed faces."""
    out[:] = 0.0
    xc = np.empty((4, 3))
    for f in range(nodes.shape[0]):
        for a in range(4):
            n = nodes[f, a]
            for c in range(3):
                xc[a, c] = X[n, c] + u[n, c]
        ps = p_side[f]
        for g in range(4):
            a1x = a1y = a1z = 0.0
            a2x = a2y = a2z = 0.0
            for a in range(4):
                a1x += d1[g, a] * xc[a, 0]
                a1y += d1[g, a] * xc[a, 1]
                a1z += d1[g, a] * xc[a, 2]
                a2x += d2[g, a] * xc[a, 0]
                a2y += d2[g, a] * xc[a, 1]
                a2z += d2[g, a] * xc[a, 2]
            cx = a1y * a2z - a1z * a2y
            cy = a1z * a2x - a1x * a2z
            cz = a1x * a2y - a1y * a2x
            for a in range(4):
                w = ps * N[g, a]
                n = nodes[f, a]
                out[n, 0] -= w * cx
                out[n, 1] -= w * cy
                out[n, 2] -= w * cz
    return out


@nb.njit(cache=True)
def follower_tangent(nodes, p_side, X, u, du, N, d1, d2, out):
    """``out = (∂f/∂u)(u) du``, the load stiffness of the follower pressure along ``du``."""
    out[:] = 0.0
    xc = np.empty((4, 3))
    dxc = np.empty((4, 3))
    for f in range(nodes.shape[0]):
        for a in range(4):
            n = nodes[f, a]
            for c in range(3):
                xc[a, c] = X[n, c] + u[n, c]
                dxc[a, c] = du[n, c]
        ps = p_side[f]
        for g in range(4):
            a1x = a1y = a1z = 0.0
            a2x = a2y = a2z = 0.0
            b1x = b1y = b1z = 0.0
            b2x = b2y = b2z = 0.0
            for a in range(4):
                s1, s2 = d1[g, a], d2[g, a]
                a1x += s1 * xc[a, 0]
                a1y += s1 * xc[a, 1]
                a1z += s1 * xc[a, 2]
                a2x += s2 * xc[a, 0]
                a2y += s2 * xc[a, 1]
                a2z += s2 * xc[a, 2]
                b1x += s1 * dxc[a, 0]
                b1y += s1 * dxc[a, 1]
                b1z += s1 * dxc[a, 2]
                b2x += s2 * dxc[a, 0]
                b2y += s2 * dxc[a, 1]
                b2z += s2 * dxc[a, 2]
            # dx,1 × x,2 + x,1 × dx,2
            cx = (b1y * a2z - b1z * a2y) + (a1y * b2z - a1z * b2y)
            cy = (b1z * a2x - b1x * a2z) + (a1z * b2x - a1x * b2z)
            cz = (b1x * a2y - b1y * a2x) + (a1x * b2y - a1y * b2x)
            for a in range(4):
                w = ps * N[g, a]
                n = nodes[f, a]
                out[n, 0] -= w * cx
                out[n, 1] -= w * cy
                out[n, 2] -= w * cz
    return out


# ------------------------------------------------------------------ NumPy twins
def _scatter_ref(nodes, fe, out):
    out[:] = 0.0
    np.add.at(out, nodes.ravel(), fe.reshape(-1, 3))
    return out


def follower_force_ref(nodes, p_side, X, u, N, d1, d2, out):
    """NumPy twin of :func:`follower_force`."""
    xc = (X + u)[nodes]  # (nf, 4, 3)
    fe = np.zeros(xc.shape)
    for g in range(4):
        a = np.cross(np.einsum("a,fac->fc", d1[g], xc), np.einsum("a,fac->fc", d2[g], xc))
        fe -= (p_side[:, None] * a)[:, None, :] * N[g][None, :, None]
    return _scatter_ref(nodes, fe, out)


def follower_tangent_ref(nodes, p_side, X, u, du, N, d1, d2, out):
    """NumPy twin of :func:`follower_tangent`."""
    xc, dxc = (X + u)[nodes], du[nodes]
    fe = np.zeros(xc.shape)
    for g in range(4):
        x1, x2 = np.einsum("a,fac->fc", d1[g], xc), np.einsum("a,fac->fc", d2[g], xc)
        dx1, dx2 = np.einsum("a,fac->fc", d1[g], dxc), np.einsum("a,fac->fc", d2[g], dxc)
        da = np.cross(dx1, x2) + np.cross(x1, dx2)
        fe -= (p_side[:, None] * da)[:, None, :] * N[g][None, :, None]
    return _scatter_ref(nodes, fe, out)
