"""Back-end: one full-smoothing pose graph (gtsam) and its file formats."""
