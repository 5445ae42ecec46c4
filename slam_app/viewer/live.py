"""Live view while mapping (`slam-app map ... --view`): current scan, trajectory and a growing
map, pushed at most every ``min_interval_s`` so that viewing costs mapping little."""

from __future__ import annotations

import time

import numpy as np

from slam_app.pointcloud import voxel_downsample
from slam_app.viewer.scene import TRAJECTORY_COLORS, height_colors, polyline_segments
from slam_app.viewer.server import start_server


class LiveViewer:
    def __init__(self, host: str = "127.0.0.1", port: int = 8080, min_interval_s: float = 2.0,
                 map_voxel: float = 0.4, point_budget: int = 1_000_000) -> None:
        self.server = start_server(host, port)
        self.min_interval_s = min_interval_s
        self.map_voxel = map_voxel
        self.point_budget = point_budget
        self._last = 0.0
        self._keyframes_shown = 0
        self._map_parts: list[int] = []
        self._points_sent = 0
        self._origin: np.ndarray | None = None
        self.status = self.server.gui.add_text("status", "waiting for scans", disabled=True)

    def __call__(self, mapper) -> None:
        """Called after every scan; does work only when ``min_interval_s`` has passed."""
        now = time.perf_counter()
        if now - self._last < self.min_interval_s or not mapper.poses:
            return
        self._last = now
        poses = np.stack(mapper.poses)
        if self._origin is None:
            self._origin = poses[0, :3, 3].copy()
        scene = self.server.scene
        segments = polyline_segments(poses[:, :3, 3] - self._origin)
        if len(segments):
            color = np.broadcast_to(np.array(TRAJECTORY_COLORS["odometry"], np.uint8), segments.shape).copy()
            scene.add_line_segments("/live/trajectory", segments.astype(np.float32), color, thickness=0.15)
        new = mapper.keyframes[self._keyframes_shown:]
        if new and self._points_sent < self.point_budget:
            # only the new keyframes go out, as one more chunk: the map is never re-sent
            chunk = np.vstack([points @ k.T_world_lidar[:3, :3].T + k.T_world_lidar[:3, 3]
                               for k, points in zip(new, mapper.keyframe_scans([k.id for k in new]))])
            chunk = voxel_downsample(chunk, self.map_voxel)
            self._points_sent += len(chunk)
            scene.add_point_cloud(f"/live/map/{len(self._map_parts)}", (chunk - self._origin).astype(np.float32),
                                  height_colors(chunk), point_size=0.08, precision="float32")
            self._map_parts.append(len(chunk))
        if new:
            latest = mapper.keyframes[-1]
            self._keyframes_shown = len(mapper.keyframes)
            T = latest.T_world_lidar
            scan = mapper.keyframe_points(latest.id) @ T[:3, :3].T + T[:3, 3] - self._origin
            scene.add_point_cloud("/live/current_scan", scan.astype(np.float32), (255, 0, 200), point_size=0.1,
                                  precision="float32")
        self.status.value = f"{len(mapper.poses)} scans, {len(mapper.keyframes)} keyframes"

    def stop(self) -> None:
        self.server.stop()


#: Colour of the live scan per localisation status.
STATUS_COLORS = {"localised": (40, 200, 60), "lost": (230, 40, 40), "outside map": (250, 170, 0)}


class LiveLocalizationViewer:
    """Live view of `slam-app localize --view`: the prior map greyed (sent once), the path so
    far and the live scan coloured by its status, pushed at most every ``min_interval_s``."""

    def __init__(self, host: str, port: int, prior, min_interval_s: float = 1.0, map_voxel: float = 0.4,
                 point_budget: int = 1_000_000) -> None:
        self.server = start_server(host, port)
        self.min_interval_s = min_interval_s
        self._last = 0.0
        world = np.vstack([scan @ T[:3, :3].T + T[:3, 3] for T, scan in zip(prior.T_world_lidar, prior.scans)])
        world = voxel_downsample(world, map_voxel)[:point_budget]
        self._origin = prior.T_world_lidar[0][:3, 3].copy()
        self.server.scene.add_point_cloud("/prior_map", (world - self._origin).astype(np.float32), (150, 150, 150),
                                          point_size=0.06, precision="float32")
        self._positions: list[np.ndarray] = []
        self.status = self.server.gui.add_text("status", "waiting for scans", disabled=True)

    def __call__(self, step, scan) -> None:
        """Called after every scan (``LocalizationStep`` and its ``LidarScan``)."""
        if step.T_map_lidar is not None:
            self._positions.append(step.T_map_lidar[:3, 3] - self._origin)
        now = time.perf_counter()
        if now - self._last < self.min_interval_s:
            return
        self._last = now
        scene = self.server.scene
        if len(self._positions) > 1:
            segments = polyline_segments(np.stack(self._positions))
            color = np.broadcast_to(np.array(TRAJECTORY_COLORS["odometry"], np.uint8), segments.shape).copy()
            scene.add_line_segments("/live/trajectory", segments.astype(np.float32), color, thickness=0.15)
        if step.T_map_lidar is not None:
            T = step.T_map_lidar
            points = voxel_downsample(scan.points, 0.2) @ T[:3, :3].T + T[:3, 3] - self._origin
            scene.add_point_cloud("/live/current_scan", points.astype(np.float32), STATUS_COLORS[step.status.value],
                                  point_size=0.1, precision="float32")
        fitness = "-" if step.fitness is None else f"{step.fitness:.2f}"
        self.status.value = f"scan {step.scan_index}: {step.status.value} (fitness {fitness})"

    def stop(self) -> None:
        self.server.stop()
