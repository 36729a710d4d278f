"""Deformable image registration (DESIGN §4): multiresolution variational optical flow.

Layers (as scikit-image's registration): the public :func:`register` with keyword-only
options, a private one-level solver (:mod:`._optical_flow`), a generic coarse-to-fine driver
(:mod:`._pyramid`) and numba kernels with NumPy twins (:mod:`voxlung.kernels.registration`).
Diagnostics live in :mod:`.diagnostics`, problems with known answers in
:mod:`voxlung.cases.registration`.
"""

from voxlung.registration._register import (
    FOLDING_WARN_FRACTION,
    PRESETS,
    FoldingWarning,
    RegistrationResult,
    intensity_convention,
    normalize_intensities,
    register,
)
from voxlung.registration.warp import warp_image

__all__ = ["register", "RegistrationResult", "PRESETS", "normalize_intensities", "warp_image",
           "FoldingWarning", "FOLDING_WARN_FRACTION", "intensity_convention"]
