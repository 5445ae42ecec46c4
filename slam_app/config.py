"""Run configuration: pydantic models, YAML load / dump, presets in ``slam_app/presets``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from kiss_icp.config import config as kiss_config
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from slam_app.choices import Factorization, Initialization, OdometryKind, RobustKernel
from slam_app.errors import InputError

PRESET_DIR = Path(__file__).parent / "presets"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class DatasetConfig(_Strict):
    name: str | None = Field(None, description="loader name; None guesses it from the path")
    nominal_period_s: float = Field(
        0.1, gt=0, description="scan period used when a folder has no times.txt (s)"
    )
    lidar_topic: str | None = Field(None, description="rosbag PointCloud2 topic (auto if None)")
    imu_topic: str | None = Field(None, description="rosbag Imu topic (auto if None)")
    gt_path: str | None = Field(None, description="ground truth file (KITTI or TUM)")


class LoamConfig(_Strict):
    """LOAM-style edge / plane feature registration (``lidar.odometry: loam | hybrid``)."""

    sensor: Literal["auto", "measured", "hdl64", "hdl32", "vlp16", "vlp32", "os1-64", "os1-128", "livox"] = Field(
        "auto", description="ring model: auto = the data's ring field if any, else ring_elevations_deg (measured), "
        "else hdl64 for elevations spanning >= 20 deg below the horizon, else the kNN curvature (non-repetitive "
        "sensors); livox = the kNN curvature")
    ring_elevations_deg: list[float] | None = Field(
        None, min_length=2, description="the sensor's ring elevations (deg, low to high; the sensor profile measures "
        "them): each point goes to the nearest ring")
    curvature_half_window: int = Field(5, ge=2, description="points each side along a ring")
    sectors_per_ring: int = Field(6, ge=1)
    edges_per_sector: int = Field(20, ge=1, description="sharpest points kept per ring sector")
    edge_threshold: float = Field(0.1, gt=0, description="curvature above which a point may be an edge")
    plane_threshold: float = Field(0.05, gt=0, description="curvature below which a point may be planar")
    occlusion_ratio: float = Field(0.1, gt=0, description="depth jump (relative) that marks an occlusion")
    edge_voxel: float = Field(0.4, gt=0, description="m, scan and map downsampling of edge features")
    plane_voxel: float = Field(0.8, gt=0, description="m, scan and map downsampling of planar features")
    map_radius: float = Field(80.0, gt=0, description="m kept around the sensor in the local feature map")
    neighbours: int = Field(5, ge=3)
    max_neighbour_distance: float = Field(1.0, gt=0, description="m")
    outer_iterations: int = Field(3, ge=1, description="re-associations per scan")
    inner_iterations: int = Field(4, ge=1, description="Gauss-Newton steps per association")
    robust_scale: float = Field(0.1, gt=0, description="m, Cauchy kernel scale on the residuals")
    still_hypothesis_margin: float | None = Field(
        None, gt=0, description="also register from the last pose (no motion) and keep that result when it has this "
        "factor more correspondences than the constant-velocity one (e.g. 1.1); for hand-held motion, where the "
        "constant-velocity guess can be far off. None = off (one registration per scan)")
    hybrid_order: Literal["kiss_then_loam", "loam_then_kiss"] = Field(
        "kiss_then_loam", description="hybrid: kiss_then_loam = KISS-ICP's motion seeds LOAM, whose pose is the "
        "output; loam_then_kiss = LOAM's pose seeds KISS-ICP, whose pose is the output")


def _check_positive(**values: float | None) -> None:
    for name, value in values.items():
        if value is not None and value <= 0:
            raise ValueError(f"{name} must be positive, got {value}")


class KissMappingConfig(kiss_config.MappingConfig):
    """kiss-icp's ``mapping`` section (its voxel map; fields as kiss-icp documents them)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)
    voxel_size: float | None = Field(None, gt=0, description="m; None = lidar.max_range / 100, as kiss-icp does")

    @model_validator(mode="after")
    def _check(self) -> KissMappingConfig:
        _check_positive(max_points_per_voxel=self.max_points_per_voxel)
        return self


class KissRegistrationConfig(kiss_config.RegistrationConfig):
    """kiss-icp's ``registration`` section (its ICP loop)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)
    max_num_threads: int = Field(1, ge=0, description="registration threads; 1 gives bit-identical runs, "
                                 "0 = all cores (their parallel sums vary in the last bits from run to run)")

    @model_validator(mode="after")
    def _check(self) -> KissRegistrationConfig:
        _check_positive(max_num_iterations=self.max_num_iterations, convergence_criterion=self.convergence_criterion)
        return self


class KissAdaptiveThresholdConfig(kiss_config.AdaptiveThresholdConfig):
    """kiss-icp's ``adaptive_threshold`` section: the ICP correspondence distance adapts to the
    recent motion from ``initial_threshold`` (m) unless ``fixed_threshold`` (m) is set."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    @model_validator(mode="after")
    def _check(self) -> KissAdaptiveThresholdConfig:
        _check_positive(initial_threshold=self.initial_threshold, fixed_threshold=self.fixed_threshold)
        return self


class KissConfig(_Strict):
    """kiss-icp's own configuration sections, passed to ``kiss_icp.config.KISSConfig`` as they are
    (its ``data`` section comes from ``lidar.max_range`` / ``min_range`` / ``deskew``)."""

    mapping: KissMappingConfig = KissMappingConfig()
    registration: KissRegistrationConfig = KissRegistrationConfig()
    adaptive_threshold: KissAdaptiveThresholdConfig = KissAdaptiveThresholdConfig()


class KissStartConfig(_Strict):
    """How KISS-ICP starts (and GenZ-ICP: ``plane_scans``): their first scans see a map of one
    or a few sweeps, where the rings a spinning lidar draws on flat ground lie at the same ranges
    in every sweep and pull point-to-point ICP towards no motion."""

    plane_scans: int = Field(20, ge=0, description="the first scans of a sensor that sees all around (a spinning "
                             "one) are registered point-to-plane against the young local map (ground then "
                             "constrains height, roll and pitch only); 0 = KISS-ICP's point-to-point from the "
                             "first scan, as for a solid-state sensor, whose scans draw no rings")
    search_first_motion: bool = Field(True, description="with per-point times: deskew the first scan with the motion "
                                      "the second one gives, registering the second again until that motion stops "
                                      "changing (else the first scan is mapped as if the sensor stood still)")


class SweepTimesConfig(_Strict):
    """Per-point times from azimuth for spinning scans stored without them. The sweep defaults
    are KITTI's Velodyne HDL-64E as kiss-icp's KITTI loader models it (the kitti preset turns them
    on); off by default, since a wrong model deskews worse than none and the point order does not
    tell the model (kitti_hdl64_101's files go round counter-clockwise; the model that fits the
    official KITTI 00 poses turns clockwise)."""

    enabled: bool = Field(False, description="give scans without per-point times the times of a spinning sweep "
                          "from each point's azimuth, so that deskewing works (a scan that does not see all "
                          "around, 330 deg of azimuth, gets none)")
    period_s: float = Field(0.1, gt=0, description="one turn of the sensor (s)")
    direction: Literal["cw", "ccw"] = Field("cw", description="which way the sensor turns, seen from above")
    start_azimuth_deg: float = Field(180.0, description="where a sweep begins (0 = the lidar's +x, 90 = +y)")
    stamp_fraction: float = Field(0.5, ge=0, le=1, description="where the scan stamp lies in the sweep "
                                  "(0 = its start, 1 = its end; KITTI's is when the sensor faces forward)")


class GenzConfig(_Strict):
    """GenZ-ICP's settings (``lidar.odometry: genz``; the defaults are the genz-icp package's)."""

    voxel_size: float = Field(0.3, gt=0, description="m: the local map's voxel, and the first scan's source voxel "
                              "(later ones adapt towards desired_num_voxelized_points)")
    desired_num_voxelized_points: int = Field(2000, ge=10, description="source points per scan the adaptive voxel "
                                              "aims at")
    planarity_threshold: float = Field(0.2, gt=0, description="a map neighbourhood flatter than this is planar "
                                       "(point-to-plane), else point-to-point")
    max_points_per_voxel: int = Field(1, ge=1)
    map_cleanup_radius: float = Field(100.0, gt=0, description="m kept around the sensor in the local map")
    max_num_iterations: int = Field(100, ge=1)
    convergence_criterion: float = Field(1e-4, gt=0)
    initial_threshold: float = Field(2.0, gt=0, description="m: the correspondence threshold until the sensor moved")
    min_motion_th: float = Field(0.1, gt=0, description="m: motion below which the threshold does not adapt")


SelfCheckStart = Literal["no motion", "scan to scan", "other backend", "coarse voxel"]


class SelfCheckConfig(_Strict):
    """The odometry's self-check (every backend, ``lidar/self_check.py``)."""

    enabled: bool = Field(True, description="register a scan whose inliers collapse, whose Hessian turns degenerate "
                          "or whose motion jumps again from the other starts, keeping the result with the most "
                          "inliers")
    starts: list[SelfCheckStart] | None = Field(
        None, min_length=1, description="the starts a checked scan is registered again from, in this order (a tie "
        "keeps the earlier): no motion since the last scan; the motion a coarse-to-fine ICP of the scan against the "
        "last one finds; the other backend's registration on this backend's map (GenZ-ICP's for KISS-ICP, "
        "KISS-ICP's for the others); the backend's own at twice its voxel. None = the backend's: all four for LOAM "
        "and KISS-ICP, the first two for GenZ-ICP")
    inlier_drop: float = Field(0.85, gt=0, le=1, description="check a registration whose inlier share is below this "
                               "fraction of the median of the last 10 scans'")
    jump: float = Field(1.0, gt=0, description="check a registration that moves the predicted pose by more than "
                        "this times the predicted step (at least 0.1 m / 2 deg)")

    @field_validator("starts")
    @classmethod
    def _unique_starts(cls, starts: list[str] | None) -> list[str] | None:
        if starts is not None and len(set(starts)) < len(starts):
            raise ValueError(f"a start is listed twice: {starts}")
        return starts


class LidarConfig(_Strict):
    """Lidar odometry: the range crop and deskewing every backend shares, the backend choice,
    KISS-ICP's settings and LOAM's."""

    profile_scans: int = Field(
        5, ge=0, description="the first scans measured for the sensor profile (rings, field of view, ranges, "
        "period); the settings that depend on the sensor follow from it unless the config sets them "
        "(lidar/sensor_defaults.py). 0 = no profile: every setting as configured")
    odometry: OdometryKind = Field(
        OdometryKind.kiss, description="kiss = KISS-ICP; loam = edge/plane features; hybrid = one after the other "
        "(lidar.loam.hybrid_order); genz = GenZ-ICP (adaptive point-to-plane / point-to-point)")
    max_range: float = Field(100.0, gt=0, description="m; points farther away are dropped")
    min_range: float = Field(0.0, ge=0, description="m; points closer are dropped")
    deskew: bool = Field(True, description="correct each point for the motion during the sweep when the scan has "
                         "per-point times")
    imu_deskew: bool = Field(True, description="with deskewing and an IMU whose rotation to the lidar is known: each "
                             "point moved to the sweep's middle by the gyro's rotation and the velocity of the last "
                             "two registrations (lidar/imu_deskew.py), in place of the odometry's own deskewing")
    gap_scaled_guess: bool = Field(True, description="a scan after a frame gap (and the one after it), in a "
                                   "recording with regular scan steps, starts from the motion guess scaled to its "
                                   "own step (lidar/scan_gaps.py); not for scans with per-point times")
    imu_prediction: bool = Field(False, description="with an IMU and kiss odometry: the gyro's rotation over each "
                                 "scan step replaces KISS-ICP's constant-velocity rotation guess (and so drives its "
                                 "deskewing)")
    kiss: KissConfig = KissConfig()
    kiss_start: KissStartConfig = KissStartConfig()
    sweep_times: SweepTimesConfig = SweepTimesConfig()
    self_check: SelfCheckConfig = SelfCheckConfig()
    loam: LoamConfig = LoamConfig()
    genz: GenzConfig = GenzConfig()

    def effective_voxel_size(self) -> float:
        voxel = self.kiss.mapping.voxel_size
        return voxel if voxel is not None else self.max_range / 100.0


class KeyframeConfig(_Strict):
    distance_m: float = Field(1.0, ge=0, description="new keyframe after this translation (m)")
    angle_deg: float = Field(10.0, ge=0, description="or after this rotation (deg)")
    voxel_size: float | None = Field(
        None, gt=0, description="downsampling of stored keyframe scans (m); None reuses KISS-ICP's "
        "map-resolution downsample (lidar voxel / 2) at no extra cost")


class LoopConfig(_Strict):
    """Pose graph and lidar loop closure (Scan Context + point-to-plane ICP verification)."""

    enabled: bool = Field(True, description="search for loop closures and add the verified ones to the pose graph")
    effective_points: float = Field(
        800.0, gt=0, description="loop edges' information, and odometry edges' unless "
        "graph.*.odometry_effective_points says otherwise: the registration Hessian's shape, scaled as this many "
        "independent point residuals at the inlier RMSE (how it matches the real errors: bench/edge_consistency.py)")
    submap_keyframes: int = Field(1, ge=1, description="keyframes accumulated per place descriptor")
    min_path_gap_m: float = Field(20.0, ge=0, description="skip keyframes less than this much path back")
    ring_key_candidates: int = Field(10, ge=1)
    max_descriptor_distance: float = Field(0.25, gt=0, le=1, description="Scan Context distance threshold")
    radius_m: float = Field(5.0, ge=0, description="radius search in the current estimate (m)")
    sc_rings: int = Field(20, ge=2)
    sc_sectors: int = Field(60, ge=4)
    sc_max_radius_m: float = Field(80.0, gt=0)
    sc_height_offset_m: float = Field(2.0, description="added to z before taking bin maxima (sensor height)")
    icp_correspondence_schedule_m: list[float] = Field([3.0, 1.5, 0.75], min_length=1)
    min_fitness: float = Field(0.5, gt=0, le=1, description="inlier fraction at the last ICP stage")
    max_rmse_m: float = Field(0.3, gt=0, description="inlier RMSE at the last ICP stage (m)")
    icp_voxel_m: float = Field(0.4, gt=0, description="submap downsampling before verification ICP (m)")
    cooldown_keyframes: int = Field(3, ge=0, description="keyframes without loop search after an accepted loop")
    robust_kernel: RobustKernel = Field(RobustKernel.cauchy, description="robust kernel on loop edges in iSAM2")
    robust_param: float = Field(1.0, gt=0, description="the loop kernel's scale (whitened units)")


class GraphSolverConfig(_Strict):
    """How the pose graph weighs and solves its odometry edges (a graph without IMU factors)."""

    factorization: Factorization = Field(Factorization.cholesky, description="linear solver of the final batch "
                                         "(GNC and LM); with IMU factors the LM pass that ends it is QR either way: "
                                         "their bias random walks stop Cholesky's LM short of the optimum")
    isam_factorization: Factorization = Field(
        Factorization.cholesky, description="linear solver of iSAM2 while mapping; cholesky goes on with qr after "
        "an update it calls indeterminate (metrics.json graph.isam_switched_to_qr: the keyframe count then)")
    final_iterations: int = Field(100, ge=1, description="iterations of the final batch optimisation (GNC / LM)")
    relinearize_threshold: float = Field(0.1, gt=0, description="iSAM2 relinearises a variable once its estimate "
                                         "moved this far from its linearisation point (the tangent vector's largest "
                                         "element: rad, m, m/s; IMU biases, in rad/s and m/s^2, stay below it)")
    odometry_kernel: RobustKernel = Field(RobustKernel.none, description="robust kernel on odometry edges")
    odometry_kernel_param: float = Field(3.0, gt=0, description="the odometry kernel's scale (whitened units)")
    odometry_effective_points: float | None = Field(
        None, gt=0, description="odometry edges' information: the registration Hessian's shape, scaled as this "
        "many independent point residuals at the inlier RMSE; None = loop.effective_points (one scale for "
        "odometry and loop edges)")


class GraphWithImuConfig(GraphSolverConfig):
    """The same, once IMU factors are in the graph: robust odometry edges so that the IMU can
    outvote one bad registration, and their information calibrated against the IMU's."""

    final_iterations: int = Field(500, ge=1, description="iterations of the final batch optimisation (GNC / LM)")
    odometry_kernel: RobustKernel = Field(RobustKernel.cauchy, description="robust kernel on odometry edges")
    odometry_effective_points: float | None = Field(
        1000.0, gt=0, description="odometry edges' information scale against the IMU's (see odometry_effective_points "
        "of graph.lidar_only; None = loop.effective_points)")
    gravity_window_s: float = Field(10.0, gt=0, description="the IMU chain starts once the keyframes the IMU covers "
                                    "span this long (s): gravity and the first velocity are fitted to them")
    measure_gyro: bool = Field(True, description="at the IMU chain's start, align the gyro with those keyframes' "
                               "rotations and raise its white noise to the RMS of its rotations against the lidar's "
                               "(never below the data sheet's); the clock offset found is reported (applied only for "
                               "an IMU with no calibration); metrics.json graph.imu.gyro_calibration")
    bias_walk_from_gps: bool = Field(True, description="with GPS fixes in the recording: scale the IMU's bias random "
                                     "walks by the factor its GPS-INS innovations are consistent with "
                                     "(gps_ins.calibrate_bias_walk over the recording's IMU and GPS) before the IMU "
                                     "factors use them; metrics.json imu_noise")


class GraphCameraConfig(_Strict):
    """Camera edges in the lidar graph: before mapping, a vision-only stereo smoother (full, iSAM2)
    runs over the camera frames of the mapped span; a keyframe's camera edge (see ``edges``) to
    the one before is that smoother's motion between the camera frames at the two stamps (its
    steps between consecutive frames composed, each with the covariance of their joint
    marginal)."""

    edges: Literal["weak_lidar", "every_keyframe"] = Field(
        "weak_lidar", description="weak_lidar: a camera edge only for the keyframe steps the lidar holds weakly (a "
        "frame gap in the step, or its registration weak or degenerate: graph.weak_lidar_ratio); every_keyframe: one "
        "for every step")
    stamp_tolerance_s: float = Field(0.005, ge=0, description="a keyframe gets a camera edge only where a camera "
                                     "frame lies this close to its stamp (s)")
    max_span_s: float = Field(10.0, gt=0, description="no camera edge between keyframes farther apart than this (s)")


class GraphConfig(_Strict):
    """The keyframe pose graph (iSAM2 while mapping, a batch optimisation at the end)."""

    enabled: bool = Field(True, description="keep a pose graph and optimise it; false = odometry only, no loops")
    imu_factors: bool = Field(True, description="with an IMU and its calibration: IMU preintegration factors between "
                              "keyframes")
    gps_factors: bool = Field(True, description="with GPS fixes and the lidar's place in the IMU frame: the final "
                              "batch is solved again with a position factor per fix (on the keyframe before it, "
                              "carried there by the lidar odometry; a Huber kernel, the georeference fit's gate) "
                              "and the odometry world's pose in the GPS frame; metrics.json graph.gps")
    camera_factors: bool = Field(True, description="with a stereo camera stream (recorded tracks) and its place "
                                 "relative to the lidar: the camera's motion between keyframes as edges (kind camera; "
                                 "graph.camera), and, for a scan after a frame gap, the odometry's start (not for "
                                 "kiss / genz on scans with point times: they deskew the sweep with that motion)")
    camera: GraphCameraConfig = GraphCameraConfig()
    weak_lidar_ratio: float = Field(
        0.2, gt=0, lt=1, description="a keyframe step's lidar registration is degenerate where its worst-held "
        "direction of translation (point-to-plane, against the last keyframe's scan) holds less than this share of "
        "the median of the last 100 steps that held (the last 100 steps once none held for 60 s; after a degenerate "
        "step: 2.5 times this), weak below 2.5 times "
        "this; a weak step gets a camera edge; a degenerate one's odometry edge keeps almost none of its information "
        "along that direction and takes its translation there from the camera or the IMU, every scan is then a "
        "keyframe (with a camera or IMU) and no loop is searched from or to it; metrics.json graph.weak_lidar_steps")
    initialization: Initialization = Field(
        Initialization.auto, description="where the final batch starts: file = the iSAM2 estimate; chordal / shonan "
        "= a global guess from the pose edges alone; auto = the chordal guess when its error is lower")
    gnc_inlier_probability: float = Field(
        0.99, gt=0, lt=1, description="the final batch's GNC keeps a loop edge whose cost is below this quantile of "
        "the chi-square distribution: a loop is an outlier where its information says it is improbable")
    lidar_only: GraphSolverConfig = GraphSolverConfig()
    with_imu: GraphWithImuConfig = GraphWithImuConfig()


class CameraConfig(_Strict):
    """Camera front-end and visual (inertial) odometry for recordings without lidar."""

    tracker: Literal["klt", "orb"] = Field("klt", description="KLT optical flow, or ORB descriptors matched")
    max_features: int = Field(400, gt=8)
    clahe: bool = Field(True, description="CLAHE contrast equalisation (else global histogram equalisation)")
    fb_threshold_px: float = Field(1.0, gt=0, description="forward-backward KLT check")
    ransac_threshold_px: float = Field(1.0, gt=0, description="essential-matrix RANSAC")
    use_imu: bool = Field(True, description="visual-inertial when the recording has an IMU")
    height_m: float | None = Field(
        None, gt=0, description="the camera's height above the ground (m): monocular VO without an IMU takes its "
        "metric scale from the ground plane below the horizon (KITTI: 1.65); None: up to scale")
    stereo: bool = Field(True, description="use a rectified right camera when there is one")
    measurement_sigma_px: float = Field(1.0, gt=0)
    stereo_disparity_offset_px: float | None = Field(
        None, description="px added to every stereo disparity (a principal-point mismatch of the rectified pair); "
        "None = estimate it from the tracks (PnP consistency of near and far points, no reference needed)")


class VioConfig(_Strict):
    """The smoother behind stereo VO and mono VIO (recordings without lidar)."""

    backend: Literal["full", "fixed_lag", "ekf"] = Field(
        "full", description="full: iSAM2 over every keyframe; fixed_lag: gtsam's incremental fixed-lag smoother "
        "over the last lag_s seconds (bounded per-frame latency, no whole-history refinement); ekf: an error-state "
        "EKF with camera-pose clones (MSCKF: the IMU predicts, each ended track updates; needs the IMU)")
    ekf_clones: int = Field(11, ge=3, description="ekf: camera-pose clones in the filter's window (the newest "
                            "included)")
    lag_s: float | None = Field(None, gt=0, description="fixed-lag window in seconds; None: 4 s for mono VIO, "
                                "0.5 s for stereo (fixed_lag only, as is marginalise_step_s)")
    marginalise_step_s: float | None = Field(
        None, ge=0, description="fixed lag: marginalise this many seconds of keyframes at a time (one long update "
        "a step, short ones between); 0: every keyframe; None: 1 s (at most a quarter of the window) for mono "
        "VIO, 0 for stereo")

    def window(self, rig: Literal["mono", "stereo"]) -> tuple[float, float]:
        """(lag_s, marginalise_step_s) for a rig, the defaults filled in."""
        lag_s = self.lag_s if self.lag_s is not None else (4.0 if rig == "mono" else 0.5)
        if self.marginalise_step_s is not None:
            return lag_s, self.marginalise_step_s
        return lag_s, min(1.0, lag_s / 4) if rig == "mono" else 0.0

    @model_validator(mode="after")
    def _step_inside_window(self) -> VioConfig:
        for rig in ("mono", "stereo"):
            lag_s, step_s = self.window(rig)
            if step_s >= lag_s:
                raise ValueError(f"vio.marginalise_step_s ({step_s}) must be shorter than the window "
                                 f"(vio.lag_s: {lag_s} for {rig} cameras)")
        return self


class MapConfig(_Strict):
    voxel_size: float = Field(0.2, gt=0, description="voxel of the global map.ply (m)")


MallocMiB = Annotated[int, Field(gt=0, lt=2048)]  # mallopt takes an int of bytes


class RunConfig(_Strict):
    max_bad_scan_fraction: float = Field(
        0.2, ge=0, le=1, description="fail the run when more scans than this are unusable"
    )
    checkpoint_interval_s: float | None = Field(
        2.0, ge=0, description="write the state `map --resume` goes on from at a keyframe at most this often (s), "
        "and never more than 2 % of the time; a resumed run redoes the scans since the last one. None: no "
        "checkpoints (a resumed run starts from the first scan). The trajectory and keyframe index are written as "
        "scans are registered, whatever this is")
    malloc_thresholds_mb: tuple[MallocMiB, MallocMiB] | None = Field(
        (64, 1024), description="glibc only: malloc's mmap and trim thresholds (MiB) fixed for the process when a "
        "mapping run starts, instead of glibc's, which move with the largest block freed (a checkpoint's "
        "buffers); for the whole process (mallopt cannot be undone). None leaves malloc as it is, and so does an "
        "environment that chooses it (a MALLOC_* variable, GLIBC_TUNABLES' malloc settings, a preloaded allocator)")


class LocalizeConfig(_Strict):
    """`slam-app localize`: tracking a recording in a saved run's map, and finding it there."""

    search_correspondence_schedule_m: list[float] = Field(
        [6.0, 2.0, 1.0], min_length=1, description="registration from a place hypothesis, the initial pose or a "
        "retry of a poorly explained scan: one KISS-ICP alignment per stage at this correspondence distance (m; its "
        "kernel a third of it)")
    inlier_distance_m: float | None = Field(
        None, gt=0, description="a scan point is explained by the map when a map point is this close after "
        "registration (m); None = half the lidar voxel size (the spacing of the stored keyframe points)")
    min_fitness: float = Field(0.85, gt=0, le=1, description="share of the scan's points the map must explain for "
                               "a scan to count as localised")
    refine_correspondence_m: float | None = Field(
        None, gt=0, description="each tracked scan's registration ends with one alignment at this correspondence "
        "distance (m; its kernel a third of it); None = the lidar voxel size")
    local_search_step_m: float = Field(
        0.3, ge=0, description="after a constant-velocity guess more than odometry_guess_above_m off, the scan's "
        "best registration is tried again from this far to either side along each map axis (m), and the one whose "
        "points lie closest to the map's kept; 0 = off")
    score_voxel_fraction: float = Field(
        0.1, gt=0, le=1, description="registrations of one scan from several starts are compared by the mean "
        "distance of its points to the map's points, each cut at inlier_distance_m, the map thinned to this "
        "fraction of the lidar voxel size (the fitness uses the map at half a voxel)")
    odometry_guess_above_m: float = Field(
        0.1, ge=0, description="when the last constant-velocity guess was further off than this (m), the next scan "
        "is registered against the recording's own recent scans first and against the map from there, then "
        "again coarse to fine from that guess and from no motion, and searched around (local_search_step_m); "
        "not for scans the recording's odometry deskews, whose guess is that odometry's")
    retry_below_fitness: float = Field(0.9, gt=0, le=1, description="a tracked scan the map explains less of is "
                                       "registered again, coarse to fine, from the motion guess and from no motion; "
                                       "of the results, the one whose points lie closest to the map's is kept")
    relocalize_min_fitness: float = Field(0.85, gt=0, le=1, description="share of the scan's points the map must "
                                          "explain for a pose found by place recognition (or a given initial pose)")
    relocalize_ambiguity_margin: float = Field(
        0.1, ge=0, le=1, description="a found pose is trusted only when every other hypothesis more than "
        "relocalize_distinct_m away explains at least this much less of the scan (else: try the next scan)")
    relocalize_distinct_m: float = Field(2.0, gt=0, description="hypotheses farther apart than this are distinct (m)")
    relocalize_candidates: int = Field(5, ge=1, description="map keyframes verified by registration per search "
                                       "(the nearest by Scan Context distance)")
    relocalize_max_descriptor_distance: float = Field(0.5, gt=0, le=1, description="Scan Context distance above "
                                                      "which a map keyframe is no candidate")
    relocalize_after_lost: int = Field(0, ge=0, description="scans lost in a row (the map explains too little of "
                                       "them from the motion guess) before the map is searched again; 0 = at once, "
                                       "on the first such scan")
    end_margin_m: float = Field(0.5, ge=0, description="a scan more than this past either end of the map run's "
                                "path is outside the map (m)")
    max_path_distance_m: float = Field(10.0, gt=0, description="a scan farther than this from the map run's path is "
                                       "outside the map (m)")


class GpsInsConfig(_Strict):
    """IMU + GPS with no lidar (a manifest with imu and gps streams): ``slam_app.graph.gps_ins``."""

    fix_every: int = Field(1, ge=1, description="a state at every fix, a GPS factor at every n-th (1: all)")
    gps_sigma_m: float = Field(0.3, gt=0, description="a fix's noise per axis (m) when the manifest gives none")
    huber_k: float = Field(1.345, gt=0, description="the GPS factors' Huber threshold (sigmas)")
    gate_probability: float = Field(0.9999, gt=0, le=1, description="a fix whose innovation is less likely than "
                                    "this under the IMU's prediction is left out (1: no gate)")
    calibrate_bias_walk: bool = Field(True, description="raise the IMU's bias random walks (x1, 3, 10, ...) until "
                                      "the GPS innovations are consistent with them; off: the data sheet's")


class SlamConfig(_Strict):
    dataset: DatasetConfig = DatasetConfig()
    lidar: LidarConfig = LidarConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    graph: GraphConfig = GraphConfig()
    loop: LoopConfig = LoopConfig()
    camera: CameraConfig = CameraConfig()
    vio: VioConfig = VioConfig()
    map: MapConfig = MapConfig()
    localize: LocalizeConfig = LocalizeConfig()
    gps_ins: GpsInsConfig = GpsInsConfig()
    run: RunConfig = RunConfig()


#: Keys of earlier versions and where each lives now.
MOVED_KEYS: dict[str, str] = {
    "lidar.voxel_size": "lidar.kiss.mapping.voxel_size",
    "lidar.max_points_per_voxel": "lidar.kiss.mapping.max_points_per_voxel",
    "lidar.max_num_iterations": "lidar.kiss.registration.max_num_iterations",
    "lidar.convergence_criterion": "lidar.kiss.registration.convergence_criterion",
    "lidar.max_num_threads": "lidar.kiss.registration.max_num_threads",
    "lidar.initial_threshold": "lidar.kiss.adaptive_threshold.initial_threshold",
    "lidar.min_motion_th": "lidar.kiss.adaptive_threshold.min_motion_th",
    "lidar.fixed_threshold": "lidar.kiss.adaptive_threshold.fixed_threshold",
    "lidar.imu_factors": "graph.imu_factors",
    "lidar.imu_odometry_cauchy": "graph.with_imu.odometry_kernel_param",
    "lidar.imu_odometry_effective_points": "graph.with_imu.odometry_effective_points",
    "loop.optimize": "graph.enabled",
    "lidar.loam.self_check": "lidar.self_check.enabled",
    "lidar.loam.self_check_inlier_drop": "lidar.self_check.inlier_drop",
    "lidar.loam.self_check_jump": "lidar.self_check.jump",
    "graph.camera.weak_lidar_ratio": "graph.weak_lidar_ratio",
}


#: Keys of earlier versions that are gone, and why.
REMOVED_KEYS: dict[str, str] = {
    "run.flush_interval_s": "the trajectory and keyframe index are now written as scans are registered; "
                            "run.checkpoint_interval_s sets how often the state for map --resume is written",
}


def _holder(data: dict[str, Any], dotted: str) -> tuple[dict[str, Any] | None, str]:
    """The mapping that holds the dotted key's last part in ``data`` (None where a section is
    missing), and that part."""
    *sections, key = dotted.split(".")
    node: Any = data
    for section in sections:
        node = node.get(section) if isinstance(node, dict) else None
    return (node if isinstance(node, dict) else None), key


def _old_key(data: dict[str, Any]) -> str | None:
    """The message for the first key of an earlier version in ``data``, or None."""
    for old, message in [*((o, f"has moved to {n}") for o, n in MOVED_KEYS.items()),
                         *((o, f"is gone: {why}") for o, why in REMOVED_KEYS.items())]:
        node, key = _holder(data, old)
        if node is not None and key in node:
            return f"config key {old} {message}"
    return None


def _moved_to_now(data: dict[str, Any]) -> dict[str, Any]:
    """``data`` with each of ``MOVED_KEYS`` it holds moved to its new place."""
    for old, new in MOVED_KEYS.items():
        node, key = _holder(data, old)
        if node is None or key not in node:
            continue
        value = node.pop(key)
        *new_sections, new_key = new.split(".")
        target = data
        for section in new_sections:
            target = target.setdefault(section, {})
        target[new_key] = value
    return data


def list_presets() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def _read_yaml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise InputError(path, "config file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except UnicodeDecodeError:
        raise InputError(path, "not a text file (a config is YAML text)") from None
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise InputError(path, f"not valid YAML: {str(exc).splitlines()[0]}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise InputError(path, "config must be a YAML mapping")
    return data


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def load_config(path: str | Path | None = None, preset: str | None = None,
                settings: dict[str, Any] | None = None, base: str | Path | None = None) -> SlamConfig:
    """Defaults, then ``base`` (a YAML file: a map run's config.yaml under ``localize``), the
    preset (if any), the YAML file (if any), then ``settings`` (dotted keys, e.g.
    ``{"lidar.kiss.mapping.voxel_size": 0.5}``: a batch plan's values). ``base`` was written by an
    earlier run: its moved keys are taken to where they live now; the user's files are refused
    with the key's new place."""
    data: dict[str, Any] = _moved_to_now(_read_yaml(Path(base))) if base is not None else {}
    if preset is not None:
        preset_path = PRESET_DIR / f"{preset}.yaml"
        if not preset_path.is_file():
            raise InputError(None, f"unknown preset {preset!r}; presets: {', '.join(list_presets())}")
        data = _merge(data, _read_yaml(preset_path))
    if path is not None:
        data = _merge(data, _read_yaml(Path(path)))
    for dotted, value in (settings or {}).items():
        nested: Any = value
        for part in reversed(dotted.split(".")):
            nested = {part: nested}
        data = _merge(data, nested)
    old = _old_key(data)
    if old is not None:
        raise InputError(path or preset, old)
    try:
        return SlamConfig.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise InputError(path or preset, f"invalid config at {where}: {first['msg']}") from None


def get_setting(config: BaseModel, key: str) -> Any:
    """The value at a dotted key, e.g. ``get_setting(config, "lidar.max_range")``."""
    value: Any = config
    for part in key.split("."):
        value = getattr(value, part)
    return value


def is_set(config: BaseModel, key: str) -> bool:
    """Whether the configuration gave the dotted key a value (a preset, a file, a setting or an
    assignment, ``config.lidar.odometry = ...`` too), as against leaving it at its default."""
    *sections, name = key.split(".")
    model: Any = config
    for part in sections:
        model = getattr(model, part)
    return name in model.model_fields_set


def with_unset(config: SlamConfig, settings: dict[str, Any]) -> tuple[SlamConfig, dict[str, Any]]:
    """A copy of ``config`` with each dotted key of ``settings`` that the configuration did not
    set given that value; returns the copy and the settings it took."""
    updated = config.model_copy(deep=True)
    taken: dict[str, Any] = {}
    for key, value in settings.items():
        if is_set(config, key):
            continue
        *sections, name = key.split(".")
        model: Any = updated
        for part in sections:
            model = getattr(model, part)
        setattr(model, name, value)
        taken[key] = value
    return updated, taken


def dump_config(config: SlamConfig) -> str:
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
