"""How good is a displacement field? Landmarks, inverse consistency, Jacobian, residual, τ.

All fields follow DESIGN §2: ``u`` on the fixed grid, ``grid.shape + (3,)``, mm, LPS, mapping
a fixed point ``X`` to ``X + u(X)`` in the moving image. Points are ``(N, 3)`` LPS mm.
Directions are reported as LR (x), AP (y) and SI (z).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid, sample_field
from voxlung.lattice import jacobian_determinant

__all__ = ["sample_field", "landmark_error", "jacobian_determinant", "jacobian_stats",
           "inverse_consistency", "residual_stats", "noise_sigma", "confidence_map",
           "endpoint_error", "mask_disagreement"]

_DIRS = ("LR", "AP", "SI")


def _lattice(u: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """Field components along the lattice axes (a view when the direction is the identity)."""
    if np.allclose(grid.direction, np.eye(3)):
        return u
    return grid.vector_to_lattice(u).astype(u.dtype)


def _stats(e: np.ndarray) -> dict:
    e = np.asarray(e, dtype=np.float64)
    if e.size == 0:
        return {"mean": float("nan"), "sd": float("nan"), "p95": float("nan"),
                "max": float("nan")}
    return {"mean": float(e.mean()), "sd": float(e.std()), "p95": float(np.percentile(e, 95)),
            "max": float(e.max())}


def landmark_error(u: np.ndarray, grid: VoxelGrid, fixed_points, moving_points, *,
                   snap: bool = False) -> dict:
    """Target registration error of landmark pairs.

    Parameters
    ----------
    u : ndarray, ``grid.shape + (3,)``, mm, LPS
    fixed_points, moving_points : array_like, (N, 3), LPS mm
        Corresponding points in the fixed and the moving image.
    snap : bool
        ``False`` (unsnapped): ``u`` is interpolated at the exact fixed points.
        ``True`` (snapped, the DIR-Lab habit): fixed points are moved to their nearest voxel
        centre, ``u`` is read there, and the predicted moving point is rounded to the nearest
        voxel centre before comparing.

    Raises
    ------
    InputError
        Point sets of different sizes, or non-finite points (with the row).

    Returns
    -------
    dict with ``n``, ``snapped``, ``magnitude`` (mean, sd, p95, max in mm), ``per_direction``
    (mean ± sd of the absolute LR/AP/SI error), ``before`` (the same for ``u = 0``).
    """
    X = np.asarray(fixed_points, dtype=np.float64).reshape(-1, 3)
    Y = np.asarray(moving_points, dtype=np.float64).reshape(-1, 3)
    if X.shape != Y.shape:
        raise InputError(f"fixed and moving landmarks differ in number: {X.shape} vs {Y.shape}")
    for name, P in (("fixed", X), ("moving", Y)):
        bad = ~np.all(np.isfinite(P), axis=1)
        if bad.any():
            row = int(np.argmax(bad))
            raise InputError(f"{name} landmarks: {int(bad.sum())} are not finite (first: row "
                             f"{row + 1}, {P[row].tolist()}); every statistic would be NaN")
    if snap:
        X = grid.world_from_index(np.round(grid.index_from_world(X)))
    pred = X + sample_field(u, grid, X)
    if snap:
        pred = grid.world_from_index(np.round(grid.index_from_world(pred)))
    d = pred - Y
    d0 = X - Y

    def table(dv):
        mag = np.linalg.norm(dv, axis=1)
        return {"magnitude": _stats(mag),
                "per_direction": {n: {"mean": float(np.abs(dv[:, a]).mean()),
                                      "sd": float(np.abs(dv[:, a]).std()),
                                      "signed_mean": float(dv[:, a].mean())}
                                  for a, n in enumerate(_DIRS)}}

    out = {"n": int(len(X)), "snapped": bool(snap), "units": "mm"}
    out.update(table(d))
    out["before"] = table(d0)
    return out


def jacobian_stats(u: np.ndarray, grid: VoxelGrid, mask=None) -> dict:
    """Jacobian determinant statistics (inside ``mask`` if given) and the folding fraction."""
    J = jacobian_determinant(u, grid)
    sel = J[mask] if mask is not None else J.reshape(-1)
    if sel.size == 0:
        sel = J.reshape(-1)
    return {"min": float(sel.min()), "max": float(sel.max()), "mean": float(sel.mean()),
            "sd": float(sel.std()), "p01": float(np.percentile(sel, 1)),
            "p99": float(np.percentile(sel, 99)),
            "folding_fraction": float(np.mean(sel <= 0.0)),
            "folding_voxels": int(np.sum(sel <= 0.0)), "voxels": int(sel.size)}


def inverse_consistency(u_fw: np.ndarray, u_bw: np.ndarray, grid: VoxelGrid, mask=None) -> dict:
    """Inverse-consistency error ``|u_fw(X) + u_bw(X + u_fw(X))|`` (mm).

    ``u_fw`` registers fixed → moving (on the fixed grid), ``u_bw`` moving → fixed (on the
    moving grid, which must be the same lattice). Statistics inside ``mask`` if given.
    """
    grid.check_array(u_fw, "forward displacement", vector=True)
    grid.check_array(u_bw, "backward displacement", vector=True)
    from voxlung.registration.warp import warp_image

    comp = np.stack([warp_image(np.ascontiguousarray(u_bw[..., c]), grid, u_fw)
                     for c in range(3)], axis=-1)
    e = np.linalg.norm(u_fw + comp, axis=-1)
    sel = e[mask] if mask is not None else e.reshape(-1)
    out = _stats(sel)
    out["units"] = "mm"
    return out


def endpoint_error(u: np.ndarray, truth: np.ndarray, mask=None) -> dict:
    """Endpoint error ``|u − truth|`` statistics (mm), inside ``mask`` if given."""
    e = np.linalg.norm(np.asarray(u, np.float64) - truth, axis=-1)
    out = _stats(e[mask] if mask is not None else e.reshape(-1))
    out["units"] = "mm"
    return out


def residual_stats(fixed: np.ndarray, warped: np.ndarray, mask=None) -> dict:
    """Intensity residual ``warped − fixed`` (in the images' units): mean ``|r|``, rms, p95."""
    r = np.asarray(warped, np.float64) - np.asarray(fixed, np.float64)
    if mask is not None:
        r = r[mask]
    a = np.abs(r)
    return {"mean_abs": float(a.mean()), "rms": float(np.sqrt(np.mean(r * r))),
            "p95_abs": float(np.percentile(a, 95)), "max_abs": float(a.max())}


def noise_sigma(image: np.ndarray) -> float:
    """Robust white-noise σ estimate: MAD of ``I − mean of its 6 neighbours``.

    For white noise of σ that difference has variance ``σ² (1 + 1/6)``; the median absolute
    deviation ignores the few large values at edges.
    """
    a = np.asarray(image, np.float32)
    if min(a.shape) < 3:
        return 0.0
    c = a[1:-1, 1:-1, 1:-1]
    nb = (a[:-2, 1:-1, 1:-1] + a[2:, 1:-1, 1:-1] + a[1:-1, :-2, 1:-1] + a[1:-1, 2:, 1:-1]
          + a[1:-1, 1:-1, :-2] + a[1:-1, 1:-1, 2:]) / 6.0
    d = c - nb
    mad = np.median(np.abs(d - np.median(d)))
    return float(1.4826 * mad / np.sqrt(7.0 / 6.0))


def _smoothed_gradient_energy(image: np.ndarray, spacing_zyx, sigma_vox: float):
    """``|∇(G_σ * I)|²`` (mm⁻²) and, for unit white noise, its expected value."""
    grad2 = np.zeros(image.shape, dtype=np.float32)
    for axis in range(3):
        order = [0, 0, 0]
        order[axis] = 1
        d = ndimage.gaussian_filter(np.asarray(image, np.float32), sigma_vox, order=order,
                                    mode="nearest") / spacing_zyx[axis]
        grad2 += d * d
    # noise gain: energy of the derivative-of-Gaussian impulse responses
    n = int(2 * np.ceil(4 * sigma_vox) + 3)
    delta = np.zeros((n, n, n))
    delta[n // 2, n // 2, n // 2] = 1.0
    gain = 0.0
    for axis in range(3):
        order = [0, 0, 0]
        order[axis] = 1
        h = ndimage.gaussian_filter(delta, sigma_vox, order=order, mode="constant")
        gain += float(np.sum(h * h)) / spacing_zyx[axis] ** 2
    return grad2, gain


def _min_structure_eigenvalue(image: np.ndarray, spacing_zyx, sigma_vox: float,
                              window_vox: float) -> np.ndarray:
    """Smallest eigenvalue of the structure tensor ``G_ρ * (∇I ∇Iᵀ)`` (mm⁻²), ``∇`` of the
    ``G_σ``-smoothed image. Small where the flow is not determined in some direction (flat
    regions, and along an edge: the aperture problem)."""
    a = np.asarray(image, np.float32)
    grads = []
    for axis in range(3):
        order = [0, 0, 0]
        order[axis] = 1
        grads.append(ndimage.gaussian_filter(a, sigma_vox, order=order, mode="nearest")
                     / np.float32(spacing_zyx[axis]))
    lam = np.empty(a.shape, np.float32)
    # the six distinct tensor components as separate volumes (not one (..., 3, 3) array
    # of nine: a third less memory), each window-smoothed
    pairs = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    T = {ij: ndimage.gaussian_filter(grads[ij[0]] * grads[ij[1]], window_vox, mode="nearest")
         for ij in pairs}
    del grads
    for k in range(a.shape[0]):  # slab by slab: the float64 temporaries stay small
        lam[k] = min_eigenvalue_sym3(*(T[ij][k] for ij in pairs))
    return np.maximum(lam, 0.0)


def min_eigenvalue_sym3(a00, a01, a02, a11, a12, a22) -> np.ndarray:
    """Smallest eigenvalue of the symmetric 3 × 3 matrices ``[[a00, a01, a02], [a01, a11,
    a12], [a02, a12, a22]]`` given component-wise (arrays of one shape), float64.

    Closed form (trigonometric solution of the characteristic cubic): with
    ``q = tr A / 3``, ``p = sqrt(|A − qI|²_F / 6)``, ``r = det((A − qI) / p) / 2``,
    ``λ_min = q + 2 p cos(arccos(r) / 3 + 2π / 3)``. Agrees with ``numpy.linalg.eigvalsh``
    to 1e-7 relative to the largest eigenvalue (≈ √eps where two eigenvalues coincide;
    test); replaces ``eigvalsh`` in :func:`confidence_map`: one vectorised pass over the
    volume instead of an eigen-decomposition per voxel.
    """
    a00, a01, a02, a11, a12, a22 = (np.asarray(x, np.float64)
                                    for x in (a00, a01, a02, a11, a12, a22))
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)
    p = np.sqrt(p2 / 6.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02)
               + a02 * (a01 * a12 - b11 * a02))
        r = np.where(p > 0.0, det / (2.0 * p * p * p), 0.0)
    phi = np.arccos(np.clip(r, -1.0, 1.0)) / 3.0
    return np.where(p > 0.0, q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0), q)


def _strain_energy(u: np.ndarray, spacing_zyx) -> np.ndarray:
    """``Σ_c |∇u_c|²`` (dimensionless), central differences along the lattice axes."""
    R = np.zeros(u.shape[:3], np.float32)
    for c in range(3):
        for axis in range(3):
            if u.shape[axis] > 1:
                d = np.gradient(np.asarray(u[..., c], np.float32), axis=axis) / spacing_zyx[axis]
                R += d * d
    return R


def confidence_map(fixed: np.ndarray, warped: np.ndarray, grid: VoxelGrid, *, valid=None,
                   sigma_vox: float = 1.0, residual_k: float = 3.0, u=None, mask=None,
                   window_vox: float = 1.0, strain_ref: float = 0.14,
                   edge_mm: float = 6.0) -> tuple[np.ndarray, dict]:
    """Per-voxel confidence τ ∈ [0, 1] of a registration (for fusion, DESIGN §5).

    ``τ = τ_texture · τ_residual`` (· ``τ_smooth · τ_edge`` when the field ``u`` is given):

    * ``τ_texture = s / (s + 4 s_noise)`` with ``s = |∇(G_σ * F)|²`` and ``s_noise`` the value
      white noise of the estimated σ (:func:`noise_sigma`) gives — times, with ``u``,
      ``λ / (λ + 4 s_noise / 3)``, ``λ`` the smallest eigenvalue of the structure tensor of
      the fixed image (window ``window_vox`` voxels): the flow is only determined where the
      image has structure above the noise in *every* direction (flat regions and the
      direction along an edge — the aperture problem — get τ → 0);
    * ``τ_residual = exp(−½ (r / (k σ_r))²)`` with ``r`` the final intensity residual and
      ``σ_r`` its robust spread (plus the noise floor): voxels the warp could not match;
    * ``τ_smooth = 1 / (1 + R / strain_ref²)``, ``R = G_1 * Σ_c |∇u_c|²``: where the field
      strains or shears much faster than breathing does (0.14 by default), it has followed
      noise or an outlier, or straddles a sliding interface;
    * ``τ_edge = d / (d + edge_mm)``, ``d`` the distance (mm) to the mask boundary (with a
      mask): sliding and a segmentation error of a voxel or two make the field uncertain
      next to the pleura.

    On the registration evaluation set (``benchmarks/registration_eval.py``) the full map's
    Spearman rank correlation with the actual error is negative on the analytic and the
    mechanical pair with a density change (a high τ where the error is small); without the
    structure-tensor, strain and edge factors the map ranked the voxels the wrong way round.
    Zero where the moving sample fell outside the image (``valid == 0``).
    Returns ``(tau, info)``.
    """
    F = np.asarray(fixed, np.float32)
    rng = float(np.ptp(F)) if F.size else 0.0
    sigma_n = noise_sigma(F)
    s, gain = _smoothed_gradient_energy(F, grid.spacing_zyx, sigma_vox)
    floor = (1e-4 * max(rng, 1e-12) / float(np.mean(grid.spacing))) ** 2 + 1e-30
    s_noise = sigma_n**2 * gain
    tau_tex = s / (s + 4.0 * s_noise + floor)
    del s
    if u is not None:
        # white noise: the tensor is isotropic, each eigenvalue a third of the trace
        lam = _min_structure_eigenvalue(F, grid.spacing_zyx, sigma_vox, window_vox)
        tau_tex *= lam / (lam + 4.0 * s_noise / 3.0 + floor)
        del lam
    r = np.asarray(warped, np.float32) - F
    rv = r if valid is None else r[valid.astype(bool)]
    sigma_r = 1.4826 * float(np.median(np.abs(rv - np.median(rv)))) if rv.size else 0.0
    sigma_r = max(sigma_r, np.sqrt(2.0) * sigma_n, 1e-6 * max(rng, 1e-12))
    tau = tau_tex * np.exp(-0.5 * (r / (residual_k * sigma_r)) ** 2)
    info = {"noise_sigma": sigma_n, "residual_sigma": sigma_r,
            "mean_tau_texture": float(tau_tex.mean())}
    del r, tau_tex
    if u is not None:
        ul = _lattice(np.asarray(u), grid)
        R = ndimage.gaussian_filter(_strain_energy(ul, grid.spacing_zyx), 1.0, mode="nearest")
        tau *= 1.0 / (1.0 + R / strain_ref**2)
        info["strain_ref"] = strain_ref
        del R
        if mask is not None and np.any(mask) and not np.all(mask):
            m = np.asarray(mask, bool)
            d = np.where(m, ndimage.distance_transform_edt(m, sampling=grid.spacing_zyx),
                         ndimage.distance_transform_edt(~m, sampling=grid.spacing_zyx))
            tau *= (d / (d + edge_mm)).astype(np.float32)
            info["edge_mm"] = edge_mm
    if valid is not None:
        tau = np.where(valid.astype(bool), tau, 0.0)
    tau = np.nan_to_num(tau, nan=0.0, posinf=0.0, neginf=0.0)
    info["mean_tau"] = float(tau.mean())
    return tau.astype(np.float32), info


def mask_disagreement(fixed_density: np.ndarray, u: np.ndarray, grid: VoxelGrid, mask, *,
                      shell_vox: float = 2.0, lung_max: float = 0.5,
                      jump_mm: float = 3.0) -> dict:
    """Does the mask agree with the image? Lung-looking voxels just outside it that move
    unlike the lung beside them.

    In the shell of ``shell_vox`` voxels outside ``mask``, voxels whose fixed density is
    lung-like (``fixed_density < lung_max`` on the scale of
    :func:`~voxlung.registration.normalize_intensities` "hu": HU < −500 by default) and
    whose displacement differs from that of the nearest mask voxel by more than ``jump_mm``
    are counted: lung the mask missed, sliding with the chest wall instead of the lung.

    Returns ``shell_voxels``, ``lung_like_outside``, ``moving_unlike_lung`` (the count),
    ``fraction_of_mask`` (that count over the mask's voxels), ``max_jump_mm``.
    """
    m = np.asarray(mask, bool)
    d, idx = ndimage.distance_transform_edt(~m, return_indices=True)
    shell = (~m) & (d <= shell_vox)
    lungish = shell & (np.asarray(fixed_density) < lung_max)
    sel = np.nonzero(lungish)
    near = tuple(i[sel] for i in idx)
    jump = np.linalg.norm(np.asarray(u)[sel] - np.asarray(u)[near], axis=-1)
    bad = int(np.sum(jump > jump_mm))
    return {"shell_voxels": int(shell.sum()), "lung_like_outside": int(lungish.sum()),
            "moving_unlike_lung": bad, "fraction_of_mask": bad / max(int(m.sum()), 1),
            "max_jump_mm": float(jump.max()) if jump.size else 0.0, "jump_mm": jump_mm,
            "lung_max_density": lung_max}
