"""Total-Lagrangian St Venant–Kirchhoff hex8 on the voxel lattice (numba) and NumPy twins.

Data layout as in :mod:`voxlung.kernels.hex8`: nodal fields ``(nz+1, ny+1, nx+1, 3)`` with
lattice components (x, y, z) last, voxel moduli ``E`` ``(nz, ny, nx)`` (0 = inactive).

Per voxel, with ``H = Σ_a u_a ⊗ ∇N_a`` the displacement gradient at an integration point,
``F = I + H``, the Green–Lagrange strain ``E_GL = ½(FᵀF − I)`` and the energy density split
into a shear and a volumetric part,

    W = w_μ · μ E_GL : E_GL  +  w_λ · ½ λ (tr E_GL)²,

each part with its own integration rule: the points ``p`` of ``G`` (shape gradients
``(n_points, 8, 3)``) carry two weights ``wmu[p]`` and ``wlam[p]`` (volume × Gauss weight).
The selective-reduced rule (the default of :mod:`voxlung.mechanics.nonlinear`) puts the
shear part on the 2×2×2 Gauss points and the volumetric part on the centre only, which is
the linear SRI element of :mod:`voxlung.mechanics.element` in the small-strain limit and
does not lock as ν → 0.5. Second Piola–Kirchhoff stress ``S = ∂W/∂E_GL``, first
Piola–Kirchhoff ``P = F S``, nodal force ``f_a = Σ_p P ∇N_a``.

The tangent product is the exact derivative of the force: ``δH = Σ δu_a ⊗ ∇N_a``,
``δE = sym(Fᵀ δH)``, ``δS = 2 μ w_μ δE + λ w_λ tr(δE) I``, ``δP = δH S + F δS``.

Kernels: :func:`svk_force`, :func:`svk_tangent` (``out = K_T(u) du``), :func:`svk_energy`,
:func:`svk_sensitivity` (per voxel ``λ_eᵀ f_e(u)`` at unit modulus: the internal force is
linear in E, ``f_int(u; E) = Σ_e E_e f_e(u)``, so this is the gradient the inverse Young's
modulus needs); twins ``*_ref`` in vectorised NumPy. Race-free parallelism as in hex8:
element layers ``k`` of equal parity share no node.
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["svk_force", "svk_tangent", "svk_energy", "svk_sensitivity", "svk_force_ref",
           "svk_tangent_ref", "svk_energy_ref", "svk_sensitivity_ref"]


@nb.njit(cache=True, inline="always")
def _gather(u, k, j, i, loc):
    for a in range(8):
        di = a & 1
        dj = (a >> 1) & 1
        dk = (a >> 2) & 1
        for c in range(3):
            loc[a, c] = u[k + dk, j + dj, i + di, c]


@nb.njit(cache=True, inline="always")
def _scatter(out, k, j, i, res, scale):
    for a in range(8):
        di = a & 1
        dj = (a >> 1) & 1
        dk = (a >> 2) & 1
        for c in range(3):
            out[k + dk, j + dj, i + di, c] += scale * res[a, c]


@nb.njit(cache=True, inline="always")
def _grad(loc, G, p, H):
    # H = Σ_a u_a ⊗ g_a (F = I + H is never formed: small strains keep their digits)
    for r in range(3):
        for s in range(3):
            acc = 0.0
            for a in range(8):
                acc += loc[a, r] * G[p, a, s]
            H[r, s] = acc


@nb.njit(cache=True, inline="always")
def _green(H, Eg):
    # E = ½ (H + Hᵀ + Hᵀ H)
    for r in range(3):
        for s in range(3):
            acc = 0.0
            for q in range(3):
                acc += H[q, r] * H[q, s]
            Eg[r, s] = 0.5 * (H[r, s] + H[s, r] + acc)


@nb.njit(cache=True, inline="always")
def _stress(H, Eg, cm, cl, S, P):
    # S = cm E + cl I (cl = λ w tr E), then P = F S = S + H S
    for r in range(3):
        for s in range(3):
            S[r, s] = cm * Eg[r, s]
        S[r, r] += cl
    for r in range(3):
        for s in range(3):
            P[r, s] = S[r, s] + (H[r, 0] * S[0, s] + H[r, 1] * S[1, s] + H[r, 2] * S[2, s])


@nb.njit(cache=True, parallel=True)
def svk_force(u, E, lam1, mu1, G, wmu, wlam, out):
    """``out = f_int(u)``: SVK internal nodal forces (kernel force units).

    Parameters
    ----------
    u : float64 (nz+1, ny+1, nx+1, 3)
        Displacement (kernel length).
    E : float64 (nz, ny, nx)
        Young's modulus per voxel; the Lamé parameters are ``E·lam1`` and ``E·mu1``.
    lam1, mu1 : float
        Lamé parameters for E = 1.
    G : float64 (n_points, 8, 3)
        Shape-function gradients at the integration points.
    wmu, wlam : float64 (n_points,)
        Weights (volume) of the shear and the volumetric part at each point.
    out : float64 like ``u``
        Overwritten.
    """
    nz, ny, nx = E.shape
    npts = G.shape[0]
    out[...] = 0.0
    for parity in range(2):
        nlayers = (nz - parity + 1) // 2
        for kk in nb.prange(nlayers):
            k = 2 * kk + parity
            loc = np.empty((8, 3))
            res = np.empty((8, 3))
            H = np.empty((3, 3))
            Eg = np.empty((3, 3))
            S = np.empty((3, 3))
            P = np.empty((3, 3))
            for j in range(ny):
                for i in range(nx):
                    e = E[k, j, i]
                    if e == 0.0:
                        continue
                    _gather(u, k, j, i, loc)
                    res[...] = 0.0
                    for p in range(npts):
                        _grad(loc, G, p, H)
                        _green(H, Eg)
                        tr = Eg[0, 0] + Eg[1, 1] + Eg[2, 2]
                        _stress(H, Eg, 2.0 * mu1 * wmu[p], lam1 * wlam[p] * tr, S, P)
                        for a in range(8):
                            for r in range(3):
                                res[a, r] += (P[r, 0] * G[p, a, 0] + P[r, 1] * G[p, a, 1]
                                              + P[r, 2] * G[p, a, 2])
                    _scatter(out, k, j, i, res, e)
    return out


@nb.njit(cache=True, parallel=True)
def svk_tangent(u, du, E, lam1, mu1, G, wmu, wlam, out):
    """``out = K_T(u) du``: the SVK tangent stiffness at ``u`` applied to ``du``.

    Arguments as :func:`svk_force`, plus ``du`` shaped like ``u``.
    """
    nz, ny, nx = E.shape
    npts = G.shape[0]
    out[...] = 0.0
    for parity in range(2):
        nlayers = (nz - parity + 1) // 2
        for kk in nb.prange(nlayers):
            k = 2 * kk + parity
            loc = np.empty((8, 3))
            dloc = np.empty((8, 3))
            res = np.empty((8, 3))
            H = np.empty((3, 3))
            dH = np.empty((3, 3))
            Eg = np.empty((3, 3))
            dE = np.empty((3, 3))
            S = np.empty((3, 3))
            dS = np.empty((3, 3))
            dP = np.empty((3, 3))
            for j in range(ny):
                for i in range(nx):
                    e = E[k, j, i]
                    if e == 0.0:
                        continue
                    _gather(u, k, j, i, loc)
                    _gather(du, k, j, i, dloc)
                    res[...] = 0.0
                    for p in range(npts):
                        _grad(loc, G, p, H)
                        _grad(dloc, G, p, dH)
                        _green(H, Eg)
                        for r in range(3):
                            for s in range(3):  # sym(Fᵀ δH) with F = I + H
                                dE[r, s] = 0.5 * (dH[r, s] + dH[s, r]
                                                  + H[0, r] * dH[0, s] + H[1, r] * dH[1, s]
                                                  + H[2, r] * dH[2, s] + H[0, s] * dH[0, r]
                                                  + H[1, s] * dH[1, r] + H[2, s] * dH[2, r])
                        tr = Eg[0, 0] + Eg[1, 1] + Eg[2, 2]
                        dtr = dE[0, 0] + dE[1, 1] + dE[2, 2]
                        cm = 2.0 * mu1 * wmu[p]
                        cl = lam1 * wlam[p]
                        for r in range(3):
                            for s in range(3):
                                S[r, s] = cm * Eg[r, s]
                                dS[r, s] = cm * dE[r, s]
                            S[r, r] += cl * tr
                            dS[r, r] += cl * dtr
                        for r in range(3):
                            for s in range(3):
                                dP[r, s] = (dH[r, 0] * S[0, s] + dH[r, 1] * S[1, s]
                                            + dH[r, 2] * S[2, s] + dS[r, s] + H[r, 0] * dS[0, s]
                                            + H[r, 1] * dS[1, s] + H[r, 2] * dS[2, s])
                        for a in range(8):
                            for r in range(3):
                                res[a, r] += (dP[r, 0] * G[p, a, 0] + dP[r, 1] * G[p, a, 1]
                                              + dP[r, 2] * G[p, a, 2])
                    _scatter(out, k, j, i, res, e)
    return out


@nb.njit(cache=True, parallel=True)
def svk_energy(u, E, lam1, mu1, G, wmu, wlam):
    """Total SVK strain energy ``Σ_e ∫ W dV`` at ``u`` (kernel energy units)."""
    nz, ny, nx = E.shape
    npts = G.shape[0]
    total = 0.0
    for k in nb.prange(nz):
        loc = np.empty((8, 3))
        H = np.empty((3, 3))
        Eg = np.empty((3, 3))
        layer = 0.0
        for j in range(ny):
            for i in range(nx):
                e = E[k, j, i]
                if e == 0.0:
                    continue
                _gather(u, k, j, i, loc)
                w = 0.0
                for p in range(npts):
                    _grad(loc, G, p, H)
                    _green(H, Eg)
                    tr = Eg[0, 0] + Eg[1, 1] + Eg[2, 2]
                    ee = 0.0
                    for r in range(3):
                        for s in range(3):
                            ee += Eg[r, s] * Eg[r, s]
                    w += mu1 * wmu[p] * ee + 0.5 * lam1 * wlam[p] * tr * tr
                layer += e * w
        total += layer
    return total


@nb.njit(cache=True, parallel=True)
def svk_sensitivity(lam, u, E, lam1, mu1, G, wmu, wlam, out):
    """``out[e] = λ_eᵀ f_e(u)``: each active voxel's SVK internal force at unit modulus,
    contracted with the adjoint field (0 where ``E == 0``).

    ``∂(λᵀ f_int(u; E))/∂E_e`` (u held fixed), since the force is linear in E; the inverse's
    gradient is ``−E_e out[e]`` for ``θ = log E``. Arguments as :func:`svk_force`; ``lam``
    like ``u``; ``out`` ``(nz, ny, nx)``, overwritten. Each voxel writes only its own entry:
    the layers run in parallel without races.
    """
    nz, ny, nx = E.shape
    npts = G.shape[0]
    for k in nb.prange(nz):
        loc = np.empty((8, 3))
        lloc = np.empty((8, 3))
        H = np.empty((3, 3))
        Eg = np.empty((3, 3))
        S = np.empty((3, 3))
        P = np.empty((3, 3))
        L = np.empty((3, 3))
        for j in range(ny):
            for i in range(nx):
                if E[k, j, i] == 0.0:
                    out[k, j, i] = 0.0
                    continue
                _gather(u, k, j, i, loc)
                _gather(lam, k, j, i, lloc)
                acc = 0.0
                for p in range(npts):
                    _grad(loc, G, p, H)
                    _green(H, Eg)
                    tr = Eg[0, 0] + Eg[1, 1] + Eg[2, 2]
                    _stress(H, Eg, 2.0 * mu1 * wmu[p], lam1 * wlam[p] * tr, S, P)
                    # λ_e · f_e = Σ_a λ_a · (P ∇N_a) = P : L with L = Σ_a λ_a ⊗ ∇N_a
                    _grad(lloc, G, p, L)
                    for r in range(3):
                        for s in range(3):
                            acc += P[r, s] * L[r, s]
                out[k, j, i] = acc
    return out


# ============================================================================ NumPy twins
def _corner(a, shape):
    nz, ny, nx = shape
    di, dj, dk = a & 1, (a >> 1) & 1, (a >> 2) & 1
    return (slice(dk, dk + nz), slice(dj, dj + ny), slice(di, di + nx))


def _element_dofs(u, shape):
    """``(nz, ny, nx, 8, 3)``: the 8 corner displacements of every voxel."""
    return np.stack([u[_corner(a, shape)] for a in range(8)], axis=-2)


def _scatter_ref(fe, shape, node_shape):
    out = np.zeros(node_shape)
    for a in range(8):
        out[_corner(a, shape)] += fe[..., a, :]
    return out


def _kinematics(ue, Gp):
    """``H = F − I`` (..., 3, 3) and ``E_GL = ½(H + Hᵀ + HᵀH)`` at one point with gradients
    ``Gp`` (8, 3)."""
    H = np.einsum("...ar,as->...rs", ue, Gp)
    Ht = np.swapaxes(H, -1, -2)
    return H, 0.5 * (H + Ht + Ht @ H)


def svk_force_ref(u, E, lam1, mu1, G, wmu, wlam):
    """NumPy twin of :func:`svk_force` (returns a new array)."""
    ue = _element_dofs(u, E.shape)
    fe = np.zeros(ue.shape)
    for p in range(G.shape[0]):
        H, Eg = _kinematics(ue, G[p])
        tr = np.trace(Eg, axis1=-2, axis2=-1)
        S = 2.0 * mu1 * wmu[p] * Eg + lam1 * wlam[p] * tr[..., None, None] * np.eye(3)
        P = S + H @ S
        fe += np.einsum("...rs,as->...ar", P, G[p])
    fe *= E[..., None, None]
    return _scatter_ref(fe, E.shape, u.shape)


def svk_tangent_ref(u, du, E, lam1, mu1, G, wmu, wlam):
    """NumPy twin of :func:`svk_tangent` (returns a new array)."""
    ue = _element_dofs(u, E.shape)
    due = _element_dofs(du, E.shape)
    fe = np.zeros(ue.shape)
    for p in range(G.shape[0]):
        H, Eg = _kinematics(ue, G[p])
        dH = np.einsum("...ar,as->...rs", due, G[p])
        FtdH = dH + np.swapaxes(H, -1, -2) @ dH
        dE = 0.5 * (FtdH + np.swapaxes(FtdH, -1, -2))
        tr = np.trace(Eg, axis1=-2, axis2=-1)[..., None, None]
        dtr = np.trace(dE, axis1=-2, axis2=-1)[..., None, None]
        S = 2.0 * mu1 * wmu[p] * Eg + lam1 * wlam[p] * tr * np.eye(3)
        dS = 2.0 * mu1 * wmu[p] * dE + lam1 * wlam[p] * dtr * np.eye(3)
        dP = dH @ S + dS + H @ dS
        fe += np.einsum("...rs,as->...ar", dP, G[p])
    fe *= E[..., None, None]
    return _scatter_ref(fe, E.shape, u.shape)


def svk_energy_ref(u, E, lam1, mu1, G, wmu, wlam):
    """NumPy twin of :func:`svk_energy`."""
    ue = _element_dofs(u, E.shape)
    W = np.zeros(E.shape)
    for p in range(G.shape[0]):
        _, Eg = _kinematics(ue, G[p])
        tr = np.trace(Eg, axis1=-2, axis2=-1)
        W += mu1 * wmu[p] * np.sum(Eg * Eg, axis=(-2, -1)) + 0.5 * lam1 * wlam[p] * tr ** 2
    return float(np.sum(E * W))


def svk_sensitivity_ref(lam, u, E, lam1, mu1, G, wmu, wlam):
    """NumPy twin of :func:`svk_sensitivity`: the unit-modulus element forces of
    :func:`svk_force_ref`, contracted with the element DOFs of ``lam`` (returns a new array)."""
    ue = _element_dofs(u, E.shape)
    le = _element_dofs(lam, E.shape)
    fe = np.zeros(ue.shape)
    for p in range(G.shape[0]):
        H, Eg = _kinematics(ue, G[p])
        tr = np.trace(Eg, axis1=-2, axis2=-1)
        S = 2.0 * mu1 * wmu[p] * Eg + lam1 * wlam[p] * tr[..., None, None] * np.eye(3)
        fe += np.einsum("...rs,as->...ar", S + H @ S, G[p])
    return np.where(E != 0.0, np.einsum("...ar,...ar->...", le, fe), 0.0)
