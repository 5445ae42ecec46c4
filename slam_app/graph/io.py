"""Pose-graph files: g2o (VERTEX_SE3:QUAT / EDGE_SE3:QUAT) and JSON.

g2o stores information matrices translation first; gtsam (and this code) rotation first.
The conversion happens here only. Robust edges are written with their Gaussian base (g2o
has no field for a kernel); graph.json keeps kind, kernel and acceptance.
"""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np

from slam_app.graph.gps_factors import HUBER_K, GpsFixFactor
from slam_app.graph.pose_graph import Edge
from slam_app.jsonio import to_json
from slam_app.trajectory import Trajectory, tum_rows_from_poses

FMT = "%.17g"
_SWAP = np.array([3, 4, 5, 0, 1, 2])  # rotation-first <-> translation-first


def info_gtsam_to_g2o(information: np.ndarray) -> np.ndarray:
    return information[np.ix_(_SWAP, _SWAP)]


def info_g2o_to_gtsam(information: np.ndarray) -> np.ndarray:
    return information[np.ix_(_SWAP, _SWAP)]


def _upper(matrix: np.ndarray) -> list[float]:
    return [matrix[r, c] for r in range(matrix.shape[0]) for c in range(r, matrix.shape[1])]


def format_g2o(poses: dict[int, np.ndarray], edges: list[Edge]) -> str:
    lines = []
    ids = sorted(poses)
    rows = tum_rows_from_poses(np.stack([poses[i] for i in ids])) if ids else []
    for node_id, row in zip(ids, rows):
        lines.append("VERTEX_SE3:QUAT " + str(node_id) + " " + " ".join(FMT % v for v in row))
    for edge in edges:
        row = tum_rows_from_poses(edge.T_i_j[None])[0]
        info = _upper(info_gtsam_to_g2o(edge.information))
        lines.append(f"EDGE_SE3:QUAT {edge.i} {edge.j} " + " ".join(FMT % v for v in [*row, *info]))
    return "\n".join(lines) + "\n"


def write_g2o(path: str | Path, poses: dict[int, np.ndarray], edges: list[Edge]) -> None:
    Path(path).write_text(format_g2o(poses, edges))


def graph_to_edges(graph: gtsam.NonlinearFactorGraph) -> tuple[list[Edge], list[int]]:
    """BetweenFactorPose3 factors of a gtsam graph (e.g. from ``gtsam.readG2o``) as edges
    with their Gaussian information; returns edges and the indices of factors skipped."""
    edges, skipped = [], []
    for index in range(graph.size()):
        factor = graph.at(index)
        if not isinstance(factor, gtsam.BetweenFactorPose3):
            skipped.append(index)
            continue
        model = factor.noiseModel()
        if isinstance(model, gtsam.noiseModel.Robust):
            model = model.noise()
        R = model.R()
        i, j = factor.keys()
        edges.append(Edge(int(gtsam.Symbol(i).index()), int(gtsam.Symbol(j).index()), "odometry",
                          factor.measured().matrix(), R.T @ R))
    return edges, skipped


def values_to_poses(values: gtsam.Values) -> dict[int, np.ndarray]:
    return {int(gtsam.Symbol(k).index()): values.atPose3(k).matrix() for k in values.keys()}


def graph_json(poses: dict[int, np.ndarray], stamps: dict[int, float], edges: list[Edge],
               rejected: list[Edge] = (), gps: dict | None = None) -> dict:
    """JSON-ready graph: nodes with stamps and poses, edges with kind, information (rotation
    first), kernel and whether they are in the optimised graph; ``gps`` (``gps_json``): the
    final batch's GPS position factors, which are on one node each, not edges."""
    def edge_dict(edge: Edge) -> dict:
        return {"from": edge.i, "to": edge.j, "kind": edge.kind, "accepted": edge.accepted,
                "T_from_to": edge.T_i_j.tolist(), "information_rot_trans": edge.information.tolist(),
                "robust_kernel": edge.robust, "robust_param": edge.robust_param if edge.robust else None,
                **({"details": edge.info} if edge.info else {})}

    return {
        "frame": "world",
        "information_order": "rotation (3), translation (3)",
        "nodes": [{"id": i, "stamp": stamps.get(i), "T_world_node": poses[i].tolist()} for i in sorted(poses)],
        "edges": [edge_dict(e) for e in edges] + [edge_dict(e) for e in rejected],
        **({"gps": gps} if gps is not None else {}),
    }


def gps_json(fixes: list[GpsFixFactor], T_gps_world: np.ndarray, sigma_m: float, huber_k: float = HUBER_K) -> dict:
    """The GPS factors for graph.json: ``T_gps_world`` (the odometry world in the GPS frame, a
    variable of the batch: its estimate), each fix's node, its position in the GPS frame and the
    antenna in the node's lidar frame; an isotropic ``sigma_m`` with a Huber kernel."""
    return {"T_gps_world": np.asarray(T_gps_world).tolist(), "sigma_m": sigma_m, "robust_kernel": "huber",
            "robust_param": huber_k,
            "factors": [{"node": fix.node, "position_gps_m": np.asarray(fix.position_gps).tolist(),
                         "antenna_in_node_m": np.asarray(fix.antenna_in_node).tolist()} for fix in fixes]}


def trajectory_graph_texts(trajectory: Trajectory, edges: list[Edge]) -> tuple[str, str]:
    """graph.json and graph.g2o texts for a graph whose nodes are the trajectory's poses (ids =
    pose index, e.g. VIO keyframes) and whose edges are ``edges``."""
    poses = dict(enumerate(trajectory.poses))
    stamps = dict(enumerate(trajectory.stamps.tolist()))
    return to_json(graph_json(poses, stamps, edges)), format_g2o(poses, edges)
