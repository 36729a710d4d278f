"""The honest registration evaluation set (issue 12): real POPI texture, independent motions.

One factory, :func:`eval_pairs`, builds every pair for the benchmark
(``benchmarks/registration_eval.py``) and the regression test alike; :func:`score` scores a
displacement field on a pair. Everything is built by code from the POPI phase-00 CT in
``shared/data`` (located by :mod:`benchmarks._popi`, the benchmarks' one POPI loader); nothing
is downloaded.

How a pair is made
------------------
The pair itself (source lattice, truth lungs, the motion models ``analytic``, ``mechanical``,
``random``, ``large``, the inverse warp, the density change, the CT noise) is the library's
one factory, :func:`voxlung.phantom.breath.breath_pair` (its module docstring describes every
step), on the POPI 2 mm CT (``source_factor=2`` first block-averages it to 3.9 × 3.9 × 4 mm,
for tests; ``factor`` takes the source lattice to the evaluation lattice). This module adds
what the benchmark scores with:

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

from benchmarks import _popi
from voxlung.grid import VoxelGrid
from voxlung.phantom.breath import (
    MOTION_MODELS,
    BreathMotion,
    BreathSource,
    block_any,
    block_mean,
    breath_motion,
    breath_pair,
    breath_source,
)

__all__ = ["MODELS", "REGIONS", "EvalPair", "eval_pairs", "eval_pair", "score",
           "popi_available"]

#: motion models of the set, in report order
MODELS = MOTION_MODELS
#: distance-to-pleura bins (mm) and motion-magnitude bins (mm)
PLEURA_BINS = ((0.0, 2.0), (2.0, 4.0), (4.0, 8.0), (8.0, np.inf))
MOTION_BINS = ((0.0, 5.0), (5.0, 10.0), (10.0, 15.0), (15.0, np.inf))


def _bin_name(what: str, a: float, b: float, above: str) -> str:
    """``"pleura 2-4 mm"``; the open last bin ``"pleura >8 mm"`` (``above`` is ``">"``)."""
    return f"{what} {a:g}-{b:g} mm" if np.isfinite(b) else f"{what} {above}{a:g} mm"


#: the regions of every pair (the keys of :attr:`EvalPair.regions`), in report order
REGIONS = ([_bin_name("pleura", a, b, ">") for a, b in PLEURA_BINS] + ["base", "middle", "apex"]
           + [_bin_name("motion", a, b, ">=") for a, b in MOTION_BINS])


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
    """True if the POPI 2 mm CT is on this machine (:func:`benchmarks._popi.ct_path`)."""
    try:
        _popi.ct_path("2mm")
    except _popi.Unavailable:
        return False
    return True


# ------------------------------------------------------------------ the base scene
@functools.lru_cache(maxsize=4)
def _scene(source_factor: int, factor: int) -> BreathSource:
    """The POPI 2 mm CT prepared by :func:`voxlung.phantom.breath.breath_source` (cached).

    Raises
    ------
    benchmarks._popi.Unavailable
        When the POPI 2 mm CT is not on this machine.
    """
    from voxlung.io import read_image

    ct, g = read_image(_popi.ct_path("2mm"))
    return breath_source(ct, g, source_factor=source_factor, factor=factor)


@functools.lru_cache(maxsize=2)
def _motion(model: str, source_factor: int, factor: int, seed: int) -> BreathMotion:
    """Truth fields and both moving images of one motion model (cached: the two intensity
    variants of a model share them)."""
    return breath_motion(_scene(source_factor, factor), model, seed=seed)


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
    bp = breath_pair(sc, model, density=density, noise_hu=noise_hu, seed=seed,
                     motion=_motion(model, source_factor, factor, seed))
    grid, f = sc.grid, factor
    lungs, truth, fixed, moving = bp.lungs, bp.truth, bp.fixed, bp.moving
    # the user's mask: voxlung's segmentation of the noisy fixed image
    import warnings

    from voxlung.segment import dice, segment_lungs

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        user = segment_lungs(fixed, grid).masks["lungs"]
    airway = block_any(sc.airway_src, f)
    # end point inside the image box (one voxel of margin)
    idx = grid.index_from_world(grid.voxel_centres() + truth.astype(np.float64))
    n = np.array(grid.shape[::-1]) - 1
    inside = np.all((idx >= 1.0) & (idx <= n - 1.0), axis=-1)
    score_mask = lungs & ~airway & inside
    # regions: distance to the pleura on the source lattice, block-averaged
    d_src = np.clip(ndimage.distance_transform_edt(sc.lungs_src, sampling=sc.src_grid.spacing_zyx)
                    - 0.5 * float(sc.src_grid.spacing.mean()), 0.0, None)
    d = block_mean(d_src, f)
    z = grid.voxel_centres()[..., 2]
    zl = z[lungs]
    zlo, zhi = float(zl.min()), float(zl.max())
    z1 = zlo + (zhi - zlo) / 3.0
    z2 = zlo + 2.0 * (zhi - zlo) / 3.0
    mag = np.linalg.norm(truth, axis=-1)
    regions = {}
    for a, b in PLEURA_BINS:
        regions[_bin_name("pleura", a, b, ">")] = score_mask & (d >= a) & (d < b)
    regions["base"] = score_mask & (z < z1)
    regions["middle"] = score_mask & (z >= z1) & (z < z2)
    regions["apex"] = score_mask & (z >= z2)
    for a, b in MOTION_BINS:
        regions[_bin_name("motion", a, b, ">=")] = score_mask & (mag >= a) & (mag < b)
    info = {**bp.info,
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
    from voxlung.lattice import jacobian_determinant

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
