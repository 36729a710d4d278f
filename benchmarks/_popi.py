"""The POPI sample data of the benchmarks: one place that finds it, or says why it cannot.

The benchmarks that run on the POPI chest CT (``bench_poro``'s and ``bench_nonlinear``'s
``popi`` section, ``bench_scenes``' ``popi``, ``bench_solver``'s ``popi`` and ``popi_full``)
ask here for the CT file, the scene ``scenes/popi_ct.toml`` or its model; a missing file raises
:class:`Unavailable`, whose message is the reason the benchmark records (``skipped`` or
``reason``) instead of failing. Nothing here downloads
(:mod:`voxlung.io.datasets`).

POPI data citation: J. Vandemeulebroucke, D. Sarrut, P. Clarysse, "The POPI-model, a
point-validated pixel-based breathing thorax model", ICCR, Toronto, 2007.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

#: the scene of the POPI lungs (lungs segmented from HU on the 2-mm CT)
SCENE = Path(__file__).resolve().parent.parent / "scenes" / "popi_ct.toml"

_WHAT = {"2mm": "POPI sample CT (popi-4dct-phase00-2mm.nii.gz)",
         "full": "full-resolution POPI CT (popi-4dct-phase00.nii.gz)"}


class Unavailable(LookupError):
    """The POPI data (or its scene file) is not on this machine; the message says which."""


def ct_path(resolution: str = "2mm") -> Path:
    """The POPI phase-00 CT file.

    Parameters
    ----------
    resolution : {"2mm", "full"}
        The 2 mm resampled CT or the full-resolution one (0.98 × 0.98 × 2 mm).

    Raises
    ------
    Unavailable
        When the file is not on this machine.
    """
    from voxlung.io import datasets  # looked up at call time: tests replace popi_ct

    path = datasets.popi_ct(resolution)
    if path is None:
        raise Unavailable(f"the {_WHAT[resolution]} is not on this machine: set VOXLUNG_DATA "
                          "(see voxlung.io.datasets)")
    return Path(path)


def scene():
    """The scene ``scenes/popi_ct.toml``, loaded, once its CT is known to be here.

    Returns
    -------
    voxlung.scene.Scene
        The parsed scene (building its model reads and segments the CT).

    Raises
    ------
    Unavailable
        When the scene file or the 2 mm CT is missing.
    """
    from voxlung.scene import load_scene

    if not SCENE.is_file():
        raise Unavailable(f"no scene file {SCENE}")
    ct_path("2mm")
    return load_scene(SCENE)


def model(say: Callable[[str], None] | None = None,
          before_build: Callable[[], None] | None = None) -> tuple:
    """The POPI scene and its model (the 2 mm CT read, the lungs segmented from HU).

    Parameters
    ----------
    say : callable, optional
        Progress messages.
    before_build : callable, optional
        Called once the data is known to be here, before the (slow) build: e.g. an untimed
        warm-up that would be wasted without the data.

    Returns
    -------
    (voxlung.scene.Scene, voxlung.pipeline.cycle.LungModel, float)
        The scene, its model and the build's wall time (s).

    Raises
    ------
    Unavailable
        When the scene file or the 2 mm CT is missing.
    """
    from voxlung.pipeline.cycle import build_model

    sc = scene()
    if before_build is not None:
        before_build()
    if say is not None:
        say("building the POPI model (read + segment)")
    t0 = time.perf_counter()
    built = build_model(sc)
    return sc, built, time.perf_counter() - t0
