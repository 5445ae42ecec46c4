"""The sensor profile: rings, field of view, ranges and period measured from the first scans
(exact synthetic scans, the real KITTI and Livox recordings), and the settings that follow
unless the configuration sets them."""

import json

import numpy as np
import pytest

from slam_app.config import SlamConfig, load_config
from slam_app.datasets import open_dataset
from slam_app.errors import InputError
from slam_app.evaluation import ate
from slam_app.lidar.loam.features import nearest_rings
from slam_app.lidar.sensor_defaults import sensor_settings
from slam_app.lidar.sensor_profile import measure_profile
from slam_app.pipelines.profile import profile_config
from slam_app.trajectory import read_tum
from slam_app.types import LidarScan

RING_ELEVATIONS = np.linspace(-15.0, 15.0, 16)  # a VLP-16


def spinning_scan(index: int, stamp: float, elevations=RING_ELEVATIONS, columns: int = 900, seed: int = 0,
                  shuffle: bool = False) -> LidarScan:
    """One sweep of a multi-beam lidar in a cylinder of radius 10-30 m, stored ring after ring,
    each ring counter-clockwise from -180 deg (as KITTI stores its scans)."""
    rng = np.random.default_rng(seed + index)
    azimuth = np.linspace(-np.pi, np.pi, columns, endpoint=False)
    el, az = np.meshgrid(np.radians(elevations), azimuth, indexing="ij")
    rng_m = rng.uniform(10.0, 30.0, el.shape)
    points = np.stack([rng_m * np.cos(el) * np.cos(az), rng_m * np.cos(el) * np.sin(az), rng_m * np.sin(el)],
                      axis=-1).reshape(-1, 3)
    if shuffle:
        points = points[rng.permutation(len(points))]
    return LidarScan(index, stamp, points)


def rosette_scan(index: int, stamp: float, points: int = 5000, fov_deg: float = 70.0,
                 petal_order: bool = False) -> LidarScan:
    """A non-repetitive solid-state pattern: directions spread over a 70 deg cone ahead, in
    random order or (``petal_order``) stroke after stroke, each sweeping the azimuth from one
    side to the other while its elevation crosses the whole view (as the petals of a Livox
    rosette go), then jumping back."""
    rng = np.random.default_rng(index)
    half = np.radians(fov_deg / 2)
    if petal_order:
        strokes = 25
        s = np.linspace(0.0, 1.0, points // strokes)
        az = np.tile(half * (2 * s - 1), strokes)
        el = np.concatenate([half * np.sin(np.pi * (s + rng.uniform())) * rng.choice([-1, 1])
                             for _ in range(strokes)])
    else:
        az = rng.uniform(-half, half, points)
        el = rng.uniform(-half, half, points)
    r = rng.uniform(2.0, 40.0, points)
    return LidarScan(index, stamp, np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az),
                                             r * np.sin(el)], axis=1))


def test_rings_from_the_point_order_and_from_the_elevations():
    scans = [spinning_scan(i, 0.1 * i) for i in range(5)]
    profile = measure_profile(scans)
    assert profile.pattern == "multi_beam" and profile.rings == 16 and profile.ring_source == "point order"
    assert profile.point_order == "ccw" and profile.all_around
    np.testing.assert_allclose(profile.ring_elevations_deg, RING_ELEVATIONS, atol=1e-3)
    assert profile.period_s == pytest.approx(0.1) and profile.period_source == "stamps" and not profile.warnings
    shuffled = measure_profile([spinning_scan(i, 0.1 * i, shuffle=True) for i in range(5)])
    assert shuffled.ring_source == "elevations" and shuffled.rings == 16 and shuffled.point_order is None
    np.testing.assert_allclose(shuffled.ring_elevations_deg, RING_ELEVATIONS, atol=0.03)
    # 32 rings of uneven spacing (KITTI-like blocks) in the point order
    uneven = np.r_[np.linspace(-24.0, -9.0, 16), np.linspace(-8.5, 2.0, 16)]
    assert measure_profile([spinning_scan(0, 0.0, uneven)]).rings == 32


def test_a_non_repetitive_sensor_gets_its_odometry_and_a_longer_place_descriptor():
    profile = measure_profile([rosette_scan(i, 0.1 * i) for i in range(10)])
    assert profile.pattern == "non_repetitive" and profile.rings is None and not profile.all_around
    assert 70.0 <= profile.azimuth_deg <= 80.0 and profile.regular_stamps
    settings = {s.key: s.value for s in sensor_settings(profile)}
    assert settings["lidar.odometry"] == "loam"  # its own scans, one period apart: LOAM's kNN features
    assert settings["lidar.loam.sensor"] == "livox"
    assert settings["keyframes.distance_m"] == 0.5 and settings["loop.submap_keyframes"] == 10
    keyframes = measure_profile([rosette_scan(i, t) for i, t in enumerate([0.0, 0.1, 0.5, 0.6, 1.4])])
    assert not keyframes.regular_stamps and any("spacing varies" in w for w in keyframes.warnings)
    settings = {s.key: s.value for s in sensor_settings(keyframes)}
    assert settings["lidar.odometry"] == "hybrid" and settings["lidar.loam.hybrid_order"] == "loam_then_kiss"
    assert settings["loop.sc_max_radius_m"] == 40.0  # 99 % of uniform 2-40 m ranges lie within 39.6 m
    petals = measure_profile([rosette_scan(i, 0.1 * i, petal_order=True) for i in range(10)])
    assert petals.pattern == "non_repetitive" and petals.rings is None  # back and forth is no ring
    spinning = {s.key: s.value for s in sensor_settings(measure_profile([spinning_scan(0, 0.0)]))}
    assert spinning["lidar.odometry"] == "loam" and "loop.submap_keyframes" not in spinning
    assert spinning["lidar.loam.ring_elevations_deg"] == pytest.approx(list(RING_ELEVATIONS), abs=1e-3)


def test_what_the_config_sets_wins_over_the_profile():
    class Folder:  # a recording of rosette scans, as a loader gives them
        has_lidar = True
        nominal_stamps = True
        path = None

        def stream(self, start, count):
            return iter([rosette_scan(i, 0.1 * i) for i in range(start, start + count)])

    profiled = profile_config(Folder(), load_config(settings={"lidar.odometry": "kiss"}))
    assert profiled.config.lidar.odometry == "kiss" and "lidar.odometry" in profiled.kept
    assert profiled.config.keyframes.distance_m == 0.5
    assert any("nominal" in w for w in profiled.profile.warnings)
    summary = profiled.summary()
    assert {s["key"] for s in summary["settings"]} >= {"keyframes.distance_m", "loop.submap_keyframes"}
    assert "lidar.odometry" not in {s["key"] for s in summary["settings"]}
    assigned = load_config()
    assigned.lidar.odometry = "loam"  # an assignment sets the key too (the benches do this)
    assert profile_config(Folder(), assigned).config.lidar.odometry == "loam"
    off = profile_config(Folder(), load_config(settings={"lidar.profile_scans": 0}))
    assert off.profile is None and off.config == load_config(settings={"lidar.profile_scans": 0})


def test_scans_that_are_no_sensor_pattern_are_reported():
    column = np.zeros((500, 3))
    column[:, 0] = np.linspace(1.0, 20.0, 500)
    with pytest.raises(InputError, match="one azimuth"):
        measure_profile([LidarScan(0, 0.0, column, source="scan0.pcd")])
    with pytest.raises(InputError, match="no points"):
        measure_profile([LidarScan(0, 0.0, np.zeros((0, 3)))])
    with pytest.raises(InputError, match="within 0.5 m"):
        measure_profile([LidarScan(0, 0.0, 0.01 * spinning_scan(0, 0.0).points)])
    skipped = measure_profile([rosette_scan(i, 0.1 * i) for i in (0, 1, 3, 4, 5)])  # scan 2 unreadable
    assert skipped.regular_stamps and skipped.period_s == pytest.approx(0.1)
    mixed = measure_profile([spinning_scan(i, 0.1 * i) if i % 2 else rosette_scan(i, 0.1 * i) for i in range(6)])
    assert any("several sensors" in w for w in mixed.warnings)


def test_loam_takes_the_nearest_measured_ring():
    elevation = np.array([-15.2, -14.1, -13.0, 0.9, 15.4, 16.5, -16.1])
    rings = nearest_rings(elevation, list(RING_ELEVATIONS))
    np.testing.assert_array_equal(rings, [0, 0, 1, 8, 15, -1, -1])


@pytest.mark.data
def test_kitti_profile(kitti_scans):
    dataset = open_dataset(kitti_scans, SlamConfig().dataset)
    profiled = profile_config(dataset, SlamConfig())
    profile = profiled.profile
    assert profile.pattern == "multi_beam" and profile.rings == 64 and profile.ring_source == "point order"
    assert profile.all_around and profile.period_s == pytest.approx(0.1, abs=1e-3) and not profile.warnings
    assert -24.5 < profile.ring_elevations_deg[0] < -23.0 and 2.0 < profile.ring_elevations_deg[-1] < 3.0
    assert profiled.config.lidar.odometry == "loam" and profiled.config.keyframes.distance_m == 1.0
    assert profiled.config.loop.sc_max_radius_m == 60.0  # 99 % of the returns within 58 m


@pytest.mark.data
def test_livox_maps_with_no_preset_and_no_config(livox_run, shared_data):
    """Issue 16: `slam-app map` on the Livox loop with no preset: the profile sees a
    non-repetitive 70 deg sensor and the ATE against the reference is at most 0.30 m (the
    loops joining its start and end are checked in test_loop_closure)."""
    metrics = json.loads((livox_run / "metrics.json").read_text())
    profile = metrics["sensor_profile"]
    assert profile["pattern"] == "non_repetitive" and not profile["all_around"] and profile["rings"] is None
    assert any("spacing varies" in w for w in profile["warnings"])  # keyframe scans, 0.1 to 7.3 s apart
    assert {s["key"] for s in profile["settings"]} >= {"lidar.odometry", "keyframes.distance_m"}
    folder = shared_data / "livox_avia_hku_loop"
    reference = open_dataset(folder, load_config(settings={"dataset.gt_path": str(folder / "optimized_poses.txt")})
                             .dataset).ground_truth
    rmse = ate(read_tum(livox_run / "trajectory_tum.txt"), reference, max_diff=0.05).stats.rmse
    assert rmse <= 0.30, rmse

