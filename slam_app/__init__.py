"""slam_app: lidar and multi-sensor SLAM in Python."""

__version__ = "0.1.0"
