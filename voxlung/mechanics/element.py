"""The trilinear hexahedron (Q1, hex8) on one voxel — readable NumPy reference.

Every active voxel is a box element of size ``(hx, hy, hz)`` with 8 nodes at its
corners and 24 degrees of freedom. Local node ``a = di + 2 dj + 4 dk`` sits at
corner offset ``(di, dj, dk)`` ∈ {0, 1}³ (x fastest); DOF ``3 a + c`` is the
displacement component ``c`` ∈ (x, y, z) of node ``a``, along the lattice axes.

Small-strain isotropic elasticity with Lamé parameters
``λ = E ν / ((1 + ν)(1 − 2ν))`` and ``μ = E / (2 (1 + ν))``::

    K_e = ∫ Bᵀ D B dV = μ K_μ + λ K_λ,
    K_μ = ∫ Bᵀ diag(2, 2, 2, 1, 1, 1) B dV     (2×2×2 Gauss points)
    K_λ = ∫ Bᵀ m mᵀ B dV,  m = (1, 1, 1, 0, 0, 0)

Selective-reduced integration (SRI) evaluates the volumetric part ``K_λ`` at
the element centre only (one point), which removes volumetric locking as
ν → 0.5; on box elements it coincides with the mean-dilatation B-bar method.
The deviatoric part keeps full integration, so no hourglass modes appear.

Because E is one number per voxel and ν one number per problem, the element
matrix is ``E_e · K_ref(spacing, ν)`` with ``K_ref`` computed once.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

__all__ = ["lame", "node_offsets", "hex8_matrices", "reference_stiffness", "modal_stiffness",
           "hadamard8", "element_B"]

GAUSS = 1.0 / np.sqrt(3.0)


def lame(E, nu):
    """Lamé parameters ``(λ, μ)`` from Young's modulus ``E`` and Poisson's ratio ``ν``.

    Units follow ``E`` (e.g. Pa in, Pa out).
    """
    E = np.asarray(E, dtype=np.float64)
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    mu = E / (2.0 * (1.0 + nu))
    return lam, mu


def node_offsets() -> np.ndarray:
    """Corner offsets ``(di, dj, dk)`` of the 8 local nodes, shape (8, 3), x fastest."""
    a = np.arange(8)
    return np.stack([a & 1, (a >> 1) & 1, (a >> 2) & 1], axis=1)


def shape_gradients(xi: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Physical gradients ∂N_a/∂x_d at local point ``xi`` ∈ [-1, 1]³: shape (8, 3)."""
    s = 2.0 * node_offsets() - 1.0  # corner signs
    one = 1.0 + s * xi  # (8, 3)
    g = np.empty((8, 3))
    g[:, 0] = s[:, 0] * one[:, 1] * one[:, 2] / 8.0 * (2.0 / h[0])
    g[:, 1] = one[:, 0] * s[:, 1] * one[:, 2] / 8.0 * (2.0 / h[1])
    g[:, 2] = one[:, 0] * one[:, 1] * s[:, 2] / 8.0 * (2.0 / h[2])
    return g


def element_B(xi, spacing) -> np.ndarray:
    """Strain-displacement matrix B (6 × 24), Voigt order (xx, yy, zz, yz, xz, xy), engineering
    shear strains, at local point ``xi`` of a box element with ``spacing`` (hx, hy, hz)."""
    g = shape_gradients(np.asarray(xi, dtype=np.float64), np.asarray(spacing, dtype=np.float64))
    B = np.zeros((6, 24))
    for a in range(8):
        gx, gy, gz = g[a]
        B[0, 3 * a + 0] = gx
        B[1, 3 * a + 1] = gy
        B[2, 3 * a + 2] = gz
        B[3, 3 * a + 1], B[3, 3 * a + 2] = gz, gy
        B[4, 3 * a + 0], B[4, 3 * a + 2] = gz, gx
        B[5, 3 * a + 0], B[5, 3 * a + 1] = gy, gx
    return B


@lru_cache(maxsize=64)
def _hex8_matrices_cached(hx: float, hy: float, hz: float, integration: str):
    h = np.array([hx, hy, hz])
    vol = hx * hy * hz
    Dmu = np.diag([2.0, 2.0, 2.0, 1.0, 1.0, 1.0])
    m = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    Kmu = np.zeros((24, 24))
    Klam = np.zeros((24, 24))
    for p in node_offsets():
        xi = (2.0 * p - 1.0) * GAUSS
        B = element_B(xi, h)
        Kmu += B.T @ Dmu @ B * (vol / 8.0)
        if integration == "full":
            Bm = m @ B
            Klam += np.outer(Bm, Bm) * (vol / 8.0)
    if integration == "sri":
        Bm = m @ element_B(np.zeros(3), h)
        Klam = np.outer(Bm, Bm) * vol
    Kmu.setflags(write=False)
    Klam.setflags(write=False)
    return Kmu, Klam


def hex8_matrices(spacing, *, integration: str = "sri") -> tuple[np.ndarray, np.ndarray]:
    """The two parts ``(K_μ, K_λ)`` of the hex8 stiffness for unit Lamé parameters.

    Parameters
    ----------
    spacing : array_like, shape (3,)
        Element size ``(hx, hy, hz)`` in the kernel length unit.
    integration : {"sri", "full"}
        ``"sri"``: one-point volumetric part (locking-free; default).
        ``"full"``: 2×2×2 Gauss for both parts (locks as ν → 0.5; kept for tests).

    Returns
    -------
    K_mu, K_lam : ndarray, shape (24, 24)
        ``K_e = μ K_mu + λ K_lam``.
    """
    if integration not in ("sri", "full"):
        raise ValueError(f"integration must be 'sri' or 'full', got {integration!r}")
    hx, hy, hz = (float(v) for v in np.asarray(spacing, dtype=np.float64).reshape(3))
    return _hex8_matrices_cached(hx, hy, hz, integration)


def reference_stiffness(spacing, nu: float, *, integration: str = "sri") -> np.ndarray:
    """``K_ref``: hex8 stiffness (24 × 24) of a box element for E = 1.

    The element stiffness of voxel e is ``E_e · K_ref``; units are those of
    ``E · length`` (force per length).
    """
    check_nu(nu)
    Kmu, Klam = hex8_matrices(spacing, integration=integration)
    lam, mu = lame(1.0, nu)
    return mu * Kmu + lam * Klam


def check_nu(nu: float) -> None:
    if not np.isfinite(nu) or not (-1.0 < nu < 0.5):
        raise ValueError(f"Poisson's ratio nu={nu} is outside (-1, 0.5); an isotropic solid "
                         "needs -1 < nu < 0.5 (use nu <= 0.499 for near-incompressible tissue)")


def hadamard8() -> np.ndarray:
    """Monomial-at-node matrix H (8 × 8): ``H[m, a]`` is the monomial ``m`` at node ``a``.

    Monomial ``m = b0 + 2 b1 + 4 b2`` is ``ξ^b0 η^b1 ζ^b2`` (local coordinates ±1 at
    the corners). A trilinear field with nodal values ``u`` has monomial
    coefficients ``H u / 8``; ``H Hᵀ = 8 I``.
    """
    off = node_offsets()
    H = np.ones((8, 8))
    for m in range(8):
        for bit in range(3):
            if (m >> bit) & 1:
                H[m] *= 2.0 * off[:, bit] - 1.0
    return H


def modal_stiffness(K: np.ndarray, *, drop: float = 1e-13):
    """The element stiffness in the monomial (modal) basis, as a sparse triplet.

    With ``T = H ⊗ I₃`` (DOF ``3 m + c``), ``K = Tᵀ K_c T / 64`` where
    ``K_c = T K Tᵀ``. For box elements ``K_c`` is very sparse (monomial
    derivatives are orthogonal under the symmetric quadrature), so the kernel
    applies ``K`` as a Walsh–Hadamard butterfly, ``nnz(K_c)`` multiply-adds and
    the transposed butterfly instead of 576 dense multiply-adds.

    Returns
    -------
    rows, cols : ndarray of int32
    vals : ndarray of float64
        Nonzeros of ``K_c / 64``.
    """
    T = np.kron(hadamard8(), np.eye(3))
    Kc = T @ K @ T.T / 64.0
    scale = np.abs(Kc).max()
    rows, cols = np.nonzero(np.abs(Kc) > drop * scale)
    return rows.astype(np.int32), cols.astype(np.int32), Kc[rows, cols].copy()
