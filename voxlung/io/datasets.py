"""Where optional sample data lives (the POPI chest CT); nothing here downloads.

The project's default job and its tests never need these files: they use the
embedded synthetic phantom. Functions return ``None`` when a file is absent so
that callers (tests, benchmarks, notebooks) can skip cleanly.

POPI data citation (keep with any use of it): J. Vandemeulebroucke, D. Sarrut,
P. Clarysse, "The POPI-model, a point-validated pixel-based breathing thorax
model", XVth International Conference on the Use of Computers in Radiation
Therapy (ICCR), Toronto, 2007.
"""

from __future__ import annotations

import os
from pathlib import Path

POPI_CITATION = (
    "J. Vandemeulebroucke, D. Sarrut, P. Clarysse, 'The POPI-model, a point-validated "
    "pixel-based breathing thorax model', ICCR, Toronto, 2007."
)


def data_dirs() -> list[Path]:
    """Candidate folders for sample data: ``$VOXLUNG_DATA``, then ``shared/data`` beside or in
    the checkout."""
    dirs = []
    env = os.environ.get("VOXLUNG_DATA")
    if env:
        dirs.append(Path(env))
    root = Path(__file__).resolve().parents[2]
    dirs += [root.parent / "shared" / "data", root / "shared" / "data"]
    return dirs


def find_data_file(name: str) -> Path | None:
    """Path of sample file ``name`` or ``None`` if it is not on this machine."""
    for d in data_dirs():
        p = d / name
        if p.is_file():
            return p
    return None


def popi_ct(resolution: str = "2mm") -> Path | None:
    """Path of the POPI phase-00 CT (``"2mm"`` or ``"full"``), or ``None`` if absent."""
    name = {"2mm": "popi-4dct-phase00-2mm.nii.gz", "full": "popi-4dct-phase00.nii.gz"}[resolution]
    return find_data_file(name)
