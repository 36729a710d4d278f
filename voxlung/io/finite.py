"""Non-finite voxels (NaN, ±inf): one rule for every format and every stage.

**The rule.** A NaN or an infinity in an image is never turned into a plausible intensity.
:func:`voxlung.io.read_image` refuses an image that holds any (``non_finite="raise"``, the
default) with their count and index box, whatever the format — NIfTI included, whose reader
would otherwise silently turn them into 0 — or, with ``non_finite="keep"``, returns them
unchanged (as MetaImage and NRRD store them) for a caller that handles them itself. Stages
that take arrays (:func:`voxlung.register`, :func:`voxlung.segment.segment_lungs`) refuse
non-finite voxels the same way, through :func:`check_finite`. To use such an image, replace
the values explicitly first (e.g. ``np.where(np.isfinite(ct), ct, -1000)`` for air outside the
field of view) — a choice only the user can make.
"""

from __future__ import annotations

import numpy as np

from voxlung.errors import InputError

__all__ = ["non_finite_summary", "check_finite"]


def non_finite_summary(array) -> dict | None:
    """Count and locate the non-finite values of an image, or None if all are finite.

    Parameters
    ----------
    array : ndarray, ``(nz, ny, nx)`` or ``(nz, ny, nx, C)``
        ``[z, y, x]`` image (a vector image counts a voxel once if any component is bad).

    Returns
    -------
    dict or None
        ``voxels`` (bad voxels), ``nan``, ``posinf``, ``neginf`` (bad values),
        ``box_zyx`` (``[[z0, y0, x0], [z1, y1, x1]]``, inclusive array indices of the box
        holding them) — None when every value is finite (always for integer images).
    """
    a = np.asarray(array)
    if a.dtype.kind not in "fc":
        return None
    finite = np.isfinite(a)
    if finite.all():
        return None
    bad = ~finite
    vox = bad if bad.ndim == 3 or a.ndim < 4 else bad.any(axis=tuple(range(3, a.ndim)))
    idx = np.nonzero(vox)
    box = [[int(i.min()) for i in idx], [int(i.max()) for i in idx]]
    return {"voxels": int(np.count_nonzero(vox)), "nan": int(np.count_nonzero(np.isnan(a))),
            "posinf": int(np.count_nonzero(np.isposinf(a))),
            "neginf": int(np.count_nonzero(np.isneginf(a))), "box_zyx": box}


def describe_non_finite(info: dict) -> str:
    """One phrase for a :func:`non_finite_summary` result."""
    (z0, y0, x0), (z1, y1, x1) = info["box_zyx"]
    kinds = ", ".join(f"{info[k]} {n}" for k, n in (("nan", "NaN"), ("posinf", "+inf"),
                                                     ("neginf", "-inf")) if info[k])
    return (f"{info['voxels']} non-finite voxels ({kinds}) in the index box z {z0}..{z1}, "
            f"y {y0}..{y1}, x {x0}..{x1}")


def check_finite(array, name: str) -> None:
    """Raise :class:`~voxlung.errors.InputError` if ``array`` holds NaN or ±inf.

    The message gives the count, the kinds and the index box, and says how to proceed
    (see the module's rule).
    """
    info = non_finite_summary(array)
    if info is not None:
        raise InputError(f"{name}: {describe_non_finite(info)}; voxlung never guesses values "
                         "for them: replace them explicitly (e.g. np.where(np.isfinite(a), a, "
                         "-1000) for air) or crop them away")
