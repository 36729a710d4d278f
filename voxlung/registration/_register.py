"""Public registration entry point :func:`register` and its result (DESIGN §4).

:func:`register` reads as its three concerns: the inputs are checked
(:mod:`voxlung.registration.inputs`), the flow is solved coarse to fine
(:func:`~voxlung.registration._pyramid.coarse_to_fine` with the one-level solver of
:mod:`voxlung.registration._optical_flow`), and the diagnostics are computed
(:mod:`voxlung.registration.diagnostics`). Its settings are one
:class:`~voxlung.registration.options.RegistrationOptions`.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from voxlung.errors import ConvergenceError, InputError
from voxlung.grid import LatticeReorder, VoxelGrid
from voxlung.registration import diagnostics as _diag
from voxlung.registration._optical_flow import dilate_labels, solve_level
from voxlung.registration._pyramid import coarse_to_fine
from voxlung.registration.inputs import (
    as_image,
    check_conventions,
    check_landmark_pair,
    check_mask,
    normalize_intensities,
)
from voxlung.registration.options import RegistrationOptions, resolve_options
from voxlung.registration.warp import warp_image

__all__ = ["register", "RegistrationResult", "FoldingWarning", "FOLDING_WARN_FRACTION",
           "MASK_WARN_FRACTION"]

#: folding (det J <= 0) inside the mask above this fraction makes a :class:`FoldingWarning`
FOLDING_WARN_FRACTION = 0.01
#: lung-like voxels outside the mask moving unlike the lung (``diagnostics["mask_check"]``),
#: as a fraction of the mask, above which :func:`register` warns
MASK_WARN_FRACTION = 0.02

#: the overrides that the backward run of ``inverse_consistency`` applies to the options
#: (or preset) it starts from: the pyramid and solver settings, not the lung-CT terms
BACKWARD_OVERRIDES = ("levels", "warps", "iterations", "alpha", "ct_alpha", "model",
                      "finest_level", "omega", "normalize", "mass_preserving", "min_size",
                      "dtype")


class FoldingWarning(UserWarning):
    """The registered field folds (det J <= 0) in more than 1 % of the mask: not a usable
    deformation (inputs with different intensity conventions, too small α, ...)."""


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
        The settings used:
        :meth:`~voxlung.registration.options.RegistrationOptions.as_dict` of the resolved
        options, with ``preset`` (the preset's name, None for other options) and
        ``sliding`` resolved.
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


@dataclass(frozen=True)
class _Pair:
    """The checked inputs of one :func:`register` call."""

    fixed: np.ndarray
    moving: np.ndarray
    grid: VoxelGrid
    mask: np.ndarray | None
    sliding: bool
    fixed_points: np.ndarray | None
    moving_points: np.ndarray | None
    order: LatticeReorder


# -------------------------------------------------------------------------- API
def register(fixed, moving, *, options: RegistrationOptions | str | None = None, mask=None,
             grid: VoxelGrid | None = None, moving_grid: VoxelGrid | None = None,
             fixed_landmarks=None, moving_landmarks=None, progress=None,
             preset: str | None = None, **overrides) -> RegistrationResult:
    """Deformable registration of two CT volumes by multiresolution variational optical flow.

    Finds ``u`` on the fixed grid such that ``moving(X + u(X)) ≈ fixed(X)``: a Gaussian
    pyramid (anisotropy-aware), several warps per level, and at each warp a Horn–Schunck
    (``model="quadratic"``) or robust TV-L1-type (``model="tv"``) energy linearised by a
    local Taylor expansion, solved by red-black SOR (numba). See
    :mod:`voxlung.registration._optical_flow` for the energy and
    :class:`~voxlung.registration.options.RegistrationOptions` for every setting.

    Parameters
    ----------
    fixed, moving : ndarray ``[z, y, x]`` with ``grid``, an ``(array, VoxelGrid)`` tuple (as
        :func:`voxlung.io.read_image` returns) or a ``SimpleITK.Image``
        The reference (e.g. end-exhale) and the target phase; same lattice required.
    options : RegistrationOptions or {"fast", "default", "accurate"}, optional
        The settings, or the name of a preset in
        :data:`~voxlung.registration.options.PRESETS` (default ``"default"``).
    mask : ndarray of bool, ``grid.shape``, optional
        Lung mask on the fixed grid: statistics are reported inside it, and with
        ``sliding`` the smoothness term is applied inside and outside separately.
    grid, moving_grid : VoxelGrid, optional
        Geometry for plain arrays (``moving_grid`` defaults to ``grid``). Without any, unit
        spacing is assumed.
    fixed_landmarks, moving_landmarks : (N, 3) array_like, LPS mm, optional
        Landmark pairs; their error (snapped and unsnapped) goes into the diagnostics.
    progress : callable(str), optional
        Receives one line per finished level.
    preset : {"fast", "default", "accurate"}, optional
        The name of a preset, as ``options`` (the keyword before the options object).
    **overrides
        Fields of :class:`~voxlung.registration.options.RegistrationOptions` that replace
        those of ``options`` (:meth:`~voxlung.registration.options.RegistrationOptions.replace`:
        an explicit ``alpha`` holds on every image and level unless ``ct_alpha`` or
        ``ct_alpha_finest`` are given too); a value None means "not given".

    Returns
    -------
    RegistrationResult
        ``displacement`` (mm, LPS, on the fixed image's own grid, in its stored axis order:
        the flow is solved on the canonical lattice of :meth:`VoxelGrid.canonical
        <voxlung.grid.VoxelGrid.canonical>`, so images stored with permuted or flipped axes
        give the same field at the same world points), ``confidence`` τ, ``diagnostics``
        (``diagnostics["warnings"]``: list of str, the warnings below, for the JSON report).

    Raises
    ------
    RegistrationOptionError
        An unknown option (:class:`~voxlung.registration.options.UnknownRegistrationOptionError`)
        or a value outside what it allows; both an :class:`~voxlung.errors.InputError`.
    InputError
        Images of different shape, spacing, origin or direction; a mask of the wrong shape;
        NaN/inf voxels (count and box); an image that carries no information (constant);
        images with different intensity conventions (rule below); non-finite landmarks
        (with the row).
    ConvergenceError
        The flow became non-finite at some pyramid level (raised before it is warped again:
        a NaN flow is never replaced by zeros and returned).

    Warns
    -----
    FoldingWarning
        det J <= 0 in more than :data:`FOLDING_WARN_FRACTION` (1 %) of the mask (of the image
        without a mask).
    UserWarning
        CT-like images that fail the HU plausibility check (``normalize="auto"``); a mask
        that misses lung (below).

    Notes
    -----
    **Intensity-convention rule** (checked before any work, except with ``normalize="none"``,
    where the user vouches for the intensities): each image is classified by
    :func:`~voxlung.registration.inputs.intensity_convention`, CT in HU (air and tissue
    present) or other. Both must have the same class, else
    :class:`~voxlung.errors.InputError` (typically a phase stored without its rescale
    intercept, HU + 1024, against one in HU). When they look like CT, or with
    ``normalize="hu"``, each image also passes the HU plausibility check of
    :func:`voxlung.segment.check_hu`: a failure is an error with ``"hu"`` and a warning (also
    in ``diagnostics["warnings"]``) with ``"auto"``. Synthetic images on any other scale
    (e.g. [0, 1]) are both "other".

    With a mask on CT images, ``diagnostics["mask_check"]``
    (:func:`~voxlung.registration.diagnostics.mask_disagreement`) counts lung-looking voxels
    just outside the mask that move unlike the lung beside them; above
    :data:`MASK_WARN_FRACTION` of the mask it warns (the mask misses lung).

    With ``inverse_consistency`` the backward registration (moving → fixed) runs without a
    mask from ``options`` with the overrides named in :data:`BACKWARD_OVERRIDES`.
    """
    t_start = time.perf_counter()
    base, opts, name, given = resolve_options(options, preset, **overrides)
    run = opts.resolved()
    pair = _check_inputs(fixed, moving, run, grid=grid, moving_grid=moving_grid, mask=mask,
                         fixed_landmarks=fixed_landmarks, moving_landmarks=moving_landmarks)
    warn_texts = check_conventions(pair.fixed, pair.moving, run.normalize)
    F, M, norm_used = normalize_intensities(pair.fixed, pair.moving, method=run.normalize,
                                            dtype=run.dtype)
    terms = _lung_ct_terms(run, hu=norm_used == "hu", sliding=pair.sliding)
    u, level_info = _solve(F, M, pair, run, terms, progress)
    diag: dict = {"normalize": norm_used, "levels": level_info,
                  "seconds_solve": time.perf_counter() - t_start, "hu_terms": terms}
    tau, more = _diagnose(F, M, u, pair, run, norm_used, warn_texts)
    diag.update(more)
    for text in diag["warnings"]:
        category = FoldingWarning if "folds" in text else UserWarning
        warnings.warn(text, category, stacklevel=2)
    if run.inverse_consistency:
        back = base.replace(**{k: v for k, v in given.items() if k in BACKWARD_OVERRIDES},
                            sliding=False, inverse_consistency=False, diagnostics=False)
        diag["inverse_consistency"] = _inverse_consistency(pair, u, back)
    diag["seconds_total"] = time.perf_counter() - t_start
    order = pair.order
    return RegistrationResult(order.undo(u), order.source, order.undo(tau), diag,
                              dict(run.as_dict(), preset=name, sliding=pair.sliding))


# ------------------------------------------------------------------------ inputs
def _check_inputs(fixed, moving, run: RegistrationOptions, *, grid, moving_grid, mask,
                  fixed_landmarks, moving_landmarks) -> _Pair:
    """Images on one lattice, the mask on it, ``sliding`` resolved, the landmarks; all on
    the canonical lattice of the fixed grid (:meth:`~voxlung.grid.VoxelGrid.canonical`:
    the same voxels in the axis order nearest to LPS, so that an image stored with permuted
    or flipped axes is registered alike; ``order`` undoes it)."""
    F0, g = as_image(fixed, grid, "fixed")
    M0, gm = as_image(moving, moving_grid if moving_grid is not None else grid, "moving")
    try:
        g.check_same(gm, "moving image")
    except ValueError as exc:
        raise InputError(str(exc)) from None
    if mask is not None:
        mask = check_mask(mask, g)
    sliding = (mask is not None) if run.sliding is None else run.sliding
    if sliding and mask is None:
        raise InputError("sliding=True needs a mask")
    X, Y = check_landmark_pair(fixed_landmarks, moving_landmarks)
    order = g.canonical()
    return _Pair(order.apply(F0), order.apply(M0), order.grid,
                 None if mask is None else order.apply(mask), sliding, X, Y, order)


# ------------------------------------------------------------------------ solve
def _lung_ct_terms(run: RegistrationOptions, *, hu: bool, sliding: bool) -> dict:
    """The terms that run (``diagnostics["hu_terms"]``): on images normalised as CT
    (``hu``) the lung-CT terms and α of ``run`` (resolved options), on others the plain
    method with ``alpha``; the mask ring only with ``sliding``."""
    alpha = run.ct_alpha if hu else run.alpha
    return {"density": run.density if hu else "none",
            "median": run.median and hu,
            "data_norm": run.data_norm if hu else 0.0,
            "edge_data": run.edge_data if hu else 1.0,
            "alpha": alpha,
            "alpha_finest": run.ct_alpha_finest if hu else alpha,
            "mask_ring": run.mask_ring if hu and sliding else 0,
            "ring_data": run.ring_data,
            "ring_eps": run.ring_eps,
            "density_sigma_mm": run.density_sigma_mm}


def _solve(F, M, pair: _Pair, run: RegistrationOptions, terms: dict, progress):
    """The coarse-to-fine solve: ``(u, level_info)``, ``u`` in world (LPS) components."""
    g = pair.grid
    labels = (pair.mask.astype(np.uint8) if pair.sliding else np.zeros(g.shape, dtype=np.uint8))
    solver = partial(_solve_one_level, terms=terms, finest_shape=tuple(g.shape),
                     warps=run.warps, iterations=run.iterations, model=run.model,
                     slide=(run.slide_weight if pair.sliding else 1.0), omega=run.omega,
                     mass_preserving=run.mass_preserving, density=terms["density"],
                     median=terms["median"], data_norm=terms["data_norm"],
                     edge_data=terms["edge_data"], density_sigma_mm=terms["density_sigma_mm"])
    u_lat, level_info = coarse_to_fine(F, M, g, labels, solver, levels=run.levels,
                                       min_size=run.min_size, finest_level=run.finest_level,
                                       progress=progress)
    _check_flow(u_lat, "the final flow")
    if np.allclose(g.direction, np.eye(3)):
        return u_lat, level_info
    return g.vector_to_world(u_lat).astype(run.dtype), level_info


def _solve_one_level(F, M, grid, u, labels, *, terms: dict, finest_shape, **kw):
    """One level of :func:`solve_level`; on the input lattice (``finest_shape``) its own α,
    and the lung compartment grown by ``mask_ring`` voxels with data weight ``ring_data``
    in the ring."""
    kw["alpha"] = terms["alpha"]
    if tuple(grid.shape) == tuple(finest_shape):
        kw["alpha"] = terms["alpha_finest"]
        if terms["mask_ring"] > 0 and labels.any():
            orig = labels > 0
            labels, ring = dilate_labels(labels, terms["mask_ring"])
            kw.update(ring=ring, ring_data=terms["ring_data"], ring_eps=terms["ring_eps"],
                      region=orig)
    u = solve_level(F, M, grid, u, labels, **kw)
    _check_flow(u, f"the flow of pyramid level {grid.shape}")  # before it is warped again
    return u


def _check_flow(u: np.ndarray, where: str) -> None:
    """Raise ConvergenceError if the flow holds NaN/inf (the iteration diverged)."""
    if not np.all(np.isfinite(u)):
        n_bad = int(np.sum(~np.all(np.isfinite(u), axis=-1)))
        raise ConvergenceError(
            f"registration diverged: {where} has {n_bad} voxels with a non-finite "
            f"displacement (grid {u.shape[:3]}); a bug or degenerate input — try a larger "
            "alpha, a smaller omega, or model='quadratic'")


# ------------------------------------------------------------------ diagnostics
def _diagnose(F, M, u, pair: _Pair, run: RegistrationOptions, norm_used: str,
              warn_texts: list[str]) -> tuple[np.ndarray, dict]:
    """τ and the diagnostics of the field ``u`` (all but inverse consistency); the texts of
    every warning, in ``diag["warnings"]``, the intensity checks' ``warn_texts`` first."""
    g, mask = pair.grid, pair.mask
    warped, valid = warp_image(M, g, u, return_valid=True)
    tau, tau_info = _diag.confidence_map(F, warped, g, valid=valid, u=u, mask=mask)
    diag: dict = {"confidence": tau_info, "sliding": pair.sliding,
                  "warnings": list(warn_texts)}
    jac = _diag.jacobian_stats(u, g, mask)
    if jac["folding_fraction"] > FOLDING_WARN_FRACTION:
        diag["warnings"].append(_folding_text(jac, mask is not None))
    if mask is not None and run.diagnostics and norm_used == "hu":
        mc = _diag.mask_disagreement(F, u, g, mask)
        diag["mask_check"] = mc
        if mc["fraction_of_mask"] > MASK_WARN_FRACTION:
            diag["warnings"].append(
                f"the mask disagrees with the image: {mc['moving_unlike_lung']} lung-like "
                f"voxels (HU < -500) just outside it ({100 * mc['fraction_of_mask']:.1f} % "
                "of the mask) move more than 3 mm unlike the lung beside them; check the "
                "lung segmentation (vessels filled, the whole base included)")
    if run.diagnostics:
        diag["jacobian"] = jac
        diag["residual_before"] = _diag.residual_stats(F, M, mask)
        diag["residual_after"] = _diag.residual_stats(F, warped, mask)
        diag["residual_units"] = "normalised intensity" if norm_used != "none" else "input"
    del warped
    if pair.fixed_points is not None:
        X, Y = pair.fixed_points, pair.moving_points
        diag["landmarks"] = {"unsnapped": _diag.landmark_error(u, g, X, Y),
                             "snapped": _diag.landmark_error(u, g, X, Y, snap=True)}
    return tau, diag


def _folding_text(jac: dict, masked: bool) -> str:
    where = "inside the mask" if masked else "of the image"
    return (f"the registered field folds (det J <= 0) in {100 * jac['folding_fraction']:.2f} % "
            f"{where} (min det J {jac['min']:.2f}; more than {100 * FOLDING_WARN_FRACTION:g} %"
            "): it is not a usable deformation; check that both images use the same intensity "
            "convention, or increase alpha")


def _inverse_consistency(pair: _Pair, u: np.ndarray, back: RegistrationOptions) -> dict:
    """Register moving → fixed with ``back`` (no mask) and compare the two fields."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # reported by the forward run already
        bw = register((pair.moving, pair.grid), (pair.fixed, pair.grid), options=back)
    ic = _diag.inverse_consistency(u, bw.displacement, pair.grid, pair.mask)
    ic["note"] = "backward registration without a mask (the mask lives on the fixed grid)"
    return ic
