"""The error-state EKF (MSCKF) behind ``vio.backend: ekf``: exact tracks of the simulator's road
(noise-free, then noisy IMU and pixels, then with gross outliers), real EuRoC V1_01 mono tracks +
IMU (gtsam's eqvio file) against vicon2gt, and the CLI."""

import json
from pathlib import Path

import gtsam
import numpy as np

from slam_app.config import DatasetConfig
from slam_app.datasets import open_dataset
from slam_app.datasets.tracks import read_eqvio_csv
from slam_app.evaluation import ate
from slam_app.imu.preintegration import combined_params, static_init
from slam_app.sim.sensors import ImuModel, simulate_imu
from slam_app.sim.sequence import SimConfig
from slam_app.trajectory import Trajectory
from slam_app.types import ImuBatch, ImuNoise
from slam_app.vio.estimator import CameraRig
from slam_app.vio.msckf import MsckfEstimator, MsckfOptions, msckf_summary
from tests.helpers import map_with_config

GTSAM_DATA = Path(gtsam.__file__).parent / "Data"
FX = 458.0  # the simulated pair's focal length (px): the tracks are normalised, noise given in px
BASELINE_M = 0.5


def _road_run(duration_s: float, imu_noise: bool, pixel_sigma: float, outlier_share: float = 0.0,
              seed: int = 1, options: MsckfOptions | None = None) -> tuple[np.ndarray, MsckfEstimator]:
    """A stereo pair looking forward on the town road with landmarks scattered along it: the
    filter's position error at every frame and the filter. ``outlier_share`` of the left
    observations are moved 30 px in a random direction."""
    road, model = SimConfig().road, ImuModel()
    rng, outlier_rng = np.random.default_rng(seed), np.random.default_rng(seed + 1)
    samples = simulate_imu(road, np.eye(3), duration_s + 1.0, model, rng, noise=imu_noise)
    imu = ImuBatch(samples["stamps"], samples["gyro"], samples["accel"])
    T_imu_cam0 = np.eye(4)
    T_imu_cam0[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # x right, y down, z forward
    T_imu_cam0[:3, 3] = [0.5, 0.0, 0.3]
    T_imu_cam1 = T_imu_cam0.copy()
    T_imu_cam1[:3, 3] += T_imu_cam0[:3, :3] @ [BASELINE_M, 0.0, 0.0]
    along = road.T_world_body(np.linspace(0.0, duration_s + 5.0, 300))[:, :3, 3]
    landmarks = np.repeat(along, 10, axis=0) + rng.uniform([-25, -25, -1], [25, 25, 6], size=(3000, 3))
    stamps = np.arange(0.0, duration_s, 0.05)
    T_world_imu = road.T_world_body(stamps)

    def observe(k: int) -> dict[int, tuple[float, float, float]]:
        T_world_cam = T_world_imu[k] @ T_imu_cam0
        pc = (landmarks - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
        xy = pc[:, :2] / np.maximum(pc[:, 2:3], 1e-9)
        seen = (pc[:, 2] > 0.5) & (pc[:, 2] < 40) & (np.abs(xy[:, 0]) < 0.8) & (np.abs(xy[:, 1]) < 0.5)
        out = {}
        for i in np.flatnonzero(seen)[:80]:
            u_left, v = xy[i] + rng.normal(scale=pixel_sigma / FX, size=2)
            u_right = (pc[i, 0] - BASELINE_M) / pc[i, 2] + rng.normal(scale=pixel_sigma / FX)
            if outlier_rng.random() < outlier_share:
                angle = outlier_rng.uniform(0, 2 * np.pi)
                u_left, v = u_left + 30 / FX * np.cos(angle), v + 30 / FX * np.sin(angle)
            out[int(i)] = (u_left, u_right, v)
        return out

    noise = ImuNoise(model.gyro_noise_density, model.gyro_random_walk, model.accel_noise_density,
                     model.accel_random_walk)
    rig = CameraRig(gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0), (T_imu_cam0, T_imu_cam1), max(pixel_sigma, 0.5) / FX)
    estimator = MsckfEstimator(combined_params(noise), rig, options)
    estimator.initialize(stamps[0], T_world_imu[0], road.velocity(stamps[:1])[0], gtsam.imuBias.ConstantBias(),
                         observe(0))
    for k in range(1, len(stamps)):
        estimator.add_frame(stamps[k], observe(k), imu)
    _, poses = estimator.finish()
    return np.linalg.norm(poses[:, :3, 3] - T_world_imu[:, :3, 3], axis=1), estimator


def test_the_filter_follows_exact_tracks_and_holds_noisy_ones():
    """Noise-free IMU and pixels: the filter stays on the truth (the zero-order hold is its only
    error). With the simulator's IMU noise and 1 px: the 160 m drive ends within 0.3 m, the gate
    rejecting a few per cent of the tracks. 10 % of the observations moved by 30 px: each is
    dropped from its track and the tracks still update (without that, the gate loses about 70 %
    of them); the error stays of the same size (over seeds 1-4 its ratio to the clean run's was
    0.65-1.37, which tracks the filter happens to use moving it either way)."""
    exact, estimator = _road_run(20.0, imu_noise=False, pixel_sigma=0.0)
    assert exact.max() < 0.02 and estimator.rejected == 0 and estimator.updates > 2000
    noisy, clean = _road_run(20.0, imu_noise=True, pixel_sigma=1.0)
    assert noisy[-1] < 0.3 and noisy.max() < 0.3  # (0.21 m at the end)
    assert 0.005 < clean.rejected / (clean.rejected + clean.updates) < 0.1  # (0.07)
    outliers, estimator = _road_run(20.0, imu_noise=True, pixel_sigma=1.0, outlier_share=0.1)
    assert estimator.observations_dropped > 3000 and estimator.updates > 0.9 * clean.updates
    assert np.sqrt(np.mean(outliers**2)) <= 2.0 * np.sqrt(np.mean(noisy**2))


def _eqvio(shared_data, outlier_share: float = 0.0) -> tuple[float, MsckfEstimator, int]:
    recording = read_eqvio_csv(GTSAM_DATA / "eqvio_processed_30s.csv")
    euroc = open_dataset(shared_data / "euroc_v101_micro",
                         DatasetConfig(gt_path=str(shared_data / "euroc_v101_micro" / "groundtruth_vicon2gt.csv")))
    init = static_init(recording.imu, "eqvio imu")
    rig = CameraRig.mono(gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0), recording.T_imu_cam, recording.measurement_sigma)
    estimator = MsckfEstimator(combined_params(euroc.calibration.imu_noise), rig, MsckfOptions())
    estimator.initialize(recording.frames[0][0], init.T_world_imu(), np.zeros(3), init.bias(), recording.frames[0][1])
    rng = np.random.default_rng(7)
    moved = 0
    for stamp, observations in recording.frames[1:]:
        observations = dict(observations)
        for landmark in observations:
            if rng.random() < outlier_share:
                angle = rng.uniform(0, 2 * np.pi)
                u, v = observations[landmark]
                observations[landmark] = (u + 30 / FX * np.cos(angle), v + 30 / FX * np.sin(angle))
                moved += 1
        estimator.add_frame(stamp, observations, recording.imu)
    stamps, poses = estimator.finish()
    return ate(Trajectory(stamps, poses), euroc.ground_truth, "se3", max_diff=0.005).stats.rmse, estimator, moved


def test_the_filter_on_real_euroc_tracks_and_their_gross_outliers(shared_data):
    """30 s of real mono tracks + IMU: within the issue's 0.10 m of vicon2gt (OpenVINS, a filter,
    reports 0.076 m on the whole V1_01; measured 0.060 m), standing still at the start detected;
    with 10 % of the observations moved by 30 px (EuRoC's fx is about 458 px), the ATE within
    10 % of the clean run and most of them dropped, the rest of their tracks kept."""
    clean, estimator, _ = _eqvio(shared_data)
    assert clean <= 0.10
    summary = msckf_summary(estimator)
    assert summary["frames"] == 601 and summary["zero_velocity_updates"] > 5 and summary["tracks_used"] > 500
    corrupted, estimator, moved = _eqvio(shared_data, outlier_share=0.1)
    assert corrupted <= 1.1 * clean
    assert estimator.observations_dropped > 0.5 * moved  # (1138 of 1312; the rest in tracks too short to use)
    assert estimator.updates > 0.9 * summary["tracks_used"]


def test_the_filter_from_the_cli(shared_data, tmp_path):
    """``vio.backend: ekf`` maps a mono + IMU recording (no pose graph behind a filter: no
    graph.json); a stereo recording without an IMU is refused in one line, exit code 2."""
    out = tmp_path / "euroc"
    result = map_with_config(shared_data / "euroc_v101_micro", out, "vio:\n  backend: ekf\n")
    assert result.returncode == 0, result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["pipeline"] == "mono_vio" and metrics["vio"]["backend"] == "ekf"
    assert metrics["vio"]["frames"] == 40 and metrics["vio"]["latency_ms"]["median"] > 0
    assert metrics["evaluation"]["ate"]["rmse"] < 0.05
    assert not (out / "graph.json").exists()
    refused = map_with_config(shared_data / "kitti01_stereo_51", tmp_path / "k01", "vio:\n  backend: ekf\n")
    assert refused.returncode == 2 and "vio.backend ekf" in refused.stderr


def test_an_interval_inside_an_imu_gap_is_not_covered():
    """The zero-order hold integrates from the sample at or before t0 to the first at or after
    t1: a step shorter than the gap that falls inside it would hold one stale sample over it."""
    from slam_app.imu.samples import covered_without_gap

    stamps = np.concatenate([np.arange(0.0, 1.0, 0.01), np.arange(2.0, 3.0, 0.01)])  # no samples in 1-2 s
    assert covered_without_gap(stamps, 0.2, 0.9, 0.1)
    assert not covered_without_gap(stamps, 1.4, 1.45, 0.1)  # 50 ms, all of it inside the gap
    assert not covered_without_gap(stamps, 0.95, 2.05, 0.1)
    assert not covered_without_gap(stamps, 2.5, 3.5, 0.1)  # past the last sample
    assert covered_without_gap(stamps, 0.5, 0.5, 0.1)


def test_the_camera_carries_an_imu_gap_on_real_euroc_tracks(shared_data):
    """1 s of the eqvio IMU removed 15 s in (moving): the smoother makes no IMU factor over the
    steps it spans and the filter predicts them without the IMU; the tracks carry both (measured:
    0.035 and 0.033 m, clean 0.039 and 0.060 m; holding the last sample over the gap, as before,
    gave 29 m), and each lists the steps."""
    from dataclasses import replace

    from slam_app.vio.estimator import VioEstimator, VioOptions, backend_summary

    recording = read_eqvio_csv(GTSAM_DATA / "eqvio_processed_30s.csv")
    euroc = open_dataset(shared_data / "euroc_v101_micro",
                         DatasetConfig(gt_path=str(shared_data / "euroc_v101_micro" / "groundtruth_vicon2gt.csv")))
    imu = recording.imu
    start = imu.stamps[0] + 15.0
    kept = ~((imu.stamps >= start) & (imu.stamps < start + 1.0))
    recording = replace(recording, imu=ImuBatch(imu.stamps[kept], imu.gyro[kept], imu.accel[kept]))
    init = static_init(recording.imu, "eqvio imu")
    rig = CameraRig.mono(gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0), recording.T_imu_cam, recording.measurement_sigma)
    params = combined_params(euroc.calibration.imu_noise)
    for estimator in (VioEstimator(params, rig, VioOptions()), MsckfEstimator(params, rig)):
        estimator.initialize(recording.frames[0][0], init.T_world_imu(), np.zeros(3), init.bias(),
                             recording.frames[0][1])
        for stamp, observations in recording.frames[1:]:
            estimator.add_frame(stamp, observations, recording.imu)
        stamps, poses = estimator.finish()
        assert ate(Trajectory(stamps, poses), euroc.ground_truth, "se3", max_diff=0.005).stats.rmse <= 0.06
        if isinstance(estimator, MsckfEstimator):
            gap = np.asarray(estimator.stamps)[msckf_summary(estimator)["imu_gap_frames"]]
        else:
            gap = stamps[backend_summary(estimator)["imu_gap_keyframes"]]
        assert start - 0.1 <= gap.min() and gap.max() <= start + 1.1 and len(gap) >= 9
