"""A procedural town around a closed road: ground, buildings of many sizes, poles, walls.
Deliberately irregular (no closed box room): symmetric scenes make ICP under-estimate motion."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d


@dataclass(frozen=True)
class RoadLoop:
    """The closed road: x = a cos(th), y = b sin(th) + c sin(2 th), th = 2 pi u / period, driven
    from ``u = start_s`` forward (``direction`` 1) or the other way round (-1): at time t the
    vehicle is where ``u = start_s + direction * t``. The town along it does not depend on
    where or which way a drive goes."""

    a: float = 70.0
    b: float = 40.0
    c: float = 10.0
    period_s: float = 80.0
    height_m: float = 1.8  # sensor height above the ground
    start_s: float = 0.0
    direction: int = 1

    def __post_init__(self) -> None:
        if self.direction not in (1, -1):
            raise ValueError(f"direction must be 1 or -1, got {self.direction}")

    def _u(self, t: np.ndarray) -> np.ndarray:
        return self.start_s + self.direction * np.asarray(t, dtype=np.float64)

    def path_position(self, u: np.ndarray) -> np.ndarray:
        """The road at path parameter ``u`` (s of the forward drive from the road's origin)."""
        th = 2 * np.pi * np.asarray(u) / self.period_s
        return np.stack([self.a * np.cos(th), self.b * np.sin(th) + self.c * np.sin(2 * th),
                         np.full_like(th, self.height_m)], axis=-1)

    def path_velocity(self, u: np.ndarray) -> np.ndarray:
        """d path_position / du."""
        w = 2 * np.pi / self.period_s
        th = w * np.asarray(u)
        return np.stack([-self.a * w * np.sin(th), self.b * w * np.cos(th) + 2 * self.c * w * np.cos(2 * th),
                         np.zeros_like(th)], axis=-1)

    def position(self, t: np.ndarray) -> np.ndarray:
        return self.path_position(self._u(t))

    def velocity(self, t: np.ndarray) -> np.ndarray:
        return self.direction * self.path_velocity(self._u(t))

    def acceleration(self, t: np.ndarray) -> np.ndarray:
        w = 2 * np.pi / self.period_s
        th = w * self._u(t)
        return np.stack([-self.a * w**2 * np.cos(th),
                         -self.b * w**2 * np.sin(th) - 4 * self.c * w**2 * np.sin(2 * th),
                         np.zeros_like(th)], axis=-1)

    def yaw(self, t: np.ndarray) -> np.ndarray:
        v = self.velocity(t)
        return np.unwrap(np.arctan2(v[..., 1], v[..., 0]))

    def yaw_rate(self, t: np.ndarray) -> np.ndarray:
        v, a = self.velocity(t), self.acceleration(t)
        return (v[..., 0] * a[..., 1] - v[..., 1] * a[..., 0]) / (v[..., 0] ** 2 + v[..., 1] ** 2)

    def T_world_body(self, t: np.ndarray) -> np.ndarray:
        """(N, 4, 4) body poses: x forward along the road, z up."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        yaw = np.arctan2(self.velocity(t)[:, 1], self.velocity(t)[:, 0])
        T = np.tile(np.eye(4), (t.size, 1, 1))
        c, s = np.cos(yaw), np.sin(yaw)
        T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
        T[:, :3, 3] = self.position(t)
        return T


@dataclass
class World:
    mesh: o3d.t.geometry.TriangleMesh
    landmarks: np.ndarray  # (M, 3) textured points on facades, world frame
    scene: o3d.t.geometry.RaycastingScene


def _box(center, size, yaw) -> o3d.geometry.TriangleMesh:
    box = o3d.geometry.TriangleMesh.create_box(*size)
    box.translate(-np.asarray(size) / 2)
    box.rotate(o3d.geometry.get_rotation_matrix_from_xyz((0, 0, yaw)), center=(0, 0, 0))
    box.translate(center)
    return box


def build_world(road: RoadLoop, seed: int = 0) -> World:
    """Buildings (5-25 m footprint, 4-20 m tall, random yaw) on both sides of the road with
    gaps, poles and short walls near the kerb, a ground plane. Deterministic for a seed."""
    rng = np.random.default_rng(seed)
    parts = [_box((0, 0, -0.05), (400, 300, 0.1), 0.0)]
    samples = road.path_position(np.linspace(0, road.period_s, 400, endpoint=False))
    tangents = road.path_velocity(np.linspace(0, road.period_s, 400, endpoint=False))
    normals = np.stack([-tangents[:, 1], tangents[:, 0]], axis=1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)

    def clear_of_road(xy: np.ndarray, radius: float) -> bool:
        return bool(np.min(np.linalg.norm(samples[:, :2] - xy, axis=1)) > radius)

    landmarks = []
    for i in range(0, 400, 6):
        for side in (-1.0, 1.0):
            if rng.random() < 0.25:  # a gap: open view
                continue
            size = (rng.uniform(5, 25), rng.uniform(5, 20), rng.uniform(4, 20))
            offset = rng.uniform(9, 22) + max(size[:2]) / 2
            xy = samples[i, :2] + side * offset * normals[i]
            if not clear_of_road(xy, max(size[:2]) / 2 + 5.0):
                continue
            yaw = rng.uniform(-np.pi, np.pi)
            parts.append(_box((xy[0], xy[1], size[2] / 2), size, yaw))
            # facade texture points: a grid on the four walls
            for face in range(4):
                u = rng.uniform(-0.5, 0.5, 12)
                h = rng.uniform(0.5, size[2] - 0.5, 12)
                local = np.zeros((12, 3))
                axis, half = (0, size[0] / 2) if face < 2 else (1, size[1] / 2)
                local[:, axis] = half * (1 if face % 2 == 0 else -1) * 1.001
                local[:, 1 - axis] = u * size[1 - axis]
                local[:, 2] = h
                c, s = np.cos(yaw), np.sin(yaw)
                R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
                landmarks.append(local @ R.T + [xy[0], xy[1], 0.0])
        if rng.random() < 0.5:  # a pole near the kerb
            side = rng.choice([-1.0, 1.0])
            xy = samples[i, :2] + side * rng.uniform(4.5, 7.0) * normals[i]
            pole = o3d.geometry.TriangleMesh.create_cylinder(radius=rng.uniform(0.1, 0.3), height=rng.uniform(3, 8))
            pole.translate((xy[0], xy[1], 0.0) - np.array([0, 0, -pole.get_max_bound()[2]]))
            parts.append(pole)
        if rng.random() < 0.2:  # a low wall parallel to the road
            side = rng.choice([-1.0, 1.0])
            xy = samples[i, :2] + side * rng.uniform(5.0, 8.0) * normals[i]
            heading = float(np.arctan2(tangents[i, 1], tangents[i, 0]))
            parts.append(_box((xy[0], xy[1], 0.6), (rng.uniform(4, 12), 0.3, 1.2), heading))
    merged = parts[0]
    for part in parts[1:]:
        merged += part
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(merged)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    return World(mesh, np.vstack(landmarks) if landmarks else np.empty((0, 3)), scene)
