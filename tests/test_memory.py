"""The run's own memory log (exact allocations) and the streamed map build (the same points
as downsampling every scan at once)."""

import gc
import mmap

import numpy as np
import pytest

from slam_app.mapping import build_map
from slam_app.pipelines.memory import MemoryLog, current_rss_mb, peak_rss_mb


def test_the_memory_log_measures_what_is_held_per_keyframe() -> None:
    gc.collect()
    log = MemoryLog()
    log.keyframe_made(5)  # a resumed run: 4 keyframes came back with the checkpoint
    # 200 MiB mapped afresh, every page written: not from malloc, which may hand back pages an
    # earlier test in this process freed (they stay resident below the fixed trim threshold)
    held = mmap.mmap(-1, 200 * 2**20)
    np.frombuffer(held, dtype=np.uint8)[::4096] = 1
    log.keyframe_made(6)  # only the first call takes the reading
    log.stream_ended(keyframes=15)  # 10 keyframes after the first reading
    summary = log.summary()
    assert summary["rss_per_keyframe_mb"] == pytest.approx(20.0, abs=2.0)
    assert summary["peak_rss_mb_after"]["stream"] >= summary["stream_end_rss_mb"]
    assert current_rss_mb() <= peak_rss_mb() + 5.0
    held.close()
    assert MemoryLog().summary()["rss_per_keyframe_mb"] is None


def _scans_and_poses(count: int, spread: float = 0.0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    rng = np.random.default_rng(3)
    scans = [rng.uniform(-5, 5, (2000, 3)) for _ in range(count)]
    poses = []
    for k in range(count):
        T = np.eye(4)
        T[:3, 3] = [0.7 * k + spread, 0.1 * k, 0.0]
        c, s = np.cos(0.2 * k), np.sin(0.2 * k)
        T[:2, :2] = [[c, -s], [s, c]]
        poses.append(T)
    return scans, poses


@pytest.mark.parametrize("spread", [0.0, 5e5])  # 5e5 m: beyond the voxel keys' range at 0.5 m
def test_the_streamed_map_has_the_points_of_the_one_go_map(spread: float) -> None:
    scans, poses = _scans_and_poses(7, spread)
    one_go = build_map(poses, scans, 0.5, chunk_points=10**9)
    streamed = build_map(poses, scans, 0.5, chunk_points=3000)  # a chunk every two scans
    assert len(streamed) == len(one_go) > 1000
    np.testing.assert_array_equal(np.unique(streamed, axis=0), np.unique(one_go, axis=0))
    from_generator = build_map(iter(poses), (s for s in scans), 0.5, chunk_points=3000)
    np.testing.assert_array_equal(np.unique(from_generator, axis=0), np.unique(one_go, axis=0))
    assert build_map([], [], 0.5).shape == (0, 3)
    with pytest.raises(ValueError):  # a pose missing: no scan silently left out
        build_map(poses[:-1], scans, 0.5)
