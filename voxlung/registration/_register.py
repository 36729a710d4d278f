"""Public registration entry point :func:`register` and its result (DESIGN §4)."""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from voxlung.errors import ConvergenceError, InputError
from voxlung.grid import VoxelGrid
from voxlung.io.finite import check_finite
from voxlung.registration import diagnostics as _diag
from voxlung.registration._optical_flow import dilate_labels, solve_level
from voxlung.registration._pyramid import coarse_to_fine

__all__ = ["register", "RegistrationResult", "PRESETS", "normalize_intensities",
           "FoldingWarning", "intensity_convention", "FOLDING_WARN_FRACTION"]

#: folding (det J <= 0) inside the mask above this fraction makes a :class:`FoldingWarning`
FOLDING_WARN_FRACTION = 0.01
#: lung-like voxels outside the mask moving unlike the lung (``diagnostics["mask_check"]``),
#: as a fraction of the mask, above which :func:`register` warns
MASK_WARN_FRACTION = 0.02


class FoldingWarning(UserWarning):
    """The registered field folds (det J <= 0) in more than 1 % of the mask: not a usable
    deformation (inputs with different intensity conventions, too small α, ...)."""

#: Named settings. ``finest_level=1`` stops at half resolution (the field is resampled).
#: All three use, on CT images, the lung-CT terms: the data term that absorbs the lung's
#: density change (``density="local"``), the compartment-wise median after every warp (the
#: outlier guard), a normalised data term (``data_norm``), a weaker data term in the mask's
#: boundary layer (``edge_data``) and their own smoothness weight ``ct_alpha`` (``alpha``
#: holds on other images); ``default`` and ``accurate`` add a 24 mm density window
#: (``density_sigma_mm``) and, on the finest level, the lung grown by one voxel with a
#: robust data weight in the ring (``mask_ring``, ``ring_data``, ``ring_eps``) and their own
#: α (``ct_alpha_finest``); all chosen on the registration evaluation set
#: (``benchmarks/registration_eval.py``, POPI texture at 3.9 mm, 4 motion models ± density
#: change). Mean EPE over its 8 pairs / time per pair (one run, 2 threads, medians of 3,
#: loaded 2-core machine): fast 1.72 mm / 0.8-1.7 s, default 0.64 mm / 2.6-5.1 s, accurate
#: 0.61 mm / 4.1-9.6 s (demons 1.34 mm / 6.1-12 s); per pair in the README's registration
#: section. ``default`` runs 12 SOR sweeps per warp at ω = 1.9 (the same errors as 30 at
#: ω = 1.8 in 0.4× the sweeps), ``accurate`` 6 warps of 20 sweeps at ω = 1.9 (the same
#: errors as 30 at ω = 1.8 to 0.01 mm).
PRESETS: dict[str, dict] = {
    "fast": {"levels": 4, "warps": 3, "iterations": 20, "alpha": 0.02, "ct_alpha": 0.005,
             "model": "quadratic", "finest_level": 1, "density": "local", "median": True,
             "data_norm": 0.025, "edge_data": 0.3},
    "default": {"levels": 5, "warps": 4, "iterations": 12, "omega": 1.9, "alpha": 0.02,
                "ct_alpha": 0.005, "model": "quadratic", "finest_level": 0, "density": "local",
                "median": True, "data_norm": 0.025, "edge_data": 0.3,
                "density_sigma_mm": 24.0, "ct_alpha_finest": 0.003, "mask_ring": 1,
                "ring_data": 0.3, "ring_eps": 0.1},
    "accurate": {"levels": 5, "warps": 6, "iterations": 20, "omega": 1.9, "alpha": 0.02,
                 "ct_alpha": 0.005, "model": "quadratic", "finest_level": 0,
                 "density": "local", "median": True, "data_norm": 0.025, "edge_data": 0.3,
                 "density_sigma_mm": 24.0, "ct_alpha_finest": 0.003, "mask_ring": 1,
                 "ring_data": 0.3, "ring_eps": 0.1},
}


@dataclass
class RegistrationResult:
    """Outcome of :func:`register`.

    Attributes
    ----------
    displacement : ndarray, ``grid.shape + (3,)``
        ``u`` in mm, LPS components (x, y, z) as last axis, on the fixed grid:
        fixed point ``X`` ↦ ``X + u(X)`` in the moving image.
    grid : VoxelGrid
        The fixed image's lattice.
    confidence : ndarray, ``grid.shape``, float32 in [0, 1]
        Per-voxel confidence τ (see :func:`voxlung.registration.diagnostics.confidence_map`).
    diagnostics : dict
        Jacobian statistics, residuals, τ summary, landmark error and inverse consistency
        (when asked for), per-level timings.
    options : dict
        The settings used (preset resolved).
    """

    displacement: np.ndarray
    grid: VoxelGrid
    confidence: np.ndarray
    diagnostics: dict = field(default_factory=dict)
    options: dict = field(default_factory=dict)

    def warp(self, moving: np.ndarray) -> np.ndarray:
        """The moving image resampled on the fixed grid: ``moving(X + u(X))`` (trilinear)."""
        from voxlung.registration.warp import warp_image

        return warp_image(np.asarray(moving), self.grid, self.displacement)

    def landmark_error(self, fixed_points, moving_points, *, snap: bool = False) -> dict:
        """See :func:`voxlung.registration.diagnostics.landmark_error`."""
        return _diag.landmark_error(self.displacement, self.grid, fixed_points, moving_points,
                                    snap=snap)

    def report(self) -> dict:
        """JSON-ready summary: grid, options, diagnostics."""
        return {"grid": self.grid.as_dict(), "options": self.options,
                "diagnostics": self.diagnostics,
                "convention": "u on the fixed grid, mm, LPS, X -> X + u(X)"}


# ------------------------------------------------------------------------ inputs
def _as_image(image, grid: VoxelGrid | None, name: str):
    """(array, grid) from an array (+grid), an (array, grid) tuple or a SimpleITK image."""
    if isinstance(image, tuple) and len(image) == 2 and isinstance(image[1], VoxelGrid):
        arr, g = image
    elif hasattr(image, "GetSize") and hasattr(image, "GetSpacing"):
        import SimpleITK as sitk

        g = VoxelGrid.from_sitk(image)
        arr = sitk.GetArrayFromImage(image)
    else:
        arr, g = image, grid
    arr = np.asarray(arr)
    if arr.ndim != 3:
        raise InputError(f"{name} must be a 3D scalar image [z, y, x], got shape {arr.shape}")
    if arr.dtype.kind not in "biuf":
        raise InputError(f"{name}: dtype {arr.dtype} is not numeric")
    if g is None:
        g = VoxelGrid(arr.shape, 1.0)
    try:
        g.check_array(arr, name)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    if min(arr.shape) < 2:
        raise InputError(f"{name}: every axis needs at least 2 voxels, got shape {arr.shape}")
    check_finite(arr, f"{name} image")
    lo, hi = float(arr.min()), float(arr.max())
    if not hi > lo:
        raise InputError(f"{name} image is constant (every voxel = {lo:g}): it carries no "
                         "information to register; check the file (an empty or failed export?)")
    return arr, g


def _percentiles(a: np.ndarray) -> tuple[float, float]:
    sample = np.asarray(a).ravel()[:: max(1, np.size(a) // 200000)]
    lo, hi = np.percentile(sample, [1, 99])
    return float(lo), float(hi)


def intensity_convention(image: np.ndarray) -> str:
    """``"ct"`` if ``image`` looks like CT in Hounsfield units — its 1st percentile below
    −500 (air) and its 99th above −200 (tissue) — else ``"other"``."""
    lo, hi = _percentiles(image)
    return "ct" if (lo < -500.0 and hi > -200.0) else "other"


def _check_conventions(F: np.ndarray, M: np.ndarray, normalize: str) -> list[str]:
    """Apply the intensity-convention rule of :func:`register`; return warning texts."""
    if normalize == "none":
        return []
    conv = {"fixed": intensity_convention(F), "moving": intensity_convention(M)}
    if conv["fixed"] != conv["moving"]:
        ct, other = ("fixed", "moving") if conv["fixed"] == "ct" else ("moving", "fixed")
        lo_c, _ = _percentiles(F if ct == "fixed" else M)
        lo_o, hi_o = _percentiles(M if ct == "fixed" else F)
        shifted = lo_o - 1024.0 < -500.0 and hi_o - 1024.0 > -200.0
        hint = " (a phase stored without its rescale intercept, HU + 1024?)" if shifted else ""
        raise InputError(
            f"the {ct} image looks like CT in HU (1st percentile {lo_c:.0f}) but the {other} "
            f"image does not (1st / 99th percentile {lo_o:.0f} / {hi_o:.0f}){hint}: the two "
            "phases do not share an intensity convention, so no displacement can match them; "
            "convert both to HU (stored * slope + intercept) first")
    found: list[str] = []
    if conv["fixed"] == "ct" or normalize == "hu":
        from voxlung.segment import check_hu

        for name, a in (("fixed", F), ("moving", M)):
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                ok = check_hu(a, f"{name} image")
            if not ok:
                text = "; ".join(str(w.message) for w in caught) or f"{name} image is not HU"
                if normalize == "hu":
                    raise InputError(f"normalize='hu' but {text}")
                found.append(text)
    return found


def normalize_intensities(fixed: np.ndarray, moving: np.ndarray, *, method: str = "auto",
                          dtype=np.float32) -> tuple[np.ndarray, np.ndarray, str]:
    """Map both images to a common scale of order 1; returns ``(F, M, method_used)``.

    * ``"hu"``: CT in Hounsfield units → density-like ``clip(HU + 1000, 0, 1200) / 1000``
      (air 0, water 1), the scale on which mass preservation holds;
    * ``"minmax"``: joint 0.5–99.5 percentile window to [0, 1];
    * ``"none"``: as given;
    * ``"auto"``: ``"hu"`` if the images look like CT (joint minimum below −500 and maximum
      above −200), else ``"minmax"``.

    Non-finite voxels are refused (:class:`~voxlung.errors.InputError` with their count and
    box, the rule of :mod:`voxlung.io.finite`): they used to become a plausible intensity
    (``+inf`` bone-like after the HU clip). The same map is applied to both images.
    """
    check_finite(fixed, "fixed image")
    check_finite(moving, "moving image")
    F = np.asarray(fixed, dtype=dtype)
    M = np.asarray(moving, dtype=dtype)
    if method == "auto":
        lo = min(float(np.nanmin(F)), float(np.nanmin(M)))
        hi = max(float(np.nanmax(F)), float(np.nanmax(M)))
        method = "hu" if (lo < -500 and hi > -200) else "minmax"
    if method == "hu":
        F = np.clip(F + 1000.0, 0.0, 1200.0) / 1000.0
        M = np.clip(M + 1000.0, 0.0, 1200.0) / 1000.0
    elif method == "minmax":
        both = np.concatenate([F[::2, ::2, ::2].ravel(), M[::2, ::2, ::2].ravel()])
        both = both[np.isfinite(both)]
        lo, hi = (np.percentile(both, [0.5, 99.5]) if both.size else (0.0, 1.0))
        if not hi > lo:
            lo, hi = (float(both.min()), float(both.max())) if both.size else (0.0, 1.0)
        scale = 1.0 / (hi - lo) if hi > lo else 1.0
        F = np.clip((F - lo) * scale, -0.5, 1.5)
        M = np.clip((M - lo) * scale, -0.5, 1.5)
    elif method != "none":
        raise InputError(f"normalize must be 'auto', 'hu', 'minmax' or 'none', got {method!r}")
    return (np.ascontiguousarray(F, dtype=dtype), np.ascontiguousarray(M, dtype=dtype), method)


#: options a preset may set beyond the pyramid counts, with their values when it does not
_METHOD_DEFAULTS = {"density": "none", "median": False, "data_norm": 0.0, "omega": 1.8,
                    "edge_data": 1.0, "ct_alpha": None, "density_sigma_mm": 12.0,
                    "ct_alpha_finest": None, "mask_ring": 0, "ring_data": 0.0,
                    "ring_eps": 0.0}


def _resolve(preset: str, **overrides) -> dict:
    if preset not in PRESETS:
        raise InputError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    opts = dict(_METHOD_DEFAULTS)
    opts.update(PRESETS[preset])
    opts.update({k: v for k, v in overrides.items() if v is not None})
    for key in ("levels", "warps", "iterations"):
        if int(opts[key]) < 1:
            raise InputError(f"{key} must be >= 1, got {opts[key]}")
        opts[key] = int(opts[key])
    if not (opts["alpha"] > 0 and np.isfinite(opts["alpha"])):
        raise InputError(f"alpha must be a finite number > 0, got {opts['alpha']}")
    explicit_alpha = overrides.get("alpha") is not None and overrides.get("ct_alpha") is None
    if explicit_alpha or opts["ct_alpha"] is None:
        opts["ct_alpha"] = opts["alpha"]  # an explicit alpha holds on every image
    if not (opts["ct_alpha"] > 0 and np.isfinite(opts["ct_alpha"])):
        raise InputError(f"ct_alpha must be a finite number > 0, got {opts['ct_alpha']}")
    if opts["model"] not in ("quadratic", "tv"):
        raise InputError(f"model must be 'quadratic' or 'tv', got {opts['model']!r}")
    opts["finest_level"] = int(min(max(opts["finest_level"], 0), opts["levels"] - 1))
    if opts["density"] not in ("none", "local"):
        raise InputError(f"density must be 'none' or 'local', got {opts['density']!r}")
    opts["median"] = bool(opts["median"])
    if not (np.isfinite(opts["data_norm"]) and opts["data_norm"] >= 0):
        raise InputError(f"data_norm must be a finite number >= 0, got {opts['data_norm']}")
    opts["data_norm"] = float(opts["data_norm"])
    if not 0.0 < opts["omega"] < 2.0:
        raise InputError(f"omega must lie in (0, 2), got {opts['omega']}")
    opts["omega"] = float(opts["omega"])
    if not (np.isfinite(opts["edge_data"]) and 0.0 <= opts["edge_data"] <= 1.0):
        raise InputError(f"edge_data must lie in [0, 1], got {opts['edge_data']}")
    opts["edge_data"] = float(opts["edge_data"])
    if overrides.get("ct_alpha_finest") is None and (
            opts["ct_alpha_finest"] is None or explicit_alpha
            or overrides.get("ct_alpha") is not None):
        opts["ct_alpha_finest"] = opts["ct_alpha"]  # an explicit alpha holds on every level
    if not (opts["ct_alpha_finest"] > 0 and np.isfinite(opts["ct_alpha_finest"])):
        raise InputError(f"ct_alpha_finest must be a finite number > 0, got "
                         f"{opts['ct_alpha_finest']}")
    opts["mask_ring"] = int(opts["mask_ring"])
    if opts["mask_ring"] < 0:
        raise InputError(f"mask_ring must be >= 0, got {opts['mask_ring']}")
    if not (np.isfinite(opts["ring_data"]) and 0.0 <= opts["ring_data"] <= 1.0):
        raise InputError(f"ring_data must lie in [0, 1], got {opts['ring_data']}")
    if not (np.isfinite(opts["ring_eps"]) and opts["ring_eps"] >= 0):
        raise InputError(f"ring_eps must be a finite number >= 0, got {opts['ring_eps']}")
    opts["ring_data"], opts["ring_eps"] = float(opts["ring_data"]), float(opts["ring_eps"])
    if not (np.isfinite(opts["density_sigma_mm"]) and opts["density_sigma_mm"] > 0):
        raise InputError(f"density_sigma_mm must be > 0, got {opts['density_sigma_mm']}")
    return opts


# -------------------------------------------------------------------------- API
def register(fixed, moving, *, mask=None, grid: VoxelGrid | None = None,
             moving_grid: VoxelGrid | None = None, preset: str = "default",
             levels: int | None = None, warps: int | None = None, iterations: int | None = None,
             alpha: float | None = None, model: str | None = None,
             finest_level: int | None = None, sliding: bool | None = None,
             slide_weight: float = 0.0, normalize: str = "auto", mass_preserving: bool = False,
             omega: float | None = None, min_size: int = 8, dtype=np.float32,
             inverse_consistency: bool = False, fixed_landmarks=None, moving_landmarks=None,
             diagnostics: bool = True, progress=None, density: str | None = None,
             median: bool | None = None, data_norm: float | None = None,
             edge_data: float | None = None, ct_alpha: float | None = None,
             ct_alpha_finest: float | None = None, mask_ring: int | None = None,
             ring_data: float | None = None, ring_eps: float | None = None,
             density_sigma_mm: float | None = None
             ) -> RegistrationResult:
    """Deformable registration of two CT volumes by multiresolution variational optical flow.

    Finds ``u`` on the fixed grid such that ``moving(X + u(X)) ≈ fixed(X)``: a Gaussian
    pyramid (anisotropy-aware), several warps per level, and at each warp a Horn–Schunck
    (``model="quadratic"``) or robust TV-L1-type (``model="tv"``) energy linearised by a
    local Taylor expansion, solved by red-black SOR (numba). See
    :mod:`voxlung.registration._optical_flow` for the energy.

    Parameters
    ----------
    fixed, moving : ndarray ``[z, y, x]`` with ``grid``, an ``(array, VoxelGrid)`` tuple (as
        :func:`voxlung.io.read_image` returns) or a ``SimpleITK.Image``
        The reference (e.g. end-exhale) and the target phase; same lattice required.
    mask : ndarray of bool, ``grid.shape``, optional
        Lung mask on the fixed grid: statistics are reported inside it, and with
        ``sliding`` the smoothness term is applied inside and outside separately.
    grid, moving_grid : VoxelGrid, optional
        Geometry for plain arrays (``moving_grid`` defaults to ``grid``). Without any, unit
        spacing is assumed.
    preset : {"fast", "default", "accurate"}
        Settings in :data:`PRESETS`; any of ``levels, warps, iterations, alpha, ct_alpha,
        model, finest_level, density, median, data_norm, edge_data, ct_alpha_finest,
        mask_ring, ring_data, ring_eps, density_sigma_mm`` given explicitly
        overrides the preset. On the registration evaluation set (POPI texture, 3.9 mm, four
        independent motion models with and without density change; README, "Registration")
        they are ordered by accuracy — mean endpoint error over the eight pairs / time per
        pair (2 threads, medians of 3, shared machine, loaded): ``fast`` 1.72 mm / 0.8–1.7 s
        (half resolution), ``default`` 0.64 mm / 2.6–5.1 s (0.38–0.46× demons' time on the
        eight pairs of the run), ``accurate`` 0.61 mm / 4.1–9.6 s (6 warps per level, 20
        sweeps at ω = 1.9; best on the mechanical pairs, 0.61 and 0.74 mm against default's
        0.68 and 0.84); SimpleITK demons 1.34 mm / 6.1–12 s in the same run. Mean error
        ≤ 0.8× demons' on all eight pairs (``default`` 0.28–0.78×; the random-field pairs
        0.78× and 0.73×).
    levels : int
        Maximum number of pyramid levels (coarsest at least ``min_size`` voxels per halved
        axis).
    warps, iterations : int
        Linearisations per level and SOR sweeps per linearisation.
    alpha : float
        Smoothness weight α (squared normalised-intensity units; spacing independent); on CT
        images the preset's ``ct_alpha`` is used instead unless ``alpha`` is given.
    model : {"quadratic", "tv"}
    finest_level : int
        Stop at this pyramid level (0 = full resolution) and resample the field up.
    sliding : bool, optional
        Smooth inside and outside ``mask`` separately (default: True when a mask is given).
    slide_weight : float in [0, 1]
        Coupling left across the mask boundary when sliding (0 = free sliding).
    normalize : {"auto", "hu", "minmax", "none"}
        Intensity normalisation, see :func:`normalize_intensities`. **Intensity-convention
        rule** (checked before any work, except with ``"none"``, where the user vouches for
        the intensities): each image is classified by :func:`intensity_convention` — CT in
        HU (air and tissue present) or other. Both must have the same class, else
        :class:`~voxlung.errors.InputError` (typically a phase stored without its rescale
        intercept, HU + 1024, against one in HU: it used to give 48 % folding). When they
        look like CT, or with ``"hu"``, each image also passes the HU plausibility check of
        :func:`voxlung.segment.check_hu`: a failure is an error with ``"hu"`` and a warning
        (also in ``diagnostics["warnings"]``) with ``"auto"``. Synthetic images on any other
        scale (e.g. [0, 1]) are both "other" and are registered as before.
    mass_preserving : bool
        Use the lagged mass-preserving data term ``ρ_M(X + u) det(I + ∇u) = ρ_F(X)``
        (densities from HU; use with ``normalize="hu"``). Superseded by ``density="local"``,
        which the presets use: the lagged Jacobian feeds the flow's own errors back into the
        data term and folded on the issue-12 density pair.
    density : {"none", "local"}, optional
        ``"local"`` (every preset): inside the mask, the warped moving image is scaled by the
        smooth local ratio of lung densities
        (:func:`~voxlung.registration._optical_flow.local_density_ratio`, window
        ``density_sigma_mm``), so parenchyma that is darker or
        brighter in the other phase (HU + 1000 ∝ 1/J) still matches; it is ≈ 1 where
        nothing changed.
    median : bool, optional
        Compartment-wise 3³ median of the flow after every warp (every preset): the outlier
        guard (no voxel jumps tens of mm in the textureless airway lumen), blind to the
        jump across the mask boundary.
    data_norm : float, optional
        ζ (mm⁻¹ on the density scale; presets 0.05 = 50 HU/mm) of the normalised data term
        ``ζ² / (|∇I|² + ζ²)``, so the pleura and vessel walls stop dominating the
        parenchyma's texture. ``density``, ``median`` and ``data_norm`` are the lung-CT terms:
        they act only on images normalised as CT (``normalize`` resolved to ``"hu"``; other
        images, e.g. synthetic textures in [0, 1], are registered as before), and
        ``diagnostics["hu_terms"]`` says what ran.
    ct_alpha : float, optional
        The smoothness weight α used on CT images (``normalize`` resolved to ``"hu"``; presets
        0.005, against ``alpha`` 0.02 on other images). On the density scale (air 0, water 1)
        the parenchyma's texture has a far smaller contrast than a [0, 1] texture, so the
        same α smooths much more; 0.005 was chosen on the evaluation set (``default``, mean
        EPE over the eight pairs 0.87 → 0.68 mm with ``data_norm`` 0.025 and ``edge_data``
        0.3; α 0.0025 was no better). An explicit ``alpha`` is used on every image.
    edge_data : float in [0, 1], optional
        Weight of the data term in the one-voxel layer on both sides of the mask boundary
        (presets 0.3; 1 = off; a lung-CT term like the three above, and only with
        ``sliding``). There the trilinear samples mix lung and chest wall that slide along
        each other, and the segmentation error of the mask lives there, so the smoothness
        inside each compartment carries more of the flow. Measured on the evaluation set
        (``default``, α = 0.005, ζ = 0.05; mean EPE over the four pairs without density
        change): 0.74 mm without, 0.70 mm with 0.3; 0 (no data at all in the layer) is
        worse on the random-field pair (0.78 → 1.06 mm).
    ct_alpha_finest : float, optional
        α on the finest (input) level of CT images (``default`` and ``accurate`` 0.003;
        ``ct_alpha`` holds on the coarser levels, and an explicit ``alpha`` or ``ct_alpha``
        on all of them unless this is given too). Measured on the evaluation set with the
        ring below (``default``, mean EPE): 0.005 → 0.003 took ``random`` 0.665 → 0.629 mm
        and ``mechanical`` 0.704 → 0.679, and cost ``analytic`` 0.521 → 0.561 mm.
    mask_ring, ring_data, ring_eps : int, float in [0, 1], float, optional
        On the finest level of CT images with ``sliding``, the lung compartment is grown by
        ``mask_ring`` face-neighbour layers (``default``/``accurate`` 1; 0 = off; a user's
        segmentation misses lung at its edge: 1.6 k of 89 k lung voxels on the evaluation
        set), with data weight ``ring_data`` (0.3) in the ring, times the robust weight
        ``ε² / (ρ² + ε²)`` of its current residual ρ with ε = ``ring_eps`` (0.1, 100 HU;
        0 = off), so the chest wall's texture that does not move with the lung (a rigid
        wall the lung slides along) stops dragging it. Measured (``default``, mean EPE
        ``random`` / ``mechanical`` / ``analytic``, mm): no ring 0.738 / 0.625 / 0.591
        (24 mm density window), ring without data 0.708 / 0.618 / –, ring 0.3 without the
        robust weight 0.642 / 1.102 / – (the rigid wall drags the lung), with it and α 0.003
        0.629 / 0.679 / 0.561. With an exact (not segmented) mask the ring only adds chest
        wall to the lung: pass ``mask_ring=0`` (quick phantom, truth mask, landmark error
        0.437 mm without, 0.505 mm with the ring).
    density_sigma_mm : float, optional
        Gaussian σ (mm) of the local density ratio of ``density="local"`` (``default`` and
        ``accurate`` 24, ``fast`` 12): a narrower window also absorbs misalignment as if it
        were density change (12 → 24 mm: ``random`` 0.768 → 0.738, ``mechanical``
        0.691 → 0.625, ``mechanical+density`` 0.77 → 0.71 mm, the others within 0.01 mm;
        on the coarse 7.8 mm test pair it costs 1.35 → 1.63 mm).
    omega : float in (0, 2), optional
        SOR relaxation factor; default the preset's (``default`` and ``accurate`` 1.9,
        ``fast`` 1.8). With 12 sweeps per warp ω = 1.9 gave the same errors as 30 sweeps
        at ω = 1.8 on the evaluation set (α = 0.02: mechanical pair 1.17 mm both; 10 sweeps
        at 1.8: 1.25 mm; ω = 1.95 overshoots: 1.25 mm); with 6 warps and ``ct_alpha``
        0.005, 20 sweeps at 1.9 matched 30 at 1.8 to 0.01 mm on all eight pairs.
    dtype : numpy float dtype
        Working precision (float32 default; float64 gives the same field to better than
        1e-5 mm: 2e-7 mm measured on a 24³ smooth-field pair).
    inverse_consistency : bool
        Also register moving → fixed and report the inverse-consistency error (twice the time).
    fixed_landmarks, moving_landmarks : (N, 3) array_like, LPS mm, optional
        Landmark pairs; their error (snapped and unsnapped) goes into the diagnostics.
    diagnostics : bool
        Compute Jacobian, residual and τ statistics (τ is always computed).
    progress : callable(str), optional
        Receives one line per finished level.

    Returns
    -------
    RegistrationResult
        ``displacement`` (mm, LPS, fixed grid), ``confidence`` τ, ``diagnostics``
        (``diagnostics["warnings"]``: list of str, the warnings below, for the JSON report).

    Raises
    ------
    InputError
        Images of different shape, spacing, origin or direction; a mask of the wrong shape;
        a bad option; NaN/inf voxels (count and box); an image that carries no information
        (constant); images with different intensity conventions (rule above); non-finite
        landmarks (with the row).
    ConvergenceError
        The flow became non-finite at some pyramid level (raised before it is warped again:
        a NaN flow is never replaced by zeros and returned).

    Notes
    -----
    With a mask on CT images, ``diagnostics["mask_check"]``
    (:func:`~voxlung.registration.diagnostics.mask_disagreement`) counts lung-looking voxels
    just outside the mask that move unlike the lung beside them; above
    :data:`MASK_WARN_FRACTION` of the mask it warns (the mask misses lung).

    Warns
    -----
    FoldingWarning
        det J <= 0 in more than :data:`FOLDING_WARN_FRACTION` (1 %) of the mask (of the image
        without a mask).
    UserWarning
        CT-like images that fail the HU plausibility check (``normalize="auto"``).
    """
    t_start = time.perf_counter()
    F0, g = _as_image(fixed, grid, "fixed")
    M0, gm = _as_image(moving, moving_grid if moving_grid is not None else grid, "moving")
    try:
        g.check_same(gm, "moving image")
    except ValueError as exc:
        raise InputError(str(exc)) from None
    dtype = np.dtype(dtype)
    if dtype not in (np.float32, np.float64):
        raise InputError(f"dtype must be float32 or float64, got {dtype}")
    if not 0.0 <= slide_weight <= 1.0:
        raise InputError(f"slide_weight must lie in [0, 1], got {slide_weight}")
    opts = _resolve(preset, levels=levels, warps=warps, iterations=iterations, alpha=alpha,
                    model=model, finest_level=finest_level, density=density, median=median,
                    data_norm=data_norm, omega=omega, edge_data=edge_data, ct_alpha=ct_alpha,
                    ct_alpha_finest=ct_alpha_finest, mask_ring=mask_ring, ring_data=ring_data,
                    ring_eps=ring_eps, density_sigma_mm=density_sigma_mm)
    if mask is not None:
        if isinstance(mask, tuple) and len(mask) == 2 and isinstance(mask[1], VoxelGrid):
            try:
                g.check_same(mask[1], "mask")
            except ValueError as exc:
                raise InputError(str(exc)) from None
            mask = mask[0]
        mask = np.asarray(mask)
        try:
            g.check_array(mask, "mask")
        except ValueError as exc:
            raise InputError(str(exc)) from None
        mask = mask.astype(bool)
        if not mask.any():
            raise InputError("mask is empty")
    sliding = (mask is not None) if sliding is None else bool(sliding)
    if sliding and mask is None:
        raise InputError("sliding=True needs a mask")
    if (fixed_landmarks is None) != (moving_landmarks is None):
        raise InputError("give both fixed_landmarks and moving_landmarks")
    if fixed_landmarks is not None:
        fixed_landmarks = _check_landmarks(fixed_landmarks, "fixed_landmarks")
        moving_landmarks = _check_landmarks(moving_landmarks, "moving_landmarks")
        if fixed_landmarks.shape != moving_landmarks.shape:
            raise InputError(f"fixed_landmarks ({len(fixed_landmarks)}) and moving_landmarks "
                             f"({len(moving_landmarks)}) must correspond one to one")
    warn_texts = _check_conventions(F0, M0, normalize)
    labels = (mask.astype(np.uint8) if sliding else np.zeros(g.shape, dtype=np.uint8))
    F, M, norm_used = normalize_intensities(F0, M0, method=normalize, dtype=dtype)
    hu_terms = norm_used == "hu"  # the lung-CT terms: defined on the density scale of CT
    alpha_used = opts["ct_alpha"] if hu_terms else opts["alpha"]
    solver = partial(_solver, alpha=alpha_used, warps=opts["warps"],
                     iterations=opts["iterations"], model=opts["model"],
                     slide=(slide_weight if sliding else 1.0), omega=opts["omega"],
                     mass_preserving=mass_preserving,
                     density=opts["density"] if hu_terms else "none",
                     median=opts["median"] and hu_terms,
                     data_norm=opts["data_norm"] if hu_terms else 0.0,
                     edge_data=opts["edge_data"] if hu_terms else 1.0,
                     density_sigma_mm=opts["density_sigma_mm"],
                     finest_shape=g.shape,
                     finest=({"alpha": opts["ct_alpha_finest"], "mask_ring": opts["mask_ring"],
                              "ring_data": opts["ring_data"], "ring_eps": opts["ring_eps"]}
                             if hu_terms and sliding else
                             {"alpha": opts["ct_alpha_finest"]} if hu_terms else {}))
    u_lat, level_info = coarse_to_fine(F, M, g, labels, solver, levels=opts["levels"],
                                       min_size=min_size, finest_level=opts["finest_level"],
                                       progress=progress)
    _check_flow(u_lat, "the final flow")
    t_solve = time.perf_counter() - t_start

    from voxlung.registration.warp import warp_image

    identity = np.allclose(g.direction, np.eye(3))
    u = u_lat if identity else g.vector_to_world(u_lat).astype(dtype)
    del u_lat
    warped, valid = warp_image(M, g, u, return_valid=True)
    tau, tau_info = _diag.confidence_map(F, warped, g, valid=valid, u=u, mask=mask)
    diag: dict = {"normalize": norm_used, "levels": level_info, "seconds_solve": t_solve,
                  "hu_terms": {"density": opts["density"] if hu_terms else "none",
                               "median": opts["median"] and hu_terms,
                               "data_norm": opts["data_norm"] if hu_terms else 0.0,
                               "edge_data": opts["edge_data"] if hu_terms else 1.0,
                               "alpha": alpha_used,
                               "alpha_finest": (opts["ct_alpha_finest"] if hu_terms
                                                else alpha_used),
                               "mask_ring": (opts["mask_ring"] if hu_terms and sliding
                                             else 0),
                               "ring_data": opts["ring_data"],
                               "ring_eps": opts["ring_eps"],
                               "density_sigma_mm": opts["density_sigma_mm"]},
                  "confidence": tau_info, "sliding": sliding, "warnings": []}
    jac = _diag.jacobian_stats(u, g, mask)
    if jac["folding_fraction"] > FOLDING_WARN_FRACTION:
        where = "inside the mask" if mask is not None else "of the image"
        warn_texts.append(
            f"the registered field folds (det J <= 0) in {100 * jac['folding_fraction']:.2f} % "
            f"{where} (min det J {jac['min']:.2f}; more than {100 * FOLDING_WARN_FRACTION:g} %"
            "): it is not a usable deformation; check that both images use the same intensity "
            "convention, or increase alpha")
    for text in warn_texts:
        diag["warnings"].append(text)
        category = FoldingWarning if "folds" in text else UserWarning
        warnings.warn(text, category, stacklevel=2)
    if mask is not None and diagnostics and norm_used == "hu":
        mc = _diag.mask_disagreement(F, u, g, mask)
        diag["mask_check"] = mc
        if mc["fraction_of_mask"] > MASK_WARN_FRACTION:
            text = (f"the mask disagrees with the image: {mc['moving_unlike_lung']} lung-like "
                    f"voxels (HU < -500) just outside it ({100 * mc['fraction_of_mask']:.1f} % "
                    "of the mask) move more than 3 mm unlike the lung beside them; check the "
                    "lung segmentation (vessels filled, the whole base included)")
            diag["warnings"].append(text)
            warnings.warn(text, UserWarning, stacklevel=2)
    if diagnostics:
        diag["jacobian"] = jac
        diag["residual_before"] = _diag.residual_stats(F, M, mask)
        diag["residual_after"] = _diag.residual_stats(F, warped, mask)
        diag["residual_units"] = "normalised intensity" if norm_used != "none" else "input"
    del warped
    if fixed_landmarks is not None:
        diag["landmarks"] = {
            "unsnapped": _diag.landmark_error(u, g, fixed_landmarks, moving_landmarks),
            "snapped": _diag.landmark_error(u, g, fixed_landmarks, moving_landmarks, snap=True)}
    if inverse_consistency:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # reported by the forward run already
            back = register((M0, g), (F0, g), mask=None, preset=preset, levels=levels,
                            warps=warps, iterations=iterations, alpha=alpha, model=model,
                            finest_level=finest_level, sliding=False, normalize=normalize,
                            mass_preserving=mass_preserving, omega=omega, min_size=min_size,
                            ct_alpha=ct_alpha,
                            dtype=dtype, diagnostics=False)
        diag["inverse_consistency"] = _diag.inverse_consistency(u, back.displacement, g, mask)
        diag["inverse_consistency"]["note"] = ("backward registration without a mask (the mask "
                                               "lives on the fixed grid)")
    diag["seconds_total"] = time.perf_counter() - t_start
    options = dict(opts, preset=preset, normalize=normalize, mass_preserving=mass_preserving,
                   sliding=sliding, slide_weight=slide_weight,
                   dtype=str(dtype), min_size=min_size)
    return RegistrationResult(u, g, tau, diag, options)


def _check_landmarks(points, name: str) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"{name}: landmarks must have shape (N, 3) (LPS mm), got {pts.shape}")
    bad = ~np.all(np.isfinite(pts), axis=1)
    if bad.any():
        row = int(np.argmax(bad))
        raise InputError(f"{name}: {int(bad.sum())} landmarks are not finite (first: row "
                         f"{row + 1} of {len(pts)}, {pts[row].tolist()}); every statistic "
                         "would be NaN — fix or remove them (and their partners)")
    return pts


def _check_flow(u: np.ndarray, where: str) -> None:
    """Raise ConvergenceError if the flow holds NaN/inf (the iteration diverged)."""
    if not np.all(np.isfinite(u)):
        n_bad = int(np.sum(~np.all(np.isfinite(u), axis=-1)))
        raise ConvergenceError(
            f"registration diverged: {where} has {n_bad} voxels with a non-finite "
            f"displacement (grid {u.shape[:3]}); a bug or degenerate input — try a larger "
            "alpha, a smaller omega, or model='quadratic'")


def _solver(F, M, grid, u, labels, *, finest_shape=None, finest=None, **kw):
    """One level of :func:`solve_level`; on the input lattice (``finest_shape``) the
    ``finest`` settings apply: its own α, and the lung compartment grown by ``mask_ring``
    voxels with data weight ``ring_data`` in the ring."""
    if finest and tuple(grid.shape) == tuple(finest_shape):
        kw["alpha"] = finest.get("alpha", kw["alpha"])
        if finest.get("mask_ring", 0) > 0 and labels.any():
            orig = labels > 0
            labels, ring = dilate_labels(labels, finest["mask_ring"])
            kw.update(ring=ring, ring_data=finest["ring_data"], ring_eps=finest["ring_eps"],
                      region=orig)
    u = solve_level(F, M, grid, u, labels, **kw)
    _check_flow(u, f"the flow of pyramid level {grid.shape}")  # before it is warped again
    return u
