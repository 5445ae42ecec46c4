"""A stereo camera in the lidar pose graph: the manifest's camera stream, the camera's motion as
edges between keyframes (exact on noise-free tracks, its information moved between frames
without changing what it says), and on the real KITTI 00 drive: lidar, IMU and stereo in one
graph, the camera edges consistent with the lidar's by their own covariances."""

from __future__ import annotations

import json
from pathlib import Path

import gtsam
import numpy as np
import pytest
import yaml
from gtsam.symbol_shorthand import X
from scipy.spatial.transform import Rotation

from slam_app.config import DatasetConfig
from slam_app.datasets.manifest import ManifestDataset
from slam_app.datasets.tracks import StereoTrackRecording
from slam_app.errors import InputError
from slam_app.evaluation import ate
from slam_app.lidar.information import registration_information, with_direction_scaled, with_translation_along
from slam_app.trajectory import Trajectory, read_tum
from slam_app.types import StereoCalibration
from slam_app.vio.camera_edges import CameraMotion, camera_motion
from slam_app.vio.stereo_smoother import smooth_stereo
from tests.helpers import example_manifest, map_with_config, run_cli, scan_room, write_manifest, write_pcd

CALIBRATION = StereoCalibration(700.0, 700.0, 0.0, 600.0, 180.0, 0.54)
PERIOD_S = 0.1


def _T_world_cam(k: int) -> np.ndarray:
    """A camera driving forward (its z) at 10 m/s, turning slowly and pitching a little."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("yx", [0.01 * k, 0.002 * k]).as_matrix()
    T[:3, 3] = [0.05 * k, 0.01 * k, 1.0 * k]
    return T


def _tracks(frames: int = 12, seed: int = 3) -> StereoTrackRecording:
    """Noise-free rectified stereo observations (u_left, u_right, v) of fixed landmarks."""
    rng = np.random.default_rng(seed)
    landmarks = np.column_stack([rng.uniform(-20, 20, 600), rng.uniform(-4, 3, 600), rng.uniform(18, 70, 600)])
    c = CALIBRATION
    out = []
    for k in range(frames):
        T = np.linalg.inv(_T_world_cam(k))
        p = landmarks @ T[:3, :3].T + T[:3, 3]
        u_left, u_right, v = c.fx * p[:, 0] / p[:, 2] + c.cx, c.fx * (p[:, 0] - c.baseline) / p[:, 2] + c.cx, \
            c.fy * p[:, 1] / p[:, 2] + c.cy
        seen = (p[:, 2] > 1) & (u_right > 0) & (u_left < 1242) & (v > 0) & (v < 375)
        out.append((k, {int(i): (float(u_left[i]), float(u_right[i]), float(v[i])) for i in np.flatnonzero(seen)}))
    return StereoTrackRecording(c, out)


def _T_lidar_cam() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [-90.0, 1.5, -90.0], degrees=True).as_matrix()
    T[:3, 3] = [0.27, -0.08, -0.4]
    return T


@pytest.fixture(scope="module")
def smoothed():
    recording = _tracks()
    stamps = PERIOD_S * np.arange(len(recording.frames))
    return smooth_stereo(recording, stamps, list(range(len(recording.frames))), None, None, None)


def test_camera_edges_are_the_lidars_true_motion_on_noise_free_tracks(smoothed):
    T_lidar_cam = _T_lidar_cam()
    motion = camera_motion(smoothed.estimator, T_lidar_cam, stamp_tolerance_s=0.005, max_span_s=0.35)
    for a, b in ((0, 1), (4, 7), (10, 11)):
        T_a_b, information = motion.edge(a * PERIOD_S + 0.003, b * PERIOD_S - 0.002)
        T_cam = np.linalg.inv(_T_world_cam(a)) @ _T_world_cam(b)
        np.testing.assert_allclose(T_a_b, T_lidar_cam @ T_cam @ np.linalg.inv(T_lidar_cam), atol=1e-4)
        assert np.linalg.eigvalsh(information).min() > 0
    assert motion.edge(0.0, 0.4) is None  # 0.4 s apart: past max_span_s
    assert motion.edge(0.0, 0.15) is None  # no camera frame within 5 ms of 0.15 s
    assert motion.edge(0.3, 0.2) is None  # backwards


def test_where_the_tracks_are_lost_each_stretch_gets_its_own_vo_and_no_edge_spans_the_break():
    """Frames 6-11 see the same landmarks under new ids (the tracks were lost at frame 6): two
    stretches, each exact within itself, and no camera edge across the break."""
    from slam_app.datasets.tracks import StereoTrackStream
    from slam_app.vio.camera_edges import stereo_camera_motion

    recording = _tracks()
    renamed = [(k, {(i + 10_000 if k >= 6 else i): obs for i, obs in frame.items()}) for k, frame in recording.frames]
    tracks = StereoTrackStream(StereoTrackRecording(recording.calibration, renamed), PERIOD_S * np.arange(12),
                               np.eye(4), 1.0, "tracks.txt")
    made = stereo_camera_motion(tracks, np.eye(4), 0.0, 1.1, 0.005, 10.0)
    assert [(segment["first_s"], segment["frames"]) for segment in made.summary["segments"]] == \
        [(0.0, 6), (pytest.approx(0.6), 6)]
    assert made.motion.edge(0.5, 0.6) is None and made.motion.edge(0.2, 0.9) is None
    for a, b in ((1, 4), (6, 9)):
        T_a_b, _ = made.motion.edge(a * PERIOD_S, b * PERIOD_S)
        np.testing.assert_allclose(T_a_b, np.linalg.inv(_T_world_cam(a)) @ _T_world_cam(b), atol=1e-4)


def test_composed_steps_have_the_covariance_of_a_chain_of_independent_steps():
    """Over several steps the edge's covariance is what gtsam's marginals give for a chain of
    between factors with the steps' covariances (exact at the estimate for such a chain)."""
    rng = np.random.default_rng(1)
    steps, covariances = [], []
    for _ in range(4):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.1, size=3)).as_matrix()
        T[:3, 3] = rng.normal(size=3)
        A = rng.normal(size=(6, 6))
        steps.append(T)
        covariances.append(1e-4 * (A @ A.T + np.eye(6)))
    motion = CameraMotion(np.arange(5.0), np.stack(steps), np.stack(covariances), 0.01, 10.0)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))
    T_world = np.eye(4)
    values.insert(X(0), gtsam.Pose3(T_world))
    for k, (T, covariance) in enumerate(zip(steps, covariances)):
        noise = gtsam.noiseModel.Gaussian.Covariance(covariance)
        graph.add(gtsam.BetweenFactorPose3(X(k), X(k + 1), gtsam.Pose3(T), noise))
        T_world = T_world @ T
        values.insert(X(k + 1), gtsam.Pose3(T_world))
    T_1_4, information = motion.edge(1.0, 4.0)
    np.testing.assert_allclose(T_1_4, steps[1] @ steps[2] @ steps[3], atol=1e-12)
    joint = gtsam.Marginals(graph, values).jointMarginalCovariance(gtsam.KeyVector([X(1), X(4)]))
    A = np.hstack([-gtsam.Pose3(T_1_4).inverse().AdjointMap(), np.eye(6)])
    blocks = np.block([[joint.at(X(1), X(1)), joint.at(X(1), X(4))], [joint.at(X(4), X(1)), joint.at(X(4), X(4))]])
    np.testing.assert_allclose(np.linalg.inv(information), A @ blocks @ A.T, rtol=1e-6, atol=1e-12)


def test_the_information_says_the_same_in_either_frame(smoothed):
    """A motion error has the same Mahalanobis length whether written in the camera's tangent or,
    moved by the adjoint, in the lidar's: the information is transported, not re-estimated."""
    T_lidar_cam = _T_lidar_cam()
    in_camera = camera_motion(smoothed.estimator, np.eye(4), 0.005, 0.35)
    in_lidar = camera_motion(smoothed.estimator, T_lidar_cam, 0.005, 0.35)
    adjoint = gtsam.Pose3(T_lidar_cam).AdjointMap()
    rng = np.random.default_rng(0)
    _, information_camera = in_camera.edge(0.5, 0.7)
    _, information_lidar = in_lidar.edge(0.5, 0.7)
    for xi_camera in rng.normal(scale=1e-3, size=(5, 6)):
        xi_lidar = adjoint @ xi_camera
        assert xi_lidar @ information_lidar @ xi_lidar == pytest.approx(xi_camera @ information_camera @ xi_camera,
                                                                          rel=1e-6)


def test_the_first_frames_tracks_join_the_smart_factors(smoothed):
    """Keyframe 0's observations are in the smoother's vision factors, not only its prior (they
    were dropped before: the first step hung on a weak pose prior)."""
    graph = smoothed.estimator.final_graph
    vision = [graph.at(i) for i in range(graph.size()) if graph.exists(i)
              and not isinstance(graph.at(i), gtsam.PriorFactorPose3)]
    assert sum(X(0) in factor.keys() for factor in vision) > 100


def _box(half_x: float, half_y: float, height: float, walls_at_ends: bool, step: float = 0.2) -> np.ndarray:
    """Points on a box's floor, ceiling and side walls (and its end walls), x along its length."""
    x = np.arange(-half_x, half_x, step)
    y = np.arange(-half_y, half_y, step)
    z = np.arange(0.0, height, step)
    sides = [np.column_stack([a.ravel(), np.full(a.size, w), b.ravel()]) for w in (-half_y, half_y)
             for a, b in [np.meshgrid(x, z)]]
    flats = [np.column_stack([a.ravel(), b.ravel(), np.full(a.size, h)]) for h in (0.0, height)
             for a, b in [np.meshgrid(x, y)]]
    ends = [np.column_stack([np.full(a.size, w), a.ravel(), b.ravel()]) for w in (-half_x, half_x)
            for a, b in [np.meshgrid(y, z)]] if walls_at_ends else []
    return np.vstack(sides + flats + ends)


def test_a_corridor_holds_no_translation_along_its_axis():
    """The point-to-plane hold the back-end uses to find weak lidar steps: in a featureless
    corridor the worst-held direction is its axis and it is held far less than in a room."""
    from slam_app.lidar.last_scan import LastScan

    T_step = np.eye(4)
    T_step[:3, 3] = [0.3, 0.0, 0.0]
    corridor, room = _box(30.0, 2.0, 3.0, False), _box(6.0, 2.0, 3.0, True)
    held = {}
    for name, points in (("corridor", corridor), ("room", room)):
        moved = points - T_step[:3, 3]  # the same surfaces seen from 0.3 m further on
        held[name] = LastScan(points, np.eye(4)).hold(moved, T_step, 0.5)
    strength, direction = held["corridor"]
    assert abs(direction[0]) > 0.99
    assert strength < 0.05 * held["room"][0]


def test_an_edge_keeps_a_share_of_what_it_says_along_a_direction_and_all_it_weighs_apart_from_it():
    """A degenerate step's odometry information: along the direction it keeps ``share``; a
    motion the information weighs independently of that direction keeps all of it; at share 0
    an error along the direction costs nothing and pulls on nothing else."""
    rng = np.random.default_rng(5)
    points = np.column_stack([rng.uniform(5, 30, 500), rng.uniform(-10, 4, 500), rng.uniform(-2, 3, 500)])
    information = registration_information(points, points, np.eye(4), 1.0).information
    direction = np.array([0.9, 0.3, 0.1])
    e = np.concatenate([np.zeros(3), direction / np.linalg.norm(direction)])
    for share in (0.0, 1e-4, 0.3):
        scaled = with_direction_scaled(information, direction, share)
        assert e @ scaled @ e == pytest.approx(share * (e @ information @ e), rel=1e-9, abs=1e-6)
        v = rng.normal(size=6)
        v -= (v @ information @ e) / (e @ information @ e) * e  # weighed apart from e
        np.testing.assert_allclose(scaled @ v, information @ v, rtol=1e-9, atol=1e-6)
        assert np.linalg.eigvalsh(scaled).min() > -1e-9 * np.linalg.eigvalsh(information).max()
    np.testing.assert_allclose(with_direction_scaled(information, direction, 0.0) @ e, 0.0, atol=1e-6)


def test_a_step_takes_its_translation_along_a_direction_from_another_sensor_and_keeps_the_rest():
    rng = np.random.default_rng(6)
    T_lidar, T_camera = np.eye(4), np.eye(4)
    T_lidar[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.1, size=3)).as_matrix()
    T_lidar[:3, 3], T_camera[:3, 3] = [0.1, 0.02, 0.0], [0.8, -0.05, 0.01]
    direction = np.array([1.0, 0.1, 0.0])
    out = with_translation_along(T_lidar, T_camera, direction)
    np.testing.assert_array_equal(out[:3, :3], T_lidar[:3, :3])
    assert np.dot(out[:3, 3] - T_camera[:3, 3], direction) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(np.cross(out[:3, 3] - T_lidar[:3, 3], direction), 0.0, atol=1e-12)


def test_a_corridor_steps_odometry_edge_says_nothing_along_the_axis_in_the_edges_own_frame():
    """Four steps in a room, then two in a featureless corridor, the last keyframe turned by
    30 deg: the back-end calls that step degenerate along the corridor's axis and its odometry
    edge (tangent in the turned keyframe's frame) keeps almost nothing along the axis as seen
    from there, and all it said across it."""
    from slam_app.config import load_config
    from slam_app.core.keyframe_backend import KeyframeBackend
    from slam_app.core.keyframe_scans import KeyframeScans
    from slam_app.types import Keyframe

    config = load_config(settings={"loop.enabled": False})
    scans = KeyframeScans(newest_held=8, cached=0)  # the caller adds each keyframe's points
    backend = KeyframeBackend(config.loop, config.graph.lidar_only, scans, 0.5)
    room, corridor = _box(6.0, 2.0, 3.0, True), _box(30.0, 2.0, 3.0, False)
    for k in range(7):
        T_world_lidar = np.eye(4)
        T_world_lidar[:3, 3] = [0.3 * k, 0.0, 1.0]
        if k == 6:
            T_world_lidar[:3, :3] = Rotation.from_euler("z", 30.0, degrees=True).as_matrix()
        world = room if k < 5 else corridor
        points = (world - T_world_lidar[:3, 3]) @ T_world_lidar[:3, :3]  # in the lidar frame
        scans.add(k, points)
        backend.add_keyframe(Keyframe(k, k, 0.1 * k, T_world_lidar, None))
    assert backend.weak_lidar[6]["reason"] == "degenerate"
    information = next(e.information for e in backend.graph.edges if (e.i, e.j) == (5, 6) and e.kind == "odometry")
    R_world_6 = Rotation.from_euler("z", 30.0, degrees=True).as_matrix()
    along, across = (np.concatenate([np.zeros(3), R_world_6.T @ axis]) for axis in np.eye(3)[:2])
    assert along @ information @ along < 1e-3 * (across @ information @ across)


def test_a_lasting_change_of_surroundings_becomes_the_holds_reference_after_a_minute():
    """Four steps in a room, then a corridor for 70 s: its steps are degenerate against the room,
    until no step has held for a minute (WEAK_LIDAR_REFERENCE_AGE_S): then the corridor's own steps
    are the reference, and they hold against it (the surroundings changed for good)."""
    from slam_app.config import load_config
    from slam_app.core.keyframe_backend import WEAK_LIDAR_REFERENCE_AGE_S, KeyframeBackend
    from slam_app.core.keyframe_scans import KeyframeScans
    from slam_app.types import Keyframe

    config = load_config(settings={"loop.enabled": False})
    scans = KeyframeScans(newest_held=2, cached=0)
    backend = KeyframeBackend(config.loop, config.graph.lidar_only, scans, 0.5)
    room, corridor = _box(6.0, 2.0, 3.0, True), _box(30.0, 2.0, 3.0, False)
    stamps = np.arange(75.0)  # a keyframe a second
    for k, stamp in enumerate(stamps):
        T_world_lidar = np.eye(4)
        T_world_lidar[:3, 3] = [0.2 * k - 7.0 if k >= 5 else 0.3 * k, 0.0, 1.0]
        scans.add(k, ((room if k < 5 else corridor) - T_world_lidar[:3, 3]) @ T_world_lidar[:3, :3])
        backend.add_keyframe(Keyframe(k, k, float(stamp), T_world_lidar, None))
    degenerate = sorted(k for k, v in backend.weak_lidar.items() if v["reason"] == "degenerate")
    last_held = 4  # the room's last step
    assert degenerate and degenerate[0] <= 6
    assert max(degenerate) == last_held + WEAK_LIDAR_REFERENCE_AGE_S  # the step a minute on is held again
    assert not [k for k in backend.weak_lidar if k > max(degenerate) + 1]


def test_a_bad_simulator_stereo_file_names_it(tmp_path):
    from slam_app.datasets.tracks import read_sim_stereo

    (tmp_path / "calibration.yaml").write_text(yaml.safe_dump({"intrinsics": [458, 458, 376, 240], "baseline_m": 0.54,
                                                              "T_body_cam0": np.eye(4).tolist(), "pixel_noise": 0.5}))
    (tmp_path / "observations.csv").write_text("#frame,stamp,landmark,u0,v0,u1,v1\n0,0.0,3,1.0,2.0,nan,2.0\n")
    with pytest.raises(InputError, match="expected finite rows") as caught:
        read_sim_stereo(tmp_path)
    assert str(tmp_path / "observations.csv") in str(caught.value)
    (tmp_path / "calibration.yaml").write_text("intrinsics: [1, 2]\n")
    with pytest.raises(InputError, match="not a simulator stereo calibration"):
        read_sim_stereo(tmp_path)


@pytest.mark.sim
def test_the_simulators_stereo_observations_are_its_camera_stream(tmp_path):
    from slam_app.datasets import open_dataset
    from slam_app.sim.sensors import StereoModel
    from slam_app.sim.sequence import SimConfig, generate

    folder = generate(SimConfig(duration_s=2.0), tmp_path / "s")
    tracks = open_dataset(folder).stereo_tracks
    np.testing.assert_allclose(tracks.T_base_cam, StereoModel().T_body_cam(0))
    np.testing.assert_allclose(tracks.frame_stamps(), 0.1 * np.arange(20), atol=1e-9)
    rows = np.loadtxt(folder / "cam" / "observations.csv", delimiter=",", comments="#")
    frame, _, landmark, u0, v0, u1, _ = rows[0]
    assert dict(tracks.recording.frames)[int(frame)][int(landmark)] == pytest.approx((u0, u1, v0))
    assert sum(len(f) for _, f in tracks.recording.frames) == len(rows)


def _camera_manifest(folder: Path, **changes) -> Path:
    """A lidar folder of three scans and gtsam-format stereo tracks of 12 frames, on one clock."""
    (folder / "scans").mkdir(exist_ok=True)
    for i in range(3):
        points, _ = scan_room(beams=8, columns=180)
        write_pcd(folder / "scans" / f"{i:06d}.pcd", [("x", "<f4", points[:, 0]), ("y", "<f4", points[:, 1]),
                                                      ("z", "<f4", points[:, 2])], "binary")
    (folder / "scans" / "times.txt").write_text("".join(f"{100.0 + 0.1 * i}\n" for i in range(3)))
    recording = _tracks()
    rows = [(k, i, *obs, 0.0, 0.0, 0.0) for k, frame in recording.frames for i, obs in frame.items()]
    np.savetxt(folder / "tracks.txt", np.asarray(rows), fmt="%.6f")
    c = CALIBRATION
    (folder / "calib.txt").write_text(f"{c.fx} {c.fy} {c.skew} {c.cx} {c.cy} {c.baseline}\n")
    (folder / "times.txt").write_text("".join(f"{200.0 + 0.1 * k}\n" for k in range(12)))
    data = {"slam_app_recording": 1, "lidar": {"path": "scans", "clock_offset_s": 100.0},
            "camera": {"format": "gtsam_stereo_factors", "path": "tracks.txt", "calibration": "calib.txt",
                       "stamps": "times.txt", "clock_offset_s": 200.0},
            "T_imu_lidar": np.eye(4).tolist(), "T_imu_camera": _T_lidar_cam().tolist()}
    return write_manifest(folder, data, changes)


def test_the_camera_stream_lands_on_the_recordings_clock(tmp_path):
    dataset = ManifestDataset(_camera_manifest(tmp_path), DatasetConfig())
    tracks = dataset.stereo_tracks
    np.testing.assert_allclose(tracks.frame_stamps(), 0.1 * np.arange(12), atol=1e-9)
    np.testing.assert_allclose(tracks.T_base_cam, _T_lidar_cam())
    assert tracks.recording.calibration == CALIBRATION and tracks.sigma_px == 1.0
    assert dataset.summary()["camera_frames"] == 12


@pytest.mark.parametrize(("changes", "message"), [
    ({"camera__sigma": 2.0}, "camera.sigma: unknown key"),
    ({"camera__path": "nope.txt"}, "camera.path:"),
    ({"camera__path": "gtsam_data:nope.txt"}, "in the installed gtsam's Data folder"),
    ({"T_imu_camera": None}, "T_imu_camera: needed with a camera stream"),
    ({"lidar": None}, "a camera stream is fused with a lidar stream"),
    ({"camera__clock_offset_s": 150.0}, "do not overlap on the recording's clock"),
])
def test_a_bad_camera_stream_is_one_line_naming_the_file_and_key(tmp_path, changes, message):
    path = _camera_manifest(tmp_path, **changes)
    with pytest.raises(InputError, match=message) as caught:
        ManifestDataset(path, DatasetConfig())
    assert str(path) in str(caught.value) and "\n" not in str(caught.value)


def test_too_few_stamps_for_the_tracks_name_the_stamps_file(tmp_path):
    path = _camera_manifest(tmp_path)
    (tmp_path / "times.txt").write_text("".join(f"{200.0 + 0.1 * k}\n" for k in range(8)))
    with pytest.raises(InputError, match="8 stamps, but the tracks reach frame 11") as caught:
        ManifestDataset(path, DatasetConfig())
    assert str(tmp_path / "times.txt") in str(caught.value)


@pytest.mark.data
def test_kitti00_lidar_imu_and_stereo_map_in_one_graph(shared_data, tmp_path):
    """KITTI 00 frames 14-100 with the HDL-64, the real IMU and gtsam's stereo tracks: every
    keyframe step the camera saw gets a camera edge, and those edges agree with the lidar's
    (no reference) as their covariances say."""
    out = tmp_path / "run"
    manifest = example_manifest("kitti00_lidar_imu_stereo.yaml", shared_data, tmp_path)
    config = tmp_path / "config.yaml"
    config.write_text("graph:\n  gps_factors: false\n  camera:\n    edges: every_keyframe\n"
                      "  with_imu:\n    gravity_window_s: 5.0\nlidar:\n  sweep_times:\n    enabled: true\n")
    result = run_cli("map", manifest, "--out", out, "--start", 14, "--config", config)
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    graph = json.loads((out / "graph.json").read_text())
    keyframes = metrics["frames"]["keyframes"]
    edges = metrics["graph"]["edges"]
    camera = metrics["graph"]["camera"]
    assert edges["camera"] == len(camera["steps"]) == keyframes - 1 - len(camera["steps_missed"])
    assert edges["camera"] >= 0.9 * (keyframes - 1)
    assert metrics["graph"]["imu_factors"] > 0.8 * (keyframes - 1)
    assert metrics["camera"]["frames"] >= 80
    odometry = {(e["from"], e["to"]): e for e in graph["edges"] if e["kind"] == "odometry"}
    nees = []
    for edge in (e for e in graph["edges"] if e["kind"] == "camera"):
        lidar = odometry[(edge["from"], edge["to"])]
        xi = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(lidar["T_from_to"]) @ np.asarray(edge["T_from_to"])))
        covariance = np.linalg.inv(edge["information_rot_trans"]) + np.linalg.inv(lidar["information_rot_trans"])
        nees.append(xi @ np.linalg.solve(covariance, xi) / 6)
    assert 0.5 < np.mean(nees) < 2.0, np.mean(nees)
    camera_only = np.loadtxt(out / "camera_vo_tum.txt")
    assert camera_only.shape[0] == metrics["camera"]["keyframes"]
    # the camera edges move the ATE against the GT from the lidar's 0.14 m to 0.21 m
    # (bench/one_graph.py: the GT is 0.5-0.9 % longer than both sensors say, the camera more so)
    assert metrics["evaluation"]["ate"]["rmse"] < 0.25


@pytest.fixture(scope="module")
def blackout_sequence() -> Path:
    from slam_app.sim.sequence import SimConfig, cached_sequence

    return cached_sequence(SimConfig(duration_s=30.0, lidar_blackout_s=(15.0, 18.0)))


@pytest.mark.sim
def test_the_camera_carries_the_lidar_across_a_3_s_blackout(blackout_sequence, tmp_path):
    """The simulator's lidar stops for 3 s (no IMU used): the scan after the gap starts from the
    camera's motion, its keyframe step gets a camera edge, and the run names that step and why.
    (Without the camera the same drive falls apart there: 7.26 m ATE, bench/one_graph.py; not
    mapped here, for the suite's time.)"""
    out = tmp_path / "run"
    result = map_with_config(blackout_sequence, out, "graph:\n  imu_factors: false\nlidar:\n  imu_deskew: false\n")
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    trajectory, reference = np.loadtxt(out / "trajectory_tum.txt"), np.loadtxt(out / "groundtruth_tum.txt")
    after = int(np.searchsorted(trajectory[:, 0], 18.0 - 1e-6))
    assert trajectory[after, 0] - trajectory[after - 1, 0] == pytest.approx(3.1)
    truth = {round(t, 3): row for t, row in zip(reference[:, 0], reference)}
    true_rows = np.stack([truth[round(t, 3)] for t in trajectory[[after - 1, after], 0]])
    moved = np.linalg.norm(trajectory[after, 1:4] - trajectory[after - 1, 1:4])
    step_error = abs(moved - np.linalg.norm(true_rows[1, 1:4] - true_rows[0, 1:4]))
    weak = metrics["graph"]["weak_lidar_steps"]
    assert [v["reason"] for v in weak.values()] == ["frame gap"]
    assert metrics["odometry"]["camera_gap_guesses"] >= 1
    assert metrics["graph"]["camera"]["steps"] == [int(k) for k in weak]
    assert step_error < 0.05 and metrics["evaluation"]["ate"]["rmse"] < 0.01  # 0.0031 m (bench/one_graph.py)


@pytest.fixture(scope="module")
def tunnel_sequence() -> tuple[Path, tuple[float, float]]:
    from slam_app.sim.sequence import cached_sequence, tunnel_drive

    config, (entry_s, exit_s) = tunnel_drive(tunnel_m=100.0, before_s=10.0, after_s=3.0)
    return cached_sequence(config), (entry_s, exit_s)


#: the other sensor, the config that maps with it and the lidar, and the keyframes' error bound
#: over the 100 m tunnel (measured 0.069 m with the IMU; the 170 m tunnel of bench/one_graph.py:
#: camera 0.024 m, IMU 0.181 m, the lidar alone 42.8 m)
TUNNEL_SENSORS = {
    "camera": ("graph:\n  imu_factors: false\nlidar:\n  imu_deskew: false\n", 0.1),
    "imu": ("graph:\n  camera_factors: false\nlidar:\n  imu_deskew: false\n", 0.15),
}


@pytest.mark.sim
@pytest.mark.parametrize("sensor", sorted(TUNNEL_SENSORS))
def test_in_a_featureless_tunnel_another_sensor_carries_the_axis_the_lidar_cannot_hold(tunnel_sequence, sensor,
                                                                                       tmp_path):
    """The simulator's straight 100 m tunnel, mapped with the lidar and the camera or the IMU:
    the run finds the keyframe steps in it degenerate along the direction of travel, makes every
    scan there a keyframe, takes the motion along the axis from the other sensor, closes no loop
    from or to them, and keeps the keyframes there near the truth."""
    settings, bound_m = TUNNEL_SENSORS[sensor]
    folder, (entry_s, exit_s) = tunnel_sequence
    out = tmp_path / "run"
    result = map_with_config(folder, out, settings)
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    graph = json.loads((out / "graph.json").read_text())
    reference = read_tum(out / "groundtruth_tum.txt")
    stamp = {node["id"]: node["stamp"] for node in graph["nodes"]}

    def truth(k: int) -> np.ndarray:
        return reference.poses[int(np.argmin(np.abs(reference.stamps - stamp[k])))]

    weak = {int(k): v for k, v in metrics["graph"]["weak_lidar_steps"].items()}
    degenerate = sorted(k for k, v in weak.items() if v["reason"] == "degenerate")
    # 40 m in, the portal behind has left the lidar's view (it finds the steps weak from 22 m);
    # they hold again 16 m before the exit
    inside = [k for k in stamp if entry_s + 5.0 <= stamp[k] <= exit_s - 2.0]
    assert all(entry_s <= stamp[k] <= exit_s + 1.0 for k in weak)
    assert inside and set(inside) <= set(degenerate)
    for k in degenerate:  # the direction it reports is the tunnel's axis, the way it drives
        travel = (np.linalg.inv(truth(k - 1)) @ truth(k))[:3, 3]
        assert abs(np.dot(weak[k]["direction"], travel)) / np.linalg.norm(travel) > np.cos(np.radians(10.0))
        assert weak[k]["along_from"] == sensor
        if k - 1 in degenerate:  # after a degenerate step every scan is a keyframe
            assert stamp[k] - stamp[k - 1] == pytest.approx(0.1, abs=1e-6)
    assert metrics["odometry"]["degenerate_guesses"] >= len(degenerate) - 1
    assert metrics["graph"]["lidar_hold"]["degenerate"] == len(degenerate)
    if sensor == "camera":
        assert set(degenerate) <= set(metrics["graph"]["camera"]["steps"])
    assert not any(e["kind"] == "loop" and ({e["from"], e["to"]} & set(degenerate)) for e in graph["edges"])
    keyframes = Trajectory(np.array(list(stamp.values())), np.array([node["T_world_node"] for node in graph["nodes"]]))
    result = ate(keyframes, reference, "se3")
    in_tunnel = (keyframes.stamps >= entry_s) & (keyframes.stamps <= exit_s)
    assert np.sqrt(np.mean(result.errors[in_tunnel] ** 2)) < bound_m
