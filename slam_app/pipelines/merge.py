"""`slam-app merge RUN_A RUN_B --out DIR`: two mapping sessions as one (``core/merge.py``),
written as a run directory of its own that ``view``, ``eval``, ``export`` and ``localize`` read.

Outputs: ``trajectory_tum.txt`` / ``_kitti.txt`` (session A's scans, then session B's scans
after A's last stamp, all in A's frame), ``trajectory_session_a_tum.txt`` and ``_b_`` (each
session whole), ``keyframes/`` (both sessions' scans, each index entry tagged with its
``session``; B's ids follow A's), ``graph.g2o`` / ``graph.json`` (nodes tagged with their session,
the ``inter_session`` edges among the rest), ``map.ply``, ``metrics.json`` (with the evaluation
against session A's reference when it has one). The input runs are only read.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam_app import __version__
from slam_app.config import SlamConfig
from slam_app.core.merge import MergeResult, NoOverlap, Session, merge_sessions, moved_with_keyframes
from slam_app.errors import InputError
from slam_app.evaluation import evaluate
from slam_app.graph.io import format_g2o, graph_json
from slam_app.graph.pose_graph import Edge
from slam_app.jsonio import to_json
from slam_app.mapping import build_map, write_map_ply
from slam_app.pipelines.lifecycle import run_lifecycle
from slam_app.pipelines.localize import read_map_run
from slam_app.pipelines.memory import peak_rss_mb
from slam_app.session import RunDirectory
from slam_app.trajectory import Trajectory, read_tum
from slam_app.types import Keyframe

log = logging.getLogger(__name__)
POSE_EDGE_KINDS = ("odometry", "loop", "imu", "camera")

@dataclass(frozen=True, eq=False)
class SessionRun:
    path: Path
    session: Session
    trajectory: Trajectory
    config: SlamConfig
    reference: Trajectory | None
    keyframes: list[dict]  # keyframes/index.json entries


def read_session(path: str | Path) -> SessionRun:
    """A complete lidar run (``read_map_run``'s checks) with its graph edges, its trajectory
    and its reference (``groundtruth_tum.txt``) when it has one."""
    map_run = read_map_run(path)
    path, run = map_run.path, map_run.run
    if run.metrics.get("pipeline") == "merge":
        raise InputError(path, "a merged run cannot be merged again yet: merge the sessions it was made of")
    edges = _read_edges(path / "graph.json", len(map_run.prior.scans))
    reference = read_tum(path / "groundtruth_tum.txt") if (path / "groundtruth_tum.txt").is_file() else None
    session = Session(map_run.prior.T_world_lidar, map_run.prior.scans, map_run.descriptors.astype(np.float64),
                      map_run.stamps, edges)
    return SessionRun(path, session, run.trajectory, map_run.config, reference, run.keyframes)


def _read_edges(path: Path, keyframes: int) -> list[Edge]:
    """The accepted pose edges of a run's graph.json: odometry, loops and the IMU edges (the
    motion its IMU factors predicted, with their information: without them two sessions' roll
    and pitch drift apart in the merged graph)."""
    if not path.is_file():
        raise InputError(path, "missing: the run kept no pose graph (graph.enabled was off); map it with the graph")
    try:
        data = json.loads(path.read_text())
        edges = [Edge(int(e["from"]), int(e["to"]), e["kind"], np.asarray(e["T_from_to"], dtype=np.float64),
                      np.asarray(e["information_rot_trans"], dtype=np.float64), e.get("robust_kernel"),
                      float(e.get("robust_param") or 1.0))
                 for e in data["edges"] if e.get("accepted", True) and e["kind"] in POSE_EDGE_KINDS]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(path, f"unreadable pose graph: {exc}".splitlines()[0]) from None
    bad = [e for e in edges if not (0 <= e.i < keyframes and 0 <= e.j < keyframes)
           or e.T_i_j.shape != (4, 4) or e.information.shape != (6, 6)]
    if bad:
        raise InputError(path, f"edge {bad[0].i}-{bad[0].j} does not join two of the run's {keyframes} keyframes")
    return edges


class MergeJob:
    def __init__(self, a: SessionRun, b: SessionRun, run: RunDirectory) -> None:
        self.a, self.b, self.run = a, b, run
        self.config = a.config
        self.started = time.perf_counter()
        self.result: MergeResult | None = None

    def execute(self) -> dict:
        a, b = self.a, self.b
        if a.session.descriptors.shape[1:] != b.session.descriptors.shape[1:]:
            raise InputError(b.path, f"place descriptors of shape {b.session.descriptors.shape[1:]}, session A's "
                                     f"{a.session.descriptors.shape[1:]}: map both with the same loop settings")
        try:
            self.result = result = merge_sessions(a.session, b.session, self.config.loop,
                                                  self.config.graph.lidar_only.final_iterations,
                                                  self.config.graph.gnc_inlier_probability)
        except NoOverlap as exc:
            raise InputError(b.path, str(exc)) from None
        poses_a = np.stack([result.T_world_lidar[k] for k in range(result.offset)])
        poses_b = np.stack([result.T_world_lidar[result.offset + j] for j in range(len(b.session.scans))])
        moved_a = self._moved(a, poses_a)
        moved_b = self._moved(b, poses_b)
        self.run.write_trajectory(moved_a, prefix="trajectory_session_a")
        self.run.write_trajectory(moved_b, prefix="trajectory_session_b")
        later = moved_b.stamps > moved_a.stamps[-1]
        union = Trajectory(np.concatenate([moved_a.stamps, moved_b.stamps[later]]),
                           np.concatenate([moved_a.poses, moved_b.poses[later]]))
        self.run.write_trajectory(union)
        self.write_keyframes(poses_a, poses_b)
        self.write_graph(result)
        world_map = build_map([*poses_a, *poses_b], [*a.session.scans, *b.session.scans], self.config.map.voxel_size)
        write_map_ply(self.run.path, world_map)
        metrics = self.metrics("complete")
        metrics["map_points"] = int(world_map.shape[0])
        if a.reference is not None:
            max_diff = 0.5 * self.config.dataset.nominal_period_s
            try:
                metrics["evaluation"] = evaluate(union, a.reference, max_diff=max_diff)
                metrics["evaluation"]["reference"] = str(a.path / "groundtruth_tum.txt")
            except ValueError as exc:
                metrics["evaluation"] = {"skipped": str(exc)}
        return metrics

    @staticmethod
    def _moved(session: SessionRun, poses: np.ndarray) -> Trajectory:
        trajectory = session.trajectory
        return Trajectory(trajectory.stamps, moved_with_keyframes(trajectory.stamps, trajectory.poses,
                                                                  session.session.stamps,
                                                                  session.session.T_world_lidar, poses))

    def write_keyframes(self, poses_a: np.ndarray, poses_b: np.ndarray) -> None:
        node = 0
        for name, entries, session, poses in (("a", self.a.keyframes, self.a.session, poses_a),
                                              ("b", self.b.keyframes, self.b.session, poses_b)):
            for entry, points, T in zip(entries, session.scans, poses):
                self.run.add_keyframe(Keyframe(node, int(entry["scan_index"]), float(entry["stamp"]), T, points),
                                      session=name)
                node += 1
        self.run.write_keyframe_index()
        self.run.write_descriptors(np.concatenate([self.a.session.descriptors, self.b.session.descriptors]))

    def write_graph(self, result: MergeResult) -> None:
        graph = result.graph
        stamps = {**{k: float(s) for k, s in enumerate(self.a.session.stamps)},
                  **{result.offset + j: float(s) for j, s in enumerate(self.b.session.stamps)}}
        data = graph_json(result.T_world_lidar, stamps, graph.edges, graph.rejected)
        for node in data["nodes"]:
            node["session"] = "a" if node["id"] < result.offset else "b"
        data["sessions"] = {"a": str(self.a.path.resolve()), "b": str(self.b.path.resolve()),
                            "b_first_node": result.offset}
        self.run.write_text("graph.json", to_json(data))
        lidar_edges = [e for e in graph.edges if e.kind != "imu"]  # as a lidar run's graph.g2o: no kinds in g2o
        self.run.write_text("graph.g2o", format_g2o(result.T_world_lidar, lidar_edges))

    def write_partial(self) -> None:
        pass  # the outputs are written at the end, each whole: nothing partial to add

    def metrics(self, status: str, error: str | None = None) -> dict:
        data = {"status": status, "slam_app_version": __version__, "pipeline": "merge",
                "sessions": {"a": str(self.a.path.resolve()), "b": str(self.b.path.resolve())},
                "frames": {"keyframes": len(self.a.session.scans) + len(self.b.session.scans),
                           "keyframes_a": len(self.a.session.scans), "keyframes_b": len(self.b.session.scans)},
                "wall_time_s": time.perf_counter() - self.started, "peak_rss_mb": peak_rss_mb()}
        if self.result is not None:
            data["inter_session"] = self.result.stats
            data["T_a_b"] = self.result.T_a_b.tolist()
        if error is not None:
            data["error"] = error
        return data


def run_merge(a: SessionRun, b: SessionRun, run: RunDirectory) -> dict:
    """Merge ``b`` into ``a``'s frame, into ``run``; returns metrics.json's content."""
    return run_lifecycle(lambda: MergeJob(a, b, run), a.config, run)


def read_sessions(path_a: Path, path_b: Path) -> tuple[SessionRun, SessionRun]:
    if Path(path_a).resolve() == Path(path_b).resolve():
        raise InputError(path_b, "is the same run as the first: merge joins two sessions")
    return read_session(path_a), read_session(path_b)

