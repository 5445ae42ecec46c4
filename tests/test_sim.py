"""The built-in simulator: deterministic, IMU consistent with the trajectory, and the demo
maps it end to end (loop closed, ATE < 0.10 m, the first poses of its moving start within 0.1 m),
and a second drive localises in the demo's map and merges with it."""

import hashlib
import json

import gtsam
import numpy as np
import pytest

from slam_app.config import DatasetConfig
from slam_app.datasets import open_dataset
from slam_app.sim.sensors import ImuModel, simulate_imu
from slam_app.sim.sequence import SimConfig, cached_sequence, generate
from slam_app.sim.world import RoadLoop, StadiumRoad
from slam_app.trajectory import read_tum
from tests.helpers import edge_chi2, run_cli


def _digest(folder):
    h = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        h.update(path.relative_to(folder).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()


@pytest.mark.sim
def test_same_seed_same_data_other_seed_other_data(tmp_path):
    a = generate(SimConfig(seed=3, duration_s=1.0), tmp_path / "a")
    b = generate(SimConfig(seed=3, duration_s=1.0), tmp_path / "b")
    c = generate(SimConfig(seed=4, duration_s=1.0), tmp_path / "c")
    assert _digest(a) == _digest(b) != _digest(c)


@pytest.mark.sim
def test_simulated_scans_load_with_point_times_and_ground_truth(tmp_path):
    folder = generate(SimConfig(duration_s=1.0), tmp_path / "s")
    dataset = open_dataset(folder / "lidar")
    assert dataset.name == "scans" and dataset.lidar_count() == 10
    scan = next(dataset.stream())
    assert scan.times is not None and 0 <= scan.times.min() and scan.times.max() < 0.1
    assert len(scan.points) > 20000
    np.testing.assert_allclose(dataset.ground_truth.poses[0], np.eye(4), atol=1e-12)
    assert open_dataset(folder).name == "sim"  # lidar + IMU together
    euroc = open_dataset(folder, DatasetConfig(name="euroc"))
    assert euroc.name == "euroc" and len(euroc.imu) == 201
    meta = json.loads((folder / "sim.json").read_text())
    assert meta["scans"] == 10


def _integrate_windows(imu: dict, road: RoadLoop, with_bias: bool) -> np.ndarray:
    """gtsam preintegration over 1 s windows from the true state; position error (m)."""
    params = gtsam.PreintegrationParams.MakeSharedU(9.81)
    params.setAccelerometerCovariance(np.eye(3) * 1e-6)
    params.setGyroscopeCovariance(np.eye(3) * 1e-8)
    params.setIntegrationCovariance(np.eye(3) * 1e-8)
    errors = []
    dt = imu["stamps"][1] - imu["stamps"][0]
    for start in range(0, len(imu["stamps"]) - 201, 400):
        k0 = start
        bias = gtsam.imuBias.ConstantBias(imu["bias_accel"][k0], imu["bias_gyro"][k0]) if with_bias else \
            gtsam.imuBias.ConstantBias()
        pim = gtsam.PreintegratedImuMeasurements(params, bias)
        for k in range(k0, k0 + 200):
            pim.integrateMeasurement(imu["accel"][k], imu["gyro"][k], dt)
        t0, t1 = imu["stamps"][k0], imu["stamps"][k0 + 200]
        state = gtsam.NavState(gtsam.Pose3(road.T_world_body(t0)[0]), road.velocity(t0))
        predicted = pim.predict(state, bias)
        errors.append(np.linalg.norm(predicted.pose().translation() - road.position(t1)))
    return np.asarray(errors)


def test_the_towns_sequences_keep_their_keys():
    """The cache and every recorded figure name the town's drives by these keys: a new road,
    tunnel or sensor option must leave them as they are."""
    assert SimConfig().key() == "88d621606a5e41d4"
    assert SimConfig(duration_s=30.0).key() == "d97a7540863908a0"
    assert SimConfig(duration_s=30.0, lidar_blackout_s=(15.0, 18.0)).key() != SimConfig(duration_s=30.0).key()


def test_the_stadium_road_is_closed_at_constant_speed_and_its_derivatives_are_exact():
    """Straights and half circles: the velocity and acceleration the IMU is made from are the
    position's derivatives (the acceleration jumps where a straight meets a half circle)."""
    road = StadiumRoad(start_s=-3.0)
    t = np.linspace(0.0, road.period_s, 20001)
    position, velocity = road.position(t), road.velocity(t)
    np.testing.assert_allclose(position[0], position[-1], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(velocity, axis=1), road.speed_mps, rtol=1e-12)
    dt = t[1] - t[0]
    # central differences, exact but beside the four joins (where the curvature jumps)
    np.testing.assert_allclose(np.gradient(position, dt, axis=0)[1:-1], velocity[1:-1], atol=2e-3)
    assert (np.linalg.norm(np.gradient(position, dt, axis=0) - velocity, axis=1)[1:-1] < 1e-5).mean() > 0.999
    acceleration = np.gradient(velocity, dt, axis=0)[1:-1]
    assert (np.linalg.norm(acceleration - road.acceleration(t)[1:-1], axis=1) < 1e-3).mean() > 0.999
    lateral = np.linalg.norm(road.acceleration(t), axis=1)
    assert set(np.round(lateral, 9)) == {0.0, round(road.speed_mps**2 / road.radius_m, 9)}


@pytest.mark.parametrize("road", [RoadLoop(), StadiumRoad()], ids=["town", "stadium"])
def test_imu_integrates_to_the_true_trajectory(road):
    model = ImuModel()
    clean = simulate_imu(road, np.eye(3), 40.0, model, np.random.default_rng(0), noise=False)
    assert np.max(_integrate_windows(clean, road, with_bias=False)) < 5e-3  # only discretisation error
    noisy = simulate_imu(road, np.eye(3), 40.0, model, np.random.default_rng(0), noise=True)
    errors = _integrate_windows(noisy, road, with_bias=True)
    # white accel noise over 1 s: sigma_p = density * T^1.5 / sqrt(3) ~ 1.2 mm; gyro noise adds tilt
    assert np.median(errors) < 0.01
    # at rest the accelerometer reads +g up (specific force)
    np.testing.assert_allclose(np.mean(clean["accel"][:, 2]), 9.81, atol=0.05)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """`slam-app demo` once per module: its run directory, command result and sequence cache."""
    root = tmp_path_factory.mktemp("demo")
    result = run_cli("demo", "--no-view", "--out", root / "demo", "--cache-dir", root / "cache", timeout=900)
    assert result.returncode == 0, result.stderr
    return root / "demo", result, root / "cache"


@pytest.mark.slow
@pytest.mark.sim
def test_demo_closes_the_loop_under_ten_centimetres(demo):
    out, result, _ = demo
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "complete"
    assert metrics["loops"]["accepted"] >= 1
    assert metrics["evaluation"]["ate"]["rmse"] < 0.10
    assert metrics["evaluation"]["ate"]["rmse"] < metrics["evaluation_odometry"]["ate"]["rmse"]
    assert (out / "groundtruth_tum.txt").is_file() and (out / "trajectory_tum.txt").is_file()
    assert "loops:" in result.stdout and "ATE" in result.stdout
    # the drive starts at speed: its first poses, unaligned (both start at the first scan's frame)
    trajectory, truth = read_tum(out / "trajectory_tum.txt"), read_tum(out / "groundtruth_tum.txt")
    np.testing.assert_allclose(trajectory.stamps[:10], truth.stamps[:10], rtol=0, atol=1e-9)
    first = np.linalg.norm(trajectory.poses[:10, :3, 3] - truth.poses[:10, :3, 3], axis=1)
    assert first.max() < 0.1, first
    # the edges' information never claims more than their errors against the truth (6 if
    # exact; 95 % trimmed mean). LOAM on the simulator's exact planes is far better than on real
    # scans: its odometry edges measure 0.09 here and 6.2 on kitti_hdl64_101 (test_mapping.py),
    # where the information is calibrated
    graph = json.loads((out / "graph.json").read_text())
    for kind in ("odometry", "loop"):
        chi2 = np.sort(edge_chi2(graph, truth, kind))
        trimmed = chi2[: int(round(0.95 * len(chi2)))].mean()
        assert (1.0 if kind == "loop" else 0.0) <= trimmed <= 12.0, (kind, trimmed)  # loops measure 1.5


@pytest.mark.slow
@pytest.mark.sim
def test_a_second_drive_localises_in_the_demo_map_and_merges_with_it(demo, tmp_path):
    """A second drive of the town (another noise seed, half a lap on, the other way round):
    found with --global and within 0.10 m RMSE of the exact truth in the demo map's frame (no
    alignment); merged with the demo run, the first session's frame is kept and inter-session
    edges join the two."""
    map_run, _, cache = demo
    first = SimConfig()
    second = SimConfig(seed=1, world_seed=0, duration_s=8.0, road=RoadLoop(start_s=40.0, direction=-1))
    drive_2 = cached_sequence(second, cache)
    out = tmp_path / "loc"
    result = run_cli("localize", map_run, drive_2, "--out", out, "--global")
    assert result.returncode == 0, result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["localization"]["scans_until_localised"] <= 5
    localised = read_tum(out / "trajectory_tum.txt")
    T_world_map = first.road.T_world_body(np.array([0.0]))[0] @ first.T_body_lidar()
    truth = np.linalg.inv(T_world_map) @ second.road.T_world_body(localised.stamps) @ second.T_body_lidar()
    errors = np.linalg.norm(truth[:, :3, 3] - localised.poses[:, :3, 3], axis=1)
    assert len(errors) >= 70 and np.sqrt(np.mean(errors**2)) <= 0.10, np.sqrt(np.mean(errors**2))
    # merge: drive 2 mapped on its own, then joined to the demo run in the demo's frame
    map_2, merged = tmp_path / "map_2", tmp_path / "merged"
    assert run_cli("map", drive_2, "--out", map_2).returncode == 0
    result = run_cli("merge", map_run, map_2, "--out", merged)
    assert result.returncode == 0, result.stderr
    graph = json.loads((merged / "graph.json").read_text())
    assert sum(e["kind"] == "inter_session" and e["accepted"] for e in graph["edges"]) >= 5
    own_first = json.loads((map_run / "keyframes" / "index.json").read_text())["keyframes"][0]["T_world_lidar"]
    np.testing.assert_allclose(graph["nodes"][0]["T_world_node"], own_first, atol=1e-6)
    b = read_tum(merged / "trajectory_session_b_tum.txt")
    truth_b = np.linalg.inv(T_world_map) @ second.road.T_world_body(b.stamps) @ second.T_body_lidar()
    assert np.sqrt(np.mean(np.sum((truth_b[:, :3, 3] - b.poses[:, :3, 3]) ** 2, axis=1))) <= 0.10


@pytest.mark.sim
def test_stereo_observations_triangulate_to_the_landmarks(tmp_path):
    """Noise-free projections, triangulated with the true pose and the written calibration,
    give back the true landmark positions."""
    import yaml

    from slam_app.sim.sensors import StereoModel

    config = SimConfig(duration_s=2.0, stereo=StereoModel(pixel_noise=0.0))
    folder = generate(config, tmp_path / "s")
    calib = yaml.safe_load((folder / "cam" / "calibration.yaml").read_text())
    fx, fy, cx, cy = calib["intrinsics"]
    T_body_cam0 = np.array(calib["T_body_cam0"])
    obs = np.loadtxt(folder / "cam" / "observations.csv", delimiter=",", comments="#", ndmin=2)
    landmarks = np.loadtxt(folder / "cam" / "landmarks.csv", delimiter=",", comments="#", ndmin=2)
    assert len(obs) > 100 and len(np.unique(obs[:, 0])) == 20
    road = config.road
    errors = []
    for _frame, stamp, lid, u0, v0, u1, v1 in obs:
        depth = fx * calib["baseline_m"] / (u0 - u1)
        p_cam = np.array([(u0 - cx) / fx * depth, (v0 - cy) / fy * depth, depth])
        T = road.T_world_body(stamp)[0] @ T_body_cam0
        errors.append(np.linalg.norm(T[:3, :3] @ p_cam + T[:3, 3] - landmarks[int(lid), 1:]))
        assert abs(v0 - v1) < 1e-6  # rectified: same row
    assert np.max(errors) < 1e-3


def test_the_rosette_pattern_stays_in_its_view_and_never_repeats():
    from slam_app.sim.sensors import LidarModel, rosette_directions

    model = LidarModel(pattern="rosette")
    first, times = rosette_directions(model, 0.0)
    second, _ = rosette_directions(model, 0.1)
    assert first.shape == (model.rosette_points, 1, 3) and np.all(np.diff(times) > 0) and times[-1] < 0.1
    np.testing.assert_allclose(np.linalg.norm(first, axis=-1), 1.0)
    azimuth = np.degrees(np.arctan2(first[:, 0, 1], first[:, 0, 0]))
    elevation = np.degrees(np.arcsin(first[:, 0, 2]))
    assert np.abs(azimuth).max() <= model.fov_deg / 2 + 1e-9 and np.abs(elevation).max() <= model.fov_deg / 2 + 1e-9
    assert np.abs(azimuth).max() > 0.95 * model.fov_deg / 2  # the petals reach the edge of the view
    assert np.min(np.linalg.norm(first[:, 0] - second[:, 0], axis=1)) > 1e-6  # the next scan draws elsewhere


@pytest.mark.sim
def test_a_rosette_sequence_profiles_as_a_non_repetitive_sensor(tmp_path):
    from slam_app.config import SlamConfig
    from slam_app.pipelines.profile import profile_config
    from slam_app.sim.sensors import LidarModel

    folder = generate(SimConfig(duration_s=1.0, lidar=LidarModel(pattern="rosette")), tmp_path / "seq")
    profiled = profile_config(open_dataset(folder / "lidar"), SlamConfig())
    assert profiled.profile.pattern == "non_repetitive" and not profiled.profile.all_around
    assert profiled.config.lidar.odometry == "loam" and profiled.profile.per_point_times
    assert profiled.config.lidar.loam.sensor == "livox"  # kNN features: no rings


@pytest.mark.sim
def test_a_process_asking_for_a_sequence_being_written_waits_for_it(tmp_path):
    """While one process holds the cache's lock (writing the sequence), another asking for the
    same sequence waits and then reads it, without simulating it a second time."""
    import fcntl
    import subprocess
    import sys
    import time

    config = SimConfig(duration_s=0.3)
    folder = tmp_path / "cache" / config.key()
    folder.parent.mkdir()
    child = subprocess.Popen(
        [sys.executable, "-c",
         "from pathlib import Path; from slam_app.sim.sequence import SimConfig, cached_sequence\n"
         "scans = []\nprint('ready', flush=True)\n"
         f"out = cached_sequence(SimConfig(duration_s=0.3), Path({str(folder.parent)!r}),\n"
         "                      lambda i, n: scans.append(i))\n"
         "print(out, len(scans))"], stdout=subprocess.PIPE, text=True)
    with open(folder.with_name(f".{folder.name}.lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        assert child.stdout.readline().strip() == "ready"
        time.sleep(1.0)  # the child is at the lock by now; without it, it would be simulating
        assert child.poll() is None  # still waiting
        generate(config, folder)
    out, simulated = child.communicate(timeout=60)[0].split()
    assert child.returncode == 0 and out == str(folder) and simulated == "0"
