"""Deformable image registration (DESIGN §4): multiresolution variational optical flow.

Layers (as scikit-image's registration): the public :func:`register`, whose settings are one
frozen :class:`RegistrationOptions` (the presets, :data:`PRESETS`, are instances of it), the
checks of its inputs (:mod:`.inputs`), a private one-level solver (:mod:`._optical_flow`), a
generic coarse-to-fine driver (:mod:`._pyramid`) and numba kernels with NumPy twins
(:mod:`voxlung.kernels.registration`). Diagnostics live in :mod:`.diagnostics`, problems with
known answers in :mod:`voxlung.cases.registration`.

The options are imported with the package; the solver and its kernels on first use of a
name that needs them, so the command line can offer the presets without loading numba.
"""

from voxlung.registration.options import (
    PRESETS,
    RegistrationOptionError,
    RegistrationOptions,
    UnknownRegistrationOptionError,
)

__all__ = ["register", "RegistrationOptions", "PRESETS", "RegistrationResult",
           "RegistrationOptionError", "UnknownRegistrationOptionError", "normalize_intensities",
           "warp_image", "FoldingWarning", "FOLDING_WARN_FRACTION", "intensity_convention"]


def __getattr__(name: str):
    if name in ("register", "RegistrationResult", "FoldingWarning", "FOLDING_WARN_FRACTION"):
        from voxlung.registration import _register as module
    elif name in ("intensity_convention", "normalize_intensities"):
        from voxlung.registration import inputs as module
    elif name == "warp_image":
        from voxlung.registration import warp as module
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(module, name)
    globals()[name] = value  # found directly from now on
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
