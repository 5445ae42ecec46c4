"""GenZ-ICP as a lidar odometry backend (``lidar.odometry: genz``): a known motion through an
exact room, its quiet registration, a settable motion guess, a moving start, and the real KITTI
drive."""

import json

import numpy as np
import pytest

from slam_app.config import LidarConfig
from slam_app.datasets import open_dataset
from slam_app.lidar.genz import GenzOdometry
from slam_app.sim.sequence import SimConfig, generate
from slam_app.types import LidarScan
from tests.helpers import run_cli, scan_room


def _sweeps(count: int, step_m: float) -> list[tuple[np.ndarray, LidarScan]]:
    """Exact scans of the box room from positions ``step_m`` apart along x (no rotation)."""
    out = []
    for k in range(count):
        position = np.array([step_m * k - 1.0, 0.3, 0.0])
        points, _ = scan_room(beams=32, columns=900, position=position)
        T = np.eye(4)
        T[:3, 3] = position - [-1.0, 0.3, 0.0]
        out.append((T, LidarScan(k, 0.1 * k, points)))
    return out


def _native(max_range: float = 30.0) -> LidarConfig:
    """GenZ-ICP's own registration from the second scan (no point-to-plane start)."""
    config = LidarConfig(max_range=max_range)
    config.kiss_start.plane_scans = 0
    return config


def test_genz_follows_a_known_motion_quietly(capfd):
    odometry = GenzOdometry(_native())
    errors = []
    for T_true, scan in _sweeps(12, 0.15):
        step = odometry.register(scan)
        errors.append(np.linalg.norm(step.T_world_lidar[:3, 3] - T_true[:3, 3]))
    assert max(errors) < 0.01, errors
    assert capfd.readouterr().out == ""  # genz-icp's status screen does not reach stdout
    summary = odometry.summary()
    assert summary["kind"] == "genz" and 0.02 <= summary["source_voxel_m"] <= 2.0


def test_a_motion_guess_starts_the_next_registration():
    scans = _sweeps(8, 0.15)
    guided, free = GenzOdometry(_native()), GenzOdometry(_native())
    for _, scan in scans[:4]:
        guided.register(scan)
        free.register(scan)
    truth = np.linalg.inv(scans[3][0]) @ scans[4][0]
    guided.set_motion_guess(truth)
    np.testing.assert_array_equal(guided.motion_guess(), truth)
    a, b = guided.register(scans[4][1]), free.register(scans[4][1])
    assert np.linalg.norm(a.T_world_lidar[:3, 3] - scans[4][0][:3, 3]) < 0.01
    assert np.linalg.norm(b.T_world_lidar[:3, 3] - scans[4][0][:3, 3]) < 0.01


def test_map_with_genz_on_real_kitti(kitti_scans, tmp_path):
    """GenZ-ICP's published strength: kitti_hdl64_101 at 0.096 m with the genz-icp package's
    defaults (measured here beside KISS-ICP's 0.122 m); through slam-app 0.0982 m (0.0958 m without the
    point-to-plane start, which the simulator's moving start needs)."""
    out = tmp_path / "genz"
    result = run_cli("map", kitti_scans, "--out", out, "--lidar-odometry", "genz")
    assert result.returncode == 0, result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"]["registered"] == 101 and metrics["odometry"]["kind"] == "genz"
    assert metrics["evaluation"]["ate"]["rmse"] <= 0.10


@pytest.mark.sim
def test_genz_tracks_a_moving_start_from_the_first_scan(tmp_path):
    """The simulator's town starts at 0.47 m per scan with per-point times: GenZ-ICP's first
    scan, mapped as if the sensor stood still, put every later pose 0.44 m off the truth; mapped
    once the second scan gives the motion to deskew it with, the first ten are within 0.05 m."""
    folder = generate(SimConfig(duration_s=2.0), tmp_path / "seq")
    dataset = open_dataset(folder / "lidar")
    odometry = GenzOdometry(LidarConfig())
    steps = [odometry.register(scan) for scan in dataset.stream() if isinstance(scan, LidarScan)]
    errors = [np.linalg.norm(s.T_world_lidar[:3, 3] - G[:3, 3]) for s, G in zip(steps, dataset.ground_truth.poses)]
    assert max(errors[:10]) < 0.05, np.round(errors, 3)
    assert steps[1].first_scan_again is not None and steps[1].first_scan_again.deskewed
