"""The end-to-end chain: registration → model → fusion → inverse E* → validation (DESIGN §5, §7).

:func:`run_chain` takes a scene with a chain (:class:`voxlung.scene.ChainSpec`) and its
:class:`~voxlung.pipeline.problems.LungModel` (two phases: the reference, end-exhale, and the inhale
phase) and runs, in order:

1. **registration** of the reference phase to the inhale phase
   (:func:`voxlung.registration.register`): ``u_dir`` on the reference grid, X → X + u(X),
   and its confidence τ;
2. the **forward model** with a homogeneous E₀ (the mean of the scene's material over the
   lungs), loaded by a pleural-pressure change Δp **calibrated** so that the model's lung
   volume change equals the registered one (``∫ (det(I + ∇u_dir) − 1) dV`` over the lungs);
   anchors and chest-wall springs as the scene declares. In a linear drained model the
   weight acts alike in both phases and cancels from the phase-to-phase motion, so gravity
   does not enter this field (the cycle's tables show its effect, see below);
3. **fusion** of model and registration (:func:`voxlung.fuse`), α by the discrepancy
   principle with the registration's expected error (:func:`registration_noise_mm`),
   solved exactly per wavenumber over the box (τ ≡ 1), or
   with the registration's confidence τ in the lungs;
4. the **inverse Young's modulus** E* from the fused field under the same Δp
   (:func:`voxlung.inverse.estimate_modulus`), on a lattice ``inverse_coarsen`` times coarser
   than the CT's (the fused field block-averaged onto it), carried back to the CT lattice;
5. the **forward model with E***, and with the mean of E* (homogeneous);
6. the **model check** (:func:`model_check`): the misfit of the model with E* to the
   registered field against the registration's expected error; above
   :data:`MODEL_CHECK_THRESHOLD` the model's boundary assumptions cannot explain the motion,
   E* is not a material property there, and a :class:`ModelMisfitWarning` says so and where;
7. **validation** on the landmarks (:func:`voxlung.validation.landmark_errors`): every field
   per lung, region and SI layer; with the breathing cycle of the same scene (when given) the
   cycle's end-inhale field with gravity and without (with ``loading.gravity_reference =
   "unloaded"`` the field with gravity includes its sag from the CT geometry; with the default
   ``"ct"`` the CT is the loaded state, and in the linear model the two fields are equal).

E* is only determined up to the scale of the load: the report states the Δp it assumes.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from voxlung.errors import InputError, NonlinearConvergenceError
from voxlung.grid import VoxelGrid
from voxlung.pipeline.problems import (
    LungModel,
    apply_material,
    constraint_terms,
    inferior_surface,
    pressure_problem,
    scene_numbers,
    support_faces,
    unit_pressure_load,
    volume_change_ml,
)
from voxlung.scene import ChainSpec, Scene, SceneError, SolverSpec

__all__ = ["ChainResult", "run_chain", "check_chain_scene", "chain_kinematics", "coarsen_lungs",
           "CoarseLungs", "phase_volume_change_ml", "enclosed_volume_change_ml",
           "registration_noise_mm", "chain_scene", "model_check", "misfit_regions",
           "explains_motion", "model_check_message", "ModelMisfitWarning",
           "chain_uncertainty", "UNCERTAINTY_OVERSAMPLING",
           "MODEL_CHECK_THRESHOLD"]

#: discrepancy ratio (RMS misfit of the model with E* to the registered field over the
#: registration's expected error) above which the chain's model is said not to explain the
#: motion. A model that explains the motion leaves a misfit of about the registration's own
#: error (ratio ≈ 1; a ratio of 2 leaves three quarters of the misfit's energy unexplained by
#: that error, a margin for the error's being a stated prior, not a measurement). Measured:
#: 4.6 on the quick demo (analytic, non-mechanical motion), 6.6 on a real-lung case whose
#: boundary assumptions were wrong (issue 26); a tiny case whose motion the same forward
#: model made stays below 1 (tests/test_chain_model_check.py).
MODEL_CHECK_THRESHOLD = 2.0


class ModelMisfitWarning(UserWarning):
    """The chain's model with E* cannot explain the registered motion (its discrepancy ratio
    is above the threshold): E* is not a material property there."""


@dataclass
class CoarseLungs:
    """The lungs on a ``factor``-times coarser lattice (for the inverse).

    Attributes
    ----------
    grid : VoxelGrid
        The coarse lattice (same box, voxels ``factor`` times larger).
    lungs, anchors, support, left, right : bool ndarray ``grid.shape``
        Coarse voxels at least half inside the lungs; anchors / costal support faces / each
        lung on them.
    fraction : ndarray ``grid.shape``
        Lung fraction of each coarse voxel.
    factor : int
    """

    grid: VoxelGrid
    lungs: np.ndarray
    anchors: np.ndarray
    support: np.ndarray | None
    left: np.ndarray
    right: np.ndarray
    fraction: np.ndarray
    factor: int

    def restrict(self, a: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """Weighted block mean of a fine field (scalar or ``(..., 3)``) onto the coarse
        lattice: ``Σ w a / Σ w`` per coarse voxel (0 where ``Σ w = 0``)."""
        f = self.factor
        w = padded_blocks(np.asarray(weight, dtype=np.float64), f)
        s = w.sum(axis=(1, 3, 5))
        a = np.asarray(a, dtype=np.float64)
        if a.ndim == 4:
            num = np.stack([(padded_blocks(a[..., c], f) * w).sum(axis=(1, 3, 5))
                            for c in range(3)], axis=-1)
            return np.where(s[..., None] > 0, num / np.maximum(s, 1e-300)[..., None], 0.0)
        num = (padded_blocks(a, f) * w).sum(axis=(1, 3, 5))
        return np.where(s > 0, num / np.maximum(s, 1e-300), 0.0)

    def prolong(self, a: np.ndarray, fine_shape, fine_lungs: np.ndarray) -> np.ndarray:
        """A coarse scalar field carried to the fine lattice (piecewise constant); fine lung
        voxels whose coarse voxel is outside the coarse lungs take the nearest coarse lung
        value."""
        from scipy import ndimage

        a = np.asarray(a, dtype=np.float64)
        idx = ndimage.distance_transform_edt(~self.lungs, return_distances=False,
                                             return_indices=True)
        filled = a[tuple(idx)]
        f = self.factor
        up = np.repeat(np.repeat(np.repeat(filled, f, 0), f, 1), f, 2)
        up = up[: fine_shape[0], : fine_shape[1], : fine_shape[2]]
        return np.where(fine_lungs, up, 0.0)


def padded_blocks(a: np.ndarray, f: int) -> np.ndarray:
    """``a`` (zero-padded to multiples of ``f``) viewed as ``(nz, f, ny, f, nx, f)``."""
    pad = [(0, (-n) % f) for n in a.shape[:3]]
    a = np.pad(a, pad)
    nz, ny, nx = (n // f for n in a.shape)
    return a.reshape(nz, f, ny, f, nx, f)


def coarsen_lungs(model: LungModel, anchors: np.ndarray, factor: int, *,
                  costal_support: bool) -> CoarseLungs:
    """The model's lungs, anchors and costal support on a ``factor``-times coarser lattice."""
    f = int(factor)
    grid = model.grid.downsample(f)
    from scipy import ndimage

    frac = padded_blocks(model.lungs.astype(np.float64), f).mean(axis=(1, 3, 5))
    lungs = frac >= 0.5
    anch = padded_blocks(anchors.astype(np.float64), f).max(axis=(1, 3, 5)) > 0
    anch &= lungs
    if not anch.any() and anchors.any():
        raise InputError(f"the anchors vanish on the {f}× coarser inverse lattice; lower "
                         "inverse.coarsen")
    # coarse pieces that lost their face connection to an anchored piece (the mechanics'
    # components are face-connected): dropped — only a hinge or nothing would hold them, and
    # their data are a handful of fine voxels
    lab, n = ndimage.label(lungs)
    if anchors.any() and n > 1:
        held = np.unique(lab[anch])
        lungs &= np.isin(lab, held[held > 0])
    frac_left = padded_blocks(model.masks["lung_left"].astype(float), f).mean(axis=(1, 3, 5))
    frac_right = padded_blocks(model.masks["lung_right"].astype(float), f).mean(axis=(1, 3, 5))
    left = lungs & (frac_left >= frac_right)
    right = lungs & ~left
    support = lungs & ~inferior_surface(lungs, grid) if costal_support else None
    return CoarseLungs(grid, lungs, anch, support, left, right, frac, f)


def phase_volume_change_ml(u: np.ndarray, grid: VoxelGrid, lungs: np.ndarray) -> float:
    """Lung volume change of a displacement field, ``∫_lungs (det(I + ∇u) − 1) dV``, mL."""
    from voxlung.lattice import jacobian_determinant

    J = jacobian_determinant(u, grid)
    return float(np.sum(J[lungs] - 1.0) * grid.voxel_volume / 1000.0)


@dataclass
class ChainResult:
    """Everything :func:`run_chain` computed (fields on the reference grid, mm, LPS).

    Attributes
    ----------
    fields : dict name → ndarray ``grid.shape + (3,)``
        The validated displacement fields (registration, model E₀, fused, model E*, …).
    E0_Pa : float
        The homogeneous modulus of the first forward model.
    pressure_Pa : float
        The calibrated pleural-pressure change Δp (negative: suction), the load E* assumes.
    calibration : dict
    registration, fusion, estimate :
        :class:`~voxlung.registration.RegistrationResult`,
        :class:`~voxlung.fusion.FusionResult`, :class:`~voxlung.inverse.ModulusEstimate`
        (None when the inverse is off).
    E_star : ndarray ``grid.shape`` or None
        E* on the CT lattice, Pa (0 outside the lungs).
    validation : ValidationTable
    coarse : CoarseLungs or None
    timings_s : dict
    solver : dict
        The solver reports of the chain's models.
    model_check : dict or None
        :func:`model_check` of the model with E* against the registration (None without
        the inverse).
    uncertainty : dict or None
        With ``[inverse] uncertainty = true`` (:func:`chain_uncertainty`): ``summary`` (the
        posterior's, JSON-ready, with the non-identifiable fraction per lung and third) and
        the CT-lattice maps ``E_std`` (posterior sd of log E), ``E_resolution`` (diagonal of
        the model resolution matrix, 0..1) and ``not_identifiable`` (bool).
    """

    scene: Scene = field(repr=False)
    model: LungModel = field(repr=False)
    spec: ChainSpec
    fields: dict = field(repr=False)
    E0_Pa: float
    pressure_Pa: float
    calibration: dict
    registration: object = field(repr=False)
    fusion: object = field(repr=False)
    estimate: object | None = field(repr=False)
    E_star: np.ndarray | None = field(repr=False)
    validation: object = field(repr=False)
    coarse: CoarseLungs | None = field(repr=False)
    timings_s: dict = field(default_factory=dict)
    solver: dict = field(default_factory=dict)
    model_check: dict | None = None
    uncertainty: dict | None = field(default=None, repr=False)

    def E_error(self) -> dict | None:
        """E* against the phantom's truth E on the lungs (median / mean relative error,
        per lung and apex/base thirds), or None without a truth."""
        truth = self.model.truth_E
        if truth is None or self.E_star is None:
            return None
        lungs = self.model.lungs
        rel = np.abs(self.E_star - truth)[lungs] / np.maximum(truth[lungs], 1e-30)
        zs = self.model.grid.world_from_index(np.argwhere(lungs)[:, ::-1])[:, 2]
        lo, hi = zs.min(), zs.max()
        third = (hi - lo) / 3.0
        out = {"median_relative_error": float(np.median(rel)),
               "mean_relative_error": float(np.mean(rel)),
               "log10_ratio_sd": float(np.std(np.log10(self.E_star[lungs] / truth[lungs]))),
               "spearman_rank_correlation": _spearman(self.E_star[lungs], truth[lungs])}
        for name, sel in (("base", zs < lo + third), ("middle", (zs >= lo + third)
                                                      & (zs < hi - third)),
                          ("apex", zs >= hi - third)):
            out[f"median_relative_error_{name}"] = float(np.median(rel[sel]))
        return out

    def summary(self) -> dict:
        """JSON-ready headline numbers."""
        reg = self.registration
        s = {"E0_Pa": self.E0_Pa, "pleural_pressure_Pa": self.pressure_Pa,
             "calibration": self.calibration,
             "registration": {"preset": self.spec.registration_preset,
                              "time_s": self.timings_s.get("registration")},
             "fusion": self.fusion.as_dict(), "timings_s": self.timings_s,
             "solver": self.solver}
        s["registration"]["jacobian"] = reg.diagnostics.get("jacobian")
        if self.estimate is not None:
            est = self.estimate.as_dict()
            est.pop("history", None)
            s["inverse"] = est
            lungs = self.model.lungs
            s["inverse"]["E_star_Pa"] = {
                "median": float(np.median(self.E_star[lungs])),
                "p5": float(np.percentile(self.E_star[lungs], 5)),
                "p95": float(np.percentile(self.E_star[lungs], 95))}
            s["inverse"]["E_error_vs_truth"] = self.E_error()
        if self.model_check is not None:
            s["model_check"] = self.model_check
        if self.uncertainty is not None:
            s["uncertainty"] = self.uncertainty["summary"]
        if self.validation is not None:
            from voxlung.validation import overall_errors

            s["landmark_error_mm"] = overall_errors(self.validation)
        return s


def _spearman(a: np.ndarray, b: np.ndarray) -> float | None:
    """Spearman's rank correlation; None where either side is constant (a homogeneous
    truth E: undefined, and a NaN would make the chain's record invalid JSON)."""
    from scipy.stats import spearmanr

    if np.ptp(a) == 0 or np.ptp(b) == 0:
        return None
    return float(spearmanr(a, b).statistic)


def _mask_terms(scene) -> dict:
    """Registration options that depend on where the lung mask came from: the phantom's own
    labels are exact by construction, so the presets' one-voxel ring (``mask_ring``, grown
    to absorb the edge a segmented mask misses) would only add chest wall to the lung there
    (quick phantom, registration landmark error 0.44 mm without it, 0.51 mm with it);
    a segmented or user-supplied mask keeps the preset's ring."""
    exact = scene.volume.source == "phantom" and scene.labels.source == "auto"
    return {"mask_ring": 0} if exact else {}


def registration_noise_mm(spec: ChainSpec, grid: VoxelGrid) -> float:
    """The registration's expected error σ per component (mm) the fusion's discrepancy rule
    uses: ``fusion_noise_mm``, or for "auto" a tenth of the mean voxel size — the sub-voxel
    accuracy a registration reaches inside textured CT lung (the quick phantom's default
    registration: 0.43 mm RMS per component at 2.5 mm voxels, measured against its truth).
    A prior, stated in the report, not an estimate from the images: the intensity residual
    after the warp is dominated by CT noise (on the phantom its spread equals √2 × the
    noise), and the displacement field's own roughness (:func:`voxlung.inverse.noise_level`,
    0.007 mm there) misses its smooth errors."""
    v = spec.fusion_noise_mm
    return 0.1 * float(np.mean(grid.spacing)) if v == "auto" else float(v)


def misfit_regions(model: LungModel) -> dict[str, np.ndarray]:
    """The regions the model check reports: each lung (``"left lung"``, ``"right lung"``)
    and the inferior, middle and superior thirds of the lungs' SI extent (``"base"``,
    ``"middle"``, ``"apex"``, as in :meth:`ChainResult.E_error`).

    Returns
    -------
    dict name → bool ndarray ``grid.shape``
        Each a subset of ``model.lungs`` (empty regions left out).
    """
    lungs = model.lungs
    out = {}
    for side in ("left", "right"):
        m = model.masks.get(f"lung_{side}")
        if m is not None and (np.asarray(m, bool) & lungs).any():
            out[f"{side} lung"] = np.asarray(m, bool) & lungs
    from voxlung.lattice import height_thirds

    out.update(height_thirds(lungs, model.grid))
    return out


def explains_motion(ratio: float, threshold: float = MODEL_CHECK_THRESHOLD) -> bool:
    """The model check's rule: the model explains the motion when its discrepancy ratio
    (misfit over the registration's expected error, dimensionless) is at most
    ``threshold`` (:data:`MODEL_CHECK_THRESHOLD`)."""
    return bool(float(ratio) <= float(threshold))


def model_check(u_model: np.ndarray, u_registered: np.ndarray, lungs: np.ndarray,
                noise_mm: float, *, regions: dict | None = None,
                threshold: float = MODEL_CHECK_THRESHOLD) -> dict:
    """Can the model explain the registered motion? Its misfit against the registration's
    expected error (the discrepancy ratio).

    The misfit is the RMS over the lungs of ``|u_model − u_registered|`` (mm); the
    registration's expected error of a displacement vector is ``√3 σ`` with σ the error per
    component the fusion's discrepancy rule uses (:func:`registration_noise_mm`: the
    scene's ``fusion.noise_mm``, or a tenth of the voxel size). The ratio is their quotient;
    above ``threshold`` the model's boundary assumptions cannot explain the motion
    (:func:`explains_motion`).

    Parameters
    ----------
    u_model, u_registered : ndarray ``grid.shape + (3,)``, mm
    lungs : bool ndarray ``grid.shape``
    noise_mm : float
        σ, the registration's expected error per component, mm (> 0).
    regions : dict name → bool ndarray ``grid.shape``, optional
        Where to report the misfit too (e.g. :func:`misfit_regions`).
    threshold : float
        The ratio above which the model does not explain the motion (dimensionless).

    Returns
    -------
    dict
        ``misfit_rms_mm``, ``noise_mm`` (√3 σ), ``noise_per_component_mm`` (σ), ``ratio``,
        ``threshold``, ``explains_motion`` and ``by_region``: name → ``misfit_rms_mm``,
        ``ratio``, ``share`` (its fraction of the summed squared misfit) and ``voxels``;
        ``worst_region``: the region with the largest ratio (None without regions).
    """
    sigma = float(noise_mm)
    if not (np.isfinite(sigma) and sigma > 0):
        raise InputError(f"the registration's noise level must be > 0 mm, got {noise_mm!r}")
    lungs = np.asarray(lungs, dtype=bool)
    if not lungs.any():
        raise InputError("the model check needs lung voxels; the mask is empty")
    e2 = np.sum((np.asarray(u_model, float) - np.asarray(u_registered, float)) ** 2, axis=-1)
    total = float(e2[lungs].sum())
    noise = float(np.sqrt(3.0) * sigma)
    rms = float(np.sqrt(e2[lungs].mean()))
    by_region = {}
    for name, r in (regions or {}).items():
        sel = np.asarray(r, dtype=bool) & lungs
        if not sel.any():
            continue
        r_rms = float(np.sqrt(e2[sel].mean()))
        by_region[name] = {"misfit_rms_mm": r_rms, "ratio": r_rms / noise,
                           "share": float(e2[sel].sum() / total) if total > 0 else 0.0,
                           "voxels": int(sel.sum())}
    worst = max(by_region, key=lambda n: by_region[n]["ratio"]) if by_region else None
    return {"misfit_rms_mm": rms, "noise_mm": noise, "noise_per_component_mm": sigma,
            "ratio": rms / noise, "threshold": float(threshold),
            "explains_motion": explains_motion(rms / noise, threshold),
            "misfit_of": "model E* − registration", "by_region": by_region,
            "worst_region": worst}


def model_check_message(check: dict) -> str:
    """The model check's verdict in one sentence (the warning's text and the reports')."""
    c = check
    head = (f"the chain's model with E* misses the registered motion by "
            f"{c['misfit_rms_mm']:.2f} mm RMS over the lungs, {c['ratio']:.1f}× the "
            f"registration's expected error {c['noise_mm']:.2f} mm (threshold "
            f"{c['threshold']:g}×)")
    if c["explains_motion"]:
        return head + ": the model explains the motion to within the registration's error"
    where = ""
    w = c.get("worst_region")
    if w is not None:
        r = c["by_region"][w]
        where = (f"; the misfit is largest in the {w} ({r['misfit_rms_mm']:.2f} mm RMS, "
                 f"{r['ratio']:.1f}×; map: chain_misfit.nii.gz)")
    return (head + ": the model's boundary assumptions (anchors, chest-wall support, a "
            "uniform pleural pressure) cannot explain the motion, and E* is not a material "
            "property here, only the modulus that brings this model closest to it" + where)


def _fuse(spec: ChainSpec, solver: SolverSpec, u_model, u_dir, reg, model: LungModel):
    """The chain's fusion: α by the spec's rule (default: the discrepancy principle with the
    noise level :func:`registration_noise_mm`) on the exact spectral solve over the box
    (τ ≡ 1); with ``fusion_confidence`` the final field is then solved with the
    registration's confidence τ in the lungs (CG to ``solver.fusion_rtol``) at that α."""
    from voxlung.fusion import fuse

    grid, lungs = model.grid, model.lungs
    noise = registration_noise_mm(spec, grid)
    kw = {"grid": grid, "beta": spec.fusion_beta_mm2}
    rule = spec.fusion_alpha_rule
    alpha = spec.fusion_alpha
    if alpha == "auto":
        if rule in ("auto", "discrepancy"):
            kw.update(noise_mm=noise, alpha_rule="discrepancy")
        else:
            kw["alpha_rule"] = rule
    fus = fuse(u_model, u_dir, alpha=alpha, **kw)
    if spec.fusion_confidence:
        curve, rule_used = fus.curve, fus.alpha_rule
        fus = fuse(u_model, u_dir, grid=grid, alpha=fus.alpha, beta=spec.fusion_beta_mm2,
                   tau=reg.confidence, mask=lungs, rtol=solver.fusion_rtol,
                   maxiter=solver.fusion_maxiter)
        fus = dataclasses.replace(fus, curve=curve, alpha_rule=rule_used)
    return fus, noise


def check_chain_scene(scene: Scene, model: LungModel) -> str:
    """Refuse, before any work, a chain scene whose effects the chain's models do not have
    (poroelasticity, inertia): the breathing cycle runs first in ``voxlung run``, so the
    refusal cannot wait for the chain. Returns the chain's kinematics; cheap (no solve).

    Raises
    ------
    SceneError
        The scene has no chain, or the model no second phase.
    EffectNotAvailableError
        The scene turns on poroelasticity or inertia.
    """
    from voxlung.scene.effects import decide_effects

    _chain_spec(scene, model)
    return chain_kinematics(decide_effects(scene, scene_numbers(scene, model)))


def chain_kinematics(decisions) -> str:
    """``"nonlinear"`` when the scene turns on large deformation, else ``"linear"``. The
    chain's models and the inverse are drained and quasi-static: a scene that turns on
    poroelasticity or inertia is refused before any work, never run without it."""
    from voxlung.scene.effects import EffectNotAvailableError

    on = [n for n in ("poroelastic", "inertia") if decisions[n].enabled]
    if on:
        why = "; ".join(f"{n}: {decisions[n].reason}" for n in on)
        raise EffectNotAvailableError(
            f"the chain (fusion, inverse E*, validation) is built for drained, quasi-static "
            f"models (linear or large-deformation), and this scene turns on {', '.join(on)} "
            f"({why}). Set " + ", ".join(f"effects.{n} = false" for n in on) + " for the "
            "chain, or run the breathing cycle with those effects in a scene without the "
            "chain sections")
    return "nonlinear" if decisions["nonlinear_geometry"].enabled else "linear"


def _solve_model(problem, kinematics: str, s: SolverSpec, progress, x0=None,
                 law: str = "svk"):
    """One forward solve of the chain: linear (CG to ``s.rtol``) or hyperelastic of ``law``
    (Newton to ``s.newton_rtol``, follower pressure)."""
    if kinematics == "linear":
        return problem.solve(method=s.method, rtol=s.rtol, maxiter=s.maxiter,
                             progress=progress, x0=x0)
    from voxlung.mechanics.nonlinear import solve_nonlinear

    return solve_nonlinear(problem, pressure="follower", method=s.method,
                           rtol=s.newton_rtol, progress=progress, law=law)


def enclosed_volume_change_ml(sol) -> float:
    """Volume change of the lungs of a (large-deformation) solution, mL: the volume enclosed
    by the deformed pleural faces minus the reference one
    (:meth:`~voxlung.mechanics.nonlinear.FollowerPressure.volume`, exact for the bilinear
    faces; its linearisation is the linear calibration's ``∮ u·n dA``). Not the voxel
    ``∫ (det F − 1)`` of :func:`phase_volume_change_ml`, whose finite differences see the
    model's field drop to 0 outside the mask (measured: half the volume change)."""
    from voxlung.mechanics.nonlinear import FollowerPressure

    sys_ = sol.system
    fol = FollowerPressure(sys_)
    lpm = sys_.units.length_per_mm
    u = np.asarray(sys_.grid.vector_to_lattice(sol.nodal_displacement)) * lpm
    # volume() orients each face by the sign of its load, i.e. the outward normal times the
    # sign of the pressure: a suction (Δp < 0, inflation) flips it
    sign = float(np.sign(np.mean(np.asarray(sol.problem.pleural_pressure, dtype=float))))
    return sign * float((fol.volume(u) - fol.volume(np.zeros_like(u))) / (1000.0 * lpm ** 3))


def _calibrate_nonlinear(p_unit, dp_lin, dV, s: SolverSpec, progress, say,
                         law: str = "svk"):
    """Δp whose large-deformation model changes the enclosed lung volume by ``dV`` (mL), by
    secant steps on ``ΔV(Δp)`` from the linear calibration: until the volume change is within
    ``s.calibration_rtol`` of ``dV``, in at most ``s.calibration_maxiter`` nonlinear solves."""
    pts = []
    dp = dp_lin
    for _ in range(s.calibration_maxiter):
        sol = _solve_model(dataclasses.replace(p_unit, pleural_pressure=dp), "nonlinear", s,
                           progress, law=law)
        v = enclosed_volume_change_ml(sol)
        pts.append((dp, v, sol))
        say(f"  nonlinear calibration: Δp = {dp:+.2f} Pa → ΔV = {v:.1f} mL (target {dV:.1f})")
        if abs(v - dV) <= s.calibration_rtol * abs(dV):
            return dp, sol, pts
        if len(pts) == 1:
            dp = dp * dV / v  # ΔV ∝ Δp to first order
        else:
            (p1, v1, _), (p2, v2, _) = pts[-2], pts[-1]
            dp = p2 + (dV - v2) * (p2 - p1) / (v2 - v1) if v2 != v1 else p2 * dV / v2
    raise InputError(f"the large-deformation model could not be calibrated to the registered "
                     f"volume change {dV:.0f} mL in {s.calibration_maxiter} solves (last "
                     f"{pts[-1][1]:.0f} mL at {pts[-1][0]:+.1f} Pa); the breath may be beyond "
                     "the material's range: set effects.nonlinear_geometry = false to use the "
                     "linear model")


def run_chain(scene: Scene, model: LungModel, *, cycle=None, progress: bool = False,
              say: Callable[[str], None] | None = None) -> ChainResult:
    """Run the end-to-end chain of a scene (see the module docstring).

    Parameters
    ----------
    scene : Scene
        With ``scene.chain`` set (a ``[registration]``/``[fusion]``/``[inverse]`` section).
    model : LungModel
        With ``ct`` and ``ct_inhale`` (two phases), on the reference grid.
    cycle : CycleResult, optional
        The scene's breathing cycle: its end-inhale field with and without gravity joins the
        landmark tables.
    progress : bool
        Progress bars (registration levels, solves, inverse stages).
    say : callable ``str -> None``, optional
        Status lines.

    Raises
    ------
    SceneError
        The scene has no chain or the model has no second phase.
    EffectNotAvailableError
        The scene turns on poroelasticity or inertia: the chain's models and the inverse are
        drained and quasi-static. With ``nonlinear_geometry`` on, every model of the chain
        (calibration, E₀, E*, mean E*) and the inverse use large-deformation St Venant–Kirchhoff
        kinematics with the pleural pressure on the deformed pleura; Δp is calibrated by
        secant steps on the nonlinear volume change (``calibration["nonlinear_solves"]``).
    """
    from voxlung.scene.effects import decide_effects

    say = say or (lambda s: None)
    spec = _chain_spec(scene, model)
    timings: dict[str, float] = {}
    model = apply_material(scene, model)
    grid, lungs = model.grid, model.lungs
    numbers = scene_numbers(scene, model)
    decisions = cycle.decisions if cycle is not None else decide_effects(scene, numbers)
    m = _chain_mechanics(scene, model, decisions, progress)
    if spec.inverse and spec.inverse_uncertainty:
        _check_uncertainty(m, spec, model)  # the rank against the inverse's lattice: now

    # 1. registration ------------------------------------------------------------------
    t0 = time.perf_counter()
    reg, u_dir = _register_phases(scene, spec, model, progress, say)
    timings["registration"] = time.perf_counter() - t0
    dV = _registered_volume_change(u_dir, grid, lungs)

    # 2. calibrated forward model with E0 -------------------------------------------------
    t0 = time.perf_counter()
    E0 = float(numbers.E_mean_Pa)
    sol0, dp, u_model, calibration, solver = _calibrated_model(m, model, E0, dV, say)
    timings["forward_E0"] = time.perf_counter() - t0

    # 3. fusion ------------------------------------------------------------------------------
    t0 = time.perf_counter()
    say("fusing model and registration")
    fus, noise = _fuse(spec, m.solver, u_model, u_dir, reg, model)
    u_fused = np.where(lungs[..., None], fus.f, 0.0)
    timings["fusion"] = time.perf_counter() - t0
    calibration["registration_noise_mm"] = noise
    fields = {"registration": u_dir, "model E0 (homogeneous)": u_model, "fused": u_fused}

    # 4. inverse E* and 5. the forward models with E* and its mean -------------------------
    estimate = E_star = coarse = unc = None
    if spec.inverse:
        t0 = time.perf_counter()
        estimate, E_star, coarse, pc = _estimate_E(m, spec, model, u_fused, E0, dp, say)
        timings["inverse"] = time.perf_counter() - t0
        if spec.inverse_uncertainty:
            t0 = time.perf_counter()
            unc = chain_uncertainty(pc, estimate, coarse, model, spec, m.solver, say)
            timings["uncertainty"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        say("forward model with E*")
        p1 = pressure_problem(grid, lungs, E_star, m.terms, pressure_Pa=dp)
        fields["model E*"], solver["forward_E_star"] = _forward_E_star(
            m, spec, model, p1, pc, estimate, coarse, sol0.nodal_displacement * dp, say)
        timings["forward_E_star"] = time.perf_counter() - t0
        fields["model mean E* (homogeneous)"] = _forward_mean_E_star(m, p1, E_star, lungs,
                                                                     u_model, E0)
    check = _check_model(fields, model, noise, say)
    if cycle is not None and "gravity" in cycle.patterns:
        k = cycle.peak_index
        fields[_gravity_field_name(cycle.scene)] = cycle.displacement(k)
        fields["cycle, no gravity"] = cycle.factors["pressure"][k] * \
            cycle.patterns["pressure"].displacement

    # 6. validation ------------------------------------------------------------------------
    table = None
    if model.landmarks is not None and model.landmarks_inhale is not None:
        t0 = time.perf_counter()
        table = _validate(scene, spec, model, fields, dp, E0)
        timings["validation"] = time.perf_counter() - t0
    return ChainResult(scene, model, spec, fields, E0, dp, calibration, reg, fus, estimate,
                       E_star, table, coarse, timings, solver, model_check=check,
                       uncertainty=unc)


def _gravity_field_name(scene: Scene) -> str:
    """The landmark tables' name of the cycle's end-inhale field with gravity: with
    ``gravity_reference = "ct"`` the motion from the gravity-loaded CT (linear: the same as
    without gravity), with ``"unloaded"`` the sag from the CT geometry included."""
    return ("cycle, gravity (CT is the loaded state)"
            if scene.loading.gravity_reference == "ct"
            else "cycle, gravity (sag from the CT geometry)")


def _check_model(fields: dict, model: LungModel, noise: float, say) -> dict | None:
    """The model check of the model with E* (None without it); a
    :class:`ModelMisfitWarning` when the model does not explain the motion."""
    if "model E*" not in fields:
        return None
    check = model_check(fields["model E*"], fields["registration"], model.lungs, noise,
                        regions=misfit_regions(model))
    text = model_check_message(check)
    say("model check: " + text)
    if not check["explains_motion"]:
        warnings.warn(text, ModelMisfitWarning, stacklevel=3)
    return check


@dataclass(frozen=True)
class _ChainMechanics:
    """What every mechanics model of the chain shares: kinematics, constraints on the CT
    lattice (``terms``, :func:`~voxlung.pipeline.problems.constraint_terms`), the solver
    settings and whether progress bars are shown."""

    scene: Scene
    solver: SolverSpec
    kinematics: str
    chest_wall: bool
    costal: bool
    anchors: np.ndarray
    terms: dict
    progress: bool


def _chain_spec(scene: Scene, model: LungModel) -> ChainSpec:
    """The scene's chain, refused without one or without a second phase."""
    spec = scene.chain
    if spec is None:
        raise SceneError("the scene has no chain: add a [registration] section (see `voxlung "
                         "scene init`)")
    if model.ct is None or model.ct_inhale is None:
        raise SceneError("the chain registers two phases, but this volume has one; use "
                         'volume.source = "4dct" (with inhale_phase) or "phantom", or add a '
                         "[volume.synthetic_motion] table to a single CT")
    return spec


def _chain_mechanics(scene: Scene, model: LungModel, decisions, progress) -> _ChainMechanics:
    """The chain's kinematics (refusing the effects it does not model) and its constraints:
    the scene's anchors and, with the chest wall, its springs on the support faces."""
    kinematics = chain_kinematics(decisions)
    chest_wall = bool(decisions["chest_wall"].enabled)
    costal = scene.constraints.chest_wall_faces == "costal"
    anchors = model.anchors(scene.constraints.anchors)
    support = support_faces(scene, model.lungs, model.grid)
    terms = constraint_terms(scene, anchors, chest_wall=chest_wall, support=support)
    return _ChainMechanics(scene, scene.solver, kinematics, chest_wall, costal, anchors, terms,
                           progress)


def _register_phases(scene: Scene, spec: ChainSpec, model: LungModel, progress, say):
    """Register the reference phase to the inhale phase: the result and ``u_dir`` (float64,
    ``grid.shape + (3,)``, mm)."""
    from voxlung.registration import register

    say(f"registering phase {scene.volume.reference_phase} → {scene.volume.inhale_phase} "
        f"({spec.registration_preset})")
    reg = register(model.ct, model.ct_inhale, mask=model.lungs, grid=model.grid,
                   preset=spec.registration_preset, sliding=spec.sliding,
                   progress=say if progress else None, **_mask_terms(scene))
    return reg, np.asarray(reg.displacement, dtype=np.float64)


def _registered_volume_change(u_dir: np.ndarray, grid: VoxelGrid, lungs: np.ndarray) -> float:
    """The registered lung volume change (mL), refused when not positive."""
    dV = phase_volume_change_ml(u_dir, grid, lungs)
    if not dV > 0:
        raise InputError(f"the registered lung volume change is {dV:+.0f} mL: the inhale phase "
                         "is not larger than the reference; check volume.reference_phase / "
                         "inhale_phase")
    return dV


def _calibrated_model(m: _ChainMechanics, model: LungModel, E0: float, dV: float, say):
    """The forward model with the homogeneous E₀, its pleural pressure Δp calibrated to the
    registered volume change ``dV`` (linear: ``Δp = dV / ΔV(1 Pa)``; large deformation: then
    secant steps on the nonlinear volume change).

    Returns
    -------
    sol0 : the unit-pressure (1 Pa) linear solution
    dp : float, Pa
    u_model : ndarray ``grid.shape + (3,)``, mm
    calibration, solver : dict
    """
    grid, lungs, s = model.grid, model.lungs, m.solver
    say(f"forward model, homogeneous E0 = {E0:.0f} Pa")
    p0 = pressure_problem(grid, lungs, np.where(lungs, E0, 0.0), m.terms)
    sol0 = p0.solve(method=s.method, rtol=s.rtol, maxiter=s.maxiter, progress=m.progress)
    dV1 = volume_change_ml(sol0, unit_pressure_load(p0))
    if dV1 == 0:
        raise InputError("the unit pleural pressure does not change the lung volume; check "
                         "the anchors and the mask")
    dp = dV / dV1
    u_model = sol0.displacement * dp
    calibration = {"target": "registered volume change", "volume_change_ml": dV,
                   "volume_per_Pa_ml": dV1, "pleural_pressure_Pa": dp, "E0_Pa": E0,
                   "segmented_volume_change_ml": model.phase_volume_change_ml,
                   "kinematics": m.kinematics}
    solver = {"forward_E0": sol0.info.as_dict()}
    if m.kinematics == "nonlinear":
        say("calibrating the large-deformation model (St Venant–Kirchhoff, follower pressure)")
        calibration["pleural_pressure_linear_Pa"] = dp
        dp, sol_nl, pts = _calibrate_nonlinear(p0, dp, dV, s, m.progress, say,
                                               law=m.scene.material.law)
        u_model = sol_nl.displacement
        calibration.update(pleural_pressure_Pa=dp, nonlinear_solves=len(pts),
                           volume_change_model_ml=pts[-1][1],
                           linear_minus_nonlinear_max_mm=float(np.linalg.norm(
                               (sol0.displacement * calibration["pleural_pressure_linear_Pa"]
                                - u_model)[lungs], axis=-1).max()))
        solver["forward_E0"] = sol_nl.summary()
    return sol0, dp, u_model, calibration, solver


def _quadrant_regions(coarse: CoarseLungs) -> np.ndarray:
    """The inverse's ``"regions"`` stage: lower and upper half of each lung (1-4, 0 outside)
    on the coarse lattice."""
    cg = coarse.grid
    regions = np.zeros(cg.shape, dtype=np.int32)
    zc = cg.world_from_index(np.argwhere(coarse.lungs)[:, ::-1])[:, 2]
    zmid = 0.5 * (zc.min() + zc.max())
    zall = cg.voxel_centres()[..., 2]
    for k, (mask, upper) in enumerate(((coarse.right, False), (coarse.right, True),
                                       (coarse.left, False), (coarse.left, True)), start=1):
        regions[mask & ((zall >= zmid) == upper)] = k
    return regions


def _estimate_E(m: _ChainMechanics, spec: ChainSpec, model: LungModel, u_fused, E0: float,
                dp: float, say):
    """The inverse Young's modulus E* from the fused field under Δp, on the
    ``spec.inverse_coarsen``-times coarser lattice, carried back to the CT lattice.

    Returns
    -------
    estimate : ModulusEstimate
    E_star : ndarray ``grid.shape``, Pa (0 outside the lungs)
    coarse : CoarseLungs
    pc : MechanicsProblem
        The coarse-lattice problem with E₀ the inverse started from.
    """
    from voxlung.inverse import estimate_modulus

    s = m.solver
    coarse = coarsen_lungs(model, m.anchors, spec.inverse_coarsen, costal_support=m.costal)
    cg = coarse.grid
    say(f"estimating E* on the {spec.inverse_coarsen}× coarser lattice {cg.shape[::-1]} "
        f"({int(coarse.lungs.sum())} voxels), Δp = {dp:+.1f} Pa")
    f_c = coarse.restrict(u_fused, model.lungs)
    regions = _quadrant_regions(coarse)
    terms_c = constraint_terms(m.scene, coarse.anchors, chest_wall=m.chest_wall,
                               support=coarse.support)
    pc = pressure_problem(cg, coarse.lungs, np.where(coarse.lungs, E0, 0.0), terms_c,
                          pressure_Pa=dp)
    estimate = estimate_modulus(pc, f_c, weight=coarse.lungs, regions=regions,
                                stages=spec.inverse_stages, block=spec.inverse_block,
                                init=E0, regularisation=spec.inverse_regularisation,
                                reg_weight=spec.inverse_reg_weight,
                                maxiter=spec.inverse_maxiter, rtol=s.inverse_rtol,
                                ftol=s.inverse_ftol, kinematics=m.kinematics,
                                law=m.scene.material.law,
                                progress=m.progress or _inverse_lines(say))
    E_star = coarse.prolong(estimate.E, model.grid.shape, model.lungs)
    return estimate, E_star, coarse, pc


#: oversampling of the chain's posterior (2 (rank + oversampling) Hessian products)
UNCERTAINTY_OVERSAMPLING = 10


def _check_uncertainty(m: _ChainMechanics, spec: ChainSpec, model: LungModel) -> None:
    """``[inverse] uncertainty_rank`` against the inverse lattice's parameters and the
    eigensolver's memory (:func:`voxlung.inverse.uncertainty.check_request`), before any
    solve of the chain."""
    from voxlung.inverse import uncertainty as U

    coarse = coarsen_lungs(model, m.anchors, spec.inverse_coarsen, costal_support=m.costal)
    try:
        U.check_request(coarse.lungs, coarse.grid, stage=spec.inverse_stages[-1],
                        block=spec.inverse_block, regions=_quadrant_regions(coarse),
                        rank=spec.inverse_uncertainty_rank,
                        oversampling=UNCERTAINTY_OVERSAMPLING,
                        max_memory_bytes=U.MAX_MEMORY_BYTES)
    except InputError as exc:
        raise SceneError(f"[inverse] uncertainty_rank = {spec.inverse_uncertainty_rank}: "
                         f"{exc}") from None


def chain_uncertainty(pc, estimate, coarse: CoarseLungs, model: LungModel, spec: ChainSpec,
                      solver: SolverSpec, say) -> dict:
    """The Laplace posterior of log E around the chain's E* (on the inverse's lattice,
    :func:`voxlung.inverse.uncertainty.posterior`), its maps carried to the CT lattice and
    where E is not identifiable per lung and third (:func:`misfit_regions`; the rule
    :func:`voxlung.inverse.uncertainty.not_identifiable`).

    Returns
    -------
    dict
        ``summary`` (JSON-ready: :meth:`voxlung.inverse.uncertainty.Posterior.as_dict`, ``time_s``,
        ``identifiability``), ``E_std``, ``E_resolution`` (float ``grid.shape``, 0 outside
        the lungs) and ``not_identifiable`` (bool ``grid.shape``).
    """
    from voxlung.inverse import uncertainty as U

    rank = spec.inverse_uncertainty_rank
    say(f"posterior of log E: rank {rank} + {UNCERTAINTY_OVERSAMPLING}, "
        f"{2 * (rank + UNCERTAINTY_OVERSAMPLING)} Hessian products")
    t0 = time.perf_counter()
    post = U.posterior(pc, estimate, weight=coarse.lungs, rank=rank,
                       oversampling=UNCERTAINTY_OVERSAMPLING,
                       regions=_quadrant_regions(coarse), rtol=solver.inverse_rtol)
    dt = time.perf_counter() - t0
    shape, lungs = model.grid.shape, model.lungs

    def fine(values):
        return coarse.prolong(np.nan_to_num(post.on_grid(values), nan=0.0), shape, lungs)

    sd = fine(post.std)
    res = fine(post.resolution)
    bad = (fine(U.not_identifiable(post).astype(np.float64)) > 0.5) & lungs
    loose = (fine((post.std >= U.NONIDENTIFIABLE_SD_RATIO * post.prior_std).astype(float))
             > 0.5) & lungs
    blurred = (fine(U._unresolved(post).astype(float)) > 0.5) & lungs
    scale_res = fine(post.scale_resolution())
    summary = post.as_dict()
    by_region = {}
    for name, r in misfit_regions(model).items():
        by_region[name] = {"fraction": float(np.mean(bad[r])), "voxels": int(r.sum()),
                           "unconstrained_fraction": float(np.mean(loose[r])),
                           "unresolved_fraction": float(np.mean(blurred[r])),
                           "std_logE_median": float(np.median(sd[r])),
                           "resolution_median": float(np.median(res[r])),
                           "scale_resolution_median": float(np.median(scale_res[r]))}
    if getattr(model, "truth_inclusions", None):  # the flagship: each inclusion's interval
        summary["inclusion_intervals"] = U.inclusion_intervals(post, model.truth_inclusions)
    coarse_summary = U.identifiability_summary(post)
    summary.update(time_s=dt, effective_parameters=post.data_determined,
                   lattice=f"inverse ({spec.inverse_coarsen}x coarser)",
                   identifiability={"rule": coarse_summary["rule"],
                                    "fraction": float(np.mean(bad[lungs])),
                                    "unconstrained_fraction": float(np.mean(loose[lungs])),
                                    "unresolved_fraction": float(np.mean(blurred[lungs])),
                                    "resolution_scale_mm": U.RESOLUTION_SCALE_MM,
                                    "note": coarse_summary["note"], "by_region": by_region})
    say(f"posterior in {dt:.1f} s: effective parameters {post.data_determined:.1f} of "
        f"{post.m_map.size}; E not identifiable on {100 * np.mean(bad[lungs]):.0f} % of the "
        "lungs")
    return {"summary": summary, "E_std": np.where(lungs, sd, 0.0),
            "E_resolution": np.where(lungs, res, 0.0), "not_identifiable": bad}


def _forward_E_star(m: _ChainMechanics, spec: ChainSpec, model: LungModel, p1, pc, estimate,
                    coarse: CoarseLungs, x0_linear, say):
    """The forward model with E* on the CT lattice (``p1``; linear from ``x0_linear``).
    Large deformation without an equilibrium there keeps the inverse lattice's solve with
    E*, carried to the CT lattice, and says why.

    Returns
    -------
    u_star : ndarray ``grid.shape + (3,)``, mm
    info : dict
        The solver report.
    """
    grid, lungs, s = model.grid, model.lungs, m.solver
    linear = m.kinematics == "linear"
    try:
        sol1 = _solve_model(p1, m.kinematics, s, m.progress, x0=x0_linear if linear else None,
                            law=m.scene.material.law)
        return sol1.displacement, (sol1.info.as_dict() if linear else sol1.summary())
    except NonlinearConvergenceError as exc:
        # E* was fitted on the inverse's lattice, where the model has an equilibrium; on
        # the CT lattice its finer soft spots may reach SVK's limit point (measured on the
        # tiny phantom: load factor 0.85). Keep the chain's answer: the inverse lattice's
        # solve with E*, carried to the CT lattice, and say so
        say(f"the large-deformation model with E* has no equilibrium on the CT lattice "
            f"({str(exc).split('. ')[0]}); using its solve on the inverse's lattice")
        solc = _solve_model(dataclasses.replace(pc, E=estimate.E), m.kinematics, s, m.progress,
                            law=m.scene.material.law)
        u_star = np.stack([coarse.prolong(solc.displacement[..., c], grid.shape, lungs)
                           for c in range(3)], axis=-1)
        return u_star, {**solc.summary(),
                        "lattice": f"inverse ({spec.inverse_coarsen}x coarser)",
                        "why": "no equilibrium on the CT lattice: " + str(exc).split(". ")[0]}


def _forward_mean_E_star(m: _ChainMechanics, p1, E_star: np.ndarray, lungs: np.ndarray,
                         u_model: np.ndarray, E0: float) -> np.ndarray:
    """The forward model with the mean of E* (homogeneous): linear, ``u`` scales as ``1/E``
    exactly; large deformation, one more solve."""
    E_mean = float(E_star[lungs].mean())
    if m.kinematics == "linear":
        return u_model * (E0 / E_mean)
    pm = dataclasses.replace(p1, E=np.where(lungs, E_mean, 0.0))
    return _solve_model(pm, m.kinematics, m.solver, m.progress,
                        law=m.scene.material.law).displacement


def _validate(scene: Scene, spec: ChainSpec, model: LungModel, fields: dict, dp: float,
              E0: float):
    """The landmark tables of every field (per lung, region and SI layer)."""
    from voxlung.validation import landmark_errors

    return landmark_errors(fields, model.grid, model.landmarks, model.landmarks_inhale,
                           lungs={"left": model.masks["lung_left"],
                                  "right": model.masks["lung_right"]},
                           n_layers=spec.validation_layers,
                           notes={"pleural_pressure_Pa": dp, "E0_Pa": E0,
                                  "phases": [scene.volume.reference_phase,
                                             scene.volume.inhale_phase]})


def _inverse_lines(say):
    """A status line every 5th L-BFGS iteration and at each new stage."""
    seen = set()

    def line(rec):
        first = rec["stage"] not in seen
        seen.add(rec["stage"])
        if first or rec["iteration"] % 5 == 0:
            say(f"inverse {rec['stage']}: iteration {rec['iteration']}, misfit RMS "
                f"{rec['misfit_rms_mm']:.3f} mm, {rec['n_solves']} solves, "
                f"{rec['time_s']:.0f} s")
    return line


def chain_scene(scene: Scene, **changes) -> Scene:
    """The scene with its chain settings changed (a chain with the defaults added if it had
    none)."""
    spec = scene.chain or ChainSpec()
    return dataclasses.replace(scene, chain=dataclasses.replace(spec, **changes))
