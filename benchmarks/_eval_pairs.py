"""The honest registration evaluation set (issue 12): real POPI texture, independent motions.

One factory, :func:`eval_pairs`, builds every pair for the benchmark
(``benchmarks/registration_eval.py``) and the regression test alike; :func:`score` scores a
displacement field on a pair. Everything is built by code from the POPI phase-00 CT in
``shared/data`` (located by :mod:`voxlung.datasets`); nothing is downloaded.

How a pair is made
------------------
* **Source lattice**: the POPI 2 mm CT (1.95 × 1.95 × 2 mm), cropped to the lungs with a margin
  (``source_factor=2`` first block-averages it to 3.9 × 3.9 × 4 mm, for tests). The *truth* lung
  mask is voxlung's segmentation of that source CT (whole lungs, vessels filled).
* **Motion models**, each a pair of smooth fields ``U_L`` (lung, continued smoothly outside) and
  ``U_W`` (everything else); the truth is ``u = U_L`` in the truth lungs and ``U_W`` outside, so
  it jumps tangentially at the pleura (sliding):

  - ``analytic``: the phantom's analytic breathing model (:mod:`voxlung.phantom.motion`)
    fitted to the POPI lungs, 15 mm diaphragm excursion; the abdomen follows the diaphragm;
  - ``mechanical``: linear elasticity solved by voxlung's mechanics on the POPI lungs
    themselves (a 7.8 mm lattice, hilum anchored, chest-wall springs, a pleural-pressure drop,
    E stiffer at the apex), scaled to a 15 mm peak; the chest wall is rigid (``U_W = 0``);
  - ``random``: smooth random fields (Gaussian-filtered noise, 25 mm correlation), the lung's
    up to 10 mm (SI dominant), the wall's an *independent* field of up to 4 mm: a sliding
    discontinuity at the pleura that no breathing template contains;
  - ``large``: 20 mm base motion with a steeper profile (depth^2.2), a left/right asymmetry and
    a lateral shear, the abdomen following; the largest motion of the set.

* **Moving image**: built on the source lattice by inverting each map (fixed-point iteration):
  a moving voxel takes the lung value at ``X_L`` (``X_L + U_L(X_L) = y``) if that point lies in
  the truth lungs, else the wall value at ``X_W``. With ``density=True`` lung values follow
  mass preservation, ``HU_moving + 1000 = (HU_fixed + 1000) / det(I + ∇U_L)``, the intensity
  change between inhale and exhale. Fixed and moving are then block-averaged by ``factor``
  onto the evaluation lattice (so the moving image is *not* a trilinear warp on the lattice the
  methods register on), and independent CT noise (``noise_hu``) is added to each.
* **User mask**: :func:`voxlung.segment.segment_lungs` of the *noisy fixed image on the
  evaluation lattice*, what a user would pass as ``mask`` — not the truth mask (its Dice against
  the truth is reported).

Scoring (:func:`score`) is inside the truth lungs, airway lumen excluded (the segmented airway
tree dilated by 2 source voxels, and lumen darker than −950 HU), and only where the true end
point lies inside the image box (no method can see beyond it). Regions: distance to the pleura
(0–2, 2–4, 4–8, > 8 mm), lung base / middle / apex (thirds of the lungs' SI extent), truth
motion magnitude (< 5, 5–10, 10–15, ≥ 15 mm).

POPI data citation: J. Vandemeulebroucke, D. Sarrut, P. Clarysse, "The POPI-model, a
point-validated pixel-based breathing thorax model", ICCR, Toronto, 2007.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from voxlung.grid import VoxelGrid

__all__ = ["MODELS", "EvalPair", "eval_pairs", "eval_pair", "score", "popi_available"]

#: motion models of the set, in report order
MODELS = ("analytic", "mechanical", "random", "large")
#: distance-to-pleura bins (mm) and motion-magnitude bins (mm)
PLEURA_BINS = ((0.0, 2.0), (2.0, 4.0), (4.0, 8.0), (8.0, np.inf))
MOTION_BINS = ((0.0, 5.0), (5.0, 10.0), (10.0, 15.0), (15.0, np.inf))
#: lung margin of the crop, mm
_CROP_MARGIN_MM = (24.0, 24.0, 40.0)


@dataclass
class EvalPair:
    """One pair of the set. Arrays are on :attr:`grid` (``[z, y, x]``; fields ``+ (3,)`` mm,
    LPS, ``u`` maps fixed ``X`` to ``X + u(X)`` in the moving image).

    Attributes
    ----------
    name : str
        ``"<model>"`` or ``"<model>+density"``.
    fixed, moving : float32, HU (noisy)
    truth : float32, mm
    user_mask : bool — voxlung's segmentation of ``fixed`` (what a user passes as ``mask``)
    lungs : bool — the truth lungs
    score_mask : bool — where errors are scored (truth lungs, no airway lumen, end point inside)
    regions : dict of str → bool arrays (subsets of ``score_mask``)
    max_motion_mm : float — largest truth motion inside the scored region
    info : dict — how the pair was made (JSON-ready)
    """

    name: str
    model: str
    density: bool
    fixed: np.ndarray
    moving: np.ndarray
    grid: VoxelGrid
    truth: np.ndarray
    user_mask: np.ndarray
    lungs: np.ndarray
    score_mask: np.ndarray
    regions: dict
    max_motion_mm: float
    info: dict = field(default_factory=dict)


def popi_available() -> bool:
    """True if the POPI 2 mm CT is on this machine (:func:`voxlung.datasets.popi_ct`)."""
    from voxlung.datasets import popi_ct

    return popi_ct("2mm") is not None


# ------------------------------------------------------------------ lattice helpers
def _block_mean(a: np.ndarray, f: int) -> np.ndarray:
    nz, ny, nx = (n // f for n in a.shape[:3])
    a = a[: nz * f, : ny * f, : nx * f]
    return a.reshape(nz, f, ny, f, nx, f, *a.shape[3:]).mean(axis=(1, 3, 5))


def _block_any(a: np.ndarray, f: int) -> np.ndarray:
    nz, ny, nx = (n // f for n in a.shape[:3])
    a = a[: nz * f, : ny * f, : nx * f]
    return a.reshape(nz, f, ny, f, nx, f).any(axis=(1, 3, 5))


def _extend(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``values`` inside ``mask``, the value of the nearest ``mask`` voxel outside it."""
    idx = ndimage.distance_transform_edt(~mask, return_distances=False, return_indices=True)
    return values[tuple(idx)]


def _sample(a: np.ndarray, grid: VoxelGrid, X: np.ndarray, order: int = 1) -> np.ndarray:
    """Samples of scalar ``a`` (or vector ``a[..., c]``) at world points ``X`` (N, 3)."""
    idx = grid.index_from_world(X)
    coords = np.stack([idx[:, 2], idx[:, 1], idx[:, 0]])
    if a.ndim == 3:
        return ndimage.map_coordinates(a, coords, order=order, mode="nearest")
    return np.stack([ndimage.map_coordinates(a[..., c], coords, order=order, mode="nearest")
                     for c in range(a.shape[-1])], axis=-1)


def _field_fn(U: np.ndarray, grid: VoxelGrid):
    """A gridded field (``grid.shape + (3,)``, mm) as a callable on world points (trilinear)."""
    U = np.ascontiguousarray(U, dtype=np.float64)
    return lambda X: _sample(U, grid, X)


def _invert(fn, y: np.ndarray, *, tol_mm: float = 2e-3, max_iter: int = 60) -> np.ndarray:
    """Points ``X`` with ``X + fn(X) = y`` (fixed-point iteration; the fields are contractions)."""
    X = y.copy()
    for _ in range(max_iter):
        X_new = y - fn(X)
        step = float(np.max(np.abs(X_new - X))) if X.size else 0.0
        X = X_new
        if step < tol_mm:
            break
    return X


def _det_at(fn, X: np.ndarray, h: float) -> np.ndarray:
    """``det(I + ∇U)`` at points ``X`` by central differences of the field callable."""
    G = np.empty(X.shape[:-1] + (3, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        G[..., :, j] = (fn(X + e) - fn(X - e)) / (2.0 * h)
    return np.linalg.det(np.eye(3) + G)


# ------------------------------------------------------------------ the base scene
@dataclass
class _Scene:
    src_grid: VoxelGrid
    hu_src: np.ndarray       # float32 HU, source lattice
    lungs_src: np.ndarray    # truth lungs
    airway_src: np.ndarray   # lumen to exclude
    hilum_src: np.ndarray
    grid: VoxelGrid          # evaluation lattice
    factor: int
    seg_seconds: float


@functools.lru_cache(maxsize=4)
def _scene(source_factor: int, factor: int) -> _Scene:
    import warnings

    from voxlung.datasets import popi_ct
    from voxlung.io import read_image
    from voxlung.segment import segment_lungs

    path = popi_ct("2mm")
    if path is None:
        raise FileNotFoundError("POPI 2 mm CT not found (shared/data, or set VOXLUNG_DATA)")
    ct, g = read_image(path)
    ct = np.asarray(ct, np.float32)
    if source_factor > 1:
        keep = [(n // source_factor) * source_factor for n in ct.shape]
        g = g.crop([0, 0, 0], keep).downsample(source_factor)
        ct = _block_mean(ct, source_factor).astype(np.float32)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seg = segment_lungs(ct, g)
    t_seg = time.perf_counter() - t0
    lungs = seg.masks["lungs"]
    # crop: the lungs' box plus a margin, the full SI extent kept where it exists; every
    # axis a multiple of `factor`
    idx = np.argwhere(lungs)
    m = np.ceil(np.asarray(_CROP_MARGIN_MM)[::-1] / g.spacing_zyx).astype(int)
    lo = np.maximum(idx.min(0) - m, 0)
    hi = np.minimum(idx.max(0) + 1 + m, g.shape)
    hi = lo + ((hi - lo) // factor) * factor
    sl = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    src = g.crop(lo, hi)
    airway = ndimage.binary_dilation(seg.masks["airway"][sl], iterations=2)
    airway |= (ct[sl] < -950.0) & ndimage.binary_dilation(lungs[sl], iterations=2)
    return _Scene(src, ct[sl].copy(), lungs[sl].copy(), airway, seg.masks["hilum"][sl].copy(),
                  src.downsample(factor), factor, t_seg)


# ------------------------------------------------------------------ motion models
def _lung_frame(sc: _Scene):
    P = sc.grid.voxel_centres()
    lungs = _block_mean(sc.lungs_src.astype(np.float32), sc.factor) >= 0.5
    pl = P[lungs]
    return P, lungs, pl.min(0), pl.max(0)


def _smooth_random(shape, sigma_vox, rng) -> np.ndarray:
    out = np.empty(tuple(shape) + (3,))
    for c in range(3):
        out[..., c] = ndimage.gaussian_filter(rng.standard_normal(shape), sigma_vox,
                                              mode="reflect")
    return out / np.percentile(np.linalg.norm(out, axis=-1), 99.5)


def _limit_folding(U: np.ndarray, grid: VoxelGrid, min_det: float = 0.25) -> np.ndarray:
    """Scale ``U`` down until ``det(I + ∇U) >= min_det`` everywhere (an invertible map)."""
    from voxlung.registration.diagnostics import jacobian_determinant

    for _ in range(20):
        if float(jacobian_determinant(U.astype(np.float32), grid).min()) >= min_det:
            return U
        U = 0.85 * U
    return U


def _model_analytic(sc: _Scene, rng, amplitude_mm: float = 15.0):
    from voxlung.phantom.texture import _fit_motion

    P, lungs, _, _ = _lung_frame(sc)
    model = _fit_motion(sc.grid, lungs, P, amplitude_mm, rng)
    return model.lung_field(P), model.wall_field(P), {"amplitude_mm": amplitude_mm,
                                                      "family": "phantom analytic (fitted)"}


def _model_large(sc: _Scene, rng, base_mm: float = 20.0):
    """Steeper SI profile, L/R asymmetry and lateral shear: 20 mm at the base."""
    from voxlung.lattice import smoothstep
    from voxlung.phantom.texture import _fit_motion

    P, lungs, lo, hi = _lung_frame(sc)
    model = _fit_motion(sc.grid, lungs, P, base_mm, rng)
    x, y, z = P[..., 0], P[..., 1], P[..., 2]
    t = np.clip((hi[2] - z) / (hi[2] - lo[2]), 0.0, 1.0)
    xm = 0.5 * (lo[0] + hi[0])
    s = smoothstep(-25.0, 25.0, x - xm)                 # 0 right lung, 1 left lung
    D = base_mm * (1.0 - s) + 0.8 * base_mm * s
    f = t ** 2.2
    UL = np.empty(P.shape)
    UL[..., 2] = -D * f
    UL[..., 0] = 0.2 * base_mm * (x - xm) / (0.5 * (hi[0] - lo[0])) * (0.5 + 0.5 * f) \
        + 0.1 * base_mm * f * np.sin(np.pi * (y - lo[1]) / (hi[1] - lo[1]))  # lateral shear
    UL[..., 1] = -0.25 * base_mm * (hi[1] + 20.0 - y) / (hi[1] - lo[1] + 40.0) * (0.6 + 0.4 * f)
    UW = model.wall_field(P)
    UW[..., 0], UW[..., 1] = UL[..., 0], UL[..., 1]     # pleural surfaces stay in contact
    return UL, UW, {"base_mm": base_mm, "family": "steep base profile + shear"}


def _model_random(sc: _Scene, rng, lung_mm: float = 10.0, wall_mm: float = 4.0,
                  corr_mm: float = 40.0):
    sig = corr_mm / sc.grid.spacing_zyx
    w = np.array([0.5, 0.6, 1.0])                       # LR, AP, SI weights
    UL = _smooth_random(sc.grid.shape, sig, rng) * w * lung_mm
    UW = _smooth_random(sc.grid.shape, sig, rng) * w * wall_mm
    UL = _limit_folding(UL, sc.grid)
    UW = _limit_folding(UW, sc.grid)
    return UL, UW, {"lung_mm_asked": lung_mm, "wall_mm_asked": wall_mm,
                    "lung_mm": float(np.max(np.linalg.norm(UL, axis=-1))),
                    "wall_mm": float(np.max(np.linalg.norm(UW, axis=-1))),
                    "correlation_mm": corr_mm, "min_det_J": 0.25,
                    "family": "independent smooth random fields"}


@functools.lru_cache(maxsize=2)
def _mechanical_field(source_factor: int, factor: int, peak_mm: float = 15.0):
    from voxlung.mechanics import solve_static

    sc = _scene(source_factor, factor)
    f_mech = max(1, int(round(7.8 / float(sc.src_grid.spacing.min()))))
    keep = [(n // f_mech) * f_mech for n in sc.src_grid.shape]
    gm = sc.src_grid.crop([0, 0, 0], keep).downsample(f_mech)
    lungs = _block_mean(sc.lungs_src.astype(np.float32), f_mech) >= 0.5
    lungs = ndimage.binary_opening(lungs)
    hilum = (_block_mean(sc.hilum_src.astype(np.float32), f_mech) >= 0.25) & lungs
    P = gm.voxel_centres()
    pl = P[lungs]
    t = np.clip((pl.max(0)[2] - P[..., 2]) / np.ptp(pl[:, 2]), 0.0, 1.0)
    E = np.where(lungs, 3000.0 * (1.0 / 3.0) ** t, 0.0)  # 3 kPa apex -> 1 kPa base
    sol = solve_static(gm, lungs, E, nu=0.35, anchors=hilum, pleural_pressure=-100.0,
                       support_stiffness=0.05, rtol=1e-6)
    u = np.asarray(sol.displacement, np.float64) * lungs[..., None]
    peak = float(np.sqrt(np.max(np.sum(u * u, axis=-1))))
    u *= peak_mm / peak
    u = np.stack([ndimage.gaussian_filter(_extend(u[..., c], lungs), 1.0) for c in range(3)],
                 axis=-1)
    return gm, u, float(-100.0 * peak_mm / peak)


def _model_mechanical(sc: _Scene, rng, source_factor: int):
    gm, u, p = _mechanical_field(source_factor, sc.factor)
    P = sc.grid.voxel_centres().reshape(-1, 3)
    UL = _sample(u, gm, P).reshape(sc.grid.shape + (3,))
    return UL, np.zeros_like(UL), {"peak_mm": 15.0, "pleural_pressure_pa": p,
                                   "family": "voxlung linear elasticity on the POPI lungs"}


# ------------------------------------------------------------------ the pair
def _warp_source(sc: _Scene, UL: np.ndarray, UW: np.ndarray):
    """The moving image on the source lattice without and with the density change (see the
    module docstring): one inversion of each map serves both."""
    g = sc.src_grid
    lung_fn, wall_fn = _field_fn(UL, sc.grid), _field_fn(UW, sc.grid)
    lungs = sc.lungs_src
    hu = sc.hu_src.astype(np.float64)
    hu_l, hu_w = _extend(hu, lungs), _extend(hu, ~lungs)
    lungs_f = lungs.astype(np.float32)
    umax = float(max(np.max(np.linalg.norm(UL, axis=-1)), np.max(np.linalg.norm(UW, axis=-1))))
    reach = umax + 2.0 * float(g.spacing.max())
    d_out = ndimage.distance_transform_edt(~lungs, sampling=g.spacing_zyx)
    d_in = ndimage.distance_transform_edt(lungs, sampling=g.spacing_zyx)
    P = g.voxel_centres()
    need_L, need_W = d_out <= reach, d_in <= reach
    XL = _invert(lung_fn, P[need_L])
    XW = _invert(wall_fn, P[need_W])
    in_lung = np.zeros(g.shape, bool)
    in_lung[need_L] = _sample(lungs_f, g, XL) >= 0.5
    wall_pre_lung = np.ones(g.shape, bool)
    wall_pre_lung[need_W] = _sample(lungs_f, g, XW) >= 0.5
    lp = in_lung | wall_pre_lung           # overlap -> lung; a gap the lung leaves -> lung
    img = np.empty(g.shape)
    wall_here = need_W & ~lp
    img[wall_here] = _sample(hu_w, g, XW[wall_here[need_W]])
    XLs = XL[lp[need_L]]
    vals = _sample(hu_l, g, XLs)
    img[lp] = vals
    plain = img.astype(np.float32)
    J = _det_at(lung_fn, XLs, 0.5 * float(sc.grid.spacing.min()))
    img[lp] = (vals + 1000.0) / np.clip(J, 0.2, 5.0) - 1000.0
    return plain, img.astype(np.float32)


@functools.lru_cache(maxsize=2)
def _motion(model: str, source_factor: int, factor: int, seed: int):
    """Truth fields and both moving images of one motion model (cached: the two intensity
    variants of a model share them)."""
    sc = _scene(source_factor, factor)
    rng = np.random.default_rng([seed, MODELS.index(model)])
    if model == "analytic":
        UL, UW, minfo = _model_analytic(sc, rng)
    elif model == "large":
        UL, UW, minfo = _model_large(sc, rng)
    elif model == "random":
        UL, UW, minfo = _model_random(sc, rng)
    else:
        UL, UW, minfo = _model_mechanical(sc, rng, source_factor)
    # POPI phase 00 is near end-inhale: the breathing models move it towards exhale (the base
    # rises, the lungs contract), so the lung base stays inside the scan's box
    if model != "random":
        UL, UW = -UL, -UW
        minfo["direction"] = "inhale (fixed, POPI phase 00) -> exhale (moving)"
    plain, dens = _warp_source(sc, UL, UW)
    return UL, UW, minfo, plain, dens


def eval_pair(model: str, *, density: bool, source_factor: int = 1, factor: int = 2,
              noise_hu: float = 15.0, seed: int = 0) -> EvalPair:
    """Build one pair of the set (see the module docstring).

    Parameters
    ----------
    model : one of :data:`MODELS`
    density : bool
        Lung intensities follow mass preservation (HU + 1000 scales with 1/J).
    source_factor : int
        Block-average the POPI 2 mm CT by this first (1: 1.95 mm source, the benchmark; 2:
        3.9 mm source, the regression test).
    factor : int
        Evaluation lattice = source lattice block-averaged by this (2: 3.9 × 3.9 × 4 mm from
        the 2 mm file).
    noise_hu : float
        σ of the white noise added to each image on the evaluation lattice (HU).
    seed : int
        Seeds the motion (amplitude variations, random fields) and the noise.
    """
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    t0 = time.perf_counter()
    sc = _scene(source_factor, factor)
    UL, UW, minfo, plain, dens = _motion(model, source_factor, factor, seed)
    moving_src = dens if density else plain
    grid, f = sc.grid, factor
    lungs = _block_mean(sc.lungs_src.astype(np.float32), f) >= 0.5
    truth = np.where(lungs[..., None], UL, UW).astype(np.float32)
    nrng = np.random.default_rng([seed, 100 + MODELS.index(model), int(density)])
    fixed = (_block_mean(sc.hu_src, f) + nrng.normal(0.0, noise_hu, grid.shape)).astype(np.float32)
    moving = (_block_mean(moving_src, f) + nrng.normal(0.0, noise_hu, grid.shape)
              ).astype(np.float32)
    # the user's mask: voxlung's segmentation of the noisy fixed image
    import warnings

    from voxlung.segment import dice, segment_lungs

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        user = segment_lungs(fixed, grid).masks["lungs"]
    airway = _block_any(sc.airway_src, f)
    # end point inside the image box (one voxel of margin)
    idx = grid.index_from_world(grid.voxel_centres() + truth.astype(np.float64))
    n = np.array(grid.shape[::-1]) - 1
    inside = np.all((idx >= 1.0) & (idx <= n - 1.0), axis=-1)
    score_mask = lungs & ~airway & inside
    # regions: distance to the pleura on the source lattice, block-averaged
    d_src = np.clip(ndimage.distance_transform_edt(sc.lungs_src, sampling=sc.src_grid.spacing_zyx)
                    - 0.5 * float(sc.src_grid.spacing.mean()), 0.0, None)
    d = _block_mean(d_src, f)
    z = grid.voxel_centres()[..., 2]
    zl = z[lungs]
    zlo, zhi = float(zl.min()), float(zl.max())
    z1 = zlo + (zhi - zlo) / 3.0
    z2 = zlo + 2.0 * (zhi - zlo) / 3.0
    mag = np.linalg.norm(truth, axis=-1)
    regions = {}
    for a, b in PLEURA_BINS:
        regions[f"pleura {a:g}-{b:g} mm" if np.isfinite(b) else f"pleura >{a:g} mm"] = (
            score_mask & (d >= a) & (d < b))
    regions["base"] = score_mask & (z < z1)
    regions["middle"] = score_mask & (z >= z1) & (z < z2)
    regions["apex"] = score_mask & (z >= z2)
    for a, b in MOTION_BINS:
        regions[f"motion {a:g}-{b:g} mm" if np.isfinite(b) else f"motion >={a:g} mm"] = (
            score_mask & (mag >= a) & (mag < b))
    info = {"model": model, "density": bool(density), "motion": dict(minfo),
            "source_spacing_xyz_mm": sc.src_grid.spacing.tolist(),
            "source_shape_zyx": list(sc.src_grid.shape),
            "shape_zyx": list(grid.shape), "spacing_xyz_mm": grid.spacing.tolist(),
            "noise_hu": noise_hu, "seed": seed,
            "user_mask_dice_vs_truth": dice(user, lungs),
            "scored_voxels": int(score_mask.sum()),
            "max_motion_mm": float(mag[score_mask].max()),
            "build_seconds": time.perf_counter() - t0}
    name = model + ("+density" if density else "")
    return EvalPair(name, model, bool(density), fixed, moving, grid, truth, user, lungs,
                    score_mask, regions, float(mag[score_mask].max()), info)


def eval_pairs(models=MODELS, *, density=(False, True), **kw) -> list[EvalPair]:
    """Every ``model × density`` pair (keyword arguments as :func:`eval_pair`)."""
    return [eval_pair(m, density=d, **kw) for m in models for d in density]


# ------------------------------------------------------------------ scoring
def _stats(e: np.ndarray) -> dict:
    if e.size == 0:
        return {"n": 0}
    return {"n": int(e.size), "mean": float(e.mean()), "p95": float(np.percentile(e, 95)),
            "max": float(e.max())}


def score(pair: EvalPair, u: np.ndarray, *, tau: np.ndarray | None = None) -> dict:
    """Endpoint error of ``u`` on ``pair``: overall and per region, folding, τ correlation.

    Returns a JSON-ready dict: ``epe`` (n, mean, p95, max in mm), ``regions`` (the same per
    region), ``folding_pct`` (det J ≤ 0, % of scored voxels), ``max_over_motion`` (largest
    error / largest truth motion) and, with ``tau``, ``tau_spearman`` (rank correlation of τ
    with the error over the scored voxels; negative = high confidence where the error is low).
    """
    from voxlung.registration.diagnostics import jacobian_determinant

    u = np.asarray(u, np.float32)
    e = np.linalg.norm(u - pair.truth, axis=-1)
    m = pair.score_mask
    out = {"epe": _stats(e[m]),
           "regions": {k: _stats(e[r]) for k, r in pair.regions.items()}}
    J = jacobian_determinant(u, pair.grid)
    out["folding_pct"] = float(100.0 * np.mean(J[m] <= 0.0))
    out["max_over_motion"] = out["epe"]["max"] / pair.max_motion_mm
    if tau is not None:
        from scipy.stats import spearmanr

        rho = spearmanr(np.asarray(tau)[m], e[m]).statistic
        out["tau_spearman"] = float(rho) if np.isfinite(rho) else None
    return out
