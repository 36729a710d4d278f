"""voxlung.cases."""
