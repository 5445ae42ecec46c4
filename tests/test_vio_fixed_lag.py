"""The fixed-lag VIO backend: which keyframes gtsam's smoother keeps (exact), the window on real
EuRoC V1_01 mono tracks + IMU (gtsam's eqvio file) and on real KITTI 00 stereo tracks, and the
``vio`` section of the configuration."""

import json
from pathlib import Path

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from slam_app.config import DatasetConfig, VioConfig
from slam_app.datasets import open_dataset
from slam_app.datasets.tracks import read_eqvio_csv, read_gtsam_stereo_factors
from slam_app.evaluation import ate
from slam_app.imu.preintegration import combined_params, static_init
from slam_app.trajectory import Trajectory, read_kitti_poses
from slam_app.vio.estimator import CameraRig, VioEstimator, VioOptions, backend_summary
from slam_app.vio.smoothers import FixedLagSmoother
from slam_app.vio.stereo_smoother import smooth_stereo, stereo_options
from tests.helpers import map_with_config

GTSAM_DATA = Path(gtsam.__file__).parent / "Data"


@pytest.mark.parametrize("step_s", [0.0, 0.5])
def test_first_kept_is_what_gtsam_keeps(step_s):
    """A chain of poses at uneven stamps: after every update the smoother holds exactly the
    keyframes from ``first_kept`` on."""
    smoother = FixedLagSmoother(gtsam.ISAM2Params(), lag_s=1.0, marginalise_step_s=step_s)
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
    stamps = list(np.cumsum(np.random.default_rng(3).uniform(0.05, 0.3, 40)))
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), noise))
    values.insert(X(0), gtsam.Pose3())
    smoother.update(graph, values, {X(0): stamps[0]}, [])
    for k in range(1, len(stamps)):
        first_kept = smoother.first_kept(stamps[:k], stamps[k])
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        graph.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(gtsam.Rot3(), [1.0, 0, 0]), noise))
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3(), [float(k), 0, 0]))
        smoother.update(graph, values, {X(k): stamps[k]}, [])
        held = sorted(gtsam.Symbol(key).index() for key in smoother.held_stamps())
        assert held == list(range(first_kept, k + 1))
    assert smoother.pose(X(39)).translation() == pytest.approx([39.0, 0, 0], abs=1e-6)


def test_vio_config_checks_the_window():
    assert VioConfig().backend == "full"
    assert VioConfig().window("mono") == (4.0, 1.0) and VioConfig().window("stereo") == (0.5, 0.0)
    assert VioConfig(lag_s=2.0).window("mono") == (2.0, 0.5)  # a step of at most a quarter window
    with pytest.raises(ValueError, match="vio.marginalise_step_s"):
        VioConfig(backend="fixed_lag", lag_s=1.0, marginalise_step_s=1.0)
    with pytest.raises(ValueError, match="vio.marginalise_step_s"):  # against the stereo default lag (0.5 s)
        VioConfig(backend="fixed_lag", marginalise_step_s=0.5)
    with pytest.raises(ValueError, match="unknown VIO backend"):
        VioOptions(backend="ekf")
    with pytest.raises(ValueError, match="final_batch"):
        VioOptions(backend="fixed_lag", final_batch=True)


def _eqvio_estimator(shared_data, options: VioOptions):
    recording = read_eqvio_csv(GTSAM_DATA / "eqvio_processed_30s.csv")
    euroc = open_dataset(shared_data / "euroc_v101_micro",
                         DatasetConfig(gt_path=str(shared_data / "euroc_v101_micro" / "groundtruth_vicon2gt.csv")))
    init = static_init(recording.imu, "eqvio imu")
    rig = CameraRig.mono(gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0), recording.T_imu_cam, recording.measurement_sigma)
    estimator = VioEstimator(combined_params(euroc.calibration.imu_noise), rig, options)
    estimator.initialize(recording.frames[0][0], init.T_world_imu(), np.zeros(3), init.bias(), recording.frames[0][1])
    return recording, euroc, estimator


def _smart_slots(estimator: VioEstimator) -> set[int]:
    factors = estimator.smoother.factors()
    return {i for i in range(factors.size()) if factors.exists(i)
            and isinstance(factors.at(i), gtsam.SmartProjectionPoseFactorCal3_S2)}


@pytest.mark.parametrize("window_tracks, step_s", [("landmarks", 0.0), ("landmarks", 0.5), ("trim", 0.0)])
def test_no_smart_factor_is_marginalised(shared_data, window_tracks, step_s):
    """Short tracks that end and restart, a 1.5 s window: after every keyframe the smart factors
    the smoother holds are exactly the ones the estimator keeps slots for (gtsam marginalising
    one, or a slot going stale, breaks the equality), and all their keyframes are in the window."""
    options = VioOptions(backend="fixed_lag", lag_s=1.5, marginalise_step_s=step_s, window_tracks=window_tracks,
                         max_track_keyframes=6)
    recording, _, estimator = _eqvio_estimator(shared_data, options)
    checked = 0
    for stamp, observations in recording.frames[1:300]:
        if not estimator.add_frame(stamp, observations, recording.imu):
            continue
        slots = _smart_slots(estimator)
        assert slots == set(estimator.smart_factor_slots())
        window = set(estimator.window_keyframes())
        factors = estimator.smoother.factors()
        for i in slots:
            assert {gtsam.Symbol(key).index() for key in factors.at(i).keys()} <= window
        checked += estimator.sliding_from is not None
    assert checked > 30  # the window slid for at least 3 s of keyframes


def test_fixed_lag_on_real_euroc_tracks(shared_data):
    """Mono VIO on 30 s of real tracks: the window waits for the static start to end, then holds
    only its last seconds, turns tracks into landmarks as they leave and stays within 0.10 m
    (the full smoother: 0.041 m; OpenVINS, a filter, 0.076 m on the whole V1_01)."""
    recording, euroc, estimator = _eqvio_estimator(shared_data, VioOptions(backend="fixed_lag", lag_s=4.0,
                                                                           marginalise_step_s=1.0))
    for stamp, observations in recording.frames[1:]:
        estimator.add_frame(stamp, observations, recording.imu)
    stamps, poses = estimator.finish()
    assert len(stamps) == len(poses) == 301
    summary = backend_summary(estimator)
    # static for the first ~8 s (keyframes 10 Hz): no sliding until vision fixes the velocity
    assert 80 <= summary["sliding_from_keyframe"] <= 130
    assert summary["window_keyframes_max"] <= summary["sliding_from_keyframe"] + 1  # the held start
    assert len(estimator.window_keyframes()) <= 10 * (4.0 + 1.0) + 1  # at the end: lag + one step
    assert summary["landmarks"] > 100
    # the oldest state's position is known to centimetres (vision and IMU), not to the 10 m of
    # the landmarks' weak priors or the metres of dead reckoning
    assert 0.005 < summary["oldest_state_position_sigma_m_median"] < 0.2
    assert ate(Trajectory(stamps, poses), euroc.ground_truth, "se3", max_diff=0.005).stats.rmse <= 0.10


def test_fixed_lag_stereo_vo_on_real_kitti00(shared_data):
    """Vision-only stereo VO over gtsam's real KITTI 00 tracks (frames 17-153, where the GT agrees
    with the images) in a 0.5 s window: no worse than the full smoother's 0.184 m, the window
    bounded."""
    recording = read_gtsam_stereo_factors(GTSAM_DATA / "VO_stereo_factors00.txt", GTSAM_DATA / "VO_calibration00.txt")
    folder = shared_data / "kitti00_imu_gps_gt"
    stamps = np.loadtxt(folder / "KITTI_00_gt_times.txt")
    reference = Trajectory(stamps, read_kitti_poses(folder / "KITTI_00_gt.txt"))
    frames = [i for i, (number, _) in enumerate(recording.frames) if number >= 17]
    result = smooth_stereo(recording, stamps, frames, None, None, None,
                           options=stereo_options(False, "fixed_lag", lag_s=0.5))
    summary = backend_summary(result.estimator, result.latency_s)
    assert summary["backend"] == "fixed_lag" and summary["sliding_from_keyframe"] == 0  # no IMU: no wait
    assert summary["window_keyframes_max"] <= 6  # 0.5 s of 10 Hz keyframes, at every keyframe
    assert len(result.trajectory) == len(frames)
    assert ate(result.trajectory, reference, "se3", max_diff=0.005).stats.rmse <= 0.20  # measured 0.170 m


def test_fixed_lag_from_the_cli(shared_data, tmp_path):
    out = tmp_path / "k01"
    result = map_with_config(shared_data / "kitti01_stereo_51", out, "vio:\n  backend: fixed_lag\n")
    assert result.returncode == 0, result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["vio"]["backend"] == "fixed_lag" and metrics["vio"]["lag_s"] == 0.5
    assert metrics["vio"]["latency_ms"]["median"] > 0 and metrics["vio"]["keyframes"] == 51
    assert metrics["evaluation"]["ate"]["rmse"] <= 0.5
