"""Total-Lagrangian compressible neo-Hookean hex8 on the voxel lattice (numba) and NumPy twins.

Data layout as in :mod:`voxlung.kernels.hex8` and :mod:`voxlung.kernels.svk`: nodal fields
``(nz+1, ny+1, nx+1, 3)`` with lattice components (x, y, z) last, voxel moduli ``E``
``(nz, ny, nx)`` (0 = inactive), integration points ``G`` ``(n_points, 8, 3)`` with the
weights ``wmu`` / ``wlam`` of the shear and the volumetric part (as the SVK kernels).

Energy density — the compressible neo-Hookean law with the Ciarlet–Geymonat volumetric
function (Ciarlet & Geymonat, C. R. Acad. Sci. Paris 295, 1982; Ciarlet, *Mathematical
Elasticity I*, 1988; Holzapfel, *Nonlinear Solid Mechanics*, 2000, on compressible
neo-Hookean models; Bonet & Wood's variant has ``½ λ (ln J)²`` instead), with
``F = I + H``, ``J = det F``, ``I₁ = tr FᵀF``:

    W = w_μ · ½ μ (I₁ − 3 − 2 ln J)  +  w_λ · ¼ λ (J² − 1 − 2 ln J).

It is polyconvex and ``W → ∞`` as ``J → 0⁺`` (both parts), so compression has no limit point,
and the volumetric pressure ``½ λ (J − 1/J)`` is monotone in J (no limit point in tension
either, unlike ``½ λ (ln J)²``). At small strain ``½ μ (I₁ − 3 − 2 ln J) → μ ε:ε`` and
``¼ λ (J² − 1 − 2 ln J) → ½ λ (tr ε)²``: with the shear part on the 2×2×2 Gauss points and the
volumetric part at the centre (the selective-reduced rule of
:func:`voxlung.mechanics.nonlinear.integration_rule`) the small-strain limit is the linear SRI
element, exactly as for SVK.

First Piola–Kirchhoff stress, with ``A = F⁻ᵀ = cof F / J``:

    P = μ w_μ (F − F⁻ᵀ) + ½ λ w_λ (J² − 1) F⁻ᵀ,

computed without cancellation at small strain: ``cof F = (1 + tr H) I − Hᵀ + cof H`` and
``J − 1 = tr H + tr cof H + det H`` exactly (3 × 3), so
``J (F − F⁻ᵀ) = H + Hᵀ + (J − 1) H − cof H + (tr cof H + det H) I``.
The tangent product is the exact derivative, with ``β = ½ λ w_λ (J² − 1)``:

    δP = μ w_μ δH + (μ w_μ − β) A δHᵀ A + λ w_λ J² (A : δH) A.

**J ≤ 0.** At a point with a nonzero weight where ``J ≤ 0`` (an inverted element) the law is
not defined: the energy is NaN, the voxel's force / tangent contributions and its sensitivity
are NaN. Newton's line search then rejects the trial (a non-finite residual) and the load
stepping cuts back — never a finite wrong answer. :func:`neo_min_jacobian` reports the
smallest J.

Kernels: :func:`neo_force`, :func:`neo_tangent` (``out = K_T(u) du``), :func:`neo_energy`,
:func:`neo_sensitivity` (per voxel ``λ_eᵀ f_e(u)`` at unit modulus: λ, μ ∝ E, so the internal
force is linear in E), :func:`neo_min_jacobian`; twins ``*_ref`` in vectorised NumPy (written
with ``np.linalg.det`` / ``inv``: an independent route to the same formulas). Race-free
parallelism as in hex8: element layers ``k`` of equal parity share no node.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

__all__ = ["neo_force", "neo_tangent", "neo_energy", "neo_sensitivity", "neo_min_jacobian",
           "neo_force_ref", "neo_tangent_ref", "neo_energy_ref", "neo_sensitivity_ref",
           "neo_min_jacobian_ref"]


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
def _kin(H, C, A, X):
    """``C = cof H``, ``A = F⁻ᵀ``, ``X = F − F⁻ᵀ``; returns ``(J − 1, tr cof H + det H)``."""
    for r in range(3):
        r1 = (r + 1) % 3
        r2 = (r + 2) % 3
        for s in range(3):
            s1 = (s + 1) % 3
            s2 = (s + 2) % 3
            C[r, s] = H[r1, s1] * H[r2, s2] - H[r1, s2] * H[r2, s1]
    tr = H[0, 0] + H[1, 1] + H[2, 2]
    q = C[0, 0] + C[1, 1] + C[2, 2] + H[0, 0] * C[0, 0] + H[0, 1] * C[0, 1] + H[0, 2] * C[0, 2]
    d = tr + q
    J = 1.0 + d
    for r in range(3):
        for s in range(3):
            A[r, s] = (C[r, s] - H[s, r]) / J
            X[r, s] = (H[r, s] + H[s, r] + d * H[r, s] - C[r, s]) / J
        A[r, r] += (1.0 + tr) / J
        X[r, r] += q / J
    return d, q


@nb.njit(cache=True, inline="always")
def _g(d):
    """``d − log(1 + d)`` without cancellation for small ``|d|``."""
    if abs(d) < 1e-2:
        # Σ_{n≥2} (−1)ⁿ dⁿ / n; truncation below d¹²/12 ≈ 1e-25 relative to d²/2
        acc = 0.0
        p = d * d
        sign = 1.0
        for n in range(2, 13):
            acc += sign * p / n
            p *= d
            sign = -sign
        return acc
    return d - math.log1p(d)


@nb.njit(cache=True, inline="always")
def _stress(H, cm, cl, C, A, X, P):
    """``P`` at one point (weighted moduli ``cm = μ w_μ``, ``cl = λ w_λ``); returns J − 1,
    or NaN (P untouched) where J ≤ 0."""
    d, _ = _kin(H, C, A, X)
    if not (1.0 + d > 0.0):
        return math.nan
    b = 0.5 * cl * d * (2.0 + d)
    for r in range(3):
        for s in range(3):
            P[r, s] = cm * X[r, s] + b * A[r, s]
    return d


@nb.njit(cache=True, parallel=True)
def neo_force(u, E, lam1, mu1, G, wmu, wlam, out):
    """``out = f_int(u)``: neo-Hookean internal nodal forces (kernel force units).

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
        Overwritten; the nodes of a voxel with J ≤ 0 at a weighted point get NaN.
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
            C = np.empty((3, 3))
            A = np.empty((3, 3))
            X = np.empty((3, 3))
            P = np.empty((3, 3))
            for j in range(ny):
                for i in range(nx):
                    e = E[k, j, i]
                    if e == 0.0:
                        continue
                    _gather(u, k, j, i, loc)
                    res[...] = 0.0
                    for p in range(npts):
                        cm = mu1 * wmu[p]
                        cl = lam1 * wlam[p]
                        if cm == 0.0 and cl == 0.0:
                            continue
                        _grad(loc, G, p, H)
                        d = _stress(H, cm, cl, C, A, X, P)
                        if math.isnan(d):
                            res[...] = math.nan
                            break
                        for a in range(8):
                            for r in range(3):
                                res[a, r] += (P[r, 0] * G[p, a, 0] + P[r, 1] * G[p, a, 1]
                                              + P[r, 2] * G[p, a, 2])
                    _scatter(out, k, j, i, res, e)
    return out


@nb.njit(cache=True, parallel=True)
def neo_tangent(u, du, E, lam1, mu1, G, wmu, wlam, out):
    """``out = K_T(u) du``: the neo-Hookean tangent stiffness at ``u`` applied to ``du``
    (NaN on the nodes of a voxel with J ≤ 0).

    Arguments as :func:`neo_force`, plus ``du`` shaped like ``u``.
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
            C = np.empty((3, 3))
            A = np.empty((3, 3))
            X = np.empty((3, 3))
            B = np.empty((3, 3))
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
                        cm = mu1 * wmu[p]
                        cl = lam1 * wlam[p]
                        if cm == 0.0 and cl == 0.0:
                            continue
                        _grad(loc, G, p, H)
                        _grad(dloc, G, p, dH)
                        d, _ = _kin(H, C, A, X)
                        J = 1.0 + d
                        if not (J > 0.0):
                            res[...] = math.nan
                            break
                        b = 0.5 * cl * d * (2.0 + d)
                        tAdH = 0.0
                        for r in range(3):
                            for s in range(3):
                                tAdH += A[r, s] * dH[r, s]
                        # B = δHᵀ A
                        for r in range(3):
                            for s in range(3):
                                B[r, s] = (dH[0, r] * A[0, s] + dH[1, r] * A[1, s]
                                           + dH[2, r] * A[2, s])
                        cv = cl * J * J * tAdH
                        cg = cm - b
                        for r in range(3):
                            for s in range(3):
                                dP[r, s] = (cm * dH[r, s] + cv * A[r, s]
                                            + cg * (A[r, 0] * B[0, s] + A[r, 1] * B[1, s]
                                                    + A[r, 2] * B[2, s]))
                        for a in range(8):
                            for r in range(3):
                                res[a, r] += (dP[r, 0] * G[p, a, 0] + dP[r, 1] * G[p, a, 1]
                                              + dP[r, 2] * G[p, a, 2])
                    _scatter(out, k, j, i, res, e)
    return out


@nb.njit(cache=True, parallel=True)
def neo_energy(u, E, lam1, mu1, G, wmu, wlam):
    """Total neo-Hookean strain energy ``Σ_e ∫ W dV`` at ``u`` (kernel energy units); NaN
    when J ≤ 0 at a weighted point of an active voxel."""
    nz, ny, nx = E.shape
    npts = G.shape[0]
    total = 0.0
    for k in nb.prange(nz):
        loc = np.empty((8, 3))
        H = np.empty((3, 3))
        C = np.empty((3, 3))
        A = np.empty((3, 3))
        X = np.empty((3, 3))
        layer = 0.0
        for j in range(ny):
            for i in range(nx):
                e = E[k, j, i]
                if e == 0.0:
                    continue
                _gather(u, k, j, i, loc)
                w = 0.0
                for p in range(npts):
                    cm = mu1 * wmu[p]
                    cl = lam1 * wlam[p]
                    if cm == 0.0 and cl == 0.0:
                        continue
                    _grad(loc, G, p, H)
                    d, q = _kin(H, C, A, X)
                    if not (1.0 + d > 0.0):
                        w = math.nan
                        break
                    hh = 0.0
                    for r in range(3):
                        for s in range(3):
                            hh += H[r, s] * H[r, s]
                    g = _g(d)
                    # ½ (I₁ − 3 − 2 ln J) = ½ |H|² − q + g;  ¼ (J² − 1 − 2 ln J) = ¼ d² + ½ g
                    w += cm * (0.5 * hh - q + g) + cl * (0.25 * d * d + 0.5 * g)
                layer += e * w
        total += layer
    return total


@nb.njit(cache=True, parallel=True)
def neo_sensitivity(lam, u, E, lam1, mu1, G, wmu, wlam, out):
    """``out[e] = λ_eᵀ f_e(u)``: each active voxel's neo-Hookean internal force at unit
    modulus, contracted with the adjoint field (0 where ``E == 0``, NaN where J ≤ 0).

    ``∂(λᵀ f_int(u; E))/∂E_e`` (u held fixed), since the force is linear in E. Arguments as
    :func:`neo_force`; ``lam`` like ``u``; ``out`` ``(nz, ny, nx)``, overwritten. Each voxel
    writes only its own entry: the layers run in parallel without races.
    """
    nz, ny, nx = E.shape
    npts = G.shape[0]
    for k in nb.prange(nz):
        loc = np.empty((8, 3))
        lloc = np.empty((8, 3))
        H = np.empty((3, 3))
        C = np.empty((3, 3))
        A = np.empty((3, 3))
        X = np.empty((3, 3))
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
                    cm = mu1 * wmu[p]
                    cl = lam1 * wlam[p]
                    if cm == 0.0 and cl == 0.0:
                        continue
                    _grad(loc, G, p, H)
                    d = _stress(H, cm, cl, C, A, X, P)
                    if math.isnan(d):
                        acc = math.nan
                        break
                    _grad(lloc, G, p, L)  # λ_e · f_e = P : Σ_a λ_a ⊗ ∇N_a
                    for r in range(3):
                        for s in range(3):
                            acc += P[r, s] * L[r, s]
                out[k, j, i] = acc
    return out


@nb.njit(cache=True, parallel=True)
def neo_min_jacobian(u, E, G, wmu, wlam):
    """The smallest ``J = det F`` over the weighted points of the active voxels (``inf``
    without active voxels): ``≤ 0`` means an inverted element, where the law is undefined."""
    nz, ny, nx = E.shape
    npts = G.shape[0]
    per = np.full(nz, np.inf)
    for k in nb.prange(nz):
        loc = np.empty((8, 3))
        H = np.empty((3, 3))
        C = np.empty((3, 3))
        A = np.empty((3, 3))
        X = np.empty((3, 3))
        m = np.inf
        for j in range(ny):
            for i in range(nx):
                if E[k, j, i] == 0.0:
                    continue
                _gather(u, k, j, i, loc)
                for p in range(npts):
                    if wmu[p] == 0.0 and wlam[p] == 0.0:
                        continue
                    _grad(loc, G, p, H)
                    d, _ = _kin(H, C, A, X)
                    m = min(m, 1.0 + d)
        per[k] = m
    return per.min() if nz > 0 else np.inf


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


def _points(G, wmu, wlam):
    """The points with a nonzero weight."""
    return [p for p in range(G.shape[0]) if wmu[p] != 0.0 or wlam[p] != 0.0]


def _deformation(ue, Gp):
    """``F`` (..., 3, 3), ``J`` (...) and ``F⁻ᵀ`` (NaN where J ≤ 0) at one point."""
    F = np.eye(3) + np.einsum("...ar,as->...rs", ue, Gp)
    J = np.linalg.det(F)
    bad = ~(J > 0.0)
    Fs = np.where(bad[..., None, None], np.eye(3), F)
    A = np.swapaxes(np.linalg.inv(Fs), -1, -2)
    A[bad] = np.nan
    return F, np.where(bad, np.nan, J), A


def _piola(ue, Gp, cm, cl):
    F, J, A = _deformation(ue, Gp)
    return F, J, A, cm * (F - A) + 0.5 * cl * (J * J - 1.0)[..., None, None] * A


def neo_force_ref(u, E, lam1, mu1, G, wmu, wlam):
    """NumPy twin of :func:`neo_force` (returns a new array)."""
    ue = _element_dofs(u, E.shape)
    fe = np.zeros(ue.shape)
    for p in _points(G, wmu, wlam):
        P = _piola(ue, G[p], mu1 * wmu[p], lam1 * wlam[p])[3]
        fe += np.einsum("...rs,as->...ar", P, G[p])
    fe *= E[..., None, None]
    fe[E == 0.0] = 0.0
    return _scatter_ref(fe, E.shape, u.shape)


def neo_tangent_ref(u, du, E, lam1, mu1, G, wmu, wlam):
    """NumPy twin of :func:`neo_tangent` (returns a new array)."""
    ue = _element_dofs(u, E.shape)
    due = _element_dofs(du, E.shape)
    fe = np.zeros(ue.shape)
    for p in _points(G, wmu, wlam):
        cm, cl = mu1 * wmu[p], lam1 * wlam[p]
        _, J, A = _deformation(ue, G[p])
        dH = np.einsum("...ar,as->...rs", due, G[p])
        b = (0.5 * cl * (J * J - 1.0))[..., None, None]
        AdH = np.einsum("...rs,...rs->...", A, dH)[..., None, None]
        dP = (cm * dH + (cm - b) * (A @ np.swapaxes(dH, -1, -2) @ A)
              + cl * (J * J)[..., None, None] * AdH * A)
        fe += np.einsum("...rs,as->...ar", dP, G[p])
    fe *= E[..., None, None]
    fe[E == 0.0] = 0.0
    return _scatter_ref(fe, E.shape, u.shape)


def neo_energy_ref(u, E, lam1, mu1, G, wmu, wlam):
    """NumPy twin of :func:`neo_energy`."""
    ue = _element_dofs(u, E.shape)
    W = np.zeros(E.shape)
    for p in _points(G, wmu, wlam):
        F, J, _ = _deformation(ue, G[p])
        lnJ = np.log(J)
        I1 = np.sum(F * F, axis=(-2, -1))
        W += (0.5 * mu1 * wmu[p] * (I1 - 3.0 - 2.0 * lnJ)
              + 0.25 * lam1 * wlam[p] * (J * J - 1.0 - 2.0 * lnJ))
    return float(np.sum(np.where(E != 0.0, E * W, 0.0)))


def neo_sensitivity_ref(lam, u, E, lam1, mu1, G, wmu, wlam):
    """NumPy twin of :func:`neo_sensitivity`: the unit-modulus element forces of
    :func:`neo_force_ref`, contracted with the element DOFs of ``lam`` (returns a new array)."""
    ue = _element_dofs(u, E.shape)
    le = _element_dofs(lam, E.shape)
    fe = np.zeros(ue.shape)
    for p in _points(G, wmu, wlam):
        P = _piola(ue, G[p], mu1 * wmu[p], lam1 * wlam[p])[3]
        fe += np.einsum("...rs,as->...ar", P, G[p])
    return np.where(E != 0.0, np.einsum("...ar,...ar->...", le, fe), 0.0)


def neo_min_jacobian_ref(u, E, G, wmu, wlam):
    """NumPy twin of :func:`neo_min_jacobian`."""
    ue = _element_dofs(u, E.shape)
    m = np.inf
    for p in _points(G, wmu, wlam):
        F = np.eye(3) + np.einsum("...ar,as->...rs", ue, G[p])
        J = np.linalg.det(F)[E != 0.0]
        if J.size:
            m = min(m, float(J.min()))
    return m
