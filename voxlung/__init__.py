"""voxlung: patient-specific mechanics of the breathing lung on the CT voxel lattice.

Stages (DESIGN §1): grid and I/O → phantom / segmentation → registration and
mechanics → fusion → inverse Young's modulus → validation and reports.
"""

from voxlung.grid import LabelMap, VoxelGrid

__version__ = "0.1.0"

__all__ = ["VoxelGrid", "LabelMap", "register", "solve_static", "make_phantom", "__version__"]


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
    raise AttributeError(f"module 'voxlung' has no attribute {name!r}")
