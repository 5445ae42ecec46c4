"""`slam-app view DIR` on a batch directory: one recording's map (from its first complete run)
with the trajectories of the runs on that recording, one colour each, to compare them; pick the
recording and which runs to show in the panel."""

from __future__ import annotations

import colorsys
import logging
from pathlib import Path

import numpy as np

from slam_app.batch.results import read_results
from slam_app.errors import InputError
from slam_app.mapping import read_map
from slam_app.session import load_run
from slam_app.trajectory import read_tum
from slam_app.viewer.scene import budget_downsample, height_colors, polyline_segments
from slam_app.viewer.server import start_server

log = logging.getLogger(__name__)


def run_colors(count: int) -> list[tuple[int, int, int]]:
    """``count`` well-separated colours (hues around the wheel)."""
    return [tuple(int(255 * c) for c in colorsys.hsv_to_rgb(i / max(count, 1), 0.85, 0.9)) for i in range(count)]


def _load_map(run_dir: Path) -> np.ndarray:
    path = run_dir / "map.ply"
    return read_map(path) if path.is_file() else np.zeros((0, 3))


class BatchViewer:
    def __init__(self, batch_dir: str | Path, host: str = "127.0.0.1", port: int = 8080,
                 point_budget: int = 1_000_000) -> None:
        self.path = Path(batch_dir)
        results = read_results(self.path)
        self.runs: dict[str, list[dict]] = {}
        for row in results["runs"]:  # each run directory is DIR/<name>, wherever DIR is now
            if row["status"] == "complete" and (self.path / row["name"] / "trajectory_tum.txt").is_file():
                self.runs.setdefault(row["recording"], []).append({**row, "run_dir": str(self.path / row["name"])})
        if not self.runs:
            raise InputError(self.path, "no complete run in this batch to show")
        self.point_budget = point_budget
        self.trajectories = {row["name"]: load_run(row["run_dir"]).trajectory
                             for rows in self.runs.values() for row in rows}
        for recording, rows in list(self.runs.items()):  # a run with an empty trajectory has nothing to draw
            self.runs[recording] = [r for r in rows if len(self.trajectories[r["name"]])]
            if not self.runs[recording]:
                del self.runs[recording]
        if not self.runs:
            raise InputError(self.path, "no complete run with a trajectory in this batch to show")
        self.server = start_server(host, port)
        self.server.gui.configure_theme(show_logo=False)
        self.layers: dict[str, object] = {}
        self.toggles: dict[str, object] = {}
        self.recording = ""
        try:
            gui = self.server.gui
            self.choice = gui.add_dropdown("recording", tuple(self.runs), initial_value=next(iter(self.runs)))
            self.folder = gui.add_folder("Runs")
            self.show(self.choice.value)
            self.choice.on_update(lambda _: self.show(self.choice.value))
        except BaseException:
            self.server.stop()
            raise

    def show(self, recording: str) -> None:
        """The map of ``recording`` and its runs' trajectories (replacing the previous recording's)."""
        for handle in [*self.layers.values(), *self.toggles.values()]:
            handle.remove()
        self.layers, self.toggles = {}, {}
        rows = self.runs[recording]
        world_map, _ = budget_downsample(_load_map(Path(rows[0]["run_dir"])), self.point_budget)
        tracks = [self.trajectories[r["name"]] for r in rows]
        positions = np.vstack([t.positions for t in tracks])
        self.origin = positions.mean(axis=0)
        scene = self.server.scene
        if len(world_map):
            self.layers["map"] = scene.add_point_cloud("/map", (world_map - self.origin).astype(np.float32),
                                                       height_colors(world_map), point_size=0.08,
                                                       precision="float32")
        reference = Path(rows[0]["run_dir"]) / "groundtruth_tum.txt"
        if reference.is_file():  # over the stamps the runs mapped
            truth = read_tum(reference)
            first, last = min(t.stamps[0] for t in tracks), max(t.stamps[-1] for t in tracks)
            inside = (truth.stamps >= first) & (truth.stamps <= last)
            segments = polyline_segments(truth.positions[inside] - self.origin).astype(np.float32)
            colors = np.full(segments.shape, 40, np.uint8)
            self.layers["ground truth"] = scene.add_line_segments("/ground_truth", segments, colors, thickness=0.08)
        for row, color in zip(rows, run_colors(len(rows))):
            segments = polyline_segments(self.trajectories[row["name"]].positions - self.origin).astype(np.float32)
            colors = np.broadcast_to(np.array(color, np.uint8), segments.shape).copy()
            self.layers[row["name"]] = scene.add_line_segments(f"/runs/{row['name']}", segments, colors,
                                                               thickness=0.12)
        with self.folder:
            for name, handle in self.layers.items():
                ate = next((r.get("ate_rmse_m") for r in rows if r["name"] == name), None)
                label = f"{name} (ATE {ate:.3f} m)" if isinstance(ate, (int, float)) else name
                toggle = self.server.gui.add_checkbox(label, True)
                toggle.on_update(lambda _, h=handle, t=toggle: setattr(h, "visible", t.value))
                self.toggles[name] = toggle
        self.recording = recording

    def stop(self) -> None:
        self.server.stop()
