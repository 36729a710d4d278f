"""Synthetic 4DCT lung phantom with exact ground truth, and real-CT motion pairs.

* :func:`make_phantom` → :class:`Phantom`: anatomy, labels, E, density, 10 phases with
  analytic (or mechanical) motion truth, 300 landmarks per phase.
* :func:`lung_shape_masks`: the phantom's analytic two-lung shape on any grid.
* :func:`real_texture_pair`: phantom-style motion applied to a real CT.
"""

from voxlung.phantom.anatomy import lung_shape_masks
from voxlung.phantom.phantom import LABELS, N_LANDMARKS, Phantom, make_phantom, phantom_grid

__all__ = ["make_phantom", "Phantom", "lung_shape_masks", "phantom_grid", "LABELS",
           "N_LANDMARKS", "real_texture_pair"]


def __getattr__(name):
    if name == "real_texture_pair":
        from voxlung.phantom.texture import real_texture_pair

        return real_texture_pair
    raise AttributeError(f"module 'voxlung.phantom' has no attribute {name!r}")
