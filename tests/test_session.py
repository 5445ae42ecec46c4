"""The run directory: complete, or marked INCOMPLETE with everything computed so far."""

import json

import numpy as np
import pytest

from slam_app.config import load_config
from slam_app.datasets import open_dataset
from slam_app.errors import InputError
from slam_app.pipelines.lidar import run_mapping
from slam_app.session import INCOMPLETE, RunDirectory, load_run, read_invocation
from slam_app.trajectory import read_tum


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


def test_interrupted_run_keeps_partial_outputs_and_resumes(kitti_scans, kitti_run, tmp_path):
    config = load_config()
    config.run.checkpoint_interval_s = 0.0  # a checkpoint at keyframes (at most 2 % of the time)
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
    # Ctrl-C is a clean stop: --resume goes on from the last checkpointed keyframe and ends as if never stopped
    keyframe_scans = {keyframe["scan_index"] for keyframe in partial.keyframes}
    saved = (run.path / "checkpoint.pkl").read_bytes()
    (run.path / "checkpoint.pkl").write_bytes(saved[: len(saved) // 3])  # damaged: refused, the run kept as it was
    with pytest.raises(InputError, match="checkpoint.pkl: not a readable checkpoint"):
        run_mapping(open_dataset(kitti_scans), config, RunDirectory.reopen(run.path), resume=True)
    assert json.loads((run.path / "metrics.json").read_text())["status"] == "interrupted"
    (run.path / "checkpoint.pkl").write_bytes(saved)
    metrics = run_mapping(open_dataset(kitti_scans), config, RunDirectory.reopen(run.path), resume=True)
    assert metrics["status"] == "complete" and len(metrics["resumed"]) == 1 and metrics["resumed"][0]["checkpoint"]
    assert metrics["resumed"][0]["from_scan"] - 1 in keyframe_scans - {0}
    reference = read_tum(kitti_run / "trajectory_tum.txt")
    np.testing.assert_allclose(load_run(run.path).trajectory.poses, reference.poses, rtol=0, atol=1e-9)


def test_only_an_unfinished_run_is_resumed(tmp_path):
    with pytest.raises(InputError, match="not a slam_app run directory"):
        RunDirectory.reopen(tmp_path)
    run = RunDirectory.create(tmp_path / "run")
    run.write_metrics({"status": "failed", "error": "bad scan"})
    run.release()
    with pytest.raises(InputError, match=r"the run failed \(bad scan\): a failed run is not resumed"):
        RunDirectory.reopen(run.path)
    run.write_metrics({"status": "interrupted"})
    again = RunDirectory.reopen(run.path)
    with pytest.raises(InputError, match="invocation.json: missing"):
        read_invocation(run.path)
    with pytest.raises(InputError, match="in use by process"):
        RunDirectory.reopen(run.path)
    again.release()
    run.write_invocation({"data": None, "start": 0, "max_frames": None, "pipeline": "lidar"})
    with pytest.raises(InputError, match="not a slam_app invocation record"):
        read_invocation(run.path)
    from tests.helpers import run_cli

    recording = tmp_path / "recording"
    recording.mkdir()
    run.write_invocation({"data": str(recording.resolve()), "start": 0, "max_frames": None, "pipeline": "mono_vio"})
    result = run_cli("map", recording, "--out", run.path, "--resume")
    assert result.returncode == 2 and "a mono_vio run cannot be resumed" in result.stderr, result.stderr
    run.write_metrics({"status": "complete"})
    (run.path / "LOCK").write_text("999999\n")  # killed after its metrics, before it removed its marker
    with pytest.raises(InputError, match="the run is complete: nothing to resume"):
        RunDirectory.reopen(run.path)
    assert not (run.path / INCOMPLETE).exists() and not (run.path / "LOCK").exists()


def test_complete_run_has_no_marker_and_reloads(kitti_scans, tmp_path):
    run = RunDirectory.create(tmp_path / "run")
    run_mapping(open_dataset(kitti_scans), load_config(), run, max_frames=8)
    loaded = load_run(run.path)
    assert loaded.complete and len(loaded.trajectory) == 8
    np.testing.assert_allclose(loaded.trajectory.stamps, np.arange(8) * 0.1)
    # --overwrite replaces an earlier run
    again = RunDirectory.create(tmp_path / "run", overwrite=True)
    assert (again.path / INCOMPLETE).exists() and not (again.path / "metrics.json").exists()


def _start_map(kitti_scans, out, *options):
    import subprocess
    import sys

    return subprocess.Popen([sys.executable, "-m", "slam_app.cli", "map", kitti_scans, "--out", out, *options],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _lines_written(out) -> int:
    path = out / "trajectory_tum.txt"
    return len(path.read_text().splitlines()) if path.is_file() else 0


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _wait_for_scans(out, count: int, timeout: float = 120.0, locked: bool = False) -> None:
    """Until ``out`` holds ``count`` poses (``locked``: and the LOCK of a new run, not an old
    run's trajectory)."""
    import time

    start = time.monotonic()
    while time.monotonic() - start < timeout:
        if (not locked or (out / "LOCK").exists()) and _lines_written(out) >= count:
            return
        time.sleep(0.05)
    raise AssertionError(f"no {count} scans written in {timeout} s")


def test_kill_9_at_several_points_then_resume_gives_the_uninterrupted_run(kitti_scans, kitti_run, tmp_path):
    """SIGKILL by PID three times while mapping kitti_hdl64_101: each time the directory holds
    every scan written a second before the kill (the same poses as the uninterrupted run's
    odometry), view / eval / export accept it, and ``map --resume`` goes on; the finished run
    has the uninterrupted run's trajectory."""
    import signal
    import time

    from slam_app.viewer.app import RunViewer
    from tests.helpers import run_cli

    reference = read_tum(kitti_run / "trajectory_tum.txt")
    reference_odometry = read_tum(kitti_run / "trajectory_odometry_tum.txt")
    out = tmp_path / "killed"
    config = tmp_path / "checkpoints.yaml"
    config.write_text("run:\n  checkpoint_interval_s: 1.0\n")
    options = ["--config", config]
    for kill_after in (8, 40, 70):  # (the last with 31 scans and the final batch to go: more than 1 s)
        process = _start_map(kitti_scans, out, *options)
        _wait_for_scans(out, kill_after)
        written = _lines_written(out)
        time.sleep(1.0)
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
        run = load_run(out)
        assert run.status == "killed" and not run.complete and len(run.trajectory) >= written
        n = len(run.trajectory)
        np.testing.assert_allclose(run.trajectory.poses, reference_odometry.poses[:n], rtol=0, atol=1e-9)
        assert len(run.keyframes) >= 1 and all((out / "keyframes" / k["file"]).is_file() for k in run.keyframes)
        options = ["--resume"]
    viewer = RunViewer(out, "127.0.0.1", _free_port())
    try:
        assert {"keyframes", "trajectory: optimised"} <= set(viewer.layers) and viewer.run.status == "killed"
    finally:
        viewer.server.stop()
    assert (out / "groundtruth_tum.txt").is_file()
    result = run_cli("eval", out, "--no-plots")
    assert result.returncode == 0 and "the run is killed" in result.stderr, result.stderr
    result = run_cli("export", out, "--format", "tum", "--out", tmp_path / "t.txt")
    assert result.returncode == 0 and len((tmp_path / "t.txt").read_text().splitlines()) == len(run.trajectory)
    result = run_cli("map", tmp_path, "--out", out, "--resume")
    assert result.returncode == 2 and f"maps {kitti_scans.resolve()}, not this input" in result.stderr, result.stderr
    result = run_cli("map", kitti_scans, "--out", out, "--resume")
    assert result.returncode == 0, result.stderr
    finished = load_run(out)
    assert finished.complete and finished.status == "complete"
    np.testing.assert_allclose(finished.trajectory.stamps, reference.stamps)
    np.testing.assert_allclose(finished.trajectory.poses, reference.poses, rtol=0, atol=1e-9)
    metrics = json.loads((out / "metrics.json").read_text())
    expected = json.loads((kitti_run / "metrics.json").read_text())
    assert metrics["frames"] == expected["frames"] and metrics["loops"] == expected["loops"]
    assert metrics["evaluation"]["ate"]["rmse"] == pytest.approx(expected["evaluation"]["ate"]["rmse"], abs=1e-9)
    assert len(metrics["resumed"]) == 3 and any(r["checkpoint"] for r in metrics["resumed"])
    assert not (out / "checkpoint.pkl").exists() and not (out / "keyframes" / "index.jsonl").exists()
    # a finished run is not resumed, and a killed one takes none of the first run's options
    result = run_cli("map", kitti_scans, "--out", out, "--resume")
    assert result.returncode == 2 and "the run is complete: nothing to resume" in result.stderr, result.stderr
    # the stale lock does not block a new run into the same folder
    process = _start_map(kitti_scans, out, "--overwrite")
    _wait_for_scans(out, 5, locked=True)
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=30)
    result = run_cli("map", kitti_scans, "--out", out, "--resume", "--max-frames", 3)
    assert result.returncode == 2 and "drop --max-frames" in result.stderr, result.stderr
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


def test_damaged_write_ahead_files_are_one_line_naming_the_file(tmp_path):
    run = RunDirectory.create(tmp_path / "run")
    (run.keyframe_dir / "index.jsonl").write_text('{"id": 0}\n')
    with pytest.raises(InputError, match=r"index.jsonl:1: not a keyframe entry"):
        run.rewind(0, 1)
    (run.keyframe_dir / "index.jsonl").write_bytes(bytes(range(256)) * 4)
    with pytest.raises(InputError, match="index.jsonl: not a text file"):
        run.rewind(0, 0)
    np.save(run.keyframe_dir / "000000.npy", np.zeros(5))
    with pytest.raises(InputError, match=r"000000.npy: not a keyframe scan \(an N x 3 float array"):
        run.keyframe_scan(0)
    run.write_text("metrics.json", "[1, 2]")
    run.release()
    with pytest.raises(InputError, match="metrics.json: not a slam_app metrics file"):
        RunDirectory.reopen(run.path)
