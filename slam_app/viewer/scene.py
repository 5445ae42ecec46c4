"""Pure scene building for the viewer: budgeted downsampling, colours, graph edge segments."""

from __future__ import annotations

import numpy as np

from slam_app.pointcloud import voxel_downsample

#: RGB per edge kind; rejected loops get their own colour.
EDGE_COLORS: dict[str, tuple[int, int, int]] = {
    "odometry": (80, 140, 255),
    "loop": (40, 200, 80),
    "loop_rejected": (230, 50, 50),
    "imu": (250, 170, 30),
    "vio": (190, 90, 230),
    "camera": (230, 90, 170),
    "inter_session": (0, 220, 220),
    "inter_session_rejected": (230, 50, 50),
}
TRAJECTORY_COLORS = {"optimised": (255, 120, 0), "odometry": (120, 120, 120), "ground truth": (0, 170, 255),
                     "session a": (255, 120, 0), "session b": (160, 60, 220)}
#: Map colour per merged session (``slam-app merge``), as the sessions' trajectories.
SESSION_COLORS = {"a": TRAJECTORY_COLORS["session a"], "b": TRAJECTORY_COLORS["session b"]}


def budget_downsample(points: np.ndarray, budget: int, initial_voxel: float = 0.05) -> tuple[np.ndarray, float]:
    """At most ``budget`` points by voxel downsampling with a growing voxel (one point per
    voxel, so the extent is kept, unlike random subsampling). Returns points and voxel size."""
    if len(points) <= budget:
        return points, 0.0
    voxel = initial_voxel
    while True:
        reduced = voxel_downsample(points, voxel)
        if len(reduced) <= budget:
            return reduced, voxel
        voxel *= 1.25


def height_colors(points: np.ndarray) -> np.ndarray:
    """uint8 RGB by z (2nd to 98th percentile mapped blue -> red)."""
    if len(points) == 0:
        return np.zeros((0, 3), np.uint8)
    z = points[:, 2]
    lo, hi = np.percentile(z, [2, 98])
    s = np.clip((z - lo) / max(hi - lo, 1e-6), 0, 1)
    rgb = np.stack([s, 1 - np.abs(2 * s - 1), 1 - s], axis=1)
    return (255 * rgb).astype(np.uint8)


def index_colors(indices: np.ndarray, count: int) -> np.ndarray:
    """uint8 RGB by keyframe index (time): early blue, late yellow."""
    s = indices / max(count - 1, 1)
    rgb = np.stack([s, 0.3 + 0.6 * s, 1 - s], axis=1)
    return (255 * np.clip(rgb, 0, 1)).astype(np.uint8)


def edge_segments(graph: dict, poses: dict[int, np.ndarray]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """graph.json edges -> per layer (``odometry``, ``loop``, ``loop_rejected``, ...) the
    segments (N, 2, 3) between node positions and their colours (N, 2, 3) uint8."""
    layers: dict[str, list[np.ndarray]] = {}
    for edge in graph.get("edges", []):
        if edge["from"] not in poses or edge["to"] not in poses:
            continue
        kind = edge["kind"]
        layer = f"{kind}_rejected" if kind in ("loop", "inter_session") and not edge["accepted"] else kind
        segment = np.stack([poses[edge["from"]][:3, 3], poses[edge["to"]][:3, 3]])
        layers.setdefault(layer, []).append(segment)
    out = {}
    for layer, segments in layers.items():
        array = np.stack(segments)
        color = np.array(EDGE_COLORS.get(layer, (200, 200, 200)), np.uint8)
        out[layer] = (array, np.broadcast_to(color, array.shape).copy())
    return out


def polyline_segments(positions: np.ndarray) -> np.ndarray:
    """(N, 3) positions -> (N-1, 2, 3) consecutive segments."""
    if len(positions) < 2:
        return np.zeros((0, 2, 3))
    return np.stack([positions[:-1], positions[1:]], axis=1)
