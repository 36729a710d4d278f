"""voxlung: patient-specific mechanics of the breathing lung on the CT voxel lattice.

What it holds: the voxel grid and image / label / landmark / HDF5 I/O
(:mod:`voxlung.grid`, :mod:`voxlung.io`, :mod:`voxlung.io.export`), the synthetic
4DCT phantom with exact truth (:mod:`voxlung.phantom`), lung segmentation
(:mod:`voxlung.segment`), optical-flow registration (:mod:`voxlung.registration`),
static hex8 elasticity with multigrid CG (:mod:`voxlung.mechanics`), scenes and the
linear breathing cycle (:mod:`voxlung.scene`, :mod:`voxlung.scene.effects`,
:mod:`voxlung.pipeline.cycle`), spectral Tikhonov fusion of model and registration
(:mod:`voxlung.fusion`), run reports (:mod:`voxlung.report.figures`,
:mod:`voxlung.report.runfolder`) and the ``voxlung`` command line (:mod:`voxlung.cli`).
"""

from voxlung.grid import LabelMap, VoxelGrid
from voxlung.version import __version__

__all__ = ["VoxelGrid", "LabelMap", "register", "solve_static", "make_phantom", "fuse",
           "load_scene", "__version__"]


def __getattr__(name):
    # stages are imported on first use, so `import voxlung` stays light
    if name == "register":
        from voxlung.registration import register

        return register
    if name == "solve_static":
        from voxlung.mechanics import solve_static

        return solve_static
    if name == "make_phantom":
        from voxlung.phantom import make_phantom

        return make_phantom
    if name == "fuse":
        from voxlung.fusion import fuse

        return fuse
    if name == "load_scene":
        from voxlung.scene import load_scene

        return load_scene
    raise AttributeError(f"module 'voxlung' has no attribute {name!r}")
