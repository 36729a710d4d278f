"""Deformable image registration (DESIGN §4): multiresolution variational optical flow.

Layers (as scikit-image's registration): the public :func:`register`, whose settings are one
frozen :class:`RegistrationOptions` (the presets, :data:`PRESETS`, are instances of it), the
checks of its inputs (:mod:`.inputs`), a private one-level solver (:mod:`._optical_flow`), a
generic coarse-to-fine driver (:mod:`._pyramid`) and numba kernels with NumPy twins
(:mod:`voxlung.kernels.registration`). Diagnostics live in :mod:`.diagnostics`, problems with
known answers in :mod:`voxlung.cases.registration`.
"""

from voxlung.registration._register import (
    FOLDING_WARN_FRACTION,
    FoldingWarning,
    RegistrationResult,
    register,
)
from voxlung.registration.inputs import intensity_convention, normalize_intensities
from voxlung.registration.options import (
    PRESETS,
    RegistrationOptionError,
    RegistrationOptions,
    UnknownRegistrationOptionError,
)
from voxlung.registration.warp import warp_image

__all__ = ["register", "RegistrationOptions", "PRESETS", "RegistrationResult",
           "RegistrationOptionError", "UnknownRegistrationOptionError", "normalize_intensities",
           "warp_image", "FoldingWarning", "FOLDING_WARN_FRACTION", "intensity_convention"]
