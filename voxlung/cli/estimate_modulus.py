"""``voxlung estimate-modulus``: the inverse Young's modulus from images a user brings.

    voxlung estimate-modulus --mask MASK --displacement U.nii.gz --anchors LABELS
        --pleural-pressure PA [--nu 0.35] [--density RHO | --ct CT] [--gravity]
        [--chest-wall K] [--regions LABELS] [--weight TAU] [--init E0] -o E.nii.gz
        [--json REPORT]

Inputs (anything :func:`voxlung.io.read_image` reads: NIfTI, MetaImage, NRRD, DICOM folders),
all on one lattice — the mask's (same shape, spacing, origin and direction; resample first
otherwise):

* ``--mask``: the lungs — of a label image whose ``.json`` sidecar names them (a phantom
  folder's or ``voxlung segment``'s ``labels.nii.gz``), the ``lung_left`` / ``lung_right``
  labels; else every nonzero voxel (a binary mask or a label image of both lungs). The
  report's notes say which labels were used. With ``--ct`` the median HU under the mask must
  be lung-like (:func:`voxlung.segment.check_lung_mask`; ``--allow-non-lung-mask`` accepts
  another).
* ``--displacement``: an ITK displacement field — a vector image with 3 components on the
  mask's grid, voxel-centre samples, mm, LPS, mapping a reference (end-exhale) point ``X`` to
  ``X + u(X)`` in the target phase; what ``voxlung register``, elastix/transformix
  (``-def all``), plastimatch or ANTs write. Its NaN/inf voxels are refused.
* ``--anchors``: a label image whose **nonzero** voxels inside the mask are clamped (u = 0) —
  the scene files' anchor regions (1 apex, 2 hilum) work as they are; every anchor label
  counts. Anchors wholly outside the mask, or none, are refused; anchor voxels outside the
  mask are ignored (with a note).
* ``--regions`` (optional): a label image; the first parameter grid has one modulus per label
  present in the mask (lungs, lobes). Default: the mask's connected components.
* ``--weight`` (optional): a per-voxel weight of the misfit (e.g. the registration confidence
  τ of ``voxlung register --confidence``), ≥ 0; ``--relative-weight FLOOR_MM`` divides it by
  ``max(|u|, FLOOR_MM)`` so that small motions (the stiff base's) count as much as large ones.

The load fixes the scale. Displacements determine E only relative to the loads (twice the
pressure, twice the E), so a load is required and the report states it:
``--pleural-pressure`` is the change of pleural pressure between the two phases in Pa, as the
forward model uses it (negative = a drop that inflates the lung, e.g. -100 for inhalation);
``--gravity`` adds the lung's weight (supine, +y posterior, 9.80665 m/s²) with the density of
``--density`` (kg/m³, uniform) or of ``--ct`` (a CT in HU on the mask's grid, ρ = HU + 1000,
at least 1.2); a density implies ``--gravity``. ``--chest-wall K`` adds the chest-wall support
(normal springs on the pleura, Pa/mm). A pleural pressure of 0 without gravity is no load and
is refused.

Every check (files, grids, NaN, anchors, load, ν, the output locations) is made before the
estimate starts; the modulus map (Pa, float32, 0 outside the mask, the mask's geometry) is
written only when the estimate has finished, the JSON report (strict JSON, the estimate's
summary with the loads it assumes, the inputs and the options) last. User errors exit with
status 2 and one message.

``--uncertainty`` adds the Laplace posterior of log E around E*
(:func:`voxlung.inverse.uncertainty.posterior`, rank ``--uncertainty-rank``, default 40, plus
``--uncertainty-oversampling`` 10: 100 Gauss–Newton Hessian products): ``E_std.nii.gz``,
``E_ci05.nii.gz``/``E_ci95.nii.gz``, ``E_resolution.nii.gz`` and ``E_psf_N.nii.gz`` per
``--resolution-at X,Y,Z`` (mm, LPS) beside ``-o``, written with it (all or none), and the
report's ``"uncertainty"``. Its rank, prior, noise and points are checked before any solve.

An estimate not to be trusted exits with status 3 (:data:`EXIT_UNTRUSTED`), each reason
printed as a warning and recorded in the report's ``"warnings"``
(:mod:`voxlung.inverse.plausibility`). Before the fit, with no solve: a negligible
displacement, or one on which the load does negative work (the pressure's sign inverted, a
field of the other direction) — then no fit is made and no map written, since E would only
run to a bound. After the fit (map and report written): E at its bounds on more than 10 % of
the mask, a stage stopped at ``--maxiter``, L-BFGS-B not converged. ``--allow-unconverged``
fits anyway and exits 0 with the warnings still printed and recorded.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from dataclasses import dataclass, field

import numpy as np

from voxlung.cli.common import note_kernel_compilation
from voxlung.errors import InputError
from voxlung.scene.spec import SolverSpec

__all__ = ["add_commands", "run_estimate_modulus", "DESCRIPTION", "EXIT_UNTRUSTED"]

#: the exit status of an estimate not to be trusted (a warning of
#: :mod:`voxlung.inverse.plausibility`) without ``--allow-unconverged``
EXIT_UNTRUSTED = 3

#: the command's description in --help (plain text; the module docstring is for the docs)
DESCRIPTION = """\
Estimate the Young's modulus E(x) (Pa) that makes the forward model reproduce a
displacement field, by adjoint gradients and L-BFGS on log E.

Inputs (NIfTI, MetaImage, NRRD or DICOM folders), all on the mask's lattice:
  --mask          the lungs: lung_left/lung_right of a label image with a .json
                  sidecar (phantom, segment), else every nonzero voxel; with --ct its
                  median HU must be lung-like (-950..-400) unless --allow-non-lung-mask
  --displacement  an ITK displacement field (3 components, mm, LPS, X -> X + u(X)), e.g.
                  from voxlung register, elastix/transformix, plastimatch or ANTs
  --anchors       label image: its nonzero voxels inside the mask are clamped (u = 0)
  --regions, --weight  optional: regions of the first parameter grid, misfit weight

The load fixes the scale: displacements determine E only relative to the loads (twice the
pressure, twice the E). Give --pleural-pressure (Pa; negative inflates) and/or gravity
(--gravity with --density or --ct); the report states the load it assumed.

Output: -o E.nii.gz (Pa, on the mask's grid) and, with --json, a report with the misfit,
the stages, the load and the warnings; with --uncertainty also E_std, E_ci05/E_ci95,
E_resolution (and E_psf_N) .nii.gz beside it. Nothing is written if the estimate fails.

Exit status: 0 done; 2 a user error (one message, nothing written); 3 an estimate not to
be trusted, each reason printed as a warning and recorded in the report's "warnings":
  before the fit (then no fit is made and no map written): a negligible displacement, or
  one on which the load does negative work (wrong pressure sign, field of the other
  direction); after the fit (map and report written): E at its bounds on more than 10 %
  of the mask, a stage stopped at --maxiter, L-BFGS-B not converged.
  --allow-unconverged fits anyway and exits 0, the warnings still printed and recorded.
"""

#: the posterior's default rank and oversampling (``--uncertainty``): 2 (40 + 10) = 100
#: Hessian products
DEFAULT_RANK, DEFAULT_OVERSAMPLING = 40, 10
#: the posterior's output files, beside ``-o`` (E_psf_N.nii.gz per point besides)
UNCERTAINTY_FILES = {"std": "E_std.nii.gz", "ci_lo": "E_ci05.nii.gz", "ci_hi": "E_ci95.nii.gz",
                     "resolution": "E_resolution.nii.gz"}
#: the credible level of E_ci05 / E_ci95
CI_LEVEL = 0.9

#: supine gravity in LPS (DESIGN §2: gravity points to +y, posterior), m/s²
_SUPINE = (0.0, 9.80665, 0.0)


def add_commands(subparsers) -> None:
    p = subparsers.add_parser(
        "estimate-modulus",
        help="estimate the Young's modulus map that reproduces a displacement field",
        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mask", required=True,
                   help="lung mask or label image: its lung_left / lung_right labels if its "
                        ".json sidecar names them (a phantom folder's or segment's "
                        "labels.nii.gz), else every nonzero voxel")
    p.add_argument("--allow-non-lung-mask", action="store_true",
                   help="with --ct: accept a mask whose median HU is not lung-like (outside "
                        "-950 to -400)")
    p.add_argument("--displacement", required=True,
                   help="ITK displacement field on the mask's grid (3-component vector image, "
                        "mm, LPS, X -> X + u(X))")
    p.add_argument("--anchors", required=True,
                   help="label image: nonzero voxels inside the mask are clamped (u = 0)")
    p.add_argument("--pleural-pressure", required=True, type=float, metavar="PA",
                   help="pleural pressure change between the phases, Pa (negative inflates)")
    p.add_argument("--nu", type=float, default=0.35, help="Poisson's ratio (default 0.35)")
    dens = p.add_mutually_exclusive_group()
    dens.add_argument("--density", type=float, metavar="RHO",
                      help="uniform lung density for gravity, kg/m^3 (implies --gravity)")
    dens.add_argument("--ct", help="CT in HU on the mask's grid: density = HU + 1000 kg/m^3 "
                                   "(implies --gravity)")
    p.add_argument("--gravity", action="store_true",
                   help="load the lung with its weight (supine: +y, 9.80665 m/s^2); needs "
                        "--density or --ct")
    p.add_argument("--chest-wall", type=float, metavar="K",
                   help="chest-wall support: normal springs on the pleura, Pa/mm")
    p.add_argument("--regions", help="label image of the first parameter grid's regions")
    p.add_argument("--weight", help="per-voxel misfit weight image (e.g. confidence τ), >= 0")
    p.add_argument("--relative-weight", type=float, metavar="FLOOR_MM",
                   help="fit each voxel's motion relative to its size: weight / max(|u|, "
                        "FLOOR_MM) (lets the stiff base's small motions count; FLOOR_MM at "
                        "least twice the displacement noise, e.g. 1)")
    p.add_argument("--init", type=float, default=1000.0, metavar="E0",
                   help="starting modulus, Pa (default 1000)")
    p.add_argument("--bounds", type=float, nargs=2, default=(1.0, 1e6), metavar=("LOW", "HIGH"),
                   help="bounds of E, Pa (default 1 1e6)")
    p.add_argument("--stages", default="regions,blocks,voxels",
                   help="coarse-to-fine parameter grids, comma-separated, from regions, "
                        "blocks, voxels, adaptive (default: regions,blocks,voxels; adaptive: "
                        "blocks from --block split only where the data ask)")
    p.add_argument("--block", type=int, default=4, help="block edge of the blocks stage, voxels")
    p.add_argument("--regularisation", choices=("h1", "tv"), default="h1",
                   help="regulariser of log E (default h1)")
    p.add_argument("--reg-weight", default="auto",
                   help='regularisation weight (mm^2), "auto" (default) or "discrepancy" '
                        '(misfit RMS = tau sigma sqrt(3), see --noise-mm)')
    # -- the discrepancy rule of --reg-weight (issue 26, inclusions)
    p.add_argument("--noise-mm", type=float, default=None, metavar="SIGMA",
                   help="noise of the displacement per component, mm, for --reg-weight "
                        "discrepancy (default: estimated from the field)")
    p.add_argument("--discrepancy-tau", type=float, default=1.1, metavar="TAU",
                   help="tau >= 1 of --reg-weight discrepancy (default 1.1)")
    p.add_argument("--maxiter", type=int, default=30, help="L-BFGS-B iterations per stage")
    p.add_argument("--ftol", type=float, default=SolverSpec.inverse_ftol,
                   help="a stage stops when an L-BFGS-B step lowers the objective by less "
                        "than this fraction (default %(default)g, the scene's "
                        "solver.inverse_ftol)")
    p.add_argument("--rtol", type=float, default=1e-8, help="relative residual of each solve")
    p.add_argument("--kinematics", choices=("linear", "nonlinear"), default="linear",
                   help="forward model: small-strain (default) or large-deformation St "
                        "Venant-Kirchhoff with the pleural pressure on the deformed pleura "
                        "(for large breaths; each evaluation is a Newton solve)")
    p.add_argument("--threads", type=int, metavar="N",
                   help="numba threads of the kernels during the estimate (default: numba's; "
                        "1 is fastest on a machine whose cores are busy)")
    _add_uncertainty_arguments(p)
    p.add_argument("-o", "--output", required=True, help="modulus map to write (Pa), e.g. "
                                                         "E.nii.gz")
    p.add_argument("--json", help="write the report (JSON) to this file")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--allow-unconverged", action="store_true",
                   help="an estimate with warnings (no motion, a motion the load cannot "
                        "cause, E at its bounds, --maxiter reached, not converged) exits 0 "
                        f"instead of {EXIT_UNTRUSTED}; the warnings are still printed and "
                        "recorded in the report")
    p.set_defaults(func=run_estimate_modulus)


def _add_uncertainty_arguments(p) -> None:
    """The options of ``--uncertainty``."""
    u = p.add_argument_group(
        "uncertainty",
        "the Laplace posterior of log E around E* (voxlung.inverse.uncertainty), written\n"
        "beside -o: E_std.nii.gz (posterior sd of ln E), E_ci05/E_ci95.nii.gz (90 % credible\n"
        "bounds, Pa), E_resolution.nii.gz (diagonal of the model resolution matrix, 0..1),\n"
        "E_psf_N.nii.gz per --resolution-at point; its summary in the --json report")
    u.add_argument("--uncertainty", action="store_true",
                   help="compute the posterior after the estimate (2 x (rank + oversampling) "
                        "Gauss-Newton Hessian products, each a tangent and an adjoint solve)")
    u.add_argument("--uncertainty-rank", type=int, default=None, metavar="R",
                   help=f"eigenpairs kept (default {DEFAULT_RANK}, or the last stage's "
                        "parameter count where that is smaller)")
    u.add_argument("--uncertainty-oversampling", type=int, default=DEFAULT_OVERSAMPLING,
                   metavar="L", help="extra random directions (default %(default)s; "
                                     "default rank and oversampling: 100 Hessian products)")
    u.add_argument("--uncertainty-prior-sd", type=float, default=1.0, metavar="S",
                   help="prior sd of the mean of log E over the mask (default 1)")
    u.add_argument("--uncertainty-noise", type=float, metavar="MM",
                   help="sd of the displacement data per component, mm (default: the noise "
                        "model of the estimate's regularisation weight)")
    u.add_argument("--resolution-at", action="append", default=[], metavar="X,Y,Z",
                   help="a point (mm, patient LPS world coordinates) inside the mask whose "
                        "point-spread map is written as E_psf_N.nii.gz (repeatable; implies "
                        "--uncertainty)")


def _same_grid(grid, other, what: str) -> None:
    try:
        grid.check_same(other, what)
    except ValueError as exc:
        raise InputError(f"{exc} (every input must be on the mask's grid)") from None


def _read_on(path, grid, what: str):
    from voxlung.io import read_image

    arr, g = read_image(path)
    _same_grid(grid, g, f"{what} {path}")
    return arr


def _labels(arr, what: str, path) -> np.ndarray:
    if arr.ndim != 3:
        raise InputError(f"{what} {path} is a vector image (shape {arr.shape}); give a label "
                         "image (one value per voxel)")
    if arr.dtype.kind == "f" and np.any(arr != np.round(arr)):
        raise InputError(f"{what} {path} holds non-integer values; give integer labels")
    return np.asarray(arr).astype(np.int64)


def _stages(text: str) -> tuple[str, ...]:
    from voxlung.inverse import STAGES

    out = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in out if s not in STAGES]
    if not out or bad:
        raise InputError(f"--stages {text!r}: give a comma-separated list of {', '.join(STAGES)}")
    return out


def _reg_weight(text: str):
    if text in ("auto", "discrepancy"):
        return text
    try:
        v = float(text)
    except ValueError:
        raise InputError(f'--reg-weight {text!r}: give a number (mm^2), "auto" or '
                         '"discrepancy"') from None
    if not (np.isfinite(v) and v >= 0):
        raise InputError(f"--reg-weight {text}: must be a finite number >= 0")
    return v


def _check_numbers(args) -> None:
    """Option values that need no file: checked before anything is read."""
    def finite(name, v):
        if v is not None and not np.isfinite(v):
            raise InputError(f"{name} {v}: must be a finite number")

    finite("--pleural-pressure", args.pleural_pressure)
    finite("--nu", args.nu)
    if not (-1.0 < args.nu < 0.5):
        raise InputError(f"--nu {args.nu}: Poisson's ratio must lie in (-1, 0.5); lung "
                         "parenchyma is about 0.3-0.45")
    if args.density is not None and not (np.isfinite(args.density) and args.density > 0):
        raise InputError(f"--density {args.density}: must be a density > 0 kg/m^3 (lung "
                         "parenchyma about 200-300)")
    if args.chest_wall is not None and not (np.isfinite(args.chest_wall)
                                            and args.chest_wall >= 0):
        raise InputError(f"--chest-wall {args.chest_wall}: must be a stiffness >= 0 Pa/mm")
    if not (np.isfinite(args.init) and args.init > 0):
        raise InputError(f"--init {args.init}: must be a modulus > 0 Pa")
    lo, hi = args.bounds
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        raise InputError(f"--bounds {lo:g} {hi:g}: need 0 < LOW < HIGH (Pa)")
    if args.block < 1:
        raise InputError(f"--block {args.block}: must be >= 1 voxel")
    if args.maxiter < 1:
        raise InputError(f"--maxiter {args.maxiter}: must be >= 1")
    if args.relative_weight is not None and not (np.isfinite(args.relative_weight)
                                                 and args.relative_weight > 0):
        raise InputError(f"--relative-weight {args.relative_weight}: the floor must be > 0 mm")
    if args.threads is not None and args.threads < 1:
        raise InputError(f"--threads {args.threads}: must be >= 1")
    if not (np.isfinite(args.rtol) and 0 < args.rtol < 1):
        raise InputError(f"--rtol {args.rtol}: must lie in (0, 1)")
    if not (np.isfinite(args.ftol) and 0 < args.ftol < 1):
        raise InputError(f"--ftol {args.ftol}: must lie in (0, 1)")
    _check_uncertainty_options(args)
    if args.gravity and args.density is None and args.ct is None:
        raise InputError("--gravity needs the lung's density: give --density RHO (kg/m^3) or "
                         "--ct CT (HU)")


def _points(args) -> list[tuple[float, float, float]]:
    out = []
    for text in args.resolution_at:
        try:
            pt = tuple(float(v) for v in text.split(","))
        except ValueError:
            pt = ()
        if len(pt) != 3 or not all(np.isfinite(pt)):
            from voxlung.inverse.uncertainty import ResolutionPointError

            raise ResolutionPointError(f"--resolution-at {text!r}: give three numbers X,Y,Z "
                                       "(mm, patient LPS), e.g. --resolution-at=-60,20,-100")
        out.append(pt)
    return out


def _check_uncertainty_options(args) -> None:
    """The posterior's options that need no file (rank, oversampling, prior, noise, points)."""
    from voxlung.inverse.uncertainty import PriorVarianceError, RankError

    if args.resolution_at:
        args.uncertainty = True
    args.resolution_points = _points(args)
    if not args.uncertainty:
        return
    if args.uncertainty_rank is not None and args.uncertainty_rank < 1:
        raise RankError(f"--uncertainty-rank {args.uncertainty_rank}: must be >= 1")
    if args.uncertainty_oversampling < 0:
        raise RankError(f"--uncertainty-oversampling {args.uncertainty_oversampling}: must "
                        "be >= 0")
    sd = args.uncertainty_prior_sd
    if not (np.isfinite(sd) and sd > 0):
        raise PriorVarianceError(f"--uncertainty-prior-sd {sd:g}: the prior sd of log E must "
                                 "be > 0 (a zero or negative prior variance has no Gaussian)")
    if args.uncertainty_noise is not None and not (np.isfinite(args.uncertainty_noise)
                                                   and args.uncertainty_noise > 0):
        raise PriorVarianceError(f"--uncertainty-noise {args.uncertainty_noise:g}: the data's "
                                 "noise sd must be > 0 mm")


def _uncertainty_paths(args) -> dict:
    """The posterior's files beside ``-o`` (``{}`` without ``--uncertainty``)."""
    from pathlib import Path

    if not args.uncertainty:
        return {}
    d = Path(args.output).parent
    out = {k: d / v for k, v in UNCERTAINTY_FILES.items()}
    for n in range(len(args.resolution_points)):
        out[f"psf_{n + 1}"] = d / f"E_psf_{n + 1}.nii.gz"
    return out


def _check_uncertainty_request(args, inputs, stages) -> dict | None:
    """Rank against the case's parameter count and memory, the points against the image and
    the mask: before any solve (None without ``--uncertainty``)."""
    from voxlung.inverse import uncertainty

    if not args.uncertainty:
        return None
    if args.uncertainty_rank is None:  # the default: no more than the case has
        n = uncertainty.parameter_count(inputs.mask, stages[-1], block=args.block,
                                        regions=inputs.regions)
        args.uncertainty_rank = max(1, min(DEFAULT_RANK, n))
    try:
        return uncertainty.check_request(
            inputs.mask, inputs.grid, stage=stages[-1], block=args.block,
            regions=inputs.regions, rank=args.uncertainty_rank,
            oversampling=args.uncertainty_oversampling, prior_mean_sd=args.uncertainty_prior_sd,
            noise_mm=args.uncertainty_noise, points_mm=args.resolution_points,
            max_memory_bytes=uncertainty.MAX_MEMORY_BYTES)
    except InputError as exc:
        raise type(exc)(f"--uncertainty: {exc}") from None


def _no_load_message() -> str:
    return ("--pleural-pressure 0 and no gravity: the problem applies no load. Displacements "
            "alone fix E only up to a scale (E and 2E move alike when nothing pushes; with no "
            "force nothing moves), so there is nothing to estimate E against. Give the "
            "pleural pressure change between the two phases (Pa; negative inflates) and/or "
            "the lung's weight (--density RHO or --ct CT)")


def run_estimate_modulus(args) -> int:
    """Check options, outputs and inputs, estimate, then write E and the report."""
    from voxlung.inverse import NoLoadError

    _check_numbers(args)
    stages = _stages(args.stages)
    reg_weight = _reg_weight(args.reg_weight)
    gravity = bool(args.gravity or args.density is not None or args.ct is not None)
    if args.pleural_pressure == 0 and not gravity:
        raise NoLoadError(_no_load_message())
    _check_outputs(args)
    inputs = _read_inputs(args)
    request = _check_uncertainty_request(args, inputs, stages)
    note_kernel_compilation(("hex8", "sensitivity"))
    problem = _problem(args, inputs, gravity)
    for text in inputs.notes:
        print(f"voxlung estimate-modulus: note: {text}", file=sys.stderr)
    found = _check_target(problem, inputs)
    if found and not args.allow_unconverged:
        return _refuse_before_fit(args, found, inputs, gravity=gravity, stages=stages,
                                  reg_weight=reg_weight)
    est = _estimate(args, problem, inputs, stages, reg_weight, shown={w.code for w in found})
    status = EXIT_UNTRUSTED if est.warnings and not args.allow_unconverged else 0
    unc = None if request is None else _posterior(args, problem, est, inputs, request)
    _write(args, est, inputs, gravity=gravity, stages=stages, reg_weight=reg_weight,
           status=status, unc=unc)
    if status:
        print(f"voxlung estimate-modulus: the estimate is not to be trusted (warnings above, "
              f"recorded in the report): exit {status}; --allow-unconverged accepts it",
              file=sys.stderr)
    return status


@dataclass
class _Uncertainty:
    """The posterior's maps (canonical lattice, 0 outside the mask) and its report."""

    maps: dict
    report: dict


def _posterior(args, problem, est, inputs: _Inputs, request: dict) -> _Uncertainty:
    """The Laplace posterior of log E around E* (:func:`voxlung.inverse.uncertainty.posterior`)
    with its maps: E_std, E_ci05/E_ci95, E_resolution, a point spread per point."""
    import time

    from voxlung.inverse.uncertainty import identifiability_summary, posterior, region_interval

    print(f"voxlung estimate-modulus: posterior of log E: rank {args.uncertainty_rank} + "
          f"oversampling {args.uncertainty_oversampling} on {request['n_parameters']} "
          f"parameters, {request['hessian_products']} Hessian products (each a tangent and "
          "an adjoint solve)", file=sys.stderr)
    t0 = time.perf_counter()
    post = posterior(problem, est, weight=inputs.weight, rank=args.uncertainty_rank,
                     oversampling=args.uncertainty_oversampling,
                     noise_mm=args.uncertainty_noise, regions=inputs.regions,
                     prior_mean_sd=args.uncertainty_prior_sd, rtol=args.rtol)
    mask = inputs.mask

    def grid_map(a):
        return np.where(mask, np.nan_to_num(a, nan=0.0), 0.0).astype(np.float32)

    lo, hi = post.interval(CI_LEVEL)
    maps = {"std": grid_map(post.std_logE), "ci_lo": grid_map(lo), "ci_hi": grid_map(hi),
            "resolution": grid_map(post.on_grid(post.resolution))}
    points = []
    for n, (pt, vox) in enumerate(zip(args.resolution_points, request["voxels"],
                                      strict=True)):
        psf = post.point_spread(vox)
        maps[f"psf_{n + 1}"] = grid_map(psf)
        points.append({"world_mm": list(pt), "voxel_zyx": list(vox),
                       "resolution": float(psf[vox]), "psf_sum": float(np.nansum(psf)),
                       "file": f"E_psf_{n + 1}.nii.gz"})
    rep = post.as_dict()
    regions = _lung_thirds(mask, inputs.grid)
    if inputs.regions is not None:  # the --regions labels too
        for k in np.unique(inputs.regions[mask]):
            regions[f"label {int(k)}"] = (inputs.regions == k) & mask
    rep["region_intervals"] = {  # each region's mean log E and its contrast with the rest
        name: region_interval(post, r, level=CI_LEVEL) for name, r in regions.items()
        if r.any() and (mask & ~r).any()}
    dt = time.perf_counter() - t0
    solves = rep.get("solves", {})
    rep.update(time_s=dt, credible_level=CI_LEVEL,
               forward_solves=solves.get("forward"),
               tangent_solves=post.n_hessian_products, adjoint_solves=post.n_hessian_products,
               effective_parameters=post.data_determined,
               identifiability=identifiability_summary(post, _lung_thirds(mask,
                                                                           inputs.grid)),
               points=points,
               files={k: v for k, v in UNCERTAINTY_FILES.items()},
               map_units={"E_std": "log E (natural log), dimensionless",
                          "E_ci05/E_ci95": "Pa", "E_resolution": "0..1",
                          "E_psf_N": "change of log E per unit change at the point"})
    if est.warnings:
        rep["note"] = ("the estimate has warnings: the Laplace approximation around a point "
                       "that is not a converged minimum is optimistic")
    print(f"voxlung estimate-modulus: posterior in {dt:.1f} s: {post.n_hessian_products} "
          f"Hessian products, effective parameters {post.data_determined:.1f} of "
          f"{post.m_map.size}, median sd of log E {np.median(post.std):.3f}, E not "
          f"identifiable on {100 * rep['identifiability']['fraction']:.0f} % of the mask",
          file=sys.stderr)
    return _Uncertainty(maps, rep)


def _lung_thirds(mask, grid) -> dict:
    """The regions the chain's model check reports: each lung (the mask's two largest
    connected components, right the one at smaller x in LPS) and the inferior, middle and
    superior thirds of the mask's SI extent (``"base"``, ``"middle"``, ``"apex"``)."""
    from scipy import ndimage

    lab, n = ndimage.label(mask)
    out = {}
    if n >= 2:
        sizes = np.bincount(lab.ravel())[1:]
        keep = np.argsort(sizes)[::-1][:2] + 1
        xs = [grid.world_from_index(np.argwhere(lab == k)[:, ::-1].astype(float))[:, 0].mean()
              for k in keep]
        for k, side in zip(keep[np.argsort(xs)], ("right", "left"), strict=True):
            out[f"{side} lung"] = lab == k
    from voxlung.lattice import height_thirds

    out.update(height_thirds(mask, grid))
    return out


def _warn(w) -> None:
    print(f"voxlung estimate-modulus: warning: {w.message}", file=sys.stderr)


def _check_target(problem, inputs: _Inputs) -> list:
    """The checks on the data that need no solve (:func:`voxlung.inverse.check_target`),
    printed."""
    from voxlung.inverse import check_target

    found, _ = check_target(problem, inputs.u, inputs.weight)
    for w in found:
        _warn(w)
    return found


def _refuse_before_fit(args, found, inputs: _Inputs, *, gravity, stages, reg_weight) -> int:
    """No fit on data that cannot fix E: the report (with ``--json``) records why; no map."""
    from voxlung.io.jsonio import write_json

    if args.json:
        report = _report(args, None, inputs, gravity=gravity, stages=stages,
                         reg_weight=reg_weight)
        report.update(warnings=[w.as_dict() for w in found], exit_status=EXIT_UNTRUSTED,
                      result="no fit made: the data cannot fix E (see warnings)")
        write_json(args.json, report, what="estimate-modulus report")
    print(f"voxlung estimate-modulus: no fit made and no modulus map written: the data "
          f"cannot fix E (exit {EXIT_UNTRUSTED}); --allow-unconverged fits anyway",
          file=sys.stderr)
    return EXIT_UNTRUSTED


def _check_outputs(args) -> None:
    """Each output its own file, none of them an input, every location writable."""
    from voxlung.cli.common import check_image_names
    from voxlung.io.outputs import check_output_files

    check_image_names({"-o/--output modulus map": args.output})
    unc = {f"--uncertainty {p.name}": p for p in _uncertainty_paths(args).values()}
    check_output_files({"-o/--output modulus map": args.output, "--json report": args.json,
                        **unc},
                       {"--mask": args.mask, "--displacement": args.displacement,
                        "--anchors": args.anchors, "--ct": args.ct, "--regions": args.regions,
                        "--weight": args.weight})


@dataclass
class _Inputs:
    """The images of the command, read and checked on the mask's grid."""

    grid: object
    mask: np.ndarray
    u: np.ndarray
    anchors: np.ndarray
    regions: np.ndarray | None
    weight: np.ndarray | None
    density: np.ndarray | float | None
    notes: list = field(default_factory=list)
    order: object = None  # LatticeReorder: the mask's lattice (as stored) -> canonical ``grid``


def _read_inputs(args) -> _Inputs:
    """Read every input, all on the mask's grid, and check what each must hold."""
    from voxlung.io import read_image
    from voxlung.segment import describe_labels, read_lung_mask

    mask, grid, used = read_lung_mask(args.mask, what="--mask")
    u, ugrid = read_image(args.displacement)
    if u.ndim != 4 or u.shape[-1] != 3:
        raise InputError(f"--displacement {args.displacement} is not a vector image (array "
                         f"shape {u.shape}); give an ITK displacement field: 3 components per "
                         "voxel (x, y, z in mm, LPS)")
    _same_grid(grid, ugrid, f"--displacement {args.displacement}")
    anchors, notes = _anchors(args, grid, mask)
    regions = None
    if args.regions:
        regions = _labels(_read_on(args.regions, grid, "--regions"), "--regions", args.regions)
        if not np.any(regions[mask] != 0):
            raise InputError(f"--regions {args.regions} has no nonzero label inside the mask")
    weight = _weight(args, grid, mask, u)
    density = _density(args, grid, mask)
    notes.insert(0, f"--mask {args.mask}: the lungs are {describe_labels(used)}")
    # solved on the canonical lattice (same voxels, axis order nearest to LPS): a mask stored
    # with permuted or flipped axes gets the same E; written back on the mask's own lattice
    o = grid.canonical()
    return _Inputs(o.grid, o.apply(mask), o.apply(u), o.apply(anchors),
                   None if regions is None else o.apply(regions),
                   None if weight is None else o.apply(weight),
                   o.apply(density) if isinstance(density, np.ndarray) else density, notes, o)


def _anchors(args, grid, mask) -> tuple[np.ndarray, list[str]]:
    """The anchor voxels inside the mask, and a note on those outside it."""
    anchors_all = _labels(_read_on(args.anchors, grid, "--anchors"), "--anchors",
                          args.anchors) != 0
    if not anchors_all.any():
        raise InputError(f"--anchors {args.anchors} is empty (no nonzero voxel): the model "
                         "needs anchor voxels (e.g. apex, hilum) to hold the lungs")
    anchors = anchors_all & mask
    if not anchors.any():
        raise InputError(f"--anchors {args.anchors}: all {int(anchors_all.sum())} anchor "
                         f"voxels lie outside the mask {args.mask}; is it the label image of "
                         "this mask?")
    notes = []
    n_out = int((anchors_all & ~mask).sum())
    if n_out:
        notes.append(f"{n_out} of {int(anchors_all.sum())} anchor voxels lie outside the mask "
                     "and are ignored")
    return anchors, notes


def _weight(args, grid, mask, u) -> np.ndarray | None:
    """The misfit weight of ``--weight`` and/or ``--relative-weight`` (None: the mask)."""
    weight = None
    if args.weight:
        weight = _read_on(args.weight, grid, "--weight")
        if weight.ndim != 3:
            raise InputError(f"--weight {args.weight} is a vector image; give one weight per "
                             "voxel")
        weight = np.asarray(weight, dtype=np.float64)
        if np.any(weight < 0):
            raise InputError(f"--weight {args.weight} has negative values; weights are >= 0")
    if args.relative_weight is not None:
        from voxlung.inverse import relative_weight

        weight = relative_weight(u, mask if weight is None else weight,
                                 floor_mm=float(args.relative_weight))
    return weight


def _density(args, grid, mask):
    """Density for gravity, kg/m³: from ``--ct`` (HU + 1000; the mask lung-like on it unless
    ``--allow-non-lung-mask``), ``--density``, or None."""
    if args.ct:
        from voxlung.pipeline.cycle import hu_to_density
        from voxlung.segment import check_lung_mask

        ct = _read_on(args.ct, grid, "--ct")
        if ct.ndim != 3:
            raise InputError(f"--ct {args.ct} is a vector image; give a CT in HU")
        if not args.allow_non_lung_mask:
            check_lung_mask(ct, mask, grid, what=f"--mask {args.mask} on --ct {args.ct}",
                            override="give --allow-non-lung-mask")
        return hu_to_density(np.asarray(ct, dtype=np.float64))
    if args.density is not None:
        return float(args.density)
    return None


def _problem(args, inputs: _Inputs, gravity: bool):
    """The static problem of the inputs and loads; its warnings and the note on gravity
    without support join ``inputs.notes``."""
    from voxlung.mechanics import MechanicsProblem

    grid, mask, notes = inputs.grid, inputs.mask, inputs.notes
    E0 = np.where(mask, float(args.init), 0.0)
    kw = {}
    if gravity:
        kw.update(density=inputs.density, gravity=_SUPINE)
    if args.chest_wall is not None:
        kw["support_stiffness"] = float(args.chest_wall)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        problem = MechanicsProblem(grid, mask, E0, nu=args.nu, anchors=inputs.anchors,
                                   pleural_pressure=float(args.pleural_pressure), **kw)
    notes += [str(w.message) for w in caught]
    if gravity and args.chest_wall is None:
        notes.append("gravity without --chest-wall: the anchors alone carry the lung's weight; "
                     "a soft lung then strains far beyond the linear model's range")
    return problem


def _estimate(args, problem, inputs: _Inputs, stages, reg_weight, shown=()):
    """:func:`voxlung.inverse.estimate_modulus` with the command's options; its warnings are
    shown (those with a code in ``shown`` were already) and its other warnings join
    ``inputs.notes`` (the estimate's own are in its ``warnings``)."""
    from voxlung.inverse import EstimateWarning, estimate_modulus

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = estimate_modulus(problem, inputs.u, weight=inputs.weight, regions=inputs.regions,
                               stages=stages, block=args.block, init=float(args.init),
                               bounds_pa=tuple(args.bounds),
                               regularisation=args.regularisation, reg_weight=reg_weight,
                               maxiter=args.maxiter, rtol=args.rtol, ftol=args.ftol,
                               progress=not args.no_progress, threads=args.threads,
                               kinematics=args.kinematics,
                               noise_mm=args.noise_mm, discrepancy_tau=args.discrepancy_tau)
    for w in caught:
        if isinstance(w.message, EstimateWarning):
            continue
        print(f"voxlung estimate-modulus: warning: {w.message}", file=sys.stderr)
        inputs.notes.append(str(w.message))
    for w in est.warnings:
        if w.code not in shown:
            _warn(w)
    return est


def _report(args, est, inputs: _Inputs, *, gravity: bool, stages, reg_weight) -> dict:
    """The JSON report: the estimate's summary (None: no fit made), the inputs, the options,
    the notes and the warnings."""
    return {"command": "voxlung estimate-modulus",
            "estimate": None if est is None else est.as_dict(),
            "warnings": [] if est is None else [w.as_dict() for w in est.warnings],
            "inputs": {"mask": str(args.mask), "displacement": str(args.displacement),
                       "anchors": str(args.anchors), "ct": args.ct,
                       "regions": args.regions, "weight": args.weight,
                       "output": str(args.output)},
            "options": {"pleural_pressure_Pa": float(args.pleural_pressure),
                        "nu": float(args.nu), "gravity_m_s2": list(_SUPINE) if gravity
                        else None,
                        "density": ("from CT (HU + 1000)" if args.ct else args.density),
                        "chest_wall_Pa_per_mm": args.chest_wall,
                        "init_Pa": float(args.init), "bounds_Pa": list(args.bounds),
                        "stages": list(stages), "block": args.block,
                        "regularisation": args.regularisation,
                        "reg_weight": reg_weight, "maxiter": args.maxiter, "ftol": args.ftol,
                        "rtol": args.rtol, "threads": args.threads,
                        "kinematics": args.kinematics,
                        "relative_weight_floor_mm": args.relative_weight,
                        "noise_mm": args.noise_mm, "discrepancy_tau": args.discrepancy_tau},
            "grid": inputs.order.source.as_dict(), "anchored_voxels": int(inputs.anchors.sum()),
            "lung_voxels": int(inputs.mask.sum()), "notes": inputs.notes}


def _write(args, est, inputs: _Inputs, *, gravity: bool, stages, reg_weight,
           status: int = 0, unc: _Uncertainty | None = None) -> None:
    """The modulus map, a summary on stdout, then the JSON report (serialised before the map
    is written, so a report that cannot be written never leaves a map without it)."""
    from voxlung.io import write_image
    from voxlung.io.jsonio import to_json, write_json

    grid, mask = inputs.order.source, inputs.mask
    E_canonical = np.where(mask, est.E, 0.0).astype(np.float32)
    E = inputs.order.undo(E_canonical)
    report = None
    if args.json:
        report = _report(args, est, inputs, gravity=gravity, stages=stages,
                         reg_weight=reg_weight)
        report.update(exit_status=status, result=("estimate" if not est.warnings else
                                                  "estimate with warnings: not to be trusted"))
        if unc is not None:
            report["uncertainty"] = unc.report
        to_json(report, what="estimate-modulus report")  # refuses NaN now, before any file
    from pathlib import Path

    from voxlung.io.atomic import staged_files

    out = Path(args.output)
    extra = _uncertainty_paths(args) if unc is not None else {}
    with staged_files([out, args.json, *extra.values()],
                      what="estimate-modulus output") as st:  # all or none
        write_image(st[out], E, grid)
        for key, path in extra.items():
            write_image(st[path], inputs.order.undo(unc.maps[key]), grid)
        if report is not None:
            write_json(st[Path(args.json)], report, what="estimate-modulus report")
    q = est.as_dict().get("E_pa_quantiles", {})
    print(f"wrote modulus map {out} (Pa, mask grid {grid.shape[::-1]} x,y,z): median "
          f"{q.get('median', float(np.median(E_canonical[mask]))):.0f} Pa, p05–p95 "
          f"{q.get('p05', float('nan')):.0f}–{q.get('p95', float('nan')):.0f} Pa; misfit RMS "
          f"{est.misfit_rms_mm:.3f} mm; {est.n_forward} forward + {est.n_adjoint} adjoint "
          f"solves in {est.time_s:.1f} s")
    print(f"  loads assumed (E scales with them): pleural pressure {args.pleural_pressure:+g} "
          f"Pa" + (", gravity (supine)" if gravity else "")
          + (f", chest wall {args.chest_wall:g} Pa/mm" if args.chest_wall is not None else ""))
