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


def _start_map(kitti_scans, out):
    import subprocess
    import sys

    return subprocess.Popen([sys.executable, "-m", "slam_app.cli", "map", kitti_scans, "--out", out],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_scans(out, count: int, timeout: float = 120.0) -> None:
    import time

    from slam_app.trajectory import read_tum

    start = time.monotonic()
    while time.monotonic() - start < timeout:
        if (out / "trajectory_tum.txt").is_file() and len(read_tum(out / "trajectory_tum.txt")) >= count:
            return
        time.sleep(0.2)
    raise AssertionError(f"no {count} scans written in {timeout} s")


def test_kill_9_leaves_a_run_that_view_eval_and_export_accept(kitti_scans, tmp_path):
    import signal
    import time

    from tests.helpers import run_cli

    out = tmp_path / "killed"
    process = _start_map(kitti_scans, out)
    _wait_for_scans(out, 20)
    time.sleep(1.5)  # more scans registered after that flush
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=30)
    run = load_run(out)
    assert run.status == "killed" and not run.complete and len(run.trajectory) >= 20
    assert (out / "groundtruth_tum.txt").is_file() and len(run.keyframes) > 5
    result = run_cli("eval", out, "--no-plots")
    assert result.returncode == 0 and "the run is killed" in result.stderr, result.stderr
    result = run_cli("export", out, "--format", "tum", "--out", tmp_path / "t.txt")
    assert result.returncode == 0 and len((tmp_path / "t.txt").read_text().splitlines()) == len(run.trajectory)
    # the stale lock does not block a new run into the same folder
    result = run_cli("map", kitti_scans, "--out", out, "--overwrite", "--max-frames", 3)
    assert result.returncode == 0 and "stale lock" in result.stderr, result.stderr


def test_sigterm_is_taken_like_ctrl_c_and_a_live_run_is_locked(kitti_scans, tmp_path):
    import signal

    from tests.helpers import run_cli

    out = tmp_path / "run"
    process = _start_map(kitti_scans, out)
    _wait_for_scans(out, 10)
    second = run_cli("map", kitti_scans, "--out", out, "--overwrite", "--max-frames", 3)
    assert second.returncode == 2 and f"in use by process {process.pid}" in second.stderr, second.stderr
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 143 and "terminated: partial outputs kept" in stderr, stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "interrupted" and metrics["frames"]["registered"] >= 10
    assert load_run(out).status == "interrupted" and not (out / "LOCK").exists()
