"""KITTI ``calib.txt`` and camera-frame ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slam_app.errors import InputError
from slam_app.trajectory import Trajectory, read_trajectory

MATRIX_KEYS = ("P0", "P1", "P2", "P3", "Tr")


def read_kitti_calib(path: Path) -> dict[str, np.ndarray]:
    """``KEY: v1 v2 ...`` lines -> arrays (P0..P3 as 3x4, Tr as 4x4). The projection matrices and
    ``Tr`` are checked where they are read: 12 finite numbers, and Tr's rotation a rotation;
    InputError names ``file:line``."""
    values: dict[str, np.ndarray] = {}
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError:
        raise InputError(path, "not a text file (a KITTI calib.txt is text)") from None
    except OSError as exc:
        raise InputError(path, f"cannot read the calibration: {exc.strerror}") from None
    for line_no, line in enumerate(lines, start=1):
        if ":" not in line:
            continue
        key, text = (part.strip() for part in line.split(":", 1))
        where = f"{path}:{line_no}"
        try:
            numbers = np.array([float(v) for v in text.split()], dtype=np.float64)
        except ValueError:
            if key in MATRIX_KEYS:
                raise InputError(where, f"{key} is not a list of numbers") from None
            continue  # e.g. calib_time: 09-Jan-2012 13:57:47
        if key in MATRIX_KEYS and numbers.size != 12:
            raise InputError(where, f"{key} needs 12 numbers (a 3x4 matrix), got {numbers.size}")
        if not np.isfinite(numbers).all():
            raise InputError(where, f"{key} holds NaN or Inf")
        if numbers.size == 12:
            matrix = numbers.reshape(3, 4)
            if key.startswith("Tr"):
                matrix = np.vstack([matrix, [0.0, 0.0, 0.0, 1.0]])
                R = matrix[:3, :3]
                if not (np.allclose(R @ R.T, np.eye(3), atol=1e-3) and np.linalg.det(R) > 0):
                    raise InputError(where, f"{key}'s rotation part is not a rotation (R R^T != I or det <= 0)")
            values[key] = matrix
        elif numbers.size:
            values[key] = numbers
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
