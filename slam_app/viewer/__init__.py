"""Browser viewer (viser): map, trajectories, pose graph, keyframes, metrics."""
