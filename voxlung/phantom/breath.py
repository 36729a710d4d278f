"""Synthetic breathing on a real CT: a second phase whose motion is known (issue 10, 12).

A single CT has one phase; the registration benchmark, the chain's example scene on the POPI
CT and their tests need two phases with a known motion between them, and that motion must
*not* come from the model being judged. :func:`breath_pair` is the one factory for such
pairs (``benchmarks/_eval_pairs.py`` and ``[volume.synthetic_motion]`` scenes build on it):

1. :func:`breath_source` prepares the CT: optionally block-averaged (``source_factor``),
   segmented by :func:`voxlung.segment.segment_lungs` (the *truth* lungs: whole lungs,
   vessels filled; the airway lumen and hilum kept aside), cropped to the lungs' box plus a
   margin, each axis a multiple of ``factor``. The pair lives on this crop block-averaged
   by ``factor`` (the *evaluation lattice*); the warp is made on the finer source lattice.
2. :func:`breath_motion` makes the motion, a pair of smooth fields on the evaluation
   lattice, ``U_L`` (the lung's, continued smoothly outside) and ``U_W`` (everything
   else's); the truth is ``U_L`` in the truth lungs and ``U_W`` outside, so it jumps
   tangentially at the pleura (sliding). Motion models (:data:`MOTION_MODELS`):

   - ``analytic``: the phantom's analytic breathing model (:mod:`voxlung.phantom.texture`'s
     fit of :mod:`voxlung.phantom.motion`) fitted to the CT's lungs, ``amplitude_mm``
     (default 15) diaphragm excursion; the abdomen follows the diaphragm;
   - ``large``: ``amplitude_mm`` (default 20) base motion with a steeper SI profile
     (depth^2.2), a left/right asymmetry and a lateral shear, the abdomen following;
   - ``random``: smooth random fields (Gaussian-filtered noise, 40 mm correlation), the
     lung's up to ``amplitude_mm`` (default 10, SI dominant), the wall's an *independent*
     field of up to 0.4 × that: a sliding discontinuity no breathing template contains;
     folding limited to det J ≥ 0.25;
   - ``mechanical``: linear elasticity solved by voxlung's own mechanics on the CT's lungs
     (7.8 mm lattice, hilum anchored, weak chest-wall springs, a pleural-pressure drop, E
     3 kPa at the apex to 1 kPa at the base), scaled to an ``amplitude_mm`` (default 15)
     peak; rigid chest wall. It is *not* independent of voxlung's model: for the
     registration benchmark only.

   The breathing models (all but ``random``) move the CT *towards exhale* (the base rises,
   the lungs contract): the CT is taken as the end-inhale phase (POPI phase 00 is near
   end-inhale), which keeps the lung base inside the scan's box.
3. The **moving image** (the synthetic phase) is built on the source lattice by inverting
   each map (fixed-point iteration): a moving voxel takes the lung value at ``X_L``
   (``X_L + U_L(X_L) = y``) if that point lies in the truth lungs, else the wall value at
   ``X_W``. With ``density=True`` lung values follow mass preservation,
   ``HU_moving + 1000 = (HU_fixed + 1000) / det(I + ∇U_L)``, the intensity change between
   inhale and exhale. Fixed (the CT) and moving are then block-averaged by ``factor`` onto
   the evaluation lattice (so the moving image is *not* a trilinear warp on the lattice a
   method registers on) and independent CT noise (``noise_hu``) is added to each.

:class:`BreathPair` carries the truth both ways (``truth``: fixed → moving on the lattice;
:meth:`BreathPair.inverse_truth`: moving → fixed) and landmarks with their exact positions
in both images (:meth:`BreathPair.landmarks`).

Measured cost (POPI 2 mm CT, 2 shared cores, loaded), source, pair, 300 landmarks, the
inverse truth and two segmentations together: ``source_factor=2, factor=2`` (7.8 mm
lattice) 5 s CPU; ``source_factor=1, factor=2`` (3.9 mm lattice, the example scene) 44 s
CPU, dominated by the inversions on the 1.95 mm source lattice.

POPI data citation: J. Vandemeulebroucke, D. Sarrut, P. Clarysse, "The POPI-model, a
point-validated pixel-based breathing thorax model", ICCR, Toronto, 2007.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.lattice import block_mean, nearest_fill

__all__ = ["MOTION_MODELS", "CROP_MARGIN_MM", "BreathSource",
           "BreathMotion", "BreathPair", "breath_source", "breath_motion", "breath_pair",
           "block_mean", "block_any"]

#: motion models, in report order (their index seeds the random streams)
MOTION_MODELS = ("analytic", "mechanical", "random", "large")
#: lung margin of the crop (x, y, z), mm
CROP_MARGIN_MM = (24.0, 24.0, 40.0)
#: default amplitude of each model, mm
DEFAULT_AMPLITUDE_MM = {"analytic": 15.0, "mechanical": 15.0, "random": 10.0, "large": 20.0}


# ------------------------------------------------------------------ lattice helpers
def block_any(a: np.ndarray, f: int) -> np.ndarray:
    """True where any voxel of an ``f × f × f`` block of boolean ``a`` is (axes trimmed)."""
    nz, ny, nx = (n // f for n in a.shape[:3])
    a = a[: nz * f, : ny * f, : nx * f]
    return a.reshape(nz, f, ny, f, nx, f).any(axis=(1, 3, 5))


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


# ------------------------------------------------------------------ the prepared CT
@dataclass
class BreathSource:
    """A CT prepared for synthetic motion (:func:`breath_source`). Arrays ``[z, y, x]``.

    Attributes
    ----------
    src_grid : VoxelGrid
        The source lattice (the crop of the CT, optionally block-averaged first).
    hu_src : float32 ndarray ``src_grid.shape``, HU
    lungs_src, airway_src, hilum_src : bool ndarray ``src_grid.shape``
        The truth lungs (voxlung's segmentation of the source CT), the airway lumen (the
        segmented airway dilated by 2 voxels, and lumen darker than −950 HU near the lungs)
        and the hilum.
    grid : VoxelGrid
        The evaluation lattice: ``src_grid`` block-averaged by ``factor``.
    factor : int
    seg_seconds : float
        Time of the segmentation, s.
    """

    src_grid: VoxelGrid
    hu_src: np.ndarray
    lungs_src: np.ndarray
    airway_src: np.ndarray
    hilum_src: np.ndarray
    grid: VoxelGrid
    factor: int
    seg_seconds: float

    @property
    def lungs(self) -> np.ndarray:
        """The truth lungs on the evaluation lattice (source voxels at least half lung)."""
        return block_mean(self.lungs_src.astype(np.float32), self.factor) >= 0.5


def breath_source(ct: np.ndarray, grid: VoxelGrid, *, source_factor: int = 1, factor: int = 2,
                  crop_margin_mm=CROP_MARGIN_MM) -> BreathSource:
    """Prepare a CT for :func:`breath_motion` / :func:`breath_pair`: block-average it by
    ``source_factor``, segment the lungs (the truth), crop to the lungs' box plus
    ``crop_margin_mm`` (x, y, z; the CT's extent where it ends sooner), each axis a multiple
    of ``factor``.

    Parameters
    ----------
    ct : ndarray ``grid.shape``, HU
    grid : VoxelGrid
        The CT's lattice, in any axis order: the source is built on its canonical lattice
        (:meth:`~voxlung.grid.VoxelGrid.canonical`, axial slices along array axis 0).
    source_factor, factor : int ≥ 1
        Block averaging before the warp, and from the source to the evaluation lattice.

    Raises
    ------
    InputError
        Factors below 1, a CT of another shape, no lungs found.
    """
    from voxlung.segment import segment_lungs

    source_factor, factor = int(source_factor), int(factor)
    if source_factor < 1 or factor < 1:
        raise InputError(f"source_factor = {source_factor}, factor = {factor}: block-average "
                         "factors must be integers ≥ 1")
    ct = np.asarray(ct, np.float32)
    if ct.shape != tuple(grid.shape):
        raise InputError(f"the CT has shape {ct.shape}, its grid {tuple(grid.shape)}")
    order = grid.canonical()
    ct, g = order.apply(ct), order.grid
    if source_factor > 1:
        keep = [(n // source_factor) * source_factor for n in ct.shape]
        g = g.crop([0, 0, 0], keep).downsample(source_factor)
        ct = block_mean(ct, source_factor).astype(np.float32)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seg = segment_lungs(ct, g)
    t_seg = time.perf_counter() - t0
    lungs = seg.masks["lungs"]
    if not lungs.any():
        raise InputError("no lungs found in the CT (HU segmentation); synthetic breathing "
                         "needs a chest CT in HU")
    # crop: the lungs' box plus a margin, the full SI extent kept where it exists; every
    # axis a multiple of `factor`
    idx = np.argwhere(lungs)
    m = np.ceil(np.asarray(crop_margin_mm)[::-1] / g.spacing_zyx).astype(int)
    lo = np.maximum(idx.min(0) - m, 0)
    hi = np.minimum(idx.max(0) + 1 + m, g.shape)
    hi = lo + ((hi - lo) // factor) * factor
    sl = tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))
    src = g.crop(lo, hi)
    airway = ndimage.binary_dilation(seg.masks["airway"][sl], iterations=2)
    airway |= (ct[sl] < -950.0) & ndimage.binary_dilation(lungs[sl], iterations=2)
    return BreathSource(src, ct[sl].copy(), lungs[sl].copy(), airway,
                        seg.masks["hilum"][sl].copy(), src.downsample(factor), factor, t_seg)


# ------------------------------------------------------------------ motion models

def _lung_frame(sc: BreathSource):
    P = sc.grid.voxel_centres()
    lungs = block_mean(sc.lungs_src.astype(np.float32), sc.factor) >= 0.5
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
    from voxlung.lattice import jacobian_determinant

    for _ in range(20):
        if float(jacobian_determinant(U.astype(np.float32), grid).min()) >= min_det:
            return U
        U = 0.85 * U
    return U


def _model_analytic(sc: BreathSource, rng, amplitude_mm: float = 15.0):
    from voxlung.phantom.texture import fit_motion

    P, lungs, _, _ = _lung_frame(sc)
    model = fit_motion(sc.grid, lungs, P, amplitude_mm, rng)
    return model.lung_field(P), model.wall_field(P), {"amplitude_mm": amplitude_mm,
                                                      "family": "phantom analytic (fitted)"}


def _model_large(sc: BreathSource, rng, base_mm: float = 20.0):
    """Steeper SI profile, L/R asymmetry and lateral shear: 20 mm at the base."""
    from voxlung.lattice import smoothstep
    from voxlung.phantom.texture import fit_motion

    P, lungs, lo, hi = _lung_frame(sc)
    model = fit_motion(sc.grid, lungs, P, base_mm, rng)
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


def _model_random(sc: BreathSource, rng, lung_mm: float = 10.0, wall_mm: float = 4.0,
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


def _model_mechanical(sc: BreathSource, rng, peak_mm: float = 15.0):
    """Voxlung's own linear elasticity on the source's lungs (see the module docstring)."""
    from voxlung.mechanics import solve_static

    f_mech = max(1, int(round(7.8 / float(sc.src_grid.spacing.min()))))
    keep = [(n // f_mech) * f_mech for n in sc.src_grid.shape]
    gm = sc.src_grid.crop([0, 0, 0], keep).downsample(f_mech)
    lungs = block_mean(sc.lungs_src.astype(np.float32), f_mech) >= 0.5
    lungs = ndimage.binary_opening(lungs)
    hilum = (block_mean(sc.hilum_src.astype(np.float32), f_mech) >= 0.25) & lungs
    P = gm.voxel_centres()
    pl = P[lungs]
    t = np.clip((pl.max(0)[2] - P[..., 2]) / np.ptp(pl[:, 2]), 0.0, 1.0)
    E = np.where(lungs, 3000.0 * (1.0 / 3.0) ** t, 0.0)  # 3 kPa apex -> 1 kPa base
    sol = solve_static(gm, lungs, E, nu=0.35, anchors=hilum, pleural_pressure=-100.0,
                       support_stiffness=0.05, rtol=1e-6)
    u = np.asarray(sol.displacement, np.float64) * lungs[..., None]
    peak = float(np.sqrt(np.max(np.sum(u * u, axis=-1))))
    u *= peak_mm / peak
    u = np.stack([ndimage.gaussian_filter(nearest_fill(u[..., c], lungs), 1.0) for c in range(3)],
                 axis=-1)
    p = float(-100.0 * peak_mm / peak)
    Pe = sc.grid.voxel_centres().reshape(-1, 3)
    UL = _sample(u, gm, Pe).reshape(sc.grid.shape + (3,))
    return UL, np.zeros_like(UL), {"peak_mm": peak_mm, "pleural_pressure_pa": p,
                                   "family": "voxlung linear elasticity on the POPI lungs"}


# ------------------------------------------------------------------ the moving image

def _warp_source(sc: BreathSource, UL: np.ndarray, UW: np.ndarray):
    """The moving image on the source lattice without and with the density change (see the
    module docstring): one inversion of each map serves both."""
    g = sc.src_grid
    lung_fn, wall_fn = _field_fn(UL, sc.grid), _field_fn(UW, sc.grid)
    lungs = sc.lungs_src
    hu = sc.hu_src.astype(np.float64)
    hu_l, hu_w = nearest_fill(hu, lungs), nearest_fill(hu, ~lungs)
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


# ------------------------------------------------------------------ the factory
@dataclass
class BreathMotion:
    """The truth fields and the moving image of one motion model on a source
    (:func:`breath_motion`): the expensive part of a pair, shared by its intensity variants.

    Attributes
    ----------
    model : str
    lung_field, wall_field : float64 ndarray ``source.grid.shape + (3,)``, mm, LPS
        ``U_L`` and ``U_W`` on the evaluation lattice (fixed ``X`` → ``X + U(X)``).
    info : dict
        How the motion was made (JSON-ready).
    moving_plain_src, moving_density_src : float32 ndarray ``source.src_grid.shape``, HU
        The moving image on the source lattice without and with the density change.
    seed : int
    """

    model: str
    lung_field: np.ndarray = field(repr=False)
    wall_field: np.ndarray = field(repr=False)
    info: dict
    moving_plain_src: np.ndarray = field(repr=False)
    moving_density_src: np.ndarray = field(repr=False)
    seed: int = 0


def _check_model(model: str) -> None:
    if model not in MOTION_MODELS:
        raise InputError(f"motion model {model!r}: allowed {', '.join(map(repr, MOTION_MODELS))}")


def breath_motion(source: BreathSource, model: str, *, amplitude_mm: float | None = None,
                  seed: int = 0) -> BreathMotion:
    """The motion of ``model`` on ``source`` and the moving image it makes (see the module
    docstring; ``amplitude_mm`` None: :data:`DEFAULT_AMPLITUDE_MM`). Seeded by
    ``(seed, model)``: the same arguments give the same motion."""
    _check_model(model)
    a = DEFAULT_AMPLITUDE_MM[model] if amplitude_mm is None else float(amplitude_mm)
    if not (np.isfinite(a) and a > 0):
        raise InputError(f"amplitude_mm = {amplitude_mm!r}: must be a positive number of mm")
    rng = np.random.default_rng([seed, MOTION_MODELS.index(model)])
    if model == "analytic":
        UL, UW, minfo = _model_analytic(source, rng, a)
    elif model == "large":
        UL, UW, minfo = _model_large(source, rng, a)
    elif model == "random":
        UL, UW, minfo = _model_random(source, rng, a, 0.4 * a)
    else:
        UL, UW, minfo = _model_mechanical(source, rng, a)
    # the CT is taken as end-inhale (POPI phase 00 is near end-inhale): the breathing models
    # move it towards exhale (the base rises, the lungs contract), so the lung base stays
    # inside the scan's box
    if model != "random":
        UL, UW = -UL, -UW
        minfo["direction"] = "inhale (fixed, POPI phase 00) -> exhale (moving)"
    plain, dens = _warp_source(source, UL, UW)
    return BreathMotion(model, UL, UW, minfo, plain, dens, int(seed))


@dataclass
class BreathPair:
    """Two phases of one CT with a known motion between them (:func:`breath_pair`). Arrays
    on :attr:`grid` (``[z, y, x]``; fields ``+ (3,)``, mm, LPS).

    Attributes
    ----------
    model : str
    density : bool
        The moving lung's HU follow mass preservation.
    fixed, moving : float32, HU (noisy)
        The CT (end-inhale) and the synthetic phase (exhale for the breathing models).
    grid : VoxelGrid
        The evaluation lattice.
    truth : float32, mm
        ``u`` mapping fixed ``X`` to ``X + u(X)`` in the moving image (``U_L`` in the truth
        lungs, ``U_W`` outside).
    lungs : bool
        The truth lungs (of the fixed image).
    source : BreathSource
    motion : BreathMotion
    info : dict
        How the pair was made (JSON-ready).
    """

    model: str
    density: bool
    fixed: np.ndarray = field(repr=False)
    moving: np.ndarray = field(repr=False)
    grid: VoxelGrid
    truth: np.ndarray = field(repr=False)
    lungs: np.ndarray = field(repr=False)
    source: BreathSource = field(repr=False)
    motion: BreathMotion = field(repr=False)
    info: dict = field(default_factory=dict)

    def volume_change_ml(self) -> float:
        """Lung volume change fixed → moving of the truth, ``∫_lungs (det(I + ∇U_L) − 1) dV``
        over the truth lungs, mL (negative: the synthetic phase is the exhale)."""
        from voxlung.lattice import jacobian_determinant

        J = jacobian_determinant(self.motion.lung_field.astype(np.float32), self.grid)
        return float(np.sum(J[self.lungs] - 1.0) * self.grid.voxel_volume / 1000.0)

    def inverse_truth(self) -> np.ndarray:
        """The motion moving → fixed on the lattice: ``v(y) = X − y`` with ``X + u(X) = y``,
        the lung's map where its pre-image lies in the truth lungs (or the wall's pre-image
        does, as the warp decides), else the wall's; float64 ``grid.shape + (3,)``, mm."""
        g, sg = self.grid, self.source.src_grid
        lung_fn = _field_fn(self.motion.lung_field, g)
        wall_fn = _field_fn(self.motion.wall_field, g)
        lungs_f = self.source.lungs_src.astype(np.float32)
        y = g.voxel_centres().reshape(-1, 3)
        XL, XW = _invert(lung_fn, y), _invert(wall_fn, y)
        lp = (_sample(lungs_f, sg, XL) >= 0.5) | (_sample(lungs_f, sg, XW) >= 0.5)
        v = np.where(lp[:, None], XL - y, XW - y)
        return v.reshape(g.shape + (3,))

    def landmarks(self, n: int, *, seed: int = 0, min_depth_mm: float = 5.0):
        """``n`` points inside the truth lungs with their exact positions in both images.

        Points are source-lattice voxel centres (jittered by up to ±0.4 voxel) at least
        ``min_depth_mm`` inside the truth lungs, off the airway lumen, whose moving position
        lies inside the lattice's box by one voxel; drawn at random (seeded).

        Returns
        -------
        X_fixed, X_moving : float64 ndarray ``(n, 3)``, LPS mm
            ``X_moving = X_fixed + U_L(X_fixed)``.

        Raises
        ------
        InputError
            Fewer than ``n`` candidates.
        """
        sc, g = self.source, self.grid
        sg = sc.src_grid
        rng = np.random.default_rng([seed, 300])
        depth = ndimage.distance_transform_edt(sc.lungs_src, sampling=sg.spacing_zyx)
        cand = sg.voxel_centres()[(depth >= min_depth_mm) & ~sc.airway_src]
        cand = cand + rng.uniform(-0.4, 0.4, size=cand.shape) * sg.spacing
        moved = cand + _sample(self.motion.lung_field, g, cand)
        idx = g.index_from_world(moved)
        hi = np.array(g.shape[::-1]) - 1.0
        ok = np.all((idx >= 1.0) & (idx <= hi - 1.0), axis=1)
        ok &= _sample(sc.lungs_src.astype(np.float32), sg, cand, order=0) >= 0.5
        cand, moved = cand[ok], moved[ok]
        if len(cand) < n:
            raise InputError(f"landmarks: only {len(cand)} lung points lie {min_depth_mm:g} mm "
                             f"inside the lungs; asked for {n}")
        pick = np.sort(rng.choice(len(cand), size=int(n), replace=False))
        return cand[pick], moved[pick]


def breath_pair(source: BreathSource, model: str, *, density: bool = True,
                amplitude_mm: float | None = None, noise_hu: float = 15.0, seed: int = 0,
                motion: BreathMotion | None = None) -> BreathPair:
    """The one factory of synthetic breathing pairs on a real CT (see the module docstring).

    Parameters
    ----------
    source : BreathSource
        :func:`breath_source` of the CT.
    model : one of :data:`MOTION_MODELS`
    density : bool
        Lung intensities of the moving image follow mass preservation (HU + 1000 scales
        with 1/J).
    amplitude_mm : float, optional
        The model's amplitude (base motion of ``analytic``/``large``, peak of ``random``/
        ``mechanical``), mm; None: :data:`DEFAULT_AMPLITUDE_MM`.
    noise_hu : float ≥ 0
        σ of the independent white noise added to each image on the evaluation lattice, HU.
    seed : int
        Seeds the motion (amplitude variations, random fields) and the noise.
    motion : BreathMotion, optional
        :func:`breath_motion` of the same source, model and seed, re-used (the two intensity
        variants of a model share it).

    Returns
    -------
    BreathPair
    """
    _check_model(model)
    if not (np.isfinite(noise_hu) and noise_hu >= 0):
        raise InputError(f"noise_hu = {noise_hu!r}: must be a number ≥ 0 (HU)")
    if motion is None:
        motion = breath_motion(source, model, amplitude_mm=amplitude_mm, seed=seed)
    elif motion.model != model:
        raise InputError(f"motion is of model {motion.model!r}, the pair asks for {model!r}")
    grid, f = source.grid, source.factor
    lungs = source.lungs
    truth = np.where(lungs[..., None], motion.lung_field, motion.wall_field).astype(np.float32)
    nrng = np.random.default_rng([seed, 100 + MOTION_MODELS.index(model), int(density)])
    moving_src = motion.moving_density_src if density else motion.moving_plain_src
    fixed = (block_mean(source.hu_src, f) + nrng.normal(0.0, noise_hu, grid.shape)
             ).astype(np.float32)
    moving = (block_mean(moving_src, f) + nrng.normal(0.0, noise_hu, grid.shape)
              ).astype(np.float32)
    info = {"model": model, "density": bool(density), "motion": dict(motion.info),
            "source_spacing_xyz_mm": source.src_grid.spacing.tolist(),
            "source_shape_zyx": list(source.src_grid.shape),
            "shape_zyx": list(grid.shape), "spacing_xyz_mm": grid.spacing.tolist(),
            "noise_hu": noise_hu, "seed": seed}
    return BreathPair(model, bool(density), fixed, moving, grid, truth, lungs, source, motion,
                      info)
