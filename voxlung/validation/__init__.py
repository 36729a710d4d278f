"""Landmark validation tables: how far a displacement field puts each landmark from its target.

The seed study's tables 4-2 (per lung and direction), 5-1 (per region) and 6-1 (per SI layer)
in form, for any number of named fields (model, registration, fused, model with E*,
homogeneous vs heterogeneous E, with vs without gravity) and the "no motion" baseline
``u = 0``:

* :func:`landmark_errors` samples each field at the reference landmarks and tabulates the
  error ``e = X + u(X) − Y`` (``X`` reference/end-exhale landmark, ``Y`` its target-phase
  position) → :class:`ValidationTable`.
* :func:`compare_tables` contrasts pairs of fields (of one table or of two) group by group.
* :func:`write_validation` writes HDF5, CSV and markdown atomically; :func:`read_validation`
  reads the HDF5 back.

Conventions (DESIGN §2): fields ``grid.shape + (3,)`` in mm, LPS components ``(x, y, z)``,
voxel-centre samples on the reference grid; points ``(N, 3)`` LPS mm. Directions: **LR** is
x (+ = patient left), **AP** is y (+ = posterior), **SI** is z (+ = superior).

Groups
------
``lungs`` table
    ``all`` landmarks, each lung, and ``outside lungs`` (landmarks whose nearest voxel is in
    no lung; only when there are any).
``regions`` table
    Each lung split at the midpoints of its SI (z) and LR (x) extent (voxel centres, world
    mm) into ``upper-medial``, ``upper-lateral``, ``lower-medial``, ``lower-lateral``; the
    medial side faces the other lung(s) (with a single lung: its name says the side, ``left``
    lungs lie at +x, so their medial side is −x; otherwise the halves are named ``patient-left``
    / ``patient-right``).
``layers`` table
    Each lung's SI extent cut into ``n_layers`` equal-thickness layers, numbered from the base
    (1, inferior) to the apex (``n_layers``); landmarks beyond the extent join the end layers.

A landmark on a split plane or a layer boundary joins the upper / +x / more superior side.

Statistics per group (mm): for LR, AP and SI the mean and sd of the absolute error and the
mean and sd of the signed error (the bias); for the magnitude ``|e|`` the mean, sd and max.
The sd is the population sd (``ddof=0``). A group without landmarks keeps its row with
``n = 0`` and no statistics (None in :meth:`ValidationTable.as_dict`, NaN in HDF5, empty in CSV,
"—" in markdown).

Layout, by role: :mod:`~voxlung.validation.landmarks` (:func:`landmark_errors`: checks, the
assignment of landmarks to lungs, regions and layers, the errors),
:mod:`~voxlung.validation.tables` (:class:`ValidationTable`, :class:`ErrorStats`, the groups
and their rows), :mod:`~voxlung.validation.compare` (:func:`compare_tables`) and
:mod:`~voxlung.validation.files` (:func:`write_validation`, :func:`read_validation`).
"""

from __future__ import annotations

from voxlung.validation.compare import Comparison, compare_tables
from voxlung.validation.files import read_validation, write_validation
from voxlung.validation.landmarks import landmark_errors, lungs_from_masks
from voxlung.validation.tables import (
    DIRECTIONS,
    NO_MOTION,
    OUTSIDE,
    REGIONS,
    TABLES,
    ErrorStats,
    ValidationTable,
    overall_errors,
)

__all__ = ["landmark_errors", "overall_errors", "lungs_from_masks", "ValidationTable", "ErrorStats",
           "Comparison", "compare_tables", "write_validation", "read_validation", "NO_MOTION",
           "TABLES", "DIRECTIONS", "REGIONS", "OUTSIDE"]
