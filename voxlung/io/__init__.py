"""Image, results and landmark I/O with their geometry (DESIGN §2 conventions).

* :func:`read_image` / :func:`write_image` — NIfTI, MetaImage, NRRD, DICOM series folders;
  vector images are ``grid.shape + (3,)`` with LPS components (ITK displacement fields).
* :func:`write_dicom_series` — int16 HU slices that keep the geometry.
* :func:`read_labels` / :func:`write_labels` — :class:`~voxlung.grid.LabelMap` with a JSON
  names sidecar.
* :func:`save_results` / :func:`load_results` — HDF5 with grid, units and metadata.
* :func:`check_finite` / :func:`non_finite_summary` — the one rule for NaN/inf voxels
  (:mod:`voxlung.io.finite`).
* :func:`read_landmarks` / :func:`write_landmarks` — DIR-Lab text, 3D Slicer markups
  (``.mrk.json``, ``.fcsv``) and CSV in mm.
"""

from voxlung.io.finite import check_finite, non_finite_summary
from voxlung.io.hdf5 import Results, load_results, save_results
from voxlung.io.images import (
    read_image,
    read_labels,
    write_dicom_series,
    write_image,
    write_labels,
)
from voxlung.io.landmarks import read_landmarks, write_landmarks

__all__ = [
    "read_image", "write_image", "write_dicom_series", "read_labels", "write_labels",
    "save_results", "load_results", "Results", "read_landmarks", "write_landmarks",
    "check_finite", "non_finite_summary",
]
