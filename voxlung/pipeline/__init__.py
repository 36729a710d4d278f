"""voxlung.pipeline.cycle."""
