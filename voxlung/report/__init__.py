"""voxlung.report.figures."""
