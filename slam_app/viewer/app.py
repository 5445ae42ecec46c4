"""The viser scene and GUI for one run directory (offline: `slam-app view RUN`)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from slam_app.errors import InputError
from slam_app.session import load_run
from slam_app.trajectory import read_tum
from slam_app.viewer.report import metrics_panel_html, write_report
from slam_app.viewer.scene import (
    SESSION_COLORS,
    TRAJECTORY_COLORS,
    budget_downsample,
    edge_segments,
    height_colors,
    index_colors,
    polyline_segments,
)
from slam_app.viewer.server import start_server

log = logging.getLogger(__name__)
SELECTED_COLOR = (255, 0, 200)


def _wxyz(R: np.ndarray) -> np.ndarray:
    q = Rotation.from_matrix(R).as_quat()  # x y z w
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


class RunViewer:
    """Builds every layer of a run in a viser server. Positions are shifted by ``origin``
    (the trajectory's centre) and sent as float32: viser's default float16 loses centimetres
    at 100 m."""

    def __init__(self, run_path: str | Path, host: str = "127.0.0.1", port: int = 8080,
                 point_budget: int = 1_000_000) -> None:
        self.run = load_run(run_path)
        # the run whose keyframes and map are shown: a localisation run's map run unless it mapped (--extend)
        self.mapped = self.run
        map_run = self.run.metrics.get("map_run") if self.run.metrics.get("pipeline") == "localize" else None
        if not self.run.keyframes and map_run is not None:
            self.mapped = load_run(map_run)
        if not self.mapped.keyframes:
            raise InputError(self.run.path, "run has no keyframes to show")
        mapped = self.mapped
        missing = [k["file"] for k in mapped.keyframes if not (mapped.path / "keyframes" / k["file"]).is_file()]
        if missing:
            raise InputError(mapped.path / "keyframes" / missing[0], f"keyframe scan listed in keyframes/index.json "
                                                                     f"is missing ({len(missing)} missing)")
        self.point_budget = point_budget
        self.server = start_server(host, port)
        self.server.gui.configure_theme(show_logo=False)
        self.keyframe_poses = np.stack([np.array(k["T_world_lidar"]) for k in self.mapped.keyframes])
        self.origin = self.run.trajectory.positions.mean(axis=0) if len(self.run.trajectory) else np.zeros(3)
        self.layers: dict[str, object] = {}
        self.selected = 0
        try:
            self._build_scene()
            self._build_gui()
        except BaseException:  # a missing keyframe file: no server left running behind the error
            self.server.stop()
            raise
        positions = self.keyframe_poses[:, :3, 3]
        extent = float(np.ptp(positions, axis=0)[:2].max()) if len(positions) > 1 else 20.0
        self.server.initial_camera.look_at = (0.0, 0.0, 0.0)
        self.server.initial_camera.position = (-0.6 * extent - 10, -0.6 * extent - 10, 0.6 * extent + 15)
        try:
            write_report(self.run.path, self.run.metrics)
        except OSError as exc:  # a read-only run is still worth viewing
            log.warning("%s: report.html not written: %s", self.run.path, exc.strerror)

    # scene ---------------------------------------------------------------------------
    def _shift(self, points: np.ndarray) -> np.ndarray:
        return (points - self.origin).astype(np.float32)

    def _load_map(self) -> np.ndarray:
        from slam_app.mapping import build_map, read_map

        path = self.mapped.path / "map.ply"
        if path.is_file():
            return read_map(path)

        mapped = self.mapped
        return build_map(list(self.keyframe_poses), [mapped.keyframe_points(k) for k in mapped.keyframes], 0.2)

    def _build_scene(self) -> None:
        scene = self.server.scene
        world_map, self.map_voxel = budget_downsample(self._load_map(), self.point_budget)
        self.map_points = world_map
        _, nearest = cKDTree(self.keyframe_poses[:, :3, 3]).query(world_map)
        self.map_colors = {"height": height_colors(world_map),
                           "time (nearest keyframe)": index_colors(nearest, len(self.keyframe_poses))}
        sessions = [k.get("session") for k in self.mapped.keyframes]
        if all(sessions):  # a merged run: the map coloured by the session that saw each part
            palette = np.array([SESSION_COLORS.get(name, (200, 200, 200)) for name in sessions], np.uint8)
            self.map_colors["session"] = palette[nearest]
        self.layers["map"] = scene.add_point_cloud("/map", self._shift(world_map), self.map_colors["height"],
                                                   point_size=0.08, precision="float32")
        trajectories = {"optimised": self.run.trajectory}
        for label, name in (("odometry", "trajectory_odometry_tum.txt"), ("ground truth", "groundtruth_tum.txt"),
                            ("session a", "trajectory_session_a_tum.txt"),
                            ("session b", "trajectory_session_b_tum.txt")):
            if (self.run.path / name).is_file():
                trajectories[label] = read_tum(self.run.path / name)
        for label, trajectory in trajectories.items():
            segments = polyline_segments(trajectory.positions - self.origin)
            color = np.broadcast_to(np.array(TRAJECTORY_COLORS[label], np.uint8), segments.shape).copy()
            self.layers[f"trajectory: {label}"] = scene.add_line_segments(
                f"/trajectory/{label.replace(' ', '_')}", segments.astype(np.float32), color, thickness=0.12)
        graph_path = self.run.path / "graph.json"
        if graph_path.is_file():
            graph = json.loads(graph_path.read_text())
            poses = {k["id"]: np.array(k["T_world_lidar"]) for k in self.mapped.keyframes}
            for layer, (segments, colors) in edge_segments(graph, poses).items():
                segments = segments - self.origin
                self.layers[f"graph: {layer}"] = scene.add_line_segments(
                    f"/graph/{layer}", segments.astype(np.float32), colors, thickness=0.08)
        self.layers["keyframes"] = scene.add_batched_axes(
            "/keyframes", _wxyz(self.keyframe_poses[:, :3, :3]), self._shift(self.keyframe_poses[:, :3, 3]),
            axes_length=0.8, axes_radius=0.05)
        self.layers["selected scan"] = scene.add_point_cloud(
            "/selected_scan", np.zeros((1, 3), np.float32), SELECTED_COLOR, point_size=0.12, precision="float32")
        self._show_keyframe(0)

    def _show_keyframe(self, index: int) -> None:
        entry = self.mapped.keyframes[index]
        T = self.keyframe_poses[index]
        points = self.mapped.keyframe_points(entry) @ T[:3, :3].T + T[:3, 3]
        self.layers["selected scan"].points = self._shift(points)
        self.layers["selected scan"].colors = np.broadcast_to(np.array(SELECTED_COLOR, np.uint8), points.shape).copy()
        self.selected = index

    # GUI -----------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Timeline"):
            self.slider = gui.add_slider("keyframe", 0, len(self.mapped.keyframes) - 1, 1, 0)
            self.selected_text = gui.add_text("selected", self._selected_label(), disabled=True)
            self.follow = gui.add_checkbox("camera follow", False)
        with gui.add_folder("Layers"):
            self.toggles = {}
            for name, handle in self.layers.items():
                toggle = gui.add_checkbox(name, True)
                toggle.on_update(lambda _, h=handle, t=toggle: setattr(h, "visible", t.value))
                self.toggles[name] = toggle
            self.point_size = gui.add_slider("point size", 0.01, 0.5, 0.01, 0.08)
            self.color_mode = gui.add_dropdown("map colour", tuple(self.map_colors), initial_value="height")
            self.export = gui.add_button("export map (PLY)")
        with gui.add_folder("Metrics"):
            gui.add_html(metrics_panel_html(self.run.metrics))
            self._add_plots()

        @self.slider.on_update
        def _(_event) -> None:
            self._show_keyframe(int(self.slider.value))
            self.selected_text.value = self._selected_label()
            if self.follow.value:
                target = self.keyframe_poses[self.selected][:3, 3] - self.origin
                for client in self.server.get_clients().values():
                    client.camera.look_at = target
                    client.camera.position = target + np.array([-15.0, -15.0, 20.0])

        @self.point_size.on_update
        def _(_event) -> None:
            self.layers["map"].point_size = float(self.point_size.value)

        @self.color_mode.on_update
        def _(_event) -> None:
            self.layers["map"].colors = self.map_colors[self.color_mode.value]

        @self.export.on_click
        def _(event) -> None:
            event.client.send_file_download(f"{self.run.path.name}_map.ply", self.map_ply_bytes())

    def _selected_label(self) -> str:
        entry = self.mapped.keyframes[self.selected]
        return f"keyframe {entry['id']} (scan {entry['scan_index']}, t = {entry['stamp']:.2f} s)"

    def _add_plots(self) -> None:
        import viser.uplot as uplot

        gui = self.server.gui
        timing = self.run.path / "scan_timing.csv"
        if timing.is_file():
            data = np.loadtxt(timing, delimiter=",", skiprows=1, ndmin=2)
            if len(data):
                gui.add_uplot((data[:, 0], data[:, 2]), (uplot.Series(label="scan"),
                              uplot.Series(label="register ms", stroke="orange", width=1)),
                              title="registration ms per scan", aspect=1.6)
        gt = self.run.path / "groundtruth_tum.txt"
        if gt.is_file() and len(self.run.trajectory) > 3:
            from slam_app.evaluation import ate

            try:
                result = ate(self.run.trajectory, read_tum(gt), "se3", 0.01)
            except ValueError:
                return
            ref, errors = result.reference_positions, result.errors
            along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ref, axis=0), axis=1))])
            gui.add_uplot((along, errors), (uplot.Series(label="distance m"),
                          uplot.Series(label="ATE m", stroke="red", width=1)),
                          title="ATE over distance (SE3)", aspect=1.6)

    def map_ply_bytes(self) -> bytes:
        """The map as shown (budgeted), binary PLY in the run's world frame (no shift)."""
        import tempfile

        from slam_app.mapping import write_cloud

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "map.ply"
            write_cloud(path, self.map_points)
            return path.read_bytes()

    def stop(self) -> None:
        self.server.stop()
