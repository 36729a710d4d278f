"""``voxlung phantom`` sub-command (``voxlung segment`` lives in :mod:`voxlung.cli.segment`).

``voxlung phantom --out DIR [--size quick|full] [--seed N] [--motion analytic|mechanical]``
writes into DIR (created; it must not exist or be empty — it appears complete or not at all:
the files are written into a hidden staging folder beside it, renamed into place at the end,
and a second command aimed at DIR while this one works is refused)::

    ct_phase00.nii.gz … ct_phase09.nii.gz   CT per phase, int16 HU (phase 5 = end-exhale)
    labels.nii.gz + labels.json             tissue labels and their names
    regions.nii.gz + regions.json           apex and hilum regions
    E.nii.gz                                Young's modulus, Pa (float32)
    density.nii.gz                          kg/m³ (float32)
    truth_u_phase00.nii.gz …                ITK displacement fields (mm, LPS, float64) on the
                                            reference grid: X → X + u(X) in that phase
    landmarks_phase00.csv …                 300 truth landmarks per phase, LPS mm
    landmarks_phase00.mrk.json …            the same as 3D Slicer markups
    phantom.json                            seed, size, motion, grid, phases, units
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from voxlung.cli.common import seed_int
from voxlung.io.outputs import check_output_dir


def add_commands(subparsers) -> None:
    p = subparsers.add_parser(
        "phantom", help="write the synthetic 4DCT lung phantom with its ground truth",
        description="Write the synthetic 4DCT lung phantom (10 phases, labels, E, density, "
                    "truth displacement fields, landmarks) into a new folder.")
    p.add_argument("--out", required=True, type=Path, help="output folder (new or empty)")
    p.add_argument("--size", choices=("quick", "full"), default="quick",
                   help="quick: 2.5 mm voxels (default); full: 1 x 1 x 2.5 mm")
    p.add_argument("--seed", type=seed_int, default=0, help="random seed, >= 0 (default 0)")
    p.add_argument("--motion", choices=("analytic", "mechanical"), default="analytic",
                   help="motion truth model (default analytic)")
    p.set_defaults(func=run_phantom)


def write_phantom(ph, out: str | Path) -> Path:
    """Write a :class:`~voxlung.phantom.Phantom` into the new folder ``out`` (see module doc);
    all files are written in a temporary folder that is renamed to ``out`` at the end."""
    from voxlung.io import write_image, write_labels, write_landmarks
    from voxlung.io.atomic import staged_folder
    from voxlung.io.export import write_displacement, write_scalar_map
    from voxlung.io.jsonio import write_json

    out = check_output_dir(out, what="phantom --out folder", overwrite_option=None)
    with staged_folder(out, what="phantom --out folder", overwrite_option=None) as tmp:
        g = ph.grid
        for p, img in enumerate(ph.ct):
            hu = np.clip(np.rint(img), -32768, 32767).astype(np.int16)
            write_image(tmp / f"ct_phase{p:02d}.nii.gz", hu, g)
            write_displacement(tmp / f"truth_u_phase{p:02d}.nii.gz", ph.displacement(p), g)
            write_landmarks(tmp / f"landmarks_phase{p:02d}.csv", ph.landmarks[p])
            write_landmarks(tmp / f"landmarks_phase{p:02d}.mrk.json", ph.landmarks[p])
        write_labels(tmp / "labels.nii.gz", ph.labels)
        write_labels(tmp / "regions.nii.gz", ph.regions)
        write_scalar_map(tmp / "E.nii.gz", ph.E, g)
        write_scalar_map(tmp / "density.nii.gz", ph.density, g)
        meta = {"format": "voxlung-phantom", "seed": ph.seed, "size": ph.size,
                "motion": ph.motion, "reference_phase": ph.reference_phase,
                "phases_percent": [10 * p for p in range(ph.n_phases)],
                "amplitude": ph.amplitude.tolist(), "grid": g.as_dict(),
                "units": {"ct": "HU", "E": "Pa", "density": "kg/m^3", "truth_u": "mm (LPS)",
                          "landmarks": "mm (LPS)"},
                "convention": "truth_u_phaseNN maps reference (end-exhale) X to X + u(X)"}
        write_json(tmp / "phantom.json", meta, what="phantom metadata")
    return out


def run_phantom(args: argparse.Namespace) -> int:
    from voxlung.phantom import make_phantom

    # before the minutes of work; claimed, so that a second command aimed at it is refused
    check_output_dir(args.out, what="phantom --out folder", overwrite_option=None, lock=True)
    ph = make_phantom(args.size, seed=args.seed, motion=args.motion)
    write_phantom(ph, args.out)
    lungs_ml = ph.masks["lungs"].sum() * ph.grid.voxel_volume / 1000.0
    print(f"voxlung phantom: wrote {args.out} ({args.size}, seed {args.seed}, {args.motion} "
          f"motion; {ph.grid.shape[::-1]} voxels, lungs {lungs_ml:.0f} mL, reference phase "
          f"{ph.reference_phase})")
    return 0

