"""The run directory: complete, or marked INCOMPLETE with everything computed so far."""

import json

import numpy as np
import pytest

from slam_app.config import load_config
from slam_app.datasets import open_dataset
from slam_app.pipelines.lidar import run_mapping
from slam_app.session import INCOMPLETE, RunDirectory, load_run


class _InterruptAfter:
    """Wraps a real data set; raises KeyboardInterrupt (as Ctrl-C would) after n scans."""

    def __init__(self, dataset, n):
        self._dataset, self._n = dataset, n

    def __getattr__(self, name):
        return getattr(self._dataset, name)

    def stream(self, start=0, max_frames=None):
        for i, item in enumerate(self._dataset.stream(start, max_frames)):
            if i == self._n:
                raise KeyboardInterrupt
            yield item


def test_interrupted_run_keeps_partial_outputs(kitti_scans, tmp_path):
    config = load_config()
    config.run.flush_interval_s = 0.0  # flush after every scan
    run = RunDirectory.create(tmp_path / "run")
    with pytest.raises(KeyboardInterrupt):
        run_mapping(_InterruptAfter(open_dataset(kitti_scans), 12), config, run)
    assert (run.path / INCOMPLETE).exists()
    metrics = json.loads((run.path / "metrics.json").read_text())
    assert metrics["status"] == "interrupted" and metrics["frames"]["registered"] == 12
    partial = load_run(run.path)
    assert not partial.complete and len(partial.trajectory) == 12
    assert len(partial.keyframes) >= 5
    assert not (run.path / "map.ply").exists()
    assert not list(run.path.glob(".*.tmp"))


def test_complete_run_has_no_marker_and_reloads(kitti_scans, tmp_path):
    run = RunDirectory.create(tmp_path / "run")
    run_mapping(open_dataset(kitti_scans), load_config(), run, max_frames=8)
    loaded = load_run(run.path)
    assert loaded.complete and len(loaded.trajectory) == 8
    np.testing.assert_allclose(loaded.trajectory.stamps, np.arange(8) * 0.1)
    # --overwrite replaces an earlier run
    again = RunDirectory.create(tmp_path / "run", overwrite=True)
    assert (again.path / INCOMPLETE).exists() and not (again.path / "metrics.json").exists()
