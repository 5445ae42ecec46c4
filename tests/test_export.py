"""`slam-app export` writes files other tools read back."""

import laspy
import numpy as np
import open3d as o3d
import pytest

from slam_app.graph.optimize import load_g2o
from slam_app.session import load_run
from slam_app.trajectory import read_trajectory
from tests.helpers import run_cli


@pytest.mark.parametrize("fmt", ["g2o", "tum", "kitti", "ply", "pcd", "laz"])
def test_export_each_format(kitti_run, tmp_path, fmt):
    out = tmp_path / f"out.{fmt}"
    result = run_cli("export", kitti_run, "--format", fmt, "--out", out)
    assert result.returncode == 0, result.stderr
    run = load_run(kitti_run)
    if fmt == "g2o":
        graph, values, is3d = load_g2o(out)
        assert is3d and values.size() == len(run.keyframes) and graph.size() == len(run.keyframes) - 1
    elif fmt in ("tum", "kitti"):
        back = read_trajectory(out, stamps=run.trajectory.stamps)
        np.testing.assert_allclose(back.poses, run.trajectory.poses, atol=1e-12)
    elif fmt == "laz":
        las = laspy.read(out)
        assert len(las.x) == run.metrics["map_points"]
    else:
        points = o3d.t.io.read_point_cloud(str(out)).point["positions"].numpy()
        assert len(points) == run.metrics["map_points"]


def test_export_unknown_format_is_exit_2(kitti_run, tmp_path):
    result = run_cli("export", kitti_run, "--format", "xyz")
    assert result.returncode == 2 and "'xyz' is not one of" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr


def test_export_and_eval_refuse_what_would_be_wrong_or_break_the_run(kitti_run, tmp_path):
    metrics_before = (kitti_run / "metrics.json").read_bytes()
    cases = [
        (["export", kitti_run, "--format", "tum", "--out", kitti_run / "metrics.json"], "one of the run's own files"),
        (["export", kitti_run, "--format", "ply", "--voxel", "0"], "--voxel must be positive"),
        (["export", kitti_run, "--format", "tum", "--out", tmp_path / "missing" / "t.txt"], "does not exist"),
        (["export", kitti_run, "--format", "tum", "--out", tmp_path], "is a folder"),
        (["eval", kitti_run, "--delta", "0"], "--delta must be positive"),
        (["eval", kitti_run, "--delta", "-2"], "--delta must be positive"),
    ]
    for args, message in cases:
        result = run_cli(*args)
        assert result.returncode == 2 and message in result.stderr, (args, result.stderr)
        assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr
    assert (kitti_run / "metrics.json").read_bytes() == metrics_before
