"""Simulated sensors on the road loop: a spinning multi-beam lidar or a non-repetitive
solid-state one (ray cast, per-point times, so motion distortion is real) and a 200 Hz IMU
consistent with the trajectory."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from slam_app.sim.world import Road, World

GRAVITY = 9.81


@dataclass(frozen=True)
class LidarModel:
    """``pattern``: ``spinning`` (``beams`` rings at even elevations, ``azimuth_steps`` columns a
    turn) or ``rosette``: a Livox-style non-repetitive pattern ahead of the sensor, ``fov_deg``
    across, ``rosette_points`` a scan, drawn by two prisms turning at ``prism_hz`` (the sum of
    two rotating deflections, as a Risley pair makes): the pattern never repeats, so each scan
    covers other directions."""

    beams: int = 64
    elevation_min_deg: float = -22.0
    elevation_max_deg: float = 10.0
    azimuth_steps: int = 1024
    rate_hz: float = 10.0
    max_range_m: float = 100.0
    range_noise_m: float = 0.02
    dropout: float = 0.05
    pattern: str = "spinning"
    fov_deg: float = 70.4
    rosette_points: int = 24_000
    prism_hz: tuple[float, float] = (1371.3, -917.9)


def rosette_directions(model: LidarModel, stamp: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions in the lidar frame (+x ahead), (rosette_points, 1, 3), and their
    times after ``stamp`` (s): each of two prisms deflects the beam by a quarter of the field of
    view, turning at its own rate, so the sum sweeps petals that never repeat."""
    times = np.arange(model.rosette_points) / model.rosette_points / model.rate_hz
    t = stamp + times
    half = np.radians(model.fov_deg / 2)
    (f1, f2) = model.prism_hz
    u = 0.5 * half * (np.cos(2 * np.pi * f1 * t) + np.cos(2 * np.pi * f2 * t))
    v = 0.5 * half * (np.sin(2 * np.pi * f1 * t) + np.sin(2 * np.pi * f2 * t))
    dirs = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], axis=-1)
    return dirs[:, None, :], times


@dataclass(frozen=True)
class ImuModel:
    rate_hz: float = 200.0
    gyro_noise_density: float = 1.7e-4  # rad/s/sqrt(Hz)
    gyro_random_walk: float = 2.0e-5  # rad/s^2/sqrt(Hz)
    accel_noise_density: float = 2.0e-3  # m/s^2/sqrt(Hz)
    accel_random_walk: float = 3.0e-3  # m/s^3/sqrt(Hz)


def lidar_directions(model: LidarModel) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions in the lidar frame, (azimuth_steps, beams, 3), and column angles."""
    elevation = np.radians(np.linspace(model.elevation_min_deg, model.elevation_max_deg, model.beams))
    azimuth = 2 * np.pi * np.arange(model.azimuth_steps) / model.azimuth_steps
    ce = np.cos(elevation)[None, :]
    dirs = np.stack([ce * np.cos(azimuth)[:, None], ce * np.sin(azimuth)[:, None],
                     np.broadcast_to(np.sin(elevation)[None, :], (azimuth.size, elevation.size))], axis=-1)
    return dirs, azimuth


def simulate_scan(world: World, road: Road, T_body_lidar: np.ndarray, stamp: float, model: LidarModel,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One sweep starting at ``stamp``: points in the lidar frame at each point's firing time
    (as a real lidar reports them) and per-point times relative to ``stamp`` (s)."""
    if model.pattern == "rosette":
        dirs, column_times = rosette_directions(model, stamp)
    else:
        dirs, _ = lidar_directions(model)
        column_times = np.arange(model.azimuth_steps) / model.azimuth_steps / model.rate_hz
    T_world_lidar = road.T_world_body(stamp + column_times) @ T_body_lidar  # (A, 4, 4)
    world_dirs = np.einsum("aij,abj->abi", T_world_lidar[:, :3, :3], dirs)
    origins = np.broadcast_to(T_world_lidar[:, None, :3, 3], world_dirs.shape)
    rays = np.concatenate([origins, world_dirs], axis=-1).reshape(-1, 6).astype(np.float32)
    hit = world.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(dirs.shape[:2])
    valid = np.isfinite(hit) & (hit < model.max_range_m) & (rng.random(hit.shape) >= model.dropout)
    ranges = hit + rng.normal(scale=model.range_noise_m, size=hit.shape)
    points = dirs[valid] * ranges[valid][:, None]
    times = np.broadcast_to(column_times[:, None], hit.shape)[valid]
    return points, times.astype(np.float64)


def simulate_imu(road: Road, T_body_imu_rotation: np.ndarray, duration_s: float, model: ImuModel,
                 rng: np.random.Generator, noise: bool = True) -> dict[str, np.ndarray]:
    """Gyro (rad/s) and specific force (m/s^2, gravity included: +9.81 up at rest) in the IMU
    frame at ``rate_hz``, with white noise and a random-walk bias; also the true biases."""
    dt = 1.0 / model.rate_hz
    t = np.arange(0.0, duration_s + 1e-9, dt)
    T = road.T_world_body(t)
    R_world_imu = T[:, :3, :3] @ T_body_imu_rotation
    omega_body = np.zeros((t.size, 3))
    omega_body[:, 2] = road.yaw_rate(t)
    gyro = omega_body @ T_body_imu_rotation  # R_imu_body @ w, rows
    accel_world = road.acceleration(t) + np.array([0.0, 0.0, GRAVITY])
    accel = np.einsum("nji,nj->ni", R_world_imu, accel_world)
    bias_gyro = np.zeros((t.size, 3))
    bias_accel = np.zeros((t.size, 3))
    if noise:
        bias_gyro = np.cumsum(rng.normal(scale=model.gyro_random_walk * np.sqrt(dt), size=(t.size, 3)), axis=0)
        bias_accel = np.cumsum(rng.normal(scale=model.accel_random_walk * np.sqrt(dt), size=(t.size, 3)), axis=0)
        gyro = gyro + bias_gyro + rng.normal(scale=model.gyro_noise_density / np.sqrt(dt), size=gyro.shape)
        accel = accel + bias_accel + rng.normal(scale=model.accel_noise_density / np.sqrt(dt), size=accel.shape)
    return {"stamps": t, "gyro": gyro, "accel": accel, "bias_gyro": bias_gyro, "bias_accel": bias_accel}


@dataclass(frozen=True)
class StereoModel:
    """Rectified stereo pair looking forward along the body x axis (camera: x right, y down,
    z forward); observations are projected landmarks, not rendered images."""

    width: int = 752
    height: int = 480
    fx: float = 458.0
    fy: float = 458.0
    cx: float = 376.0
    cy: float = 240.0
    baseline_m: float = 0.54  # a car's stereo rig (KITTI's)
    rate_hz: float = 10.0
    max_range_m: float = 60.0
    pixel_noise: float = 0.5
    offset_m: tuple[float, float, float] = (0.5, 0.0, 0.2)  # cam0 in the body frame

    def T_body_cam(self, cam: int) -> np.ndarray:
        """cam0 / cam1 poses in the body frame; cam1 is ``baseline_m`` to the right of cam0."""
        T = np.eye(4)
        T[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: cam x, y, z in body
        T[:3, 3] = self.offset_m
        if cam == 1:
            T[:3, 3] += T[:3, :3] @ np.array([self.baseline_m, 0.0, 0.0])
        return T


def observe_landmarks(world: World, T_world_body: np.ndarray, model: StereoModel,
                      rng: np.random.Generator | None) -> np.ndarray:
    """Visible landmarks (in front, in both images, in range, not occluded) as rows
    ``id, u0, v0, u1, v1`` (pixels; Gaussian pixel noise when ``rng`` is given)."""
    rows = []
    T_world_cam0 = T_world_body @ model.T_body_cam(0)
    T_world_cam1 = T_world_body @ model.T_body_cam(1)
    uv = []
    for T in (T_world_cam0, T_world_cam1):
        p = (world.landmarks - T[:3, 3]) @ T[:3, :3]  # landmarks in the camera frame
        with np.errstate(divide="ignore", invalid="ignore"):
            u = model.fx * p[:, 0] / p[:, 2] + model.cx
            v = model.fy * p[:, 1] / p[:, 2] + model.cy
        ok = (p[:, 2] > 0.5) & (np.linalg.norm(p, axis=1) < model.max_range_m)
        ok &= (u >= 0) & (u < model.width) & (v >= 0) & (v < model.height)
        uv.append((u, v, ok))
    visible = uv[0][2] & uv[1][2]
    ids = np.flatnonzero(visible)
    if ids.size == 0:
        return np.zeros((0, 5))
    origin = T_world_cam0[:3, 3]
    direction = world.landmarks[ids] - origin
    distance = np.linalg.norm(direction, axis=1)
    rays = np.hstack([np.broadcast_to(origin, direction.shape), direction / distance[:, None]]).astype(np.float32)
    hit = world.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    unoccluded = hit > distance - 0.05
    ids = ids[unoccluded]
    rows = np.column_stack([ids, uv[0][0][ids], uv[0][1][ids], uv[1][0][ids], uv[1][1][ids]])
    if rng is not None and len(rows):
        rows[:, 1:] += rng.normal(scale=model.pixel_noise, size=(len(rows), 4))
    return rows
