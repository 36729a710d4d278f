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

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from voxlung.grid import VoxelGrid
from voxlung.kernels import registration as _k
from voxlung.threads import serial_below

#: below this many voxels a level runs the single-threaded SOR kernel (a half-sweep is then
#: shorter than waking the thread team, the more so when other work holds the cores)
PARALLEL_MIN_VOXELS = 1 << 15


#: a density window this wide (σ in voxels on every axis) is smoothed on the lattice
#: block-averaged by 2 (:func:`_gaussian_half`)
HALF_GRID_SIGMA_VOX = 4.0


def _gaussian_half(arrays, sigma_vox) -> tuple[np.ndarray, ...]:
    """``gaussian_filter(a, sigma_vox, mode="nearest")`` for each of a few same-shape arrays,
    computed on their 2×2×2 block means with σ / 2 and interpolated back trilinearly at the
    fine voxel centres (clamped at the border). For σ ≥ 4 voxels the box adds 1/3 voxel² to
    σ² ≥ 16, so the result stays close to the direct filter (least so at the corners), and
    as numerator and denominator of :func:`local_density_ratio` share the difference, the
    registration errors on the evaluation set (``benchmarks/registration_eval.py``) do not
    change; the filters run on an eighth of the voxels."""
    return tuple(_gaussian_half_one(a, sigma_vox) for a in arrays)


def _gaussian_half_one(a: np.ndarray, sigma_vox) -> np.ndarray:
    """:func:`_gaussian_half` of one array (one at a time, so that the temporaries of only
    one array and its result are alive, not those of all three stacked)."""
    shape = a.shape
    st = a[..., None]
    pad = [(0, n % 2) for n in shape] + [(0, 0)]
    if any(p[1] for p in pad):
        st = np.pad(st, pad, mode="edge")
    nz, ny, nx = (n // 2 for n in st.shape[:3])
    c = st.reshape(nz, 2, ny, 2, nx, 2, 1).mean(axis=(1, 3, 5)).astype(a.dtype)
    del st
    half = np.asarray(sigma_vox, dtype=np.float64) / 2.0
    c[..., 0] = ndimage.gaussian_filter(c[..., 0], half, mode="nearest")
    zc, yc, xc = (np.arange(n, dtype=np.float64) / 2.0 - 0.25 for n in shape)
    out = np.empty(shape + (1,), dtype=a.dtype)
    _k.resample_separable(np.ascontiguousarray(c), zc, yc, xc, out)
    return out[..., 0]


def local_density_ratio(F: np.ndarray, Mw: np.ndarray, valid: np.ndarray, region: np.ndarray,
                        grid: VoxelGrid, *, sigma_mm: float = 12.0,
                        lo: float = 0.02, hi: float = 0.6, clip: float = 2.0) -> np.ndarray:
    """Smooth multiplicative correction ``c`` with ``c · Mw ≈ F`` in ``region`` (1 elsewhere).

    ``c = G_σ * (F w) / G_σ * (Mw w)``, ``w`` = valid parenchyma-range voxels of both images
    (``lo < F, Mw < hi`` on the density scale of :func:`normalize_intensities` "hu": air 0,
    water 1), so vessels, airway lumen and chest wall do not bias the local means. For lung
    that inflates, ``HU + 1000`` scales with ``1/J`` and ``c`` estimates that smooth ``J``
    from the images themselves (no feedback from the flow's own Jacobian, which is what made
    the lagged mass-preserving term fold). Clipped to ``[1/clip, clip]``.
    """
    sig = sigma_mm / grid.spacing_zyx
    w = (region & (valid > 0) & (F > lo) & (F < hi) & (Mw > lo) & (Mw < hi)).astype(F.dtype)
    if np.all(sig >= HALF_GRID_SIGMA_VOX) and min(F.shape) >= 8:
        # one product at a time: each is freed once filtered
        num = _gaussian_half_one(F * w, sig)
        den = _gaussian_half_one(Mw * w, sig)
        cnt = _gaussian_half_one(w, sig)
    else:
        num = ndimage.gaussian_filter(F * w, sig, mode="nearest")
        den = ndimage.gaussian_filter(Mw * w, sig, mode="nearest")
        cnt = ndimage.gaussian_filter(w, sig, mode="nearest")
    ok = (cnt > 0.05) & (den > 1e-6)
    del cnt
    c = np.ones(F.shape, dtype=F.dtype)  # in place from here: no full-size temporaries
    np.divide(num, den, out=c, where=ok)
    del num, den, ok
    np.clip(c, 1.0 / clip, clip, out=c)
    c[~region] = 1.0
    return c


def compartment_edge(labels: np.ndarray) -> np.ndarray:
    """Bool ``labels.shape``: voxels with a face neighbour (6-connectivity) of another label,
    on both sides of every compartment boundary; all False for a single label."""
    L = np.asarray(labels)
    edge = np.zeros(L.shape, bool)
    for a in range(L.ndim):
        lo = [slice(None)] * L.ndim
        hi = [slice(None)] * L.ndim
        lo[a], hi[a] = slice(0, -1), slice(1, None)
        d = L[tuple(lo)] != L[tuple(hi)]
        edge[tuple(lo)] |= d
        edge[tuple(hi)] |= d
    return edge


def dilate_labels(labels: np.ndarray, voxels: int) -> tuple[np.ndarray, np.ndarray]:
    """Grow compartment 1 of a 0/1 label volume by ``voxels`` face-neighbour steps.

    Returns ``(labels', ring)``: the grown labels (uint8) and the bool ring that changed
    from 0 to 1. A user's segmentation misses lung at its edge (on the evaluation set part
    of the lung's outer layer lies outside the mask), so the lung's outer layer sat on
    the sliding boundary, where the data term is weakened; grown by one voxel, that layer
    is inside the lung compartment and the ring absorbs the segmentation error.
    """
    lab = np.asarray(labels) > 0
    if voxels <= 0 or not lab.any() or lab.all():
        return np.asarray(labels, np.uint8), np.zeros(lab.shape, bool)
    grown = ndimage.binary_dilation(lab, iterations=int(voxels))
    return grown.astype(np.uint8), grown & ~lab


def solve_level(F: np.ndarray, M: np.ndarray, grid: VoxelGrid, u: np.ndarray,
                labels: np.ndarray, *, alpha: float, warps: int, iterations: int,
                model: str = "quadratic", slide: float = 1.0, omega: float = 1.8,
                mass_preserving: bool = False, eps_data: float = 0.02,
                eps_smooth: float = 0.05, lag_every: int = 10, density: str = "none",
                density_sigma_mm: float = 12.0, median: bool = False,
                data_norm: float = 0.0, region: np.ndarray | None = None,
                median_every_warp: bool = True, edge_data: float = 1.0,
                ring: np.ndarray | None = None, ring_data: float = 0.0,
                ring_eps: float = 0.0) -> np.ndarray:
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
    density : {"none", "local"}
        ``"local"``: before each linearisation the warped moving image is multiplied, inside
        ``region``, by the smooth local density ratio of :func:`local_density_ratio`.
    density_sigma_mm : float
        Its Gaussian window σ, mm.
    median : bool
        Replace the flow by its compartment-wise 3³ median
        (:func:`voxlung.kernels.registration.median_flow`), the outlier guard: after every
        warp (``median_every_warp``) or after the last warp of the level only.
    data_norm : float
        ζ (mm⁻¹) > 0 normalises the data term, weight ``ζ² / (|g|² + ζ²)``: strong edges
        (pleura, vessel walls) stop dominating the parenchyma's texture (demons-like).
    region : bool ndarray, optional
        Where the density ratio applies (the lungs); default ``labels == 1`` if any, else
        everywhere.
    edge_data : float in [0, 1]
        Weight of the data term in the compartment-boundary layer
        (:func:`compartment_edge`: the voxels with a face neighbour of the other label).
        Their trilinear samples mix the two sides of a sliding interface (and the mask's
        segmentation error lives there), so with ``edge_data < 1`` the smoothness inside
        each compartment carries more of their flow. 1 = no change; no effect without
        labels.
    ring : bool ndarray, optional
        Voxels whose data term is weighted by ``ring_data`` instead (the ring a mask was
        dilated by, :func:`dilate_labels`: they smooth with the lung but their samples are
        mostly chest wall, whose texture must not drag the lung along).
    ring_data : float in [0, 1]
        Data weight in ``ring``.
    ring_eps : float
        > 0: the ring's data weight is also multiplied by ``ε² / (ρ² + ε²)``, ``ρ = Mw − F``
        the residual of the current warp (image units; Geman–McClure-type weight, lagged
        once per warp): chest-wall texture that does not move with the lung (a rigid wall
        the lung slides along) stops pulling the lung, while the pleural edge, which moves
        with the lung, keeps its pull. 0 = off.
    """
    if model not in ("quadratic", "tv"):
        raise ValueError(f"model must be 'quadratic' or 'tv', got {model!r}")
    if density not in ("none", "local"):
        raise ValueError(f"density must be 'none' or 'local', got {density!r}")
    F = np.ascontiguousarray(F)  # (a no-op for the pyramid's levels) flat views below
    dtype = F.dtype
    sx, sy, sz = (float(s) for s in grid.spacing)
    tv = model == "tv"
    work = _Work.allocate(F, u, tv=tv, median=median)
    ax, ay, az = (alpha / sx**2, alpha / sy**2, alpha / sz**2)
    if region is None:
        region = labels > 0 if labels.any() else np.ones(F.shape, bool)
    layer_w = layer_data_weight(labels, edge_data, ring, ring_data, dtype)
    # the ring's flat indices: its robust weight reads only those voxels (no full-size
    # residual temporary)
    ring_w = (np.flatnonzero(ring) if (ring is not None and ring.any() and ring_eps > 0
                                       and not tv) else None)
    e2 = dtype.type(ring_eps * ring_eps)
    with serial_below(F.size, PARALLEL_MIN_VOXELS):
        for w in range(warps):
            _warp_moving(F, M, u, grid, work, mass_preserving=mass_preserving,
                         density=density, region=region, density_sigma_mm=density_sigma_mm)
            _k.data_terms(F, work.Mw, work.valid, u, sx, sy, sz, work.g, work.b)
            if not tv:
                _quadratic_data_weight(F, work, data_norm, layer_w, ring_w, e2)
                _k.sor_flow(u, work.g, work.b, work.wd, labels, work.diff, False, ax, ay, az,
                            slide, omega, iterations)
            else:
                done = 0
                while done < iterations:
                    n = min(lag_every, iterations - done)
                    _k.robust_data_weights(work.g, work.b, u, work.valid, eps_data, work.wd)
                    if layer_w is not None:
                        work.wd *= layer_w
                    _k.tv_diffusivity(u, sx, sy, sz, eps_smooth, work.diff)
                    _k.sor_flow(u, work.g, work.b, work.wd, labels, work.diff, True, ax, ay, az,
                                slide, omega, n)
                    done += n
            if median and (median_every_warp or w == warps - 1):
                _k.median_flow(u, labels, work.med)
                u[...] = work.med
    return u


@dataclass
class _Work:
    """The arrays one level's warps write into (``F.shape``, the dtype of ``F``): the warped
    moving image ``Mw``, its in-image map ``valid``, the data term's gradient ``g`` and
    right-hand side ``b``, the data weight ``wd``, TV's diffusivity ``diff`` (a 1³ dummy
    for the quadratic model) and the median's output ``med``."""

    Mw: np.ndarray
    b: np.ndarray
    valid: np.ndarray
    g: np.ndarray
    wd: np.ndarray
    diff: np.ndarray
    med: np.ndarray | None

    @classmethod
    def allocate(cls, F: np.ndarray, u: np.ndarray, *, tv: bool, median: bool) -> _Work:
        dtype = F.dtype
        return cls(Mw=np.empty_like(F), b=np.empty_like(F),
                   valid=np.empty(F.shape, dtype=np.uint8),
                   g=np.empty(F.shape + (3,), dtype=dtype), wd=np.empty_like(F),
                   diff=np.empty_like(F) if tv else np.ones((1, 1, 1), dtype=dtype),
                   med=np.empty_like(u) if median else None)


def layer_data_weight(labels: np.ndarray, edge_data: float, ring: np.ndarray | None,
                      ring_data: float, dtype) -> np.ndarray | None:
    """The fixed part of the data weight, ``labels.shape``: ``edge_data`` in the
    compartment-boundary layer (:func:`compartment_edge`), ``ring_data`` in ``ring``, 1
    elsewhere; None where it is 1 everywhere (``edge_data == 1`` or no boundary, no ring).

    Raises
    ------
    ValueError
        ``edge_data`` or (with a ring) ``ring_data`` outside [0, 1].
    """
    dtype = np.dtype(dtype)
    weight = None
    if edge_data != 1.0:
        if not 0.0 <= edge_data <= 1.0:
            raise ValueError(f"edge_data must lie in [0, 1], got {edge_data}")
        edge = compartment_edge(labels)
        if edge.any():
            weight = np.where(edge, dtype.type(edge_data), dtype.type(1.0)).astype(dtype)
    if ring is not None and ring.any():
        if not 0.0 <= ring_data <= 1.0:
            raise ValueError(f"ring_data must lie in [0, 1], got {ring_data}")
        if weight is None:
            weight = np.ones(labels.shape, dtype=dtype)
        weight[ring] = dtype.type(ring_data)
    return weight


def _warp_moving(F, M, u, grid: VoxelGrid, work: _Work, *, mass_preserving: bool,
                 density: str, region: np.ndarray, density_sigma_mm: float) -> None:
    """``work.Mw = M(x + u)`` (and ``work.valid``), times ``det(I + ∇u)`` with
    ``mass_preserving`` (lagged, clipped to [0.25, 4]) and the local density ratio with
    ``density="local"``."""
    sx, sy, sz = (float(s) for s in grid.spacing)
    _k.warp_trilinear(M, u, sx, sy, sz, work.Mw, work.valid)
    if mass_preserving:
        _k.jacobian_det(u, sx, sy, sz, work.b)
        np.clip(work.b, 0.25, 4.0, out=work.b)
        work.Mw *= work.b
    if density == "local":
        work.Mw *= local_density_ratio(F, work.Mw, work.valid, region, grid,
                                       sigma_mm=density_sigma_mm)


def _quadratic_data_weight(F, work: _Work, data_norm: float, layer_w, ring_w, e2) -> None:
    """``work.wd`` of the quadratic model for this warp: the in-image map, times
    ``ζ² / (|g|² + ζ²)`` (``data_norm`` ζ > 0), times ``layer_w``, times the ring's robust
    weight ``ε² / (ρ² + ε²)`` at the flat indices ``ring_w`` (``e2`` = ε²)."""
    wd = work.wd
    np.copyto(wd, work.valid, casting="unsafe")
    if data_norm > 0:  # wd *= ζ² / (|∇M|² + ζ²), one temporary
        z2 = wd.dtype.type(data_norm * data_norm)
        t = np.einsum("...i,...i->...", work.g, work.g)
        t += z2
        np.divide(z2, t, out=t)
        wd *= t
        del t
    if layer_w is not None:
        wd *= layer_w
    if ring_w is not None:
        rr = work.Mw.reshape(-1)[ring_w] - F.reshape(-1)[ring_w]
        wdf = wd.reshape(-1)
        wdf[ring_w] *= e2 / (rr * rr + e2)
