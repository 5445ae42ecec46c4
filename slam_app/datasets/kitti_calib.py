"""KITTI ``calib.txt`` and camera-frame ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slam_app.errors import InputError
from slam_app.trajectory import Trajectory, read_trajectory


def read_kitti_calib(path: Path) -> dict[str, np.ndarray]:
    """``KEY: v1 v2 ...`` lines -> arrays (P0..P3 as 3x4, Tr as 4x4)."""
    values: dict[str, np.ndarray] = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            continue
        key, text = line.split(":", 1)
        try:
            numbers = np.array([float(v) for v in text.split()], dtype=np.float64)
        except ValueError:
            continue  # e.g. calib_time: 09-Jan-2012 13:57:47
        if numbers.size == 12:
            matrix = numbers.reshape(3, 4)
            if key.strip().startswith("Tr"):
                matrix = np.vstack([matrix, [0.0, 0.0, 0.0, 1.0]])
            values[key.strip()] = matrix
        elif numbers.size:
            values[key.strip()] = numbers
    if not values:
        raise InputError(path, "no calibration entries found")
    return values


def T_cam0_lidar_from_calib(path: Path) -> np.ndarray | None:
    """The velodyne -> cam0 transform ``Tr`` of a KITTI calib.txt, or None without one."""
    calib = read_kitti_calib(path)
    return calib.get("Tr")


def load_ground_truth(
    gt_path: Path, scan_stamps: np.ndarray, calib_path: Path | None
) -> tuple[Trajectory, str]:
    """GT as ``T_world_lidar``. A KITTI file (one pose per scan, no stamps) takes the scan
    stamps; with a ``calib.txt`` holding ``Tr`` beside it the camera poses ``P_i`` are moved
    to the lidar frame as ``inv(Tr) @ P_i @ Tr``. Returns the trajectory and a note."""
    trajectory = read_trajectory(gt_path, stamps=scan_stamps)  # KITTI takes the scan stamps, TUM has its own
    if calib_path is not None and calib_path.is_file():
        T_cam_lidar = T_cam0_lidar_from_calib(calib_path)
        if T_cam_lidar is not None:
            return (
                trajectory.transformed(np.linalg.inv(T_cam_lidar), T_cam_lidar),
                f"camera-frame poses moved to the lidar frame with Tr of {calib_path}",
            )
    return trajectory, "poses used as given (lidar frame)"
