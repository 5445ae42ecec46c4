"""The global map: rebuilt from keyframe scans and their poses, never stored as truth."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from slam_app.errors import InputError
from slam_app.pointcloud import voxel_downsample


def build_map(T_world_lidar: Sequence[np.ndarray], scans_lidar: Sequence[np.ndarray], voxel_size: float,
              chunk_points: int = 2_000_000) -> np.ndarray:
    """Transform each keyframe scan (lidar frame) by its pose and voxel-downsample the union
    (the first point in a voxel stays). Returns (N, 3) float64 points in the world frame.

    Streamed: the map so far and the next keyframes' points, about ``chunk_points`` of them,
    are downsampled together, so memory holds the map and one chunk, not every scan at once;
    the same points as downsampling the union in one go (their order may differ)."""
    world_map = np.empty((0, 3))
    chunk: list[np.ndarray] = []
    in_chunk = 0
    for i, (T, points) in enumerate(zip(T_world_lidar, scans_lidar)):
        chunk.append(points @ T[:3, :3].T + T[:3, 3])
        in_chunk += len(points)
        if in_chunk >= chunk_points or i == len(scans_lidar) - 1:
            world_map = voxel_downsample(np.vstack([world_map, *chunk]), voxel_size)
            chunk, in_chunk = [], 0
    return world_map


def read_map(path: str | Path) -> np.ndarray:
    """A run's map.ply as (N, 3) float64 points; InputError when open3d finds no points in it."""
    import open3d as o3d

    cloud = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in cloud.point:
        raise InputError(path, "unreadable map (no points)")
    return cloud.point["positions"].numpy().astype(np.float64)


def write_map_ply(run_path: Path, points: np.ndarray) -> None:
    """A run's ``map.ply``, written beside it and renamed (never half-written)."""
    tmp = Path(run_path) / ".map.tmp.ply"
    write_cloud(tmp, points)
    tmp.replace(Path(run_path) / "map.ply")


def write_cloud(path: str | Path, points: np.ndarray) -> None:
    """Write points (float64) as .ply / .pcd (open3d) or .las / .laz (laspy, 1 mm scale)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".ply", ".pcd"):
        import open3d as o3d

        cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float64)))
        if not o3d.t.io.write_point_cloud(str(path), cloud, write_ascii=False):
            raise OSError(f"{path}: open3d could not write the point cloud")
    elif suffix in (".las", ".laz"):
        import laspy

        header = laspy.LasHeader(point_format=0, version="1.4")
        header.scales = np.array([0.001, 0.001, 0.001])
        header.offsets = np.floor(points.min(axis=0)) if len(points) else np.zeros(3)
        las = laspy.LasData(header)
        las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
        las.write(str(path))
    else:
        raise ValueError(f"{path}: unsupported point-cloud format {suffix!r} (ply, pcd, las, laz)")
