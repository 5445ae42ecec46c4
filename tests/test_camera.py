"""Camera front-end and camera-only / camera+IMU mapping on real images (KITTI 07 mono, KITTI 01
stereo, EuRoC V1_01)."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam_app.datasets import open_dataset
from slam_app.errors import InputError
from slam_app.evaluation import ate
from slam_app.trajectory import Trajectory
from slam_app.types import CameraFrame
from slam_app.vio.ground_scale import ground_height, scale_from_heights, scaled
from slam_app.vio.mono_vo import mono_vo, mono_vo_ground
from slam_app.vio.tracking import (
    FeatureTracker,
    TrackerOptions,
    camera_matrix,
    detect_grid,
    equalize,
    essential_ransac,
    klt_track,
    stereo_match_calibrated,
)
from tests.helpers import map_with_config, run_cli


@pytest.fixture(scope="module")
def kitti07(shared_data):
    dataset = open_dataset(shared_data / "kitti07_mono_160")
    K = camera_matrix(dataset.calibration.cameras["cam0"])
    tracker = FeatureTracker(K, TrackerOptions())
    observations = [tracker.step(frame.image()) for frame in dataset.stream()]
    return dataset, K, observations


def test_kitti07_frame_to_frame_rotation(kitti07):
    """KLT + essential-matrix RANSAC + Sampson refinement against the GT rotation of every step
    (the data README's bare KLT + essential matrix: median 0.057 deg). Measured: median 0.025."""
    dataset, K, observations = kitti07
    poses = dataset.ground_truth.poses
    errors = []
    for k in range(1, len(observations)):
        common = [i for i in observations[k] if i in observations[k - 1]]
        a = np.array([observations[k - 1][i] for i in common])
        b = np.array([observations[k][i] for i in common])
        relative = essential_ransac(a, b, K, 1.0, seed=k)
        R_gt = (np.linalg.inv(poses[k]) @ poses[k - 1])[:3, :3]
        errors.append(np.degrees(Rotation.from_matrix(relative.R_b_a.T @ R_gt).magnitude()))
    assert len(errors) == 159
    assert np.median(errors) <= 0.04 and np.max(errors) < 0.5


def test_kitti07_monocular_trajectory_sim3(kitti07):
    dataset, K, observations = kitti07
    trajectory = mono_vo(observations, dataset.stamps, K)
    result = ate(trajectory, dataset.ground_truth, "sim3", max_diff=0.01)
    assert result.pairs == 160
    assert result.stats.rmse < 1.5  # measured 0.78 m over 90 m, up to scale


def test_kitti01_stereo_map_from_the_cli(shared_data, tmp_path):
    out = tmp_path / "k01"
    result = run_cli("map", shared_data / "kitti01_stereo_51", "--out", out)
    assert result.returncode == 0, result.stderr
    assert "no times.txt" in result.stderr  # nominal 10 Hz, said in the log
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["pipeline"] == "stereo_vo" and metrics["frames"]["camera_frames"] == 51
    # the pair's disparities are ~1.3 px short of what calib.txt predicts (found from the tracks,
    # no reference): without the offset the VO is 11 % long and its ATE 1.5 m
    assert metrics["stereo_disparity_offset_px"] == pytest.approx(1.3, abs=0.3)
    assert metrics["evaluation"]["ate"]["rmse"] <= 0.5  # measured 0.285 m over 52 m
    assert len((out / "trajectory_kitti.txt").read_text().splitlines()) == 51
    assert not (out / "INCOMPLETE").exists()


def test_euroc_images_stereo_depths_and_static_tracks(shared_data):
    dataset = open_dataset(shared_data / "euroc_v101_micro")
    frames = [f for f in dataset.stream() if isinstance(f, CameraFrame)]
    left = [equalize(f.image()) for f in frames if f.cam_id == "cam0"]
    right = [equalize(f.image()) for f in frames if f.cam_id == "cam1"]
    assert len(left) == len(right) == 40
    options = TrackerOptions()
    points = detect_grid(left[0], options)
    cam0, cam1 = dataset.calibration.cameras["cam0"], dataset.calibration.cameras["cam1"]
    xyz, ok = stereo_match_calibrated(left[0], right[0], points, cam0, cam1, options)
    assert ok.sum() > 100
    depth = xyz[ok, 2]
    assert 1.0 < np.median(depth) < 6.0 and np.percentile(depth, 95) < 15.0  # a room
    # the start is static: tracks over the 40 frames hardly move
    tracker = FeatureTracker(camera_matrix(cam0), options)
    observations = [tracker.step(image) for image in left]
    moved = [np.hypot(*np.subtract(observations[-1][i], observations[0][i])) for i in observations[-1]
             if i in observations[0]]
    assert len(moved) > 100 and np.median(moved) < 0.5


def test_forward_backward_check_rejects_corrupted_tracks(shared_data):
    dataset = open_dataset(shared_data / "euroc_v101_micro")
    frames = [equalize(f.image()) for f in dataset.stream() if isinstance(f, CameraFrame) and f.cam_id == "cam0"]
    options = TrackerOptions()
    points = detect_grid(frames[0], options)
    corrupted = frames[1].copy()
    rng = np.random.default_rng(3)
    corrupted[:, :376] = rng.integers(0, 255, corrupted[:, :376].shape, dtype=np.uint8)  # left half: noise
    _, ok = klt_track(frames[0], corrupted, points, options)
    in_noise = points[:, 0] < 376 - options.klt_window
    assert in_noise.sum() > 50 and (~in_noise).sum() > 50
    assert np.mean(~ok[in_noise]) > 0.9  # injected bad tracks rejected
    assert np.mean(ok[~in_noise & (points[:, 0] > 376 + options.klt_window)]) > 0.8  # good ones kept


def test_euroc_map_runs_vio_from_the_cli(shared_data, tmp_path):
    out = tmp_path / "euroc"
    result = run_cli("map", shared_data / "euroc_v101_micro", "--out", out)
    assert result.returncode == 0, result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["pipeline"] == "mono_vio" and metrics["frames"]["camera_frames"] == 40
    assert metrics["evaluation"]["ate"]["rmse"] < 0.05  # measured 0.0007 m (2 s, nearly static)
    # the smoother's factors in the run's pose graph: imu and vio edges per keyframe step
    graph = json.loads((out / "graph.json").read_text())
    kinds = [e["kind"] for e in graph["edges"]]
    steps = len(graph["nodes"]) - 1
    assert steps >= 30 and kinds.count("imu") == kinds.count("vio") == steps
    assert metrics["graph_edges"] == {"imu": steps, "vio": steps}
    assert (out / "graph.g2o").read_text().count("EDGE_SE3:QUAT") == 2 * steps


def test_ground_height_of_a_known_plane():
    """Points on a road 1.65 m below the camera, pitched 4 deg, among clutter below the optical
    axis (a kerb-high box, scattered points) and a wall (tilted beyond 15 deg, never the ground):
    the height is the plane's distance, to the noise."""
    rng = np.random.default_rng(5)
    pitch = np.radians(4.0)
    normal = np.array([0.0, np.cos(pitch), np.sin(pitch)])  # camera frame, y down
    x, z = rng.uniform(-4, 4, 300), rng.uniform(4, 9, 300)
    road = np.column_stack([x, (1.65 - normal[2] * z) / normal[1], z]) + rng.normal(0, 0.005, (300, 3))
    # a box 0.3-0.5 m above the road (y down: smaller y), a wall 0.4 m and more above it
    box = np.column_stack([rng.uniform(2, 3, 60), rng.uniform(0.75, 0.95, 60), rng.uniform(5, 7, 60)])
    wall = np.column_stack([np.full(120, -3.5), rng.uniform(0.5, 0.7, 120), rng.uniform(4, 5, 120)])
    height = ground_height(np.vstack([road, box, wall]), np.random.default_rng(0))
    assert height == pytest.approx(1.65, abs=0.004)
    assert ground_height(wall, np.random.default_rng(0)) is None  # a vertical plane is no ground
    above = road.copy()
    above[:, 1] *= -1  # the same points above the optical axis: no candidates
    assert ground_height(above, np.random.default_rng(0)) is None


def test_scale_from_heights_and_scaled():
    heights = np.r_[np.full(30, 2.0), np.linspace(0.3, 1.5, 20), [np.nan] * 10]
    ground = scale_from_heights(heights, 1.65)
    assert ground.scale == pytest.approx(1.65 / 2.0, rel=0.01)  # the peak, not the median (1.9)
    assert ground.frames_with_ground == 50 and ground.frame_pairs == 60
    with pytest.raises(ValueError, match="3 of 50 frame pairs held a ground plane"):
        scale_from_heights(np.r_[[2.0, 2.1, 1.9], [np.nan] * 47], 1.65)
    first = np.eye(4)
    first[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    first[:3, 3] = [5.0, -2.0, 1.0]
    step = np.eye(4)
    step[:3, 3] = [0.0, 0.0, 2.0]
    trajectory = Trajectory(np.arange(3.0), np.stack([first, first @ step, first @ step @ step]))
    out = scaled(trajectory, 0.5)
    assert out.poses[0] == pytest.approx(first)
    assert np.linalg.norm(out.poses[2][:3, 3] - first[:3, 3]) == pytest.approx(2.0)  # 4 m of motion, halved
    assert out.poses[2][:3, :3] == pytest.approx(trajectory.poses[2][:3, :3])


def test_kitti07_scale_from_the_camera_height(kitti07):
    """AFIT's known-height scale on real KITTI 07 images: within 5 % of the true scale (the
    Sim3 alignment's; measured +1.9 %, on the recording the peak estimator was chosen on), and
    the metric trajectory's SE3 ATE near the Sim3 one (measured 0.957 against 0.781 m)."""
    dataset, K, observations = kitti07
    trajectory, heights = mono_vo_ground(observations, dataset.stamps, K)
    sim3 = ate(trajectory, dataset.ground_truth, "sim3", max_diff=0.01)
    ground = scale_from_heights(heights, 1.65)
    assert ground.frames_with_ground > 100
    assert abs(ground.scale / sim3.scale - 1) < 0.05
    metric = ate(scaled(trajectory, ground.scale), dataset.ground_truth, "se3", max_diff=0.01)
    assert metric.stats.rmse < 1.25 * sim3.stats.rmse


def test_kitti07_metric_mono_vo_from_the_cli(shared_data, tmp_path):
    out = tmp_path / "k07"
    result = map_with_config(shared_data / "kitti07_mono_160", out, "camera:\n  height_m: 1.65\n")
    assert result.returncode == 0, result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["pipeline"] == "mono_vo" and metrics["evaluation"]["ate"]["alignment"] == "se3"
    assert metrics["ground_scale"]["frame_pairs_with_ground"] > 100
    assert metrics["evaluation"]["ate"]["rmse"] < 1.0  # measured 0.957 m over 90 m


def test_too_little_ground_is_one_clear_error(shared_data, tmp_path):
    """KITTI 01's left images (a highway ramp, far points): one frame pair of 50 holds a road
    plane, too few for a scale: exit 2, one line naming the recording, no run left complete."""
    out = tmp_path / "k01"
    result = map_with_config(shared_data / "kitti01_stereo_51", out, "camera:\n  height_m: 1.65\n  stereo: false\n")
    assert result.returncode == 2
    assert "1 of 50 frame pairs held a ground plane" in result.stderr and "kitti01_stereo_51" in result.stderr
    assert not (out / "metrics.json").exists() or json.loads((out / "metrics.json").read_text())["status"] != "complete"


def test_orb_mode_tracks(kitti07):
    dataset, K, _ = kitti07
    tracker = FeatureTracker(K, TrackerOptions(mode="orb"))
    frames = [frame.image() for _, frame in zip(range(5), dataset.stream())]
    observations = [tracker.step(image) for image in frames]
    carried = [len(set(a) & set(b)) for a, b in zip(observations[:-1], observations[1:])]
    assert min(carried) > 200


def test_kitti_images_loader_errors(tmp_path):
    (tmp_path / "sequences" / "05" / "image_0").mkdir(parents=True)
    with pytest.raises(InputError, match="no .png"):
        open_dataset(tmp_path)
