"""Back-end: one full-smoothing pose graph (gtsam) and its file formats.

What other subsystems (the VIO) may use: relative-pose edges and the helpers that turn IMU
and smoother factors into edges. The modules inside are the graph's own."""

from slam_app.graph.factor_edges import imu_edges, marginal_edges, velocity_bias_covariances
from slam_app.graph.pose_graph import Edge

__all__ = ["Edge", "imu_edges", "marginal_edges", "velocity_bias_covariances"]
