"""The run's own memory log (exact allocations) and the streamed map build (the same points
as downsampling every scan at once)."""

import numpy as np
import pytest

from slam_app.mapping import build_map
from slam_app.pipelines.memory import MemoryLog, current_rss_mb, peak_rss_mb


def test_the_memory_log_measures_what_is_held_per_keyframe() -> None:
    log = MemoryLog()
    log.first_keyframe()
    held = np.ones((25, 2**20 // 8 * 8))  # 200 MB, every page written
    log.first_keyframe()  # only the first call counts
    log.stream_ended(keyframes=11)  # 10 keyframes after the first
    summary = log.summary()
    assert summary["rss_per_keyframe_mb"] == pytest.approx(20.0, abs=2.0)
    assert summary["peak_rss_mb_after"]["stream"] >= summary["stream_end_rss_mb"] - 1.0
    assert current_rss_mb() <= peak_rss_mb() + 1.0
    del held
    assert MemoryLog().summary()["rss_per_keyframe_mb"] is None


def test_the_streamed_map_has_the_points_of_the_one_go_map() -> None:
    rng = np.random.default_rng(3)
    scans = [rng.uniform(-5, 5, (2000, 3)) for _ in range(7)]
    poses = []
    for k in range(7):
        T = np.eye(4)
        T[:3, 3] = [0.7 * k, 0.1 * k, 0.0]
        c, s = np.cos(0.2 * k), np.sin(0.2 * k)
        T[:2, :2] = [[c, -s], [s, c]]
        poses.append(T)
    one_go = build_map(poses, scans, 0.5, chunk_points=10**9)
    streamed = build_map(poses, scans, 0.5, chunk_points=3000)  # a chunk every two scans
    assert len(streamed) == len(one_go) > 1000
    np.testing.assert_array_equal(np.unique(streamed, axis=0), np.unique(one_go, axis=0))
    assert build_map([], [], 0.5).shape == (0, 3)
