"""``voxlung segment``: lung labels of a chest CT from the command line.

    voxlung segment CT --out LABELS [--threshold HU]

Segments the lungs of a CT (file or DICOM folder) and writes the label image LABELS (+ its
``.json`` names: lung_left 1, lung_right 2, airway 3) and ``<LABELS stem>_regions`` (apex 1,
hilum 2, + its ``.json``) beside it. Every output location is checked before the CT is read.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from voxlung.errors import InputError


def add_commands(subparsers) -> None:
    s = subparsers.add_parser(
        "segment", help="segment the lungs of a chest CT from HU",
        description="Segment left/right lungs (vessels filled), airways, apex and hilum regions "
                    "of a chest CT in HU.")
    s.add_argument("ct", type=Path, help="CT image file (NIfTI, MHA, NRRD) or DICOM folder")
    s.add_argument("--out", required=True, type=Path, help="label image to write, e.g. "
                   "lungs.nii.gz")
    s.add_argument("--threshold", type=_threshold, default=-400.0,
                   help="air/tissue threshold in HU, a number from -1024 to 3071 "
                        "(default -400)")
    s.set_defaults(func=run_segment)


def _threshold(text: str) -> float:
    """argparse type of ``--threshold``: a finite HU value in the range of CT values."""
    from voxlung.segment import check_threshold_hu

    try:
        return check_threshold_hu(float(text))
    except ValueError as exc:  # float() of a word, or InputError (a ValueError)
        raise argparse.ArgumentTypeError(str(exc) if isinstance(exc, InputError)
                                         else f"{text!r} is not a number") from None


def _regions_path(path: Path) -> Path:
    from voxlung.io.images import IMAGE_SUFFIXES

    name = path.name
    for suf in IMAGE_SUFFIXES:
        if name.lower().endswith(suf):
            return path.with_name(name[: -len(suf)] + "_regions" + suf)
    raise InputError(f"{path}: unknown image file ending; use one of {', '.join(IMAGE_SUFFIXES)}")


def run_segment(args: argparse.Namespace) -> int:
    from voxlung.grid import LabelMap
    from voxlung.io import read_image, write_labels
    from voxlung.io.images import label_sidecar_path
    from voxlung.io.outputs import check_not_inputs, check_output_file
    from voxlung.segment import segment_lungs

    regions_path = _regions_path(args.out)
    outputs = {}
    for what, p in (("--out label image", args.out), ("regions image", regions_path)):
        check_output_file(p, what=what)
        check_output_file(label_sidecar_path(p), what=f"names sidecar of {p.name}")
        outputs[what] = p
        outputs[f"names sidecar of {p.name}"] = label_sidecar_path(p)
    check_not_inputs(outputs, {"CT": args.ct})
    ct, grid = read_image(args.ct)
    if ct.ndim != 3:
        raise InputError(f"{args.ct}: a CT must be a scalar image, got a vector image")
    seg = segment_lungs(ct, grid, threshold_hu=args.threshold, name=str(args.ct))
    reg = np.zeros(grid.shape, np.uint8)
    reg[seg.masks["apex"]] = 1
    reg[seg.masks["hilum"]] = 2
    from voxlung.io.atomic import staged_files

    files = [args.out, label_sidecar_path(args.out), regions_path,
             label_sidecar_path(regions_path)]
    with staged_files(files, what="segment output") as st:  # all four, or none
        write_labels(st[files[0]], seg.labels)
        write_labels(st[files[2]], LabelMap(reg, grid, {"apex": 1, "hilum": 2}))
        for image, side in ((files[0], files[1]), (files[2], files[3])):
            label_sidecar_path(st[image]).replace(st[side])
    v = seg.volumes_ml
    print(f"voxlung segment: lungs {v['lungs']:.0f} mL (left {v['lung_left']:.0f}, right "
          f"{v['lung_right']:.0f}); wrote {args.out} and {regions_path}")
    return 0
