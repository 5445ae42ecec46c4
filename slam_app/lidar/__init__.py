"""Lidar front-end: scan checks and preprocessing, registration, keyframe selection."""
