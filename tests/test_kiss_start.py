"""KISS-ICP's start: the rings a spinning lidar draws on flat ground pull point-to-point ICP
towards no motion while the local map holds a scan or a few, and the first scan is mapped with
no motion to deskew it with. The young map is registered point-to-plane, and the first motion
is searched (``lidar.kiss_start``)."""

import gtsam
import numpy as np
import pytest
from kiss_icp.config import KISSConfig
from kiss_icp.kiss_icp import KissICP
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from slam_app.config import SlamConfig
from slam_app.core.slam import LidarSlam
from slam_app.datasets import open_dataset
from slam_app.lidar.kiss import KissOdometry
from slam_app.lidar.plane_icp import align_to_map_planes
from slam_app.pointcloud import voxel_downsample
from slam_app.sim.sequence import SimConfig, generate


def _ring_scene_scan(x_sensor: float) -> np.ndarray:
    """A sensor at (x_sensor, 0, 0) in a street: ground rings at fixed ranges around the sensor
    (flat ground at z = -2: the same in every scan) and three walls fixed in the world, clear
    of the ground; downsampled at 0.5 m as KISS-ICP maps a scan with a 1 m voxel."""
    azimuth = np.radians(np.arange(0.0, 360.0, 0.5))
    rings = [np.c_[r * np.cos(azimuth), r * np.sin(azimuth), np.full_like(azimuth, -2.0)]
             for r in np.arange(4.0, 30.0, 1.5)]
    u, v = (a.ravel() for a in np.meshgrid(np.arange(-20.0, 20.0, 0.25), np.arange(0.5, 5.0, 0.25)))
    walls = [np.c_[np.full(u.size, 25.0), u, v], np.c_[u + 5.0, np.full(u.size, 9.0), v],
             np.c_[u + 5.0, np.full(u.size, -11.0), v]]
    return voxel_downsample(np.vstack(rings + [np.vstack(walls) - [x_sensor, 0.0, 0.0]]), 0.5)


def test_point_to_plane_sees_the_motion_over_ground_rings_that_point_to_point_misses():
    map_scan, scan = _ring_scene_scan(0.0), _ring_scene_scan(0.5)  # moved 0.5 m along x
    T = align_to_map_planes(scan, map_scan, np.eye(4), max_distance=3.0, kernel=1.0, normal_radius=2.0,
                            max_iterations=50)
    np.testing.assert_allclose(T[:3, 3], [0.5, 0.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-4)
    config = KISSConfig()
    config.mapping.voxel_size = 1.0
    config.registration.max_num_threads = 1  # kiss-icp's thread limit is process-wide: keep ours (1)
    kiss = KissICP(config)
    kiss.local_map.update(map_scan, np.eye(4))
    T_point = kiss.registration.align_points_to_map(points=scan, voxel_map=kiss.local_map, initial_guess=np.eye(4),
                                                    max_correspondance_distance=6.0, kernel=2.0)
    assert T_point[0, 3] < 0.25  # the rings hold point-to-point ICP near no motion
    shuffled = map_scan[np.random.default_rng(0).permutation(len(map_scan))]
    np.testing.assert_array_equal(
        align_to_map_planes(scan, shuffled, np.eye(4), max_distance=3.0, kernel=1.0, normal_radius=2.0,
                            max_iterations=50), T)  # the map's order in memory does not matter


@pytest.fixture(scope="module")
def moving_start(tmp_path_factory):
    """3 s of the simulator's town, which starts at speed (0.47 m per scan), exact truth."""
    folder = generate(SimConfig(duration_s=3.0), tmp_path_factory.mktemp("sim") / "seq")
    dataset = open_dataset(folder / "lidar")
    return list(dataset.stream()), dataset.ground_truth


def _position_errors(config: SlamConfig, scans, truth) -> np.ndarray:
    odometry = KissOdometry(config.lidar)
    poses = [odometry.register(scan).T_world_lidar for scan in scans]
    return np.array([np.linalg.norm(T[:3, 3] - G[:3, 3]) for T, G in zip(poses, truth.poses)])


@pytest.mark.sim
def test_a_moving_start_is_tracked_from_the_first_scan(moving_start):
    scans, truth = moving_start
    errors = _position_errors(SlamConfig(), scans[:12], truth)
    assert errors[:10].max() < 0.05, errors
    plain = SlamConfig()
    plain.lidar.kiss_start.plane_scans = 0
    plain.lidar.kiss_start.search_first_motion = False
    assert _position_errors(plain, scans[:12], truth)[9] > 0.3  # KISS-ICP's own start, as before


@pytest.mark.sim
def test_the_first_keyframe_is_deskewed_with_the_searched_motion(moving_start):
    scans, truth = moving_start
    slam = LidarSlam(SlamConfig())
    first = slam.process(scans[0])
    skewed = first.keyframe.points
    second = slam.process(scans[1])
    assert first.keyframe is not None and second.first_keyframe_again.id == 0
    np.testing.assert_array_equal(slam.keyframe_points(0), second.first_keyframe_again.points)
    np.testing.assert_array_equal(slam.keyframes[0].T_world_lidar, np.eye(4))
    # the first scan moved to its stamp with the true motion (times from the stamp, constant velocity)
    scan = scans[0]
    xi = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(truth.poses[0]) @ truth.poses[1]))
    share = (scan.times / (scans[1].stamp - scan.stamp))[:, None]
    true_points = Rotation.from_rotvec(share * xi[:3]).apply(scan.points) + share * xi[3:]
    tree = cKDTree(true_points)
    again = np.median(tree.query(second.first_keyframe_again.points)[0])
    before = np.median(tree.query(skewed)[0])
    assert again < 0.02 and before > 0.1, (again, before)  # measured 0.007 and 0.14


@pytest.mark.sim
def test_no_first_motion_is_searched_across_a_lost_scan(moving_start):
    """The search takes the motion between the first two stamps as one sweep's: with the second
    scan lost, the third comes two sweeps later, and the first keyframe stays as it was."""
    scans, _ = moving_start
    slam = LidarSlam(SlamConfig())
    slam.process(scans[0])
    assert slam.process(scans[2]).first_keyframe_again is None
