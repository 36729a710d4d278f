"""One pyramid level of the variational optical flow (private; see :func:`voxlung.register`).

Model (per level, lattice frame, mm). With ``F`` the fixed image, ``M`` the moving one and
``u`` the flow (``M(x + u(x)) ≈ F(x)``), each *warp* linearises brightness constancy by a
first-order Taylor expansion around the current flow ``u₀``:

    ρ(u) = M(x + u₀) − F(x) + g·(u − u₀),   g = ½ (∇F + ∇(M∘(x + u₀)))

and minimises

    E(u) = Σ_x ψ(ρ(u)²) + α Σ_edges s_e φ(|∇u|²) |u_a − u_b|² / h_e²

``ψ, φ`` are the identity (Horn–Schunck, ``model="quadratic"``) or Charbonnier penalties
(``model="tv"``: robust L1 data term and TV smoothness, solved by lagged weights).
``s_e = 1`` inside one compartment and ``slide`` across the mask boundary, so that the lung
and its surroundings are smoothed separately and may slide along each other.
The inner solver is red-black SOR with a coupled 3 × 3 point update (numba).

Mass-preserving data term (``mass_preserving=True``): for density images (HU + 1000) the
warped moving image is multiplied by the Jacobian determinant of the current map (lagged),
``ρ_M(x + u) · det(I + ∇u) ≈ ρ_F(x)``, so that parenchyma that gets darker as it inflates
still matches.
"""

from __future__ import annotations

import numba
import numpy as np

from voxlung.grid import VoxelGrid
from voxlung.kernels import registration as _k

#: below this many voxels a level runs the single-threaded SOR kernel (a half-sweep is then
#: shorter than waking the thread team, especially on a loaded machine)
PARALLEL_MIN_VOXELS = 1 << 15


def solve_level(F: np.ndarray, M: np.ndarray, grid: VoxelGrid, u: np.ndarray,
                labels: np.ndarray, *, alpha: float, warps: int, iterations: int,
                model: str = "quadratic", slide: float = 1.0, omega: float = 1.8,
                mass_preserving: bool = False, eps_data: float = 0.02,
                eps_smooth: float = 0.05, lag_every: int = 10) -> np.ndarray:
    """Refine flow ``u`` (``grid.shape + (3,)``, mm, lattice frame) on one level, in place.

    Parameters
    ----------
    F, M : ndarray, ``grid.shape``
        Normalised fixed and moving images (same dtype as ``u``).
    alpha : float
        Smoothness weight α (image units², independent of spacing because gradients are
        per mm and the flow is in mm).
    warps, iterations : int
        Outer linearisations and red-black SOR sweeps per linearisation.
    model : {"quadratic", "tv"}
    slide : float in [0, 1]
        Coupling across a label boundary (0 = free sliding).
    omega : float in (0, 2)
        SOR relaxation factor.
    mass_preserving : bool
        Multiply the warped moving image by ``det(I + ∇u)`` (lagged).
    eps_data, eps_smooth : float
        Charbonnier ε of the robust data term (image units) and of TV (strain), ``model="tv"``.
    lag_every : int
        Sweeps between updates of the lagged robust weights (``model="tv"``).
    """
    if model not in ("quadratic", "tv"):
        raise ValueError(f"model must be 'quadratic' or 'tv', got {model!r}")
    dtype = F.dtype
    sx, sy, sz = (float(s) for s in grid.spacing)
    Mw = np.empty_like(F)
    b = np.empty_like(F)
    valid = np.empty(F.shape, dtype=np.uint8)
    g = np.empty(F.shape + (3,), dtype=dtype)
    wd = np.empty_like(F)
    tv = model == "tv"
    diff = np.empty_like(F) if tv else np.ones((1, 1, 1), dtype=dtype)
    ax, ay, az = (alpha / sx**2, alpha / sy**2, alpha / sz**2)
    threads = numba.get_num_threads()
    if F.size < PARALLEL_MIN_VOXELS:
        numba.set_num_threads(1)
    try:
        for _ in range(warps):
            _k.warp_trilinear(M, u, sx, sy, sz, Mw, valid)
            if mass_preserving:
                _k.jacobian_det(u, sx, sy, sz, b)
                np.clip(b, 0.25, 4.0, out=b)
                Mw *= b
            _k.data_terms(F, Mw, valid, u, sx, sy, sz, g, b)
            if not tv:
                np.copyto(wd, valid, casting="unsafe")
                _k.sor_flow(u, g, b, wd, labels, diff, False, ax, ay, az, slide, omega,
                            iterations)
                continue
            done = 0
            while done < iterations:
                n = min(lag_every, iterations - done)
                _k.robust_data_weights(g, b, u, valid, eps_data, wd)
                _k.tv_diffusivity(u, sx, sy, sz, eps_smooth, diff)
                _k.sor_flow(u, g, b, wd, labels, diff, True, ax, ay, az, slide, omega, n)
                done += n
    finally:
        numba.set_num_threads(threads)
    return u
