"""voxlung: patient-specific mechanics of the breathing lung on the CT voxel lattice.

Stages (DESIGN §1): grid and I/O → phantom / segmentation → registration and
mechanics → fusion → inverse Young's modulus → validation and reports.
"""

from voxlung.grid import LabelMap, VoxelGrid

__version__ = "0.1.0"

__all__ = ["VoxelGrid", "LabelMap", "__version__"]
