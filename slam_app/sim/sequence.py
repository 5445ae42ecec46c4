"""Write a simulated sequence to disk in formats the real loaders read, cached by its
parameters: ``lidar/`` (a scan folder: binary PCD with x y z intensity t, times.txt, poses.txt
as TUM in the first lidar frame) and ``mav0/`` (EuRoC IMU + ground truth)."""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from slam_app.sim.sensors import (
    ImuModel,
    LidarModel,
    StereoModel,
    observe_landmarks,
    simulate_imu,
    simulate_scan,
)
from slam_app.sim.world import Road, RoadLoop, StadiumRoad, build_world
from slam_app.trajectory import Trajectory, format_tum

log = logging.getLogger(__name__)
FORMAT_VERSION = 2


@dataclass(frozen=True)
class SimConfig:
    seed: int = 0  # sensor noise and dropout (and the town, unless world_seed is set)
    world_seed: int | None = None  # the town; None = seed. Two drives of one town: same world_seed
    duration_s: float = 95.0  # one lap of the road loop (80 s) and 15 s more over the start
    road: Road = field(default_factory=RoadLoop)  # RoadLoop (the town) or StadiumRoad (straights)
    lidar: LidarModel = field(default_factory=LidarModel)
    imu: ImuModel = field(default_factory=ImuModel)
    stereo: StereoModel = field(default_factory=StereoModel)
    lidar_offset_m: tuple[float, float, float] = (0.3, 0.0, 0.4)  # lidar in the body (= IMU) frame
    # (start, end) s: the lidar's scans stamped in it are not written (a lidar that stopped); the
    # other sensors and every random draw as without it
    lidar_blackout_s: tuple[float, float] | None = None
    # (start, end) path parameters (s of the forward drive): the road runs through a featureless
    # tunnel there (world.build_world)
    tunnel_s: tuple[float, float] | None = None
    # (start, end) s: the IMU's samples in it are not written (an IMU that stopped); every random
    # draw as without it
    imu_gap_s: tuple[float, float] | None = None

    def key(self) -> str:
        """Hash of the parameters; the parameters added later are left out at their defaults,
        so that sequences made before them keep their key."""
        params = asdict(self)
        params["duration_s"] = float(params["duration_s"])  # 400 and 400.0: one sequence
        for name in ("world_seed", "lidar_blackout_s", "tunnel_s", "imu_gap_s"):
            if params[name] is None:
                del params[name]
        for name, default in (("start_s", 0.0), ("direction", 1)):
            if params["road"][name] == default:
                del params["road"][name]
        if not isinstance(self.road, RoadLoop):  # the town's road came first: its key holds no shape
            params["road"]["shape"] = type(self.road).__name__
        if params["lidar"]["pattern"] == "spinning":  # the solid-state pattern came later
            for name in ("pattern", "fov_deg", "rosette_points", "prism_hz"):
                del params["lidar"][name]
        text = json.dumps({"v": FORMAT_VERSION, **params}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def T_body_lidar(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = self.lidar_offset_m
        return T


#: Where on the stadium's first straight a tunnel starts (m), and the least straight left after it.
TUNNEL_ENTRY_M = 15.0


def tunnel_drive(tunnel_m: float = 170.0, before_s: float = 10.0, after_s: float = 6.0,
                 seed: int = 0) -> tuple[SimConfig, tuple[float, float]]:
    """A drive on the ``StadiumRoad`` through a featureless tunnel ``tunnel_m`` long on its first
    straight, from ``before_s`` before the entrance (on the half circle before it) to ``after_s``
    after the exit; and the drive's times at the entrance and the exit (s)."""
    road = StadiumRoad()
    if TUNNEL_ENTRY_M + tunnel_m > road.straight_m - TUNNEL_ENTRY_M:
        raise ValueError(f"a {tunnel_m} m tunnel does not fit the {road.straight_m} m straight")
    entry_u, exit_u = TUNNEL_ENTRY_M / road.speed_mps, (TUNNEL_ENTRY_M + tunnel_m) / road.speed_mps
    config = SimConfig(seed=seed, duration_s=before_s + (exit_u - entry_u) + after_s,
                       road=StadiumRoad(start_s=entry_u - before_s), tunnel_s=(entry_u, exit_u))
    return config, (before_s, before_s + exit_u - entry_u)


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "slam_app" / "sim"


def write_pcd(path: Path, points: np.ndarray, intensity: np.ndarray, times: np.ndarray) -> None:
    table = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("t", "<f4")])
    table["x"], table["y"], table["z"] = points[:, 0], points[:, 1], points[:, 2]
    table["intensity"], table["t"] = intensity, times
    header = (f"# .PCD v0.7 - slam_app simulator\nVERSION 0.7\nFIELDS x y z intensity t\nSIZE 4 4 4 4 4\n"
              f"TYPE F F F F F\nCOUNT 1 1 1 1 1\nWIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
              f"POINTS {len(points)}\nDATA binary\n")
    with open(path, "wb") as handle:
        handle.write(header.encode("ascii"))
        handle.write(table.tobytes())


def _euroc_yaml(imu: ImuModel) -> str:
    return ("%YAML:1.0\nsensor_type: imu\ncomment: slam_app simulated IMU\nT_BS:\n  cols: 4\n  rows: 4\n"
            "  data: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]\n"
            f"rate_hz: {imu.rate_hz}\ngyroscope_noise_density: {imu.gyro_noise_density}\n"
            f"gyroscope_random_walk: {imu.gyro_random_walk}\naccelerometer_noise_density: {imu.accel_noise_density}\n"
            f"accelerometer_random_walk: {imu.accel_random_walk}\n")


def generate(config: SimConfig, out: Path, on_scan: Callable[[int, int], None] | None = None) -> Path:
    """Simulate and write the sequence into ``out`` (written beside it, then renamed)."""
    rng = np.random.default_rng(config.seed)
    world = build_world(config.road, config.seed if config.world_seed is None else config.world_seed,
                        config.tunnel_s)
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "lidar" / "scans").mkdir(parents=True)
    T_body_lidar = config.T_body_lidar()
    stamps = np.arange(0.0, config.duration_s, 1.0 / config.lidar.rate_hz)
    blackout = config.lidar_blackout_s
    written = np.ones(len(stamps), bool) if blackout is None else ~((stamps >= blackout[0]) & (stamps < blackout[1]))
    for index, stamp in enumerate(stamps):
        points, times = simulate_scan(world, config.road, T_body_lidar, float(stamp), config.lidar, rng)
        intensity = np.clip(20 + 5 * points[:, 2], 0, 255)
        if written[index]:
            write_pcd(tmp / "lidar" / "scans" / f"{index:06d}.pcd", points, intensity, times)
        if on_scan is not None:
            on_scan(index + 1, len(stamps))
    (tmp / "lidar" / "times.txt").write_text("".join(f"{s:.9f}\n" for s in stamps[written]))
    T_world_lidar = config.road.T_world_body(stamps) @ T_body_lidar
    T_lidar0_world = np.linalg.inv(T_world_lidar[0])
    (tmp / "lidar" / "poses.txt").write_text(format_tum(Trajectory(stamps, T_lidar0_world @ T_world_lidar)))
    imu = simulate_imu(config.road, np.eye(3), config.duration_s, config.imu, rng)
    imu_dir = tmp / "mav0" / "imu0"
    imu_dir.mkdir(parents=True)
    ns = np.round(imu["stamps"] * 1e9).astype(np.int64) + 1_000_000_000  # EuRoC-style positive ns
    rows = np.column_stack([imu["gyro"], imu["accel"]])
    gap = config.imu_gap_s
    recorded = np.ones(len(ns), bool) if gap is None else ~((imu["stamps"] >= gap[0]) & (imu["stamps"] < gap[1]))
    with open(imu_dir / "data.csv", "w") as handle:
        handle.write("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
                     "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n")
        for stamp_ns, row in zip(ns[recorded], rows[recorded]):
            handle.write(f"{stamp_ns}," + ",".join(f"{v:.12g}" for v in row) + "\n")
    (imu_dir / "sensor.yaml").write_text(_euroc_yaml(config.imu))
    gt_dir = tmp / "mav0" / "state_groundtruth_estimate0"
    gt_dir.mkdir(parents=True)
    T_body = config.road.T_world_body(imu["stamps"])
    quat = Rotation.from_matrix(T_body[:, :3, :3]).as_quat()  # x y z w
    velocity = config.road.velocity(imu["stamps"])
    with open(gt_dir / "data.csv", "w") as handle:
        handle.write("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], "
                     "q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], "
                     "b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], "
                     "b_a_RS_S_z [m s^-2]\n")
        for k, stamp_ns in enumerate(ns):
            values = [*T_body[k, :3, 3], quat[k, 3], *quat[k, :3], *velocity[k], *imu["bias_gyro"][k],
                      *imu["bias_accel"][k]]
            handle.write(f"{stamp_ns}," + ",".join(f"{v:.12g}" for v in values) + "\n")
    _write_stereo(tmp, world, config, rng)
    meta = {"format_version": FORMAT_VERSION, "key": config.key(), "config": asdict(config),
            "T_body_lidar": T_body_lidar.tolist(), "imu_time_offset_ns": 1_000_000_000,
            "scans": int(written.sum()), "landmarks": int(len(world.landmarks)),
            "path_length_m": float(np.linalg.norm(np.diff(T_world_lidar[:, :3, 3], axis=0), axis=1).sum()),
            "frames": {"lidar/poses.txt": "T_lidar0_lidar (TUM, scan stamps)",
                       "mav0/state_groundtruth_estimate0": "T_world_body, world gravity-aligned z up"}}
    (tmp / "sim.json").write_text(json.dumps(meta, indent=2))
    if (out / "sim.json").is_file():  # another process finished the same (seeded) sequence first:
        shutil.rmtree(tmp)           # replacing it would pull files from under its readers
        return out
    if out.exists():  # a partial folder without sim.json
        shutil.rmtree(out)
    try:
        os.replace(tmp, out)
    except OSError:
        if not (out / "sim.json").is_file():
            raise
        shutil.rmtree(tmp)  # lost the race between the check and the rename
    return out


def _write_stereo(out: Path, world, config: SimConfig, rng: np.random.Generator) -> None:
    """cam/observations.csv (frame, stamp, landmark id, u0, v0, u1, v1 px), cam/landmarks.csv
    (true world positions) and cam/calibration.yaml (intrinsics, T_body_cam0/1)."""
    model = config.stereo
    cam_dir = out / "cam"
    cam_dir.mkdir()
    stamps = np.arange(0.0, config.duration_s, 1.0 / model.rate_hz)
    with open(cam_dir / "observations.csv", "w") as handle:
        handle.write("#frame,stamp [s],landmark,u0 [px],v0 [px],u1 [px],v1 [px]\n")
        for frame, stamp in enumerate(stamps):
            rows = observe_landmarks(world, config.road.T_world_body(stamp)[0], model, rng)
            for row in rows:
                handle.write(f"{frame},{stamp:.9f},{int(row[0])}," + ",".join(f"{v:.6f}" for v in row[1:]) + "\n")
    np.savetxt(cam_dir / "landmarks.csv", np.column_stack([np.arange(len(world.landmarks)), world.landmarks]),
               delimiter=",", fmt=["%d", "%.9f", "%.9f", "%.9f"], header="landmark,x,y,z (world, m)")
    calib = {"model": "pinhole, rectified stereo, no distortion", "width": model.width, "height": model.height,
             "intrinsics": [model.fx, model.fy, model.cx, model.cy], "baseline_m": model.baseline_m,
             "rate_hz": model.rate_hz, "pixel_noise": model.pixel_noise,
             "T_body_cam0": model.T_body_cam(0).tolist(), "T_body_cam1": model.T_body_cam(1).tolist()}
    (cam_dir / "calibration.yaml").write_text(yaml.safe_dump(calib, sort_keys=False))


def cached_sequence(config: SimConfig, cache_dir: Path | None = None,
                    on_scan: Callable[[int, int], None] | None = None) -> Path:
    """The sequence for ``config``, generated once per parameter set: processes that ask for
    the same one at once (test workers, benches) wait for the first to write it, through a lock
    file beside it (POSIX ``flock``)."""
    folder = (cache_dir or default_cache_dir()) / config.key()
    if (folder / "sim.json").is_file():
        return folder
    folder.parent.mkdir(parents=True, exist_ok=True)
    with open(folder.with_name(f".{folder.name}.lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if (folder / "sim.json").is_file():  # another process wrote it meanwhile
            return folder
        log.info("simulating sequence %s into %s", config.key(), folder)
        return generate(config, folder, on_scan)
