"""Accepted loops enter iSAM2 in batches (``loop.isam_loop_batch``), on a synthetic two-lap drive
through a scene of walls, with exact odometry: every revisit verifies."""

from __future__ import annotations

import numpy as np

from slam_app.config import GraphSolverConfig, LoopConfig
from slam_app.core.keyframe_backend import KeyframeBackend
from slam_app.core.keyframe_scans import KeyframeScans
from slam_app.types import Keyframe


def _scene(rng: np.random.Generator) -> np.ndarray:
    """A ground grid and 40 random upright walls (points 0.3 m apart) over 100 m x 100 m."""
    g = np.arange(-50, 50, 1.0)
    x, y = np.meshgrid(g, g)
    parts = [np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])]
    for _ in range(40):
        start, angle, length = rng.uniform(-45, 45, 2), rng.uniform(0, np.pi), rng.uniform(3, 12)
        s, z = np.meshgrid(np.arange(0, length, 0.3), np.arange(0, 3, 0.3))
        direction = np.array([np.cos(angle), np.sin(angle)])
        xy = start + s.ravel()[:, None] * direction
        parts.append(np.column_stack([xy, z.ravel()]))
    return np.vstack(parts)


def _drive(batch: int, wait: int) -> tuple[list[int], KeyframeBackend]:
    """Two laps of a 15 m circle, 30 keyframes a lap; the graph's loop count after each keyframe."""
    scene = _scene(np.random.default_rng(3))
    scans = KeyframeScans(newest_held=1, cached=0)
    scans.read_back_with(lambda k: held[k])
    held: dict[int, np.ndarray] = {}
    config = LoopConfig(isam_loop_batch=batch, isam_loop_wait_keyframes=wait, min_path_gap_m=40.0)
    backend = KeyframeBackend(config, GraphSolverConfig(), scans, 1.0)
    counts = []
    for k in range(60):
        angle = 2 * np.pi * k / 30
        T = np.eye(4)
        T[:3, :3] = [[np.cos(angle + np.pi / 2), -np.sin(angle + np.pi / 2), 0],
                     [np.sin(angle + np.pi / 2), np.cos(angle + np.pi / 2), 0], [0, 0, 1]]
        T[:3, 3] = [15 * np.cos(angle), 15 * np.sin(angle), 1.8]
        local = (scene - T[:3, 3]) @ T[:3, :3]
        points = local[np.linalg.norm(local[:, :2], axis=1) < 40].astype(np.float32).astype(np.float64)
        held[k] = points
        scans.add(k, points)
        backend.add_keyframe(Keyframe(k, k, float(k), T, None))
        counts.append(sum(e.kind == "loop" for e in backend.graph.edges))
    return counts, backend


def test_accepted_loops_enter_the_graph_in_batches_and_all_of_them_by_the_end():
    each, at_once = _drive(batch=1, wait=0)
    batched, backend = _drive(batch=3, wait=10)
    accepted = at_once.stats.accepted
    assert accepted >= 6 and backend.stats.accepted == accepted  # the same loops verified
    assert each[-1] == accepted  # batch 1: each loop is in the graph at its keyframe
    steps = [b - a for a, b in zip(batched, batched[1:]) if b != a]
    assert steps and all(step == 3 for step in steps[:-1])  # three at a time, the rest later
    assert batched[-1] < accepted  # the last loops still wait when the drive ends ...
    poses = backend.finish(None)
    assert sum(e.kind == "loop" for e in backend.graph.edges) == accepted  # ... and the final batch has them
    reference = at_once.finish(None)
    for k, T in reference.items():
        np.testing.assert_allclose(poses[k], T, atol=1e-6)


def test_a_loop_waits_at_most_its_keyframes_for_a_batch():
    each, _ = _drive(batch=1, wait=0)
    waited, _ = _drive(batch=100, wait=6)
    first = each.index(1)  # the keyframe of the first loop
    assert waited.index(next(c for c in waited if c)) == first + 6
    assert waited[first + 6] == each[first + 6]  # every loop accepted by then went in with it
