"""``voxlung register``: deformable registration of two CT volumes from the command line.

    voxlung register FIXED MOVING -o DISP.nii.gz [--mask M]
        [--fixed-landmarks F --moving-landmarks M] [--preset NAME] [--json REPORT]

``--mask`` takes the lungs of a label image by their names (its ``.json`` sidecar:
``lung_left``, ``lung_right``; a phantom folder's or ``voxlung segment``'s ``labels.nii.gz``
holds body and airways too), else every nonzero voxel, and says which labels it used; on a CT
the median HU under it must be lung-like (:func:`voxlung.segment.check_lung_mask`), unless
``--allow-non-lung-mask``.

``--preset`` offers the names of :data:`voxlung.registration.PRESETS`; ``--alpha``,
``--levels``, ``--warps``, ``--iterations`` and ``--model`` replace the preset's values
(:meth:`voxlung.registration.RegistrationOptions.replace`).

Reads anything :func:`voxlung.io.read_image` reads (NIfTI, MetaImage, NRRD, DICOM folders) and
writes an ITK displacement field (vector image on the fixed grid, LPS mm, float64) that 3D
Slicer, elastix/transformix and plastimatch read.

Every output location (``-o``, ``--confidence``, ``--warped``, ``--json``) is checked before
anything is read or computed; the files are written only once everything is computed (the
report is serialised, and so checked for NaN, before any file is written), and they appear
together or not at all (:func:`voxlung.io.atomic.staged_files`: a full disk while writing
the last one leaves none of them). Warnings (folding above
1 % inside the mask, implausible HU) are printed to stderr and kept in the report's
``diagnostics.warnings``.
"""

from __future__ import annotations

import sys

import numpy as np

from voxlung.cli.common import note_kernel_compilation
from voxlung.errors import InputError
from voxlung.registration.options import PRESETS


def add_commands(subparsers) -> None:
    p = subparsers.add_parser(
        "register", help="deformable registration (multiresolution optical flow)",
        description="Register MOVING to FIXED: writes u on the fixed grid (mm, LPS) with "
                    "moving(X + u(X)) ≈ fixed(X), as an ITK displacement field.")
    p.add_argument("fixed", help="reference image (e.g. end-exhale phase)")
    p.add_argument("moving", help="image to register (e.g. end-inhale phase)")
    p.add_argument("-o", "--output", required=True, help="displacement field file (.nii.gz, ...)")
    p.add_argument("--mask", help="lung mask or label image on the fixed grid (enables sliding "
                                  "regularisation); of a label image with names (its .json "
                                  "sidecar, e.g. a phantom folder's or segment's "
                                  "labels.nii.gz) only lung_left / lung_right count, else "
                                  "every nonzero voxel; the median HU under it on FIXED must "
                                  "be lung-like (-950 to -400)")
    p.add_argument("--allow-non-lung-mask", action="store_true",
                   help="accept a --mask whose median HU on FIXED is not lung-like")
    p.add_argument("--fixed-landmarks", help="landmarks of the fixed image (DIR-Lab .txt, "
                   "Slicer .mrk.json/.fcsv, CSV in mm)")
    p.add_argument("--moving-landmarks", help="corresponding landmarks of the moving image")
    p.add_argument("--preset", choices=list(PRESETS), default="default",
                   help="named settings, from fastest to most accurate (default: default)")
    p.add_argument("--alpha", type=float, help="smoothness weight alpha on every image and "
                   "pyramid level (overrides the preset)")
    p.add_argument("--levels", type=int, help="pyramid levels (overrides the preset)")
    p.add_argument("--warps", type=int, help="warps per level (overrides the preset)")
    p.add_argument("--iterations", type=int, help="SOR sweeps per warp (overrides the preset)")
    p.add_argument("--model", choices=["quadratic", "tv"],
                   help="regulariser: quadratic (Horn-Schunck) or tv (overrides the preset)")
    p.add_argument("--no-sliding", action="store_true",
                   help="one smoothness across the mask boundary")
    p.add_argument("--mass-preserving", action="store_true",
                   help="mass-preserving data term (CT densities)")
    p.add_argument("--inverse-consistency", action="store_true",
                   help="also register MOVING→FIXED and report the inverse-consistency error")
    p.add_argument("--confidence", help="also write the confidence map τ to this file")
    p.add_argument("--warped", help="also write the moving image warped onto the fixed grid")
    p.add_argument("--json", help="write the diagnostics report (JSON) to this file")
    p.set_defaults(func=run_register)


def _summary(diag: dict) -> str:
    lines = []
    j = diag.get("jacobian")
    if j:
        lines.append(f"  Jacobian det: min {j['min']:.3f}, mean {j['mean']:.3f}, "
                     f"folding {100 * j['folding_fraction']:.4f} %")
    lm = diag.get("landmarks")
    if lm:
        for kind in ("unsnapped", "snapped"):
            m = lm[kind]["magnitude"]
            b = lm[kind]["before"]["magnitude"]
            pd = lm[kind]["per_direction"]
            lines.append(f"  landmarks ({kind}, n={lm[kind]['n']}): {m['mean']:.2f} ± "
                         f"{m['sd']:.2f} mm (before {b['mean']:.2f} ± {b['sd']:.2f}); "
                         + ", ".join(f"{k} {v['mean']:.2f}" for k, v in pd.items()))
    ic = diag.get("inverse_consistency")
    if ic:
        lines.append(f"  inverse consistency: mean {ic['mean']:.3f} mm, p95 {ic['p95']:.3f} mm")
    lines.append(f"  mean confidence τ: {diag['confidence']['mean_tau']:.3f}; "
                 f"time {diag['seconds_total']:.1f} s")
    return "\n".join(lines)


def _same_grid(grid, other, what: str) -> None:
    try:
        grid.check_same(other, what)
    except ValueError as exc:
        raise InputError(str(exc)) from None


def run_register(args) -> int:
    """Check every output location, read, register, then write: the images first, the JSON
    report last (serialised before any file is written, so a report that cannot be written
    never leaves a displacement without it)."""
    import warnings

    from voxlung.io.jsonio import to_json
    from voxlung.registration import register

    _check_outputs(args)
    _check_options(args)
    fixed, grid, moving, mgrid, mask, X, Y = _read_inputs(args)
    note_kernel_compilation(("registration",))
    with warnings.catch_warnings():  # printed below as one line each, and in the report
        warnings.simplefilter("ignore")
        res = register((fixed, grid), (moving, mgrid), mask=mask, options=args.preset,
                       alpha=args.alpha, levels=args.levels, warps=args.warps,
                       iterations=args.iterations, model=args.model,
                       sliding=(False if args.no_sliding else None),
                       mass_preserving=args.mass_preserving,
                       inverse_consistency=args.inverse_consistency, fixed_landmarks=X,
                       moving_landmarks=Y,
                       progress=lambda s: print("  " + s, file=sys.stderr))
    warped = res.warp(moving.astype(np.float32)) if args.warped else None
    report = None
    if args.json:
        report = res.report()
        report["inputs"] = {"fixed": str(args.fixed), "moving": str(args.moving),
                            "mask": args.mask,
                            "mask_labels": getattr(args, "mask_labels", None),
                            "mask_hu": getattr(args, "mask_hu", None),
                            "fixed_landmarks": args.fixed_landmarks,
                            "moving_landmarks": args.moving_landmarks,
                            "output": str(args.output), "confidence": args.confidence,
                            "warped": args.warped}
        to_json(report, what="registration report")  # refuses NaN now, before any file
    for text in res.diagnostics.get("warnings", []):
        print(f"voxlung register: warning: {text}", file=sys.stderr)
    _write_outputs(args, res, grid, warped, report)
    return 0


def _check_outputs(args) -> None:
    """Every output location writable, each its own file and none an input, before anything
    is read."""
    from voxlung.cli.common import check_image_names
    from voxlung.io.outputs import check_output_files

    images = {"-o/--output displacement field": args.output,
              "--confidence map": args.confidence, "--warped image": args.warped}
    check_image_names(images)
    check_output_files(
        {**images, "--json report": args.json},
        {"fixed image": args.fixed, "moving image": args.moving, "--mask": args.mask,
         "--fixed-landmarks": args.fixed_landmarks, "--moving-landmarks": args.moving_landmarks})


def _check_options(args) -> None:
    """The registration options (preset and overrides), checked before anything is read."""
    from voxlung.registration.options import resolve_options

    resolve_options(args.preset, alpha=args.alpha, levels=args.levels, warps=args.warps,
                    iterations=args.iterations, model=args.model)


def _read_inputs(args):
    """``(fixed, grid, moving, moving_grid, mask, X, Y)``: the two scalar images on one
    lattice, the mask (bool, or None) and the landmarks (``(N, 3)`` LPS mm, or None)."""
    from voxlung.io import read_image, read_landmarks

    fixed, grid = read_image(args.fixed)
    moving, mgrid = read_image(args.moving)
    for name, a in (("fixed", fixed), ("moving", moving)):
        if a.ndim != 3:
            raise InputError(f"{name} image must be scalar (one value per voxel), got array "
                             f"shape {a.shape}")
    _same_grid(grid, mgrid, f"moving image {args.moving}")
    mask = _read_mask(args, fixed, grid)
    if bool(args.fixed_landmarks) != bool(args.moving_landmarks):
        raise InputError("give both --fixed-landmarks and --moving-landmarks")
    X = Y = None
    if args.fixed_landmarks:
        X = read_landmarks(args.fixed_landmarks, grid=grid)
        Y = read_landmarks(args.moving_landmarks, grid=mgrid)
        if X.shape != Y.shape:
            raise InputError(f"landmark files hold {len(X)} and {len(Y)} points; they must "
                             "correspond one to one")
    return fixed, grid, moving, mgrid, mask, X, Y


def _read_mask(args, fixed, grid):
    """The lungs of ``--mask`` (by their label names if it has them, which is said), on the
    fixed grid and lung-like on the fixed CT (unless ``--allow-non-lung-mask``); or None."""
    if not args.mask:
        return None
    from voxlung.registration.inputs import intensity_convention
    from voxlung.segment import check_lung_mask, describe_labels, read_lung_mask

    mask, mg, used = read_lung_mask(args.mask, what="--mask")
    _same_grid(grid, mg, f"mask {args.mask}")
    args.mask_labels = used
    print(f"voxlung register: --mask {args.mask}: the lungs are {describe_labels(used)}",
          file=sys.stderr)
    if not args.allow_non_lung_mask and intensity_convention(fixed) == "ct":
        args.mask_hu = check_lung_mask(fixed, mask, grid, what=f"--mask {args.mask}",
                                       override="give --allow-non-lung-mask")
    return mask


def _write_outputs(args, res, grid, warped, report) -> None:
    """The displacement field, the optional images and the JSON report, all or none; then
    the summary."""
    from pathlib import Path

    from voxlung.io import write_image
    from voxlung.io.atomic import staged_files
    from voxlung.io.jsonio import write_json

    out = Path(args.output)
    with staged_files([out, args.confidence, args.warped, args.json],
                      what="register output") as st:  # all of them, or none
        write_image(st[out], res.displacement.astype(np.float64), grid)
        if args.confidence:
            write_image(st[Path(args.confidence)], res.confidence, grid)
        if warped is not None:
            write_image(st[Path(args.warped)], warped, grid)
        if report is not None:
            write_json(st[Path(args.json)], report, what="registration report")
    print(f"wrote displacement field {out} (mm, LPS, fixed grid {grid.shape[::-1]} x,y,z)")
    print(_summary(res.diagnostics))
