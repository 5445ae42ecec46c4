"""The global map: rebuilt from keyframe scans and their poses, never stored as truth."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from slam_app.errors import InputError
from slam_app.pointcloud import voxel_downsample

MAP_CHUNK_POINTS = 1_000_000
_KEY_HALF_RANGE = 2**20  # voxel indices in (-2**20, 2**20) per axis pack into one int64 key


def _voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray | None:
    """One int64 per point naming its voxel (KISS-ICP's: the floor of each coordinate over the
    voxel size), or None when an index is beyond what a key packs (21 bits per axis)."""
    voxels = np.floor(points / voxel_size).astype(np.int64)
    if voxels.size and np.abs(voxels).max() >= _KEY_HALF_RANGE:
        return None
    voxels += _KEY_HALF_RANGE
    return (voxels[:, 0] << 42) | (voxels[:, 1] << 21) | voxels[:, 2]


def _world_chunks(T_world_lidar: Iterable[np.ndarray], scans_lidar: Iterable[np.ndarray],
                  chunk_points: int) -> Iterator[np.ndarray]:
    """The scans moved into the world frame, stacked about ``chunk_points`` at a time."""
    chunk: list[np.ndarray] = []
    in_chunk = 0
    for T, points in zip(T_world_lidar, scans_lidar, strict=True):
        chunk.append(points @ T[:3, :3].T + T[:3, 3])
        in_chunk += len(points)
        if in_chunk >= chunk_points:
            yield np.vstack(chunk)
            chunk, in_chunk = [], 0
    if chunk:
        yield np.vstack(chunk)


def build_map(T_world_lidar: Iterable[np.ndarray], scans_lidar: Iterable[np.ndarray], voxel_size: float,
              chunk_points: int = MAP_CHUNK_POINTS) -> np.ndarray:
    """Transform each keyframe scan (lidar frame) by its pose and voxel-downsample the union
    (the first point in a voxel stays). Returns (N, 3) float64 points in the world frame.

    Streamed (the scans may come from a generator): about ``chunk_points`` at a time are
    downsampled and only their points in voxels the map does not have yet are kept (by voxel
    key), so memory holds the map, its keys and one chunk, never every scan at once; the same
    points as downsampling the union in one go (their order may differ)."""
    parts: list[np.ndarray] = []
    map_keys = np.empty(0, dtype=np.int64)  # sorted, one per voxel of the map
    keyed = True
    for chunk in _world_chunks(T_world_lidar, scans_lidar, chunk_points):
        points = voxel_downsample(chunk, voxel_size)
        keys = _voxel_keys(points, voxel_size) if keyed else None
        if keys is None:  # too wide for the keys: the map so far and the chunk downsampled together
            keyed = False
            parts = [voxel_downsample(np.vstack([*parts, points]), voxel_size)]
            continue
        new = np.ones(len(keys), dtype=bool)
        if len(map_keys):
            found = np.minimum(np.searchsorted(map_keys, keys), len(map_keys) - 1)
            new = map_keys[found] != keys
        parts.append(points[new])
        # two sorted runs: the stable sort (timsort) merges them in linear time
        map_keys = np.sort(np.concatenate([map_keys, np.sort(keys[new])]), kind="stable")
    return np.vstack(parts) if parts else np.empty((0, 3))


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
