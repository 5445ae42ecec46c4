"""The SLAM core and the pieces under it, on exact synthetic input (no data files): the core
tracks a sensor moving through a box room without touching the file system, keyframes follow
their thresholds, scans are checked at the boundary, configs name moved keys, stamps associate."""

import os

import numpy as np
import pytest

from slam_app.config import SlamConfig, dump_config, load_config
from slam_app.core.slam import LidarSlam
from slam_app.datasets.pointcloud_io import RawCloud
from slam_app.datasets.scan_checks import make_scan
from slam_app.errors import InputError, ScanError
from slam_app.evaluation import associate
from slam_app.imu.samples import ImuSamples
from slam_app.lidar.keyframes import KeyframeSelector
from slam_app.types import ImuBatch, LidarScan

ROOM = np.array([6.0, 4.0, 1.5])  # half extents (m) of the box room the sensor drives through


def _room_surface(n: int = 30000, seed: int = 0) -> np.ndarray:
    """Points spread over the room's six faces (seeded), in the world frame."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-ROOM, ROOM, size=(n, 3))
    axis = rng.integers(0, 3, n)
    points[np.arange(n), axis] = np.where(rng.random(n) < 0.5, -1.0, 1.0) * ROOM[axis]
    return points


WORLD = _room_surface()


def _pose(x: float, yaw_deg: float = 0.0) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[0, 3] = x
    return T


def _room_scan(index: int, T_world_lidar: np.ndarray) -> LidarScan:
    """The room's surface points seen from ``T_world_lidar``, in the lidar frame (a rigid copy
    of one fixed point set: registration can be exact)."""
    points = (WORLD - T_world_lidar[:3, 3]) @ T_world_lidar[:3, :3]
    return LidarScan(index=index, stamp=0.1 * index, points=points, source=f"room[{index}]")


def test_the_core_tracks_a_known_motion_without_touching_files(tmp_path):
    config = SlamConfig()
    config.lidar.max_range = 20.0
    config.keyframes.distance_m = 0.5
    config.loop.enabled = False
    truth = [_pose(0.1 * k, 0.5 * k) for k in range(20)]  # 0.1 m and 0.5 deg per scan
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        slam = LidarSlam(config)
        steps = [slam.process(_room_scan(k, T)) for k, T in enumerate(truth)]
        result = slam.finish()
    finally:
        os.chdir(cwd)
    assert list(tmp_path.iterdir()) == []  # no file written, read or created
    assert [s.scan_index for s in steps] == list(range(20))
    keyframes = [s.keyframe for s in steps if s.keyframe is not None]
    assert [k.id for k in keyframes] == list(range(len(keyframes))) and 3 <= len(keyframes) <= 5
    assert all(s.loops == [] for s in steps)
    errors = [np.linalg.norm(T[:3, 3] - T_true[:3, 3]) for T, T_true in zip(result.trajectory.poses, truth)]
    assert max(errors) < 0.005  # a rigid copy of the same points: millimetres over 1.9 m
    assert len(result.keyframe_poses) == len(keyframes) and result.graph is not None
    assert slam.summary()["graph"]["edges"] == {"odometry": len(keyframes) - 1}


@pytest.mark.parametrize("odometry", ["kiss", "loam", "genz"])
def test_a_checkpointed_core_goes_on_exactly_as_the_uninterrupted_one(odometry):
    from slam_app.core import checkpoint

    config = SlamConfig()
    config.lidar.max_range = 20.0
    config.lidar.odometry = odometry
    config.keyframes.distance_m = 0.3
    truth = [_pose(0.1 * k, 0.5 * k) for k in range(24)]
    scans = [_room_scan(k, T) for k, T in enumerate(truth)]
    straight = LidarSlam(config)
    for scan in scans[:12]:
        straight.process(scan)
    stored = {k.id: straight.keyframe_points(k.id).astype(np.float32) for k in straight.keyframes}  # the run's files
    data = checkpoint.dumps(straight, {"scans_seen": 12})
    resumed, progress = checkpoint.loads(data, stored.__getitem__)
    assert progress == {"scans_seen": 12} and len(resumed.keyframes) == len(straight.keyframes) >= 3
    assert resumed.backend.keyframes[0] is resumed.keyframes[0]  # one object per keyframe, as before
    for scan in scans[12:]:
        a, b = straight.process(scan), resumed.process(scan)
        np.testing.assert_array_equal(a.T_world_lidar, b.T_world_lidar)  # registration state exact
        assert (a.keyframe is None) == (b.keyframe is None)
    first, second = straight.finish(), resumed.finish()
    np.testing.assert_allclose(second.trajectory.poses, first.trajectory.poses, rtol=0, atol=1e-12)
    assert straight.summary() == resumed.summary()
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        checkpoint.loads(data[: len(data) // 2], stored.__getitem__)


def test_a_core_that_reads_its_keyframe_scans_back_maps_as_one_that_holds_them_all():
    """With ``read_keyframe_scans_back`` the core keeps only the newest scans (a checkpoint
    refers to them by id) and reads the others back: the same poses, map scans and descriptors."""
    from slam_app.core import checkpoint

    config = SlamConfig()
    config.lidar.max_range = 20.0
    config.keyframes.distance_m = 0.3
    scans = [_room_scan(k, _pose(0.1 * k, 0.5 * k)) for k in range(24)]
    held, stored = LidarSlam(config), {}
    reading = LidarSlam(config)
    reading.read_keyframe_scans_back(lambda k: stored[k])
    for scan in scans[:12]:
        a, b = held.process(scan), reading.process(scan)
        if b.keyframe is not None:
            stored[b.keyframe.id] = b.keyframe.points.astype(np.float32)  # as the run directory writes it
    assert reading.scans.in_ram() == config.loop.submap_keyframes + 1 < len(reading.keyframes)
    resumed, _ = checkpoint.loads(checkpoint.dumps(reading, {}), stored.__getitem__)
    resumed.read_keyframe_scans_back(lambda k: stored[k])
    for scan in scans[12:]:
        a, b = held.process(scan), resumed.process(scan)
        np.testing.assert_array_equal(a.T_world_lidar, b.T_world_lidar)
        if b.keyframe is not None:
            stored[b.keyframe.id] = b.keyframe.points.astype(np.float32)
    for ours, theirs in zip(held.keyframe_scans(), resumed.keyframe_scans(), strict=True):
        np.testing.assert_array_equal(ours, theirs)
    np.testing.assert_array_equal(held.place_descriptors(), resumed.place_descriptors())
    assert resumed.scans.reads >= len(resumed.keyframes) - resumed.scans.newest_held
    np.testing.assert_allclose(held.finish().trajectory.poses, resumed.finish().trajectory.poses, rtol=0, atol=1e-12)


def test_keyframe_scans_hold_the_newest_and_cache_the_last_read():
    from slam_app.core.keyframe_scans import KeyframeScans

    scans = KeyframeScans(newest_held=2, cached=2)
    files = {k: np.full((3, 3), k, dtype=np.float32) for k in range(6)}
    for k in range(6):
        scans.add(k, files[k].astype(np.float64))
    assert scans.in_ram() == 6  # no reader: every scan stays
    with pytest.raises(KeyError, match="keyframe 9"):
        scans.points(9)
    read: list[int] = []
    scans.read_back_with(lambda k: read.append(k) or files[k])
    assert scans.in_ram() == 2 and scans.points(5)[0, 0] == 5 and read == []
    for k in (0, 1, 0, 2):  # 2 pushes out the least recently used: 1
        assert scans.points(k)[0, 0] == k
    assert read == [0, 1, 2] and scans.reads == 3
    assert scans.points(0)[0, 0] == 0 and read == [0, 1, 2]
    assert scans.points(1)[0, 0] == 1 and read == [0, 1, 2, 1]  # and pushes out 2
    assert [p[0, 0] for p in scans.each(list(range(6)))] == list(range(6))
    assert read == [0, 1, 2, 1, 2, 3] and scans.in_ram() == 4  # the map's pass fills no cache


def test_the_core_refuses_stamps_that_go_backwards():
    slam = LidarSlam(SlamConfig())
    slam.process(_room_scan(1, _pose(0.0)))
    with pytest.raises(InputError, match="timestamps go backwards"):
        slam.process(_room_scan(0, _pose(0.1)))


def test_keyframes_follow_distance_and_angle_thresholds():
    selector = KeyframeSelector(distance_m=1.0, angle_deg=10.0)
    decisions = [selector.is_keyframe(T) for T in (_pose(0.0), _pose(0.6), _pose(0.99), _pose(1.0),
                                                    _pose(1.0, 9.9), _pose(1.0, 10.1), _pose(1.5, 10.1))]
    assert decisions == [True, False, False, True, False, True, False]


def test_scan_checks_drop_non_finite_points_and_refuse_empty_scans():
    points = np.array([[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0], [4.0, 5.0, 6.0]])
    scan = make_scan(RawCloud(points, time_values=np.array([0.0, 0.05, 0.1], dtype=np.float32)), 7, 100.0, "s.pcd")
    np.testing.assert_array_equal(scan.points, points[[0, 2]])
    np.testing.assert_allclose(scan.times, [0.0, 0.1], atol=1e-7)
    assert (scan.index, scan.stamp, scan.source) == (7, 100.0, "s.pcd")
    with pytest.raises(ScanError, match="empty scan"):
        make_scan(RawCloud(np.empty((0, 3))), 0, 0.0, "e.pcd")
    with pytest.raises(ScanError, match="NaN or inf"):
        make_scan(RawCloud(np.full((4, 3), np.inf)), 0, 0.0, "n.pcd")


def test_config_names_moved_keys_and_round_trips(tmp_path):
    old = tmp_path / "old.yaml"
    old.write_text("lidar:\n  voxel_size: 0.5\n")
    with pytest.raises(InputError, match="lidar.voxel_size has moved to lidar.kiss.mapping.voxel_size"):
        load_config(old)
    (tmp_path / "graph_off.yaml").write_text("loop:\n  optimize: false\n")
    with pytest.raises(InputError, match="loop.optimize has moved to graph.enabled"):
        load_config(tmp_path / "graph_off.yaml")
    (tmp_path / "check.yaml").write_text("lidar:\n  loam:\n    self_check_jump: 2.0\n")  # three levels deep
    with pytest.raises(InputError, match="lidar.loam.self_check_jump has moved to lidar.self_check.jump"):
        load_config(tmp_path / "check.yaml")
    # an earlier run's config.yaml (localize's base) is read with its moved keys in their new place
    assert load_config(base=tmp_path / "check.yaml").lidar.self_check.jump == 2.0
    (tmp_path / "ratio.yaml").write_text("graph:\n  camera:\n    weak_lidar_ratio: 0.3\n")
    assert load_config(base=tmp_path / "ratio.yaml").graph.weak_lidar_ratio == 0.3
    (tmp_path / "flush.yaml").write_text("run:\n  flush_interval_s: 1.0\n")
    with pytest.raises(InputError, match="run.flush_interval_s is gone: .* run.checkpoint_interval_s"):
        load_config(tmp_path / "flush.yaml")
    (tmp_path / "typo.yaml").write_text("graph:\n  enabeld: false\n")
    with pytest.raises(InputError, match="graph.enabeld"):
        load_config(tmp_path / "typo.yaml")
    for preset in (None, "kitti", "livox"):
        config = load_config(preset=preset)
        dumped = tmp_path / f"{preset}.yaml"
        dumped.write_text(dump_config(config))
        assert load_config(dumped) == config
    assert load_config(preset="livox").lidar.odometry == "hybrid"


def test_association_takes_the_nearest_stamp_within_the_limit():
    i, j = associate(np.array([0.0, 1.0, 2.04, 3.0]), np.array([0.01, 0.98, 2.0, 2.1, 5.0]), max_diff=0.05)
    assert i.tolist() == [0, 1, 2] and j.tolist() == [0, 1, 2]


def test_without_a_graph_the_trajectory_is_the_odometry():
    config = SlamConfig()
    config.lidar.max_range = 20.0
    config.graph.enabled = False
    slam = LidarSlam(config)
    for k in range(5):
        slam.process(_room_scan(k, _pose(0.1 * k)))
    result = slam.finish()
    assert result.graph is None and result.imu_edges == []
    np.testing.assert_array_equal(result.trajectory.poses, result.odometry.poses)
    assert "graph" not in slam.summary() and "loops" not in slam.summary()


def test_graph_sections_keep_their_own_defaults_when_partly_set():
    config = SlamConfig.model_validate({"graph": {"with_imu": {"final_iterations": 300}},
                                        "loop": {"effective_points": 250.0}})
    with_imu = config.graph.with_imu
    assert (with_imu.final_iterations, with_imu.factorization, with_imu.odometry_kernel,
            with_imu.odometry_effective_points) == (300, "cholesky", "cauchy", 1000.0)
    # a lidar-only graph scales odometry edges like loop edges unless told otherwise
    slam = LidarSlam(config)
    assert slam.backend.odometry_effective_points == 250.0 and slam.backend.graph.qr is False


def test_imu_samples_append_in_order_and_cover_their_span():
    samples = ImuSamples(ImuBatch(np.array([0.0, 0.01]), np.zeros((2, 3)), np.ones((2, 3))))
    for start in (0.02, 0.05):
        stamps = start + 0.01 * np.arange(3)
        samples.append(ImuBatch(stamps, np.full((3, 3), start), np.ones((3, 3))))
    batch = samples.batch
    np.testing.assert_allclose(batch.stamps, [0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07])
    assert batch.gyro[3, 0] == 0.02 and batch.gyro[-1, 0] == 0.05 and len(samples) == 8
    assert samples.covers(0.0, 0.07) and not samples.covers(0.0, 0.08)
    with pytest.raises(ValueError, match="do not follow"):
        samples.append(ImuBatch(np.array([0.07]), np.zeros((1, 3)), np.zeros((1, 3))))
    assert not ImuSamples().covers(0.0, 0.0)


def test_a_missing_system_library_names_its_package():
    from slam_app.cli import missing_library_hint

    error = ImportError("libusb-1.0.so.0: cannot open shared object file: No such file or directory")
    assert missing_library_hint(error) == "a system library is missing, libusb-1.0.so.0: apt-get install libusb-1.0-0"
    assert "install the system package" in missing_library_hint(ImportError("libfoo.so.3: cannot open shared "
                                                                            "object file: No such file"))
    assert missing_library_hint(ImportError("No module named 'open3d'")) is None


def test_a_lock_whose_holder_is_gone_is_stale_even_when_its_pid_is_alive(tmp_path):
    from slam_app.session import LOCK, RunDirectory, lock_owner

    run = RunDirectory.create(tmp_path / "run")
    assert lock_owner(run.path) == (os.getpid(), True)
    run.release()
    assert lock_owner(run.path) is None
    (run.path / LOCK).write_text(f"{os.getpid()}\n")  # a killed run whose PID is in use again (our own)
    assert lock_owner(run.path) == (os.getpid(), False)
    again = RunDirectory.create(run.path, overwrite=True)
    assert lock_owner(again.path)[1]
    again.release()


def test_input_errors_travel_between_processes_whole():
    """A worker process (bench/run_all.py's pool, a Ray task) sends its InputError back pickled:
    it must come back the same, not as an unpicklable object that hangs the pool."""
    import pickle

    from slam_app.errors import InputError, ScanError

    for error in (InputError("/data/x.bin", "truncated"), ScanError("/data/y.bin", "all NaN"), InputError(None, "bad")):
        back = pickle.loads(pickle.dumps(error))
        assert type(back) is type(error) and back.path == error.path and str(back) == str(error)
