"""Run configuration: pydantic models, YAML load / dump, presets in ``slam_app/presets``."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from slam_app.errors import InputError

PRESET_DIR = Path(__file__).parent / "presets"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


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

    sensor: Literal["auto", "hdl64", "hdl32", "vlp16", "vlp32", "os1-64", "os1-128", "livox"] = Field(
        "auto", description="ring model: auto = the data's ring field if any, else hdl64 for elevations "
        "spanning >= 20 deg below the horizon, else the kNN curvature (non-repetitive sensors)")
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
        "kiss_then_loam", description="hybrid: which registration gives the coarse pose (measured: "
        "see bench/loam_vs_kiss.py)")


class LidarConfig(_Strict):
    """Lidar odometry: KISS-ICP registration settings (passed to kiss_icp.config.KISSConfig), or
    the LOAM feature backend, or both."""

    odometry: Literal["kiss", "loam", "hybrid"] = Field(
        "kiss", description="kiss = KISS-ICP; loam = edge/plane features; hybrid = one after the other")
    imu_factors: bool = Field(True, description="with an IMU (and T_base_lidar, IMU noise): IMU preintegration "
                              "factors between keyframes in the pose graph. Simulated ATE, lidar only -> with them: "
                              "45 s 0.071 -> 0.040 m, 95 s 0.255 -> 0.142 m, 95 s with loops 0.055 -> 0.038 m "
                              "(bench/lidar_inertial_sim.py [--duration])")
    imu_odometry_cauchy: float = Field(3.0, gt=0, description="with IMU factors: Cauchy kernel (whitened units) on "
                                       "the odometry edges, so that the IMU can outvote one bad registration")
    imu_odometry_effective_points: float = Field(
        1000.0, gt=0, description="with IMU factors: the odometry edges' information scale (loop.effective_points "
        "otherwise). At the default 100, KISS-ICP's keyframe edges have a chi-square of 0.41 (95 % trimmed mean) "
        "against the simulator's exact truth instead of 6, which over-weights the IMU; consistency would need "
        "about 1460 (bench/edge_consistency.py), and 1000 came from a first, rougher estimate")
    imu_prediction: bool = Field(False, description="with an IMU: its rotation seeds KISS-ICP's motion guess "
                                 "(and so its deskewing). Off: mixed on the simulator (with the factors, 95 s "
                                 "0.142 -> 0.117 m, 45 s 0.040 -> 0.042 m)")
    loam: LoamConfig = LoamConfig()

    max_range: float = Field(100.0, gt=0, description="m")
    min_range: float = Field(0.0, ge=0, description="m")
    deskew: bool = True
    voxel_size: float | None = Field(None, gt=0, description="m; None = max_range / 100")
    max_points_per_voxel: int = Field(20, gt=0)
    initial_threshold: float = Field(2.0, gt=0, description="m")
    min_motion_th: float = Field(0.1, ge=0, description="m")
    fixed_threshold: float | None = Field(
        None, gt=0, description="m; fixed ICP correspondence threshold instead of KISS-ICP's adaptive one")
    max_num_iterations: int = Field(500, gt=0)
    convergence_criterion: float = Field(1e-4, gt=0)
    max_num_threads: int = Field(1, ge=0, description="KISS-ICP registration threads. 1 (default): runs are "
                                 "reproducible; 0 = all cores, whose parallel sums vary in the last bits from run to "
                                 "run, which loop-closure ICP and the IMU graph amplify to millimetres")

    def effective_voxel_size(self) -> float:
        return self.voxel_size if self.voxel_size is not None else self.max_range / 100.0


class KeyframeConfig(_Strict):
    distance_m: float = Field(1.0, ge=0, description="new keyframe after this translation (m)")
    angle_deg: float = Field(10.0, ge=0, description="or after this rotation (deg)")
    voxel_size: float | None = Field(
        None, gt=0, description="downsampling of stored keyframe scans (m); None reuses KISS-ICP's "
        "map-resolution downsample (lidar voxel / 2) at no extra cost")


class LoopConfig(_Strict):
    """Pose graph and lidar loop closure (Scan Context + point-to-plane ICP verification)."""

    enabled: bool = Field(True, description="search and add loop closures")
    optimize: bool = Field(True, description="keep a pose graph and optimise it (iSAM2 + final LM)")
    effective_points: float = Field(100.0, gt=0, description="scale of registration information (see docs)")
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
    robust_kernel: Literal["cauchy", "dcs"] = "cauchy"
    robust_param: float = Field(1.0, gt=0)


class CameraConfig(_Strict):
    """Camera front-end and visual (inertial) odometry for recordings without lidar."""

    tracker: Literal["klt", "orb"] = Field("klt", description="KLT optical flow, or ORB descriptors matched")
    max_features: int = Field(400, gt=8)
    clahe: bool = Field(True, description="CLAHE contrast equalisation (else global histogram equalisation)")
    fb_threshold_px: float = Field(1.0, gt=0, description="forward-backward KLT check")
    ransac_threshold_px: float = Field(1.0, gt=0, description="essential-matrix RANSAC")
    use_imu: bool = Field(True, description="visual-inertial when the recording has an IMU")
    stereo: bool = Field(True, description="use a rectified right camera when there is one")
    measurement_sigma_px: float = Field(1.0, gt=0)
    stereo_disparity_offset_px: float | None = Field(
        None, description="px added to every stereo disparity (a principal-point mismatch of the rectified pair); "
        "None = estimate it from the tracks (PnP consistency of near and far points, no reference needed)")


class MapConfig(_Strict):
    voxel_size: float = Field(0.2, gt=0, description="voxel of the global map.ply (m)")


class RunConfig(_Strict):
    max_bad_scan_fraction: float = Field(
        0.2, ge=0, le=1, description="fail the run when more scans than this are unusable"
    )
    flush_interval_s: float = Field(
        10.0, ge=0, description="write partial trajectories at most this often (s); every flush rewrites them")


class SlamConfig(_Strict):
    dataset: DatasetConfig = DatasetConfig()
    lidar: LidarConfig = LidarConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    loop: LoopConfig = LoopConfig()
    camera: CameraConfig = CameraConfig()
    map: MapConfig = MapConfig()
    run: RunConfig = RunConfig()


def list_presets() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def _read_yaml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise InputError(path, "config file not found")
    try:
        data = yaml.safe_load(path.read_text())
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


def load_config(path: str | Path | None = None, preset: str | None = None) -> SlamConfig:
    """Defaults, then the preset (if any), then the YAML file (if any)."""
    data: dict[str, Any] = {}
    if preset is not None:
        preset_path = PRESET_DIR / f"{preset}.yaml"
        if not preset_path.is_file():
            raise InputError(None, f"unknown preset {preset!r}; presets: {', '.join(list_presets())}")
        data = _merge(data, _read_yaml(preset_path))
    if path is not None:
        data = _merge(data, _read_yaml(Path(path)))
    try:
        return SlamConfig.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise InputError(path or preset, f"invalid config at {where}: {first['msg']}") from None


def dump_config(config: SlamConfig) -> str:
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
