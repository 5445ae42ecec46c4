"""`slam-app map` for recordings without lidar: camera front-end, then stereo VO (rectified
pair), monocular VIO (camera + IMU) or monocular VO (up to scale), into a run directory."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import gtsam
import numpy as np

from slam_app import __version__
from slam_app.config import SlamConfig, dump_config
from slam_app.datasets.base import Dataset
from slam_app.errors import InputError
from slam_app.evaluation import evaluate
from slam_app.graph.io import trajectory_graph_texts
from slam_app.session import RunDirectory
from slam_app.trajectory import Trajectory
from slam_app.types import CameraFrame, ImuBatch
from slam_app.vio.estimator import CameraRig, VioEstimator, VioOptions
from slam_app.vio.imu import check_imu, combined_params, static_init
from slam_app.vio.mono_vo import mono_vo
from slam_app.vio.stereo import StereoCalibration, apply_disparity_offset, estimate_disparity_offset
from slam_app.vio.stereo_smoother import smooth_stereo
from slam_app.vio.tracking import FeatureTracker, TrackerOptions, camera_matrix, undistort_normalized
from slam_app.vio.tracks import StereoTrackRecording

log = logging.getLogger(__name__)


def _is_rectified_pair(dataset: Dataset) -> bool:
    cameras = dataset.calibration.cameras
    if "cam0" not in cameras or "cam1" not in cameras:
        return False
    c0, c1 = cameras["cam0"], cameras["cam1"]
    T_cam0_cam1 = np.linalg.inv(c0.T_base_cam) @ c1.T_base_cam
    return (c0.distortion_model == c1.distortion_model == "none" and c0.intrinsics == c1.intrinsics
            and np.allclose(T_cam0_cam1[:3, :3], np.eye(3), atol=1e-9) and np.allclose(T_cam0_cam1[1:3, 3], 0))


def choose_mode(dataset: Dataset, config: SlamConfig) -> str:
    """stereo_vo | mono_vio | mono_vo, from what the recording has and the config allows."""
    has_imu = getattr(dataset, "imu", None) is not None
    if "cam0" not in dataset.calibration.cameras:
        raise InputError(dataset.path, "no lidar and no cam0 calibration: nothing to map")
    if config.camera.stereo and _is_rectified_pair(dataset):
        return "stereo_vo"
    if has_imu and config.camera.use_imu:
        if dataset.calibration.imu_noise is None:
            raise InputError(dataset.path, "IMU without noise parameters (imu0/sensor.yaml)")
        return "mono_vio"
    return "mono_vo"


def run_visual(dataset: Dataset, config: SlamConfig, run: RunDirectory, start: int = 0,
               max_frames: int | None = None, on_frame: Callable[[int], None] | None = None) -> dict:
    """Track features over the cam0 (and cam1) images and estimate the camera trajectory."""
    mode = choose_mode(dataset, config)
    run.write_config(dump_config(config))
    started = time.perf_counter()
    calibration = dataset.calibration.cameras["cam0"]
    K = camera_matrix(calibration)
    options = TrackerOptions(mode=config.camera.tracker, max_features=config.camera.max_features,
                             clahe=config.camera.clahe, fb_threshold_px=config.camera.fb_threshold_px,
                             ransac_threshold_px=config.camera.ransac_threshold_px)
    tracker = FeatureTracker(K, options)
    stereo = mode == "stereo_vo"
    log.info("visual pipeline %s on %s (%s loader)", mode, dataset.path, dataset.name)
    stamps: list[float] = []
    observations: list[dict] = []
    pending: dict[str, CameraFrame] = {}
    status = "failed"
    try:
        for item in dataset.stream(start, max_frames):
            if not isinstance(item, CameraFrame):
                continue
            pending[item.cam_id] = item
            if "cam0" not in pending or (stereo and "cam1" not in pending):
                continue
            left = pending.pop("cam0")
            right = pending.pop("cam1") if stereo else None
            if stamps and left.stamp <= stamps[-1]:
                raise InputError(left.path, f"image stamp {left.stamp!r} is not after {stamps[-1]!r}")
            observations.append(tracker.step(left.image(), None if right is None else right.image()))
            stamps.append(left.stamp)
            if on_frame is not None:
                on_frame(len(stamps))
        if len(stamps) < 6:
            raise InputError(dataset.path, f"only {len(stamps)} camera frames: at least 6 are needed")
        tracking_s = time.perf_counter() - started
        stamp_array = np.asarray(stamps)
        t0 = time.perf_counter()
        extra: dict = {}
        if mode == "stereo_vo":
            c0, c1 = dataset.calibration.cameras["cam0"], dataset.calibration.cameras["cam1"]
            fx, fy, cx, cy = c0.intrinsics
            baseline = float((np.linalg.inv(c0.T_base_cam) @ c1.T_base_cam)[0, 3])
            stereo_calibration = StereoCalibration(fx, fy, 0.0, cx, cy, baseline)
            offset = config.camera.stereo_disparity_offset_px
            if offset is None:
                offset = estimate_disparity_offset(stereo_calibration, observations)
                log.info("stereo disparity offset estimated from the tracks: %+.2f px", offset)
            extra["stereo_disparity_offset_px"] = offset
            recording = StereoTrackRecording(stereo_calibration,
                                             list(enumerate(apply_disparity_offset(observations, offset))))
            trajectory, _ = smooth_stereo(recording, stamp_array, list(range(len(observations))), None, None, None,
                                          config.camera.measurement_sigma_px)
            alignment = "se3"
        elif mode == "mono_vio":
            trajectory, estimator = _mono_vio(dataset, observations, stamp_array, calibration)
            alignment = "se3"
            # the smoother as a pose graph (T_world_imu nodes): imu and vio edges per keyframe step
            edges = estimator.export_edges()
            graph_json_text, graph_g2o_text = trajectory_graph_texts(trajectory, edges)
            run.write_text("graph.json", graph_json_text)
            run.write_text("graph.g2o", graph_g2o_text)
            extra["graph_edges"] = {kind: sum(e.kind == kind for e in edges) for kind in ("imu", "vio")}
        else:
            trajectory = mono_vo(observations, stamp_array, K, config.camera.ransac_threshold_px)
            alignment = "sim3"
        estimate_s = time.perf_counter() - t0
        run.write_trajectory(trajectory)
        metrics = {
            "status": "complete", "slam_app_version": __version__, "pipeline": mode,
            "dataset": dataset.summary(),
            "frames": {"camera_frames": len(stamps), "poses": len(trajectory)},
            "tracks": {"mean_per_frame": float(np.mean([len(o) for o in observations])),
                       "rejected_forward_backward": tracker.rejected_fb, "rejected_ransac": tracker.rejected_ransac,
                       "tracker": config.camera.tracker},
            "stages_s": {"tracking": tracking_s, "estimation": estimate_s},
            "frames_per_s": len(stamps) / (time.perf_counter() - started),
            **extra,
        }
        if dataset.ground_truth is not None:
            try:
                metrics["evaluation"] = evaluate(trajectory, dataset.ground_truth, max_diff=0.01, alignment=alignment)
                metrics["evaluation"]["frame"] = dataset.ground_truth_frame
            except ValueError as exc:
                metrics["evaluation"] = {"skipped": str(exc)}
        run.write_metrics(metrics)
        run.mark_complete()
        status = "complete"
        return metrics
    except KeyboardInterrupt:
        status = "interrupted"
        raise
    finally:
        if status != "complete":
            run.write_metrics({"status": status, "pipeline": mode, "frames": {"camera_frames": len(stamps)}})


def _mono_vio(dataset: Dataset, observations: list[dict], stamps: np.ndarray, calibration
              ) -> tuple[Trajectory, VioEstimator]:
    """cam0 tracks (undistorted to normalised coordinates) + IMU in the smart-factor smoother;
    attitude and gyro bias from the static start. Returns T_world_imu."""
    imu: ImuBatch = dataset.imu
    check_imu(imu, str(dataset.path))
    init = static_init(imu, str(dataset.path))
    fx = calibration.intrinsics[0]
    T_base_imu = dataset.calibration.T_base_imu if dataset.calibration.T_base_imu is not None else np.eye(4)
    T_imu_cam = np.linalg.inv(T_base_imu) @ calibration.T_base_cam
    rig = CameraRig.mono(gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0), T_imu_cam, sigma=1.0 / fx)
    estimator = VioEstimator(combined_params(dataset.calibration.imu_noise), rig, VioOptions(keyframe_every=1))
    estimator.initialize(float(stamps[0]), init.T_world_imu(), np.zeros(3), init.bias())
    for stamp, frame in zip(stamps[1:], observations[1:]):
        if not frame:
            continue
        ids = list(frame)
        normalised = undistort_normalized(np.array([frame[i] for i in ids]), calibration)
        estimator.add_frame(float(stamp), {i: tuple(p) for i, p in zip(ids, normalised)}, imu)
    keyframe_stamps, poses = estimator.finish()
    return Trajectory(keyframe_stamps, poses), estimator
