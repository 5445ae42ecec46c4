"""Pseudo-sensors derived from kitti_hdl64_101 at test time (32 and 16 of its rings, every 5th
scan, a 70 deg forward view): the profile names them right, and a recording that starts moving
fast for its scan rate does not send LOAM or GenZ-ICP off (their first motion is searched)."""

import json

import pytest

from slam_app.config import SlamConfig
from slam_app.datasets import open_dataset
from slam_app.datasets.derived import derive_scan_folder
from slam_app.pipelines.profile import profile_config
from tests.helpers import run_cli

pytestmark = pytest.mark.data


@pytest.mark.parametrize("derivation, rings, period, all_around", [
    ({"ring_step": 2}, 32, 0.1, True), ({"ring_step": 4}, 16, 0.1, True),
    ({"step": 5}, 64, 0.5, True), ({"forward_fov_deg": 70.0}, 64, 0.1, False)])
def test_the_profile_of_each_pseudo_sensor(kitti_scans, tmp_path, derivation, rings, period, all_around):
    derivation = dict(derivation)
    indices = list(range(0, 30, derivation.pop("step", 1)))[:6]
    folder = derive_scan_folder(kitti_scans, tmp_path / "derived", indices, **derivation)
    profile = profile_config(open_dataset(folder, SlamConfig().dataset), SlamConfig()).profile
    assert profile.pattern == "multi_beam" and profile.rings == rings and profile.ring_source == "point order"
    assert profile.period_s == pytest.approx(period, abs=0.01) and profile.all_around == all_around


@pytest.mark.parametrize("odometry", ["loam", "genz"])
def test_a_fast_start_at_2_hz_does_not_diverge(kitti_scans, tmp_path, odometry):
    """kitti_hdl64_101 at 2 Hz: 3.5 m between the first two scans. From no motion, LOAM ended
    21.9 m and GenZ-ICP 23.4 m off (ATE); with the first motion searched 0.111 / 0.100 m, against
    KISS-ICP's 0.097 m (python bench/any_lidar.py): below 2x KISS-ICP's is the bar."""
    folder = derive_scan_folder(kitti_scans, tmp_path / "2hz", list(range(0, 101, 5)))
    out = tmp_path / odometry
    result = run_cli("map", folder, "--out", out, "--lidar-odometry", odometry)
    assert result.returncode == 0, result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["sensor_profile"]["period_s"] == pytest.approx(0.5, abs=0.01)
    assert metrics["evaluation"]["ate"]["rmse"] < 0.2
