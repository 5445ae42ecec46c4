"""`slam-app map` for recordings without lidar: camera front-end, then stereo VO (rectified
pair), monocular VIO (camera + IMU) or monocular VO (up to scale), into a run directory
(the lifecycle is ``lifecycle.py``'s, shared with the lidar pipeline)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import gtsam
import numpy as np

from slam_app import __version__
from slam_app.config import SlamConfig
from slam_app.datasets.base import Dataset
from slam_app.datasets.tracks import StereoTrackRecording
from slam_app.errors import InputError
from slam_app.evaluation import evaluate
from slam_app.graph.io import trajectory_graph_texts
from slam_app.imu.preintegration import check_imu, combined_params, static_init
from slam_app.pipelines.lifecycle import run_lifecycle
from slam_app.session import RunDirectory
from slam_app.trajectory import Trajectory
from slam_app.types import CameraFrame, ImuBatch, StereoCalibration
from slam_app.vio.estimator import CameraRig, VioEstimator, VioOptions, backend_summary
from slam_app.vio.ground_scale import scale_from_heights, scaled
from slam_app.vio.mono_vo import mono_vo, mono_vo_ground
from slam_app.vio.msckf import MsckfEstimator, MsckfOptions, msckf_summary
from slam_app.vio.stereo import apply_disparity_offset, estimate_disparity_offset
from slam_app.vio.stereo_smoother import smooth_stereo, stereo_options
from slam_app.vio.tracking import FeatureTracker, TrackerOptions, camera_matrix, undistort_normalized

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
    if dataset.calibration is None or "cam0" not in dataset.calibration.cameras:
        raise InputError(dataset.path, "no lidar and no cam0 calibration: nothing to map")
    if config.camera.stereo and _is_rectified_pair(dataset):
        return "stereo_vo"
    if dataset.imu is not None and config.camera.use_imu:
        if dataset.calibration.imu_noise is None:
            raise InputError(dataset.path, "IMU without noise parameters (imu0/sensor.yaml)")
        return "mono_vio"
    return "mono_vo"


class VisualMappingJob:
    """Track features over the cam0 (and cam1) images, then estimate the camera trajectory."""

    def __init__(self, dataset: Dataset, config: SlamConfig, run: RunDirectory, start: int = 0,
                 max_frames: int | None = None, on_frame: Callable[[int], None] | None = None) -> None:
        self.dataset = dataset
        self.config = config
        self.run = run
        self.start = start
        self.max_frames = max_frames
        self.on_frame = on_frame
        self.mode = choose_mode(dataset, config)
        self.calibration = dataset.calibration.cameras["cam0"]
        self.K = camera_matrix(self.calibration)
        options = TrackerOptions(mode=config.camera.tracker, max_features=config.camera.max_features,
                                 clahe=config.camera.clahe, fb_threshold_px=config.camera.fb_threshold_px,
                                 ransac_threshold_px=config.camera.ransac_threshold_px)
        self.tracker = FeatureTracker(self.K, options)
        self.stamps: list[float] = []
        self.observations: list[dict] = []
        self.started = time.perf_counter()

    def execute(self) -> dict:
        log.info("visual pipeline %s on %s (%s loader)", self.mode, self.dataset.path, self.dataset.name)
        self.track()
        tracking_s = time.perf_counter() - self.started
        t0 = time.perf_counter()
        trajectory, alignment, extra = self.estimate()
        estimate_s = time.perf_counter() - t0
        self.run.write_trajectory(trajectory)
        metrics = {
            **self.metrics("complete"),
            "frames": {"camera_frames": len(self.stamps), "poses": len(trajectory)},
            "tracks": {"mean_per_frame": float(np.mean([len(o) for o in self.observations])),
                       "rejected_forward_backward": self.tracker.rejected_fb,
                       "rejected_ransac": self.tracker.rejected_ransac, "tracker": self.config.camera.tracker},
            "stages_s": {"tracking": tracking_s, "estimation": estimate_s},
            "frames_per_s": len(self.stamps) / (time.perf_counter() - self.started),
            **extra,
        }
        if self.dataset.ground_truth is not None:
            try:
                metrics["evaluation"] = evaluate(trajectory, self.dataset.ground_truth, max_diff=0.01,
                                                 alignment=alignment)
                metrics["evaluation"]["frame"] = self.dataset.ground_truth_frame
            except ValueError as exc:
                metrics["evaluation"] = {"skipped": str(exc)}
        return metrics

    def track(self) -> None:
        """The camera front-end over every (cam0[, cam1]) image of the selected frames."""
        stereo = self.mode == "stereo_vo"
        pending: dict[str, CameraFrame] = {}
        for item in self.dataset.stream(self.start, self.max_frames):
            if not isinstance(item, CameraFrame):
                continue
            pending[item.cam_id] = item
            if "cam0" not in pending or (stereo and "cam1" not in pending):
                continue
            left = pending.pop("cam0")
            right = pending.pop("cam1") if stereo else None
            if self.stamps and left.stamp <= self.stamps[-1]:
                raise InputError(left.path, f"image stamp {float(left.stamp)!r} is not after "
                                            f"{float(self.stamps[-1])!r}")
            self.observations.append(self.tracker.step(left.image(), None if right is None else right.image()))
            self.stamps.append(left.stamp)
            if self.on_frame is not None:
                self.on_frame(len(self.stamps))
        if len(self.stamps) < 6:
            raise InputError(self.dataset.path, f"only {len(self.stamps)} camera frames: at least 6 are needed")

    def estimate(self) -> tuple[Trajectory, str, dict]:
        """The trajectory for the mode, the ATE alignment it needs and extra metrics."""
        dataset, config, observations = self.dataset, self.config, self.observations
        stamp_array = np.asarray(self.stamps)
        extra: dict = {}
        if config.camera.height_m is not None and self.mode != "mono_vo":
            log.warning("camera.height_m is for monocular VO without an IMU; %s has its scale and ignores it",
                        self.mode)
        if self.mode == "stereo_vo" and config.vio.backend == "ekf":
            raise InputError(self.dataset.path, "vio.backend ekf: the filter's prediction is the IMU's, and this "
                                                "recording's stereo VO has no IMU (full or fixed_lag)")
        if self.mode == "stereo_vo":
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
            options = stereo_options(False, config.vio.backend, *config.vio.window("stereo"))
            result = smooth_stereo(recording, stamp_array, list(range(len(observations))), None, None, None,
                                   config.camera.measurement_sigma_px, options)
            extra["vio"] = backend_summary(result.estimator, result.latency_s)
            return result.trajectory, "se3", extra
        if self.mode == "mono_vio":
            trajectory, estimator = _mono_vio(dataset, observations, stamp_array, self.calibration, config)
            if isinstance(estimator, MsckfEstimator):  # a filter: no graph behind its estimate
                extra["vio"] = msckf_summary(estimator)
                return trajectory, "se3", extra
            extra["vio"] = backend_summary(estimator)
            # the smoother as a pose graph (T_world_imu nodes): imu and vio edges per keyframe step
            edges = estimator.export_edges()
            graph_json_text, graph_g2o_text = trajectory_graph_texts(trajectory, edges)
            self.run.write_text("graph.json", graph_json_text)
            self.run.write_text("graph.g2o", graph_g2o_text)
            extra["graph_edges"] = {kind: sum(e.kind == kind for e in edges) for kind in ("imu", "vio")}
            return trajectory, "se3", extra
        if config.camera.height_m is None:
            return mono_vo(observations, stamp_array, self.K, config.camera.ransac_threshold_px), "sim3", extra
        trajectory, heights = mono_vo_ground(observations, stamp_array, self.K, config.camera.ransac_threshold_px)
        try:
            ground = scale_from_heights(heights, config.camera.height_m)
        except ValueError as exc:
            raise InputError(self.dataset.path, str(exc)) from exc
        log.info("monocular scale from the camera height (%.2f m): %.4f m per VO unit, %d of %d frame pairs "
                 "with a ground plane", config.camera.height_m, ground.scale, ground.frames_with_ground,
                 ground.frame_pairs)
        extra["ground_scale"] = {"camera_height_m": config.camera.height_m, "m_per_vo_unit": ground.scale,
                                 "m_per_vo_unit_from_median": ground.median_scale,
                                 "frame_pairs_with_ground": ground.frames_with_ground,
                                 "frame_pairs": ground.frame_pairs,
                                 "height_iqr_over_peak": ground.height_iqr_over_peak}
        return scaled(trajectory, ground.scale), "se3", extra

    def write_partial(self) -> None:
        """Nothing is estimated before the end: tracks alone are not written."""

    def metrics(self, status: str, error: str | None = None) -> dict:
        data = {"status": status, "slam_app_version": __version__, "pipeline": self.mode,
                "dataset": self.dataset.summary(), "frames": {"camera_frames": len(self.stamps)}}
        if error is not None:
            data["error"] = error
        return data


def run_visual(dataset: Dataset, config: SlamConfig, run: RunDirectory, start: int = 0,
               max_frames: int | None = None, on_frame: Callable[[int], None] | None = None) -> dict:
    """Map a camera (+ IMU) recording into ``run``; returns metrics.json's content."""
    return run_lifecycle(lambda: VisualMappingJob(dataset, config, run, start, max_frames, on_frame), config, run)


def _mono_vio(dataset: Dataset, observations: list[dict], stamps: np.ndarray, calibration, config: SlamConfig
              ) -> tuple[Trajectory, VioEstimator | MsckfEstimator]:
    """cam0 tracks (undistorted to normalised coordinates) + IMU in the smart-factor smoother,
    or the error-state EKF (``vio.backend: ekf``); attitude and gyro bias from the static start.
    Returns T_world_imu (the smoother's keyframes, or the filter's estimate at every frame)."""
    imu: ImuBatch = dataset.imu
    check_imu(imu, str(dataset.path))
    init = static_init(imu, str(dataset.path))
    fx = calibration.intrinsics[0]
    T_base_imu = dataset.calibration.T_base_imu if dataset.calibration.T_base_imu is not None else np.eye(4)
    T_imu_cam = np.linalg.inv(T_base_imu) @ calibration.T_base_cam
    rig = CameraRig.mono(gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0), T_imu_cam, sigma=1.0 / fx)
    params = combined_params(dataset.calibration.imu_noise)
    if config.vio.backend == "ekf":
        estimator: VioEstimator | MsckfEstimator = MsckfEstimator(params, rig,
                                                                  MsckfOptions(max_clones=config.vio.ekf_clones))
    else:
        lag_s, step_s = config.vio.window("mono")
        estimator = VioEstimator(params, rig, VioOptions(keyframe_every=1, backend=config.vio.backend, lag_s=lag_s,
                                                         marginalise_step_s=step_s))
    def normalised(frame: dict[int, tuple[float, float]]) -> dict[int, tuple[float, ...]]:
        if not frame:
            return {}
        ids = list(frame)
        return {i: tuple(p) for i, p in zip(ids, undistort_normalized(np.array([frame[i] for i in ids]), calibration))}

    estimator.initialize(float(stamps[0]), init.T_world_imu(), np.zeros(3), init.bias(), normalised(observations[0]))
    for stamp, frame in zip(stamps[1:], observations[1:]):
        if frame:
            estimator.add_frame(float(stamp), normalised(frame), imu)
    keyframe_stamps, poses = estimator.finish()
    return Trajectory(keyframe_stamps, poses), estimator
