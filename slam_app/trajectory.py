"""Trajectories (stamped 4x4 poses) and their TUM / KITTI text formats.

TUM: ``t tx ty tz qx qy qz qw`` per line. KITTI: the first three rows of the 4x4 pose,
row-major, 12 numbers per line, no stamps.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from slam_app.errors import InputError

FULL_PRECISION = "%.17g"


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Poses ``T_world_frame`` (N, 4, 4) at ``stamps`` (N,) seconds."""

    stamps: np.ndarray
    poses: np.ndarray

    def __post_init__(self) -> None:
        if self.poses.ndim != 3 or self.poses.shape[1:] != (4, 4):
            raise ValueError(f"poses must be (N, 4, 4), got {self.poses.shape}")
        if self.stamps.shape != (self.poses.shape[0],):
            raise ValueError("stamps and poses differ in length")

    def __len__(self) -> int:
        return int(self.stamps.shape[0])

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    def path_length(self) -> float:
        """Length of the polyline through the positions, metres."""
        if len(self) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    def transformed(self, T_left: np.ndarray | None = None, T_right: np.ndarray | None = None):
        """``T_left @ pose @ T_right`` for every pose (change of world / body frame)."""
        poses = self.poses
        if T_left is not None:
            poses = T_left @ poses
        if T_right is not None:
            poses = poses @ T_right
        return Trajectory(self.stamps.copy(), np.ascontiguousarray(poses))


    def interpolated(self, stamps: np.ndarray) -> Trajectory:
        """The poses at ``stamps`` (inside this trajectory's span): positions linear, rotations
        slerped between the neighbouring poses."""
        stamps = np.asarray(stamps, dtype=np.float64)
        if len(self) < 2 or stamps.min() < self.stamps[0] or stamps.max() > self.stamps[-1]:
            raise ValueError(f"stamps {stamps.min():.3f}-{stamps.max():.3f} s are outside the trajectory's "
                             f"{self.stamps[0]:.3f}-{self.stamps[-1]:.3f} s")
        poses = np.tile(np.eye(4), (len(stamps), 1, 1))
        for axis in range(3):
            poses[:, axis, 3] = np.interp(stamps, self.stamps, self.poses[:, axis, 3])
        poses[:, :3, :3] = Slerp(self.stamps, Rotation.from_matrix(self.poses[:, :3, :3]))(stamps).as_matrix()
        return Trajectory(stamps.copy(), poses)


def poses_from_tum_rows(rows: np.ndarray) -> np.ndarray:
    """(N, 7) ``tx ty tz qx qy qz qw`` -> (N, 4, 4)."""
    poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(rows[:, 3:7]).as_matrix()
    poses[:, :3, 3] = rows[:, :3]
    return poses


def tum_rows_from_poses(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) -> (N, 7) ``tx ty tz qx qy qz qw`` (qw >= 0)."""
    quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    quats[quats[:, 3] < 0] *= -1.0
    return np.hstack([poses[:, :3, 3], quats])


def kitti_rows_to_poses(rows: np.ndarray) -> np.ndarray:
    poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return poses


def _load_numeric(path: Path, columns: int, what: str) -> np.ndarray:
    if not path.is_file():
        raise InputError(path, f"{what} file not found")
    rows = []
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError:
        raise InputError(path, f"not a text file (a {what} file is text)") from None
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror}") from None
    for line_no, line in enumerate(lines, start=1):
        text = line.strip().replace(",", " ")
        if not text or text.startswith("#"):
            continue
        parts = text.split()
        try:
            values = [float(v) for v in parts]
        except ValueError:
            if not rows:  # a header line
                continue
            raise InputError(path, f"line {line_no}: not numeric: {text[:60]!r}") from None
        if len(values) != columns:
            raise InputError(
                path, f"line {line_no}: expected {columns} numbers for {what}, got {len(values)}"
            )
        rows.append(values)
    array = np.asarray(rows, dtype=np.float64).reshape(-1, columns)
    if not np.isfinite(array).all():
        raise InputError(path, f"{what} contains NaN or inf")
    return array


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI pose file -> (N, 4, 4)."""
    return kitti_rows_to_poses(_load_numeric(Path(path), 12, "KITTI poses"))


def read_tum(path: str | Path) -> Trajectory:
    rows = _load_numeric(Path(path), 8, "TUM trajectory")
    norms = np.linalg.norm(rows[:, 4:8], axis=1)
    if rows.shape[0] and norms.min() < 1e-6:
        raise InputError(path, f"row {int(np.argmin(norms)) + 1} of the poses has a zero quaternion")
    return Trajectory(rows[:, 0].copy(), poses_from_tum_rows(rows[:, 1:]))


def read_trajectory(path: str | Path, stamps: np.ndarray | None = None) -> Trajectory:
    """Read a TUM (8 columns) or KITTI (12 columns) file; KITTI needs ``stamps`` (or gets
    the frame index as stamp)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "trajectory file not found")
    first = ""
    try:
        with open(path) as handle:
            for line in handle:
                if line.strip() and not line.lstrip().startswith("#"):
                    first = line
                    break
    except UnicodeDecodeError:
        raise InputError(path, "not a text file (a TUM or KITTI trajectory is text)") from None
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror}") from None
    n_columns = len(first.replace(",", " ").split())
    if n_columns == 8:
        return read_tum(path)
    if n_columns == 12:
        poses = read_kitti_poses(path)
        if stamps is None:
            stamps = np.arange(len(poses), dtype=np.float64)
        if len(stamps) != len(poses):
            raise InputError(path, f"{len(poses)} poses but {len(stamps)} stamps")
        return Trajectory(np.asarray(stamps, dtype=np.float64), poses)
    raise InputError(path, f"neither TUM (8 columns) nor KITTI (12 columns): {n_columns} columns")


def format_tum(trajectory: Trajectory) -> str:
    rows = np.hstack([trajectory.stamps[:, None], tum_rows_from_poses(trajectory.poses)])
    return "".join(" ".join(FULL_PRECISION % v for v in row) + "\n" for row in rows)


def format_kitti(trajectory: Trajectory) -> str:
    rows = trajectory.poses[:, :3, :].reshape(-1, 12)
    return "".join(" ".join(FULL_PRECISION % v for v in row) + "\n" for row in rows)
