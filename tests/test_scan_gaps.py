"""Frame gaps: the motion guess scaled to a scan's own step (exact math), and the real KITTI
drive with frames skipped."""

import numpy as np
import pytest

from slam_app.lidar.scan_gaps import gap_scale, scaled_motion


def test_a_frame_gap_scales_the_motion_guess_to_its_step():
    stamps = [0.1 * k for k in range(8)]
    assert gap_scale(stamps, 0.8) is None  # one period on: constant velocity as it is
    assert gap_scale(stamps, 1.1) == pytest.approx(4.0)  # three scans skipped
    assert gap_scale(stamps + [1.1], 1.2) == pytest.approx(0.25)  # the step after the gap
    assert gap_scale([0.0, 0.1, 0.5, 0.6, 2.0, 2.3], 2.4) is None  # keyframe spacing: no period to trust
    assert gap_scale(stamps[:3], 0.6) is None  # too little history
    T = np.eye(4)
    T[:3, :3] = [[np.cos(0.1), -np.sin(0.1), 0], [np.sin(0.1), np.cos(0.1), 0], [0, 0, 1]]
    T[:3, 3] = [1.0, 0.05, 0.0]
    np.testing.assert_allclose(scaled_motion(T, 2.0), T @ T, atol=1e-12)  # twice the twist: twice the motion


@pytest.mark.data
def test_kitti_with_frames_skipped(kitti_scans, tmp_path):
    """kitti_hdl64_101 with 14 of its scans dropped in five gaps of 2 to 4 scans: one step of
    constant velocity as the guess across each gap sent KISS-ICP to 1.78 m ATE; the guess scaled
    to the gap keeps it at 0.127 m (python bench/frame_gaps.py, LOAM and GenZ-ICP too)."""
    import json

    from slam_app.datasets.derived import derive_scan_folder
    from tests.helpers import run_cli

    skipped = {15, 16, 17, 35, 36, 50, 51, 52, 53, 70, 71, 85, 86, 87}
    folder = derive_scan_folder(kitti_scans, tmp_path / "gaps", [i for i in range(101) if i not in skipped])
    result = run_cli("map", folder, "--out", tmp_path / "run")
    assert result.returncode == 0, result.stderr
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["odometry"]["gap_scaled_guesses"] == 10  # each gap, and the step after it
    assert metrics["evaluation"]["ate"]["rmse"] < 0.2


def test_a_skipped_scan_leaves_the_motion_guess_as_it_was():
    from slam_app.config import SlamConfig
    from slam_app.core.slam import LidarSlam
    from slam_app.errors import ScanError
    from slam_app.types import LidarScan
    from tests.helpers import scan_room

    config = SlamConfig()
    config.lidar.max_range = 30.0
    slam = LidarSlam(config)
    for k in range(6):
        points, _ = scan_room(beams=16, columns=360, position=np.array([0.1 * k - 1.0, 0.0, 0.0]))
        slam.process(LidarScan(k, 0.1 * k, points))
    guess = slam.odometry.motion_guess()
    with pytest.raises(ScanError):  # two periods on (a gap), but too few points to register
        slam.register(LidarScan(6, 0.7, np.full((5, 3), 1.0)))
    np.testing.assert_array_equal(slam.odometry.motion_guess(), guess)
    assert slam.summary()["odometry"]["gap_scaled_guesses"] == 0
