"""LOAM feature backend: exact geometry (a synthetic room, a known rigid motion of a real KITTI
scan) and the real KITTI / Livox runs."""

import json

import laspy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam_app.config import LoamConfig
from slam_app.lidar.loam.eigen3 import eigenvector, symmetric_eigenvalues
from slam_app.lidar.loam.features import assign_rings, extract_features, resolve_sensor
from slam_app.lidar.loam.registration import FeatureMap, register
from slam_app.types import LidarScan
from tests.helpers import ROOM, run_cli, scan_room


def distance_to_room_edges(points: np.ndarray) -> np.ndarray:
    """Distance to the nearest of the box's 12 edges."""
    best = np.full(len(points), np.inf)
    for free in range(3):  # edges parallel to axis `free`
        others = [a for a in range(3) if a != free]
        for sa in (-1, 1):
            for sb in (-1, 1):
                corner = np.array([sa * ROOM[others[0]], sb * ROOM[others[1]]])
                best = np.minimum(best, np.linalg.norm(points[:, others] - corner, axis=1))
    return best


def test_room_features_lie_on_its_edges_and_faces():
    points, rings = scan_room()
    # the curvature is |sum of the 2w neighbour offsets| / (2w range): a noise-free 90 deg corner
    # at 0.2 deg azimuth steps scores ~2 * 0.0035 rad; the defaults (0.1 / 0.05) are for noisy
    # real scans, where the sharpest points are what matters
    config = LoamConfig(edge_threshold=0.004, plane_threshold=0.001)
    features = extract_features(points, config, rings=rings, sensor="ring-field")
    assert len(features.edges) >= 20 and len(features.planes) >= 100
    edge_distance = distance_to_room_edges(features.edges)
    assert np.mean(edge_distance < 0.15) >= 0.9, np.percentile(edge_distance, [50, 90])
    # each of the four vertical corners gets edge features
    corners = [(sx * ROOM[0], sy * ROOM[1]) for sx in (-1, 1) for sy in (-1, 1)]
    for corner in corners:
        assert np.any(np.linalg.norm(features.edges[:, :2] - corner, axis=1) < 0.15), corner
    # planar features are on a face (every point is) and away from the corners a ring crosses
    # (a ring runs along a wall-floor crease, so only the vertical corners are visible to it)
    on_face = np.min(np.abs(np.abs(features.planes) - ROOM), axis=1)
    assert np.max(on_face) < 1e-9
    to_vertical_corner = np.min([np.linalg.norm(features.planes[:, :2] - c, axis=1) for c in corners], axis=0)
    assert np.mean(to_vertical_corner > 0.1) >= 0.99


@pytest.fixture(scope="module")
def kitti_scan(kitti_scans) -> np.ndarray:
    las = laspy.read(kitti_scans / "scans" / "000000.laz")
    return np.c_[las.x, las.y, las.z].astype(np.float64)


def test_kitti_rings_from_elevation(kitti_scan):
    config = LoamConfig()
    assert resolve_sensor(config, kitti_scan, None) == "hdl64"
    rings = assign_rings(kitti_scan, "hdl64")
    assert len(np.unique(rings[rings >= 0])) == 64
    assert np.mean(rings >= 0) > 0.95
    assert assign_rings(kitti_scan, "ring-field", rings) is not None
    assert assign_rings(kitti_scan, "livox") is None


def test_known_motion_of_a_real_kitti_scan_is_recovered(kitti_scan):
    config = LoamConfig()
    T_true = np.eye(4)  # the sensor moved by T_true: the new scan sees the points at inv(T_true)
    T_true[:3, :3] = Rotation.from_euler("xyz", [0.3, -0.2, 2.0], degrees=True).as_matrix()
    T_true[:3, 3] = [0.6, -0.25, 0.05]
    moved = (kitti_scan - T_true[:3, 3]) @ T_true[:3, :3]
    feature_map = FeatureMap(config)
    feature_map.add(extract_features(kitti_scan, config, sensor="hdl64"), np.eye(4))
    result = register(extract_features(moved, config, sensor="hdl64"), feature_map, np.eye(4), config)
    error = np.linalg.inv(T_true) @ result.T_world_lidar
    assert np.linalg.norm(error[:3, 3]) < 0.01
    assert np.degrees(Rotation.from_matrix(error[:3, :3]).magnitude()) < 0.1
    assert result.edge_matches > 50 and result.plane_matches > 500


def test_livox_features_without_rings(shared_data):
    from slam_app.datasets.pointcloud_io import read_pcd

    points = read_pcd(shared_data / "livox_avia_hku_loop" / "scans" / "000010.pcd").points
    config = LoamConfig()
    assert resolve_sensor(config, points, None) == "livox"
    features = extract_features(points, config)
    assert len(features.edges) > 10 and len(features.planes) > 100


def test_map_with_loam_on_real_kitti(kitti_scans, tmp_path):
    out = tmp_path / "loam"
    result = run_cli("map", kitti_scans, "--out", out, "--lidar-odometry", "loam")
    assert result.returncode == 0, result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"]["registered"] == 101
    assert metrics["evaluation"]["ate"]["rmse"] <= 0.15  # measured 0.059 m (KISS-ICP: 0.122 m)
    config = (out / "config.yaml").read_text()
    assert "odometry: loam" in config
    # the pose graph and loop search run unchanged on the LOAM poses: no revisit, no loop
    assert metrics["loops"]["accepted"] == 0
    assert (out / "graph.g2o").is_file()


def test_lidar_odometry_option_is_checked(kitti_scans, tmp_path):
    result = run_cli("map", kitti_scans, "--out", tmp_path / "x", "--lidar-odometry", "gicp")
    assert result.returncode == 2
    assert "error: Invalid value for '--lidar-odometry': 'gicp' is not one of 'kiss', 'loam', 'hybrid'" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_closed_form_eigen_decomposition_matches_lapack():
    rng = np.random.default_rng(3)
    shapes = rng.normal(size=(2000, 6, 3)) * [4.0, 1.0, 0.02]  # plane-like, line-like and round ones
    shapes[:500] *= [1.0, 0.01, 0.01]
    shapes[500:700] *= [1.0, 1.0, 50.0]
    rotations = Rotation.random(2000, random_state=4).as_matrix()
    points = np.einsum("mij,mkj->mki", rotations, shapes) + rng.normal(size=(2000, 1, 3)) * 100.0
    centred = points - points.mean(axis=1, keepdims=True)
    covariance = np.einsum("mki,mkj->mij", centred, centred) / 6
    covariance[-1] = np.eye(3)  # a triple eigenvalue: any unit vector is an eigenvector
    line = rng.normal(size=(20, 3))
    covariance[-21:-1] = np.einsum("mi,mj->mij", line, line)  # collinear: two zero eigenvalues
    covariance[-22] = 1e-130 * covariance[0]  # tiny: no underflow
    values, vectors = np.linalg.eigh(covariance)
    scale = np.abs(values).max(axis=1, keepdims=True)  # each matrix's largest: errors are relative to it
    closed = symmetric_eigenvalues(covariance)
    assert np.all(np.abs(closed - values) < 1e-7 * scale)  # half the digits near a repeated root
    for which in (0, 2):
        vector = eigenvector(covariance, closed[:, which])
        assert np.allclose(np.linalg.norm(vector, axis=1), 1.0)
        residual = np.einsum("mij,mj->mi", covariance, vector) - closed[:, which, None] * vector
        assert np.all(np.abs(residual) < 1e-7 * scale)
        simple = np.abs(np.diff(values, axis=1)).min(axis=1) > 1e-3 * values[:, 2]
        alignment = np.abs(np.einsum("mi,mi->m", vector, vectors[:, :, which]))[simple]
        assert simple.sum() > 1000 and np.allclose(alignment, 1.0, atol=1e-6)


def moving_room_scans(count: int, velocity: np.ndarray, period: float = 0.1, columns: int = 1800
                      ) -> list[LidarScan]:
    """A 32-beam sweep of the box room per ``period`` from a sensor moving at ``velocity`` (m/s,
    no rotation): each column cast from where the sensor is when it fires, the points in that
    column's sensor frame, with their times after the sweep's stamp (as a real lidar gives them)."""
    scans = []
    for index in range(count):
        stamp = index * period
        times = np.arange(columns) / columns * period
        points, rings = scan_room(columns=columns)  # directions only: ranges follow per column
        directions = (points / np.linalg.norm(points, axis=1)[:, None]).reshape(32, columns, 3)
        positions = (stamp + times)[:, None] * velocity  # (columns, 3)
        faces = np.where(directions > 0, ROOM - positions, -ROOM - positions)
        with np.errstate(divide="ignore", invalid="ignore"):
            ranges = np.min(np.where(np.abs(directions) > 1e-12, faces / directions, np.inf), axis=2)
        scans.append(LidarScan(index, stamp, (directions * ranges[:, :, None]).reshape(-1, 3),
                               times=np.tile(times, 32), rings=rings, source=f"room {index}"))
    return scans


def test_loam_deskews_a_moving_sweep_without_feedback():
    """The room swept at 3 m/s (0.3 m per sweep, so a sweep's end is 0.3 m from its start): the
    poses at the stamps follow the motion from the second scan on, with a steady step. The
    velocity that deskews each sweep comes from the last two registrations; deskewed to the
    stamp with the velocity from the stamps' poses (the code before), the steps swung by +-30 %."""
    from slam_app.config import LidarConfig
    from slam_app.lidar.loam.odometry import LoamOdometry

    velocity = np.array([3.0, 0.5, 0.0])
    config = LidarConfig(min_range=0.5, loam=LoamConfig(
        edge_threshold=0.004, plane_threshold=0.001, edge_voxel=0.05, plane_voxel=0.1))
    odometry = LoamOdometry(config)
    steps = [odometry.register(scan) for scan in moving_room_scans(8, velocity)]
    assert all(step.deskewed for step in steps[1:])
    assert steps[1].first_scan_again is not None  # the first sweep deskewed once the motion is known
    positions = np.array([step.T_world_lidar[:3, 3] for step in steps])
    truth = np.arange(8)[:, None] * 0.1 * velocity
    assert np.abs(positions - truth).max() < 0.02, positions - truth
    step_lengths = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert np.ptp(step_lengths[1:]) < 0.02, step_lengths


#: plain kiss-icp (pip package, defaults) on the same Livox scans: python bench/any_lidar.py
#: (its "kiss-icp" row; 3.888 m measured again on 2026-12-22), deterministic: not re-run here
PLAIN_KISS_ICP_LIVOX_ATE_M = 3.89


def test_the_self_checked_backends_do_not_diverge_on_the_real_livox_loop(shared_data):
    """`--lidar-odometry loam` on the Livox loop (the profile's other settings) against plain
    kiss-icp on the same scans (3.89 m: hand-held motion at uneven spacing breaks its
    constant-velocity guess): LOAM stays below a tenth of it (0.22 m; it diverged to 6 m before
    its self-check, and reached 0.66 m with the first two starts only, before the other backend's).
    Our KISS-ICP self-checked the same way gets 0.70 m (3.89 m with ``lidar.self_check.enabled:
    false``): ``python bench/self_check.py`` measures both, no longer this test (45 s)."""
    from slam_app.config import DatasetConfig, load_config
    from slam_app.datasets import open_dataset
    from slam_app.evaluation import ate
    from slam_app.lidar.odometry import make_odometry
    from slam_app.pipelines.profile import profile_config
    from slam_app.trajectory import Trajectory

    folder = shared_data / "livox_avia_hku_loop"
    dataset = open_dataset(folder, DatasetConfig(gt_path=str(folder / "optimized_poses.txt")))
    scans = [item for item in dataset.stream() if isinstance(item, LidarScan)]
    stamps = np.array([scan.stamp for scan in scans])

    def odometry_ate(poses) -> float:
        return ate(Trajectory(stamps, np.stack(poses)), dataset.ground_truth, max_diff=0.05).stats.rmse

    kiss_ate = PLAIN_KISS_ICP_LIVOX_ATE_M
    for kind, bound in (("loam", 0.1),):
        config = profile_config(dataset, load_config(settings={"lidar.odometry": kind})).config
        odometry = make_odometry(config.lidar)
        ours = odometry_ate([odometry.register(scan).T_world_lidar for scan in scans])
        assert ours < bound * kiss_ate, (kind, ours, kiss_ate)
        checks = odometry.summary()["self_check"]
        assert checks["checked"] > 50 and checks["kept"].get("scan to scan", 0) > 0, (kind, checks)
        assert checks["kept"].get("other backend", 0) > 0, (kind, checks)
