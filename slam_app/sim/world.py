"""A procedural town around a closed road: ground, buildings of many sizes, poles, walls.
Deliberately irregular (no closed box room): symmetric scenes make ICP under-estimate motion."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d


class Road:
    """A closed road driven at time t where its path parameter is ``u = start_s + direction * t``
    (``u``: s of the forward drive from the road's origin). Subclasses give the path
    (``path_position``, ``path_velocity``, ``path_acceleration``: derivatives in u), its
    ``period_s`` and the ground it lies on (``ground_box``); the vehicle's motion follows."""

    period_s: float
    height_m: float
    start_s: float
    direction: int

    def __post_init__(self) -> None:
        if self.direction not in (1, -1):
            raise ValueError(f"direction must be 1 or -1, got {self.direction}")

    def path_position(self, u: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def path_velocity(self, u: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def path_acceleration(self, u: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def ground_box(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """The ground plane's centre and size (x, y), m."""
        raise NotImplementedError

    def _u(self, t: np.ndarray) -> np.ndarray:
        return self.start_s + self.direction * np.asarray(t, dtype=np.float64)

    def position(self, t: np.ndarray) -> np.ndarray:
        return self.path_position(self._u(t))

    def velocity(self, t: np.ndarray) -> np.ndarray:
        return self.direction * self.path_velocity(self._u(t))

    def acceleration(self, t: np.ndarray) -> np.ndarray:
        return self.path_acceleration(self._u(t))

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


@dataclass(frozen=True)
class RoadLoop(Road):
    """The town's road: x = a cos(th), y = b sin(th) + c sin(2 th), th = 2 pi u / period: it
    keeps turning (the speed varies too). The town along it does not depend on where or which
    way a drive goes."""

    a: float = 70.0
    b: float = 40.0
    c: float = 10.0
    period_s: float = 80.0
    height_m: float = 1.8  # sensor height above the ground
    start_s: float = 0.0
    direction: int = 1

    def path_position(self, u: np.ndarray) -> np.ndarray:
        th = 2 * np.pi * np.asarray(u) / self.period_s
        return np.stack([self.a * np.cos(th), self.b * np.sin(th) + self.c * np.sin(2 * th),
                         np.full_like(th, self.height_m)], axis=-1)

    def path_velocity(self, u: np.ndarray) -> np.ndarray:
        w = 2 * np.pi / self.period_s
        th = w * np.asarray(u)
        return np.stack([-self.a * w * np.sin(th), self.b * w * np.cos(th) + 2 * self.c * w * np.cos(2 * th),
                         np.zeros_like(th)], axis=-1)

    def path_acceleration(self, u: np.ndarray) -> np.ndarray:
        w = 2 * np.pi / self.period_s
        th = w * np.asarray(u)
        return np.stack([-self.a * w**2 * np.cos(th),
                         -self.b * w**2 * np.sin(th) - 4 * self.c * w**2 * np.sin(2 * th),
                         np.zeros_like(th)], axis=-1)

    def ground_box(self) -> tuple[tuple[float, float], tuple[float, float]]:
        return (0.0, 0.0), (400.0, 300.0)


@dataclass(frozen=True)
class StadiumRoad(Road):
    """Two straights of ``straight_m`` joined by half circles of ``radius_m``, driven at a
    constant ``speed_mps``: the first straight from (0, -r) along +x, the first half circle
    round (straight_m, 0), the second straight back along -x at y = r, the second half circle
    round the origin. A straight is where a tunnel along it leaves a lidar nothing to hold
    along its axis (a curved one would: its walls turn)."""

    straight_m: float = 200.0
    radius_m: float = 40.0
    speed_mps: float = 8.0
    height_m: float = 1.8
    start_s: float = 0.0
    direction: int = 1

    @property
    def length_m(self) -> float:
        return 2 * self.straight_m + 2 * np.pi * self.radius_m

    @property
    def period_s(self) -> float:  # type: ignore[override]
        return self.length_m / self.speed_mps

    def _pieces(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (x, y), unit tangent and curvature (1/m, left positive) at ``u``."""
        S, r = self.straight_m, self.radius_m
        s = np.mod(self.speed_mps * np.asarray(u, dtype=np.float64), self.length_m)
        arc = np.pi * r
        position, tangent, curvature = np.zeros(s.shape + (2,)), np.zeros(s.shape + (2,)), np.zeros(s.shape)
        first = s < S
        position[first] = np.stack([s[first], np.full(first.sum(), -r)], axis=-1)
        tangent[first] = (1.0, 0.0)
        turn = (s >= S) & (s < S + arc)
        phi = -np.pi / 2 + (s[turn] - S) / r
        position[turn] = np.stack([S + r * np.cos(phi), r * np.sin(phi)], axis=-1)
        tangent[turn] = np.stack([-np.sin(phi), np.cos(phi)], axis=-1)
        curvature[turn] = 1.0 / r
        back = (s >= S + arc) & (s < 2 * S + arc)
        position[back] = np.stack([S - (s[back] - S - arc), np.full(back.sum(), r)], axis=-1)
        tangent[back] = (-1.0, 0.0)
        home = s >= 2 * S + arc
        phi = np.pi / 2 + (s[home] - 2 * S - arc) / r
        position[home] = np.stack([r * np.cos(phi), r * np.sin(phi)], axis=-1)
        tangent[home] = np.stack([-np.sin(phi), np.cos(phi)], axis=-1)
        curvature[home] = 1.0 / r
        return position, tangent, curvature

    def path_position(self, u: np.ndarray) -> np.ndarray:
        position, _, _ = self._pieces(u)
        return np.concatenate([position, np.full(position.shape[:-1] + (1,), self.height_m)], axis=-1)

    def path_velocity(self, u: np.ndarray) -> np.ndarray:
        _, tangent, _ = self._pieces(u)
        return np.concatenate([self.speed_mps * tangent, np.zeros(tangent.shape[:-1] + (1,))], axis=-1)

    def path_acceleration(self, u: np.ndarray) -> np.ndarray:
        _, tangent, curvature = self._pieces(u)
        normal = np.stack([-tangent[..., 1], tangent[..., 0]], axis=-1)
        lateral = (self.speed_mps**2 * curvature)[..., None] * normal
        return np.concatenate([lateral, np.zeros(lateral.shape[:-1] + (1,))], axis=-1)

    def ground_box(self) -> tuple[tuple[float, float], tuple[float, float]]:
        return (self.straight_m / 2, 0.0), (self.straight_m + 2 * self.radius_m + 300.0, 2 * self.radius_m + 300.0)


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


def _tunnel(road: Road, span_s: tuple[float, float], half_width_m: float = 4.0, height_m: float = 5.0,
            step_s: float = 0.1) -> o3d.geometry.TriangleMesh:
    """Smooth walls ``half_width_m`` either side of the road and a ceiling ``height_m`` above the
    ground over the path parameters ``span_s``: nothing along its axis for a lidar to hold."""
    u = np.arange(span_s[0], span_s[1] + 1e-9, step_s)
    centre, tangent = road.path_position(u), road.path_velocity(u)
    normal = np.stack([-tangent[:, 1], tangent[:, 0], np.zeros(len(u))], axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    ground = centre * [1.0, 1.0, 0.0]
    left, right = ground + half_width_m * normal, ground - half_width_m * normal
    up = np.array([0.0, 0.0, height_m])
    # four rails along the tunnel: left floor, left top, right top, right floor
    rails = np.stack([left, left + up, right + up, right], axis=1)  # (n, 4, 3)
    vertices = rails.reshape(-1, 3)
    triangles = []
    for k in range(len(u) - 1):
        for side in range(3):  # left wall, ceiling, right wall
            a, b = 4 * k + side, 4 * k + side + 1
            c, d = a + 4, b + 4
            triangles += [[a, b, d], [a, d, c]]
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))


def _tunnel_landmarks(road: Road, span_s: tuple[float, float], rng: np.random.Generator,
                      half_width_m: float = 4.0, height_m: float = 5.0, per_metre: float = 3.0) -> np.ndarray:
    """Texture points on the tunnel's walls (lights, signs, stains) for the camera."""
    length = float(np.sum(np.linalg.norm(np.diff(road.path_position(np.linspace(*span_s, 200)), axis=0), axis=1)))
    count = int(per_metre * length)
    u = rng.uniform(*span_s, count)
    side = rng.choice([-1.0, 1.0], count)
    centre, tangent = road.path_position(u), road.path_velocity(u)
    normal = np.stack([-tangent[:, 1], tangent[:, 0], np.zeros(count)], axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    points = centre * [1.0, 1.0, 0.0] + (side * 0.999 * half_width_m)[:, None] * normal
    points[:, 2] = rng.uniform(0.3, height_m - 0.3, count)
    return points


def build_world(road: Road, seed: int = 0, tunnel_s: tuple[float, float] | None = None) -> World:
    """Buildings (5-25 m footprint, 4-20 m tall, random yaw) on both sides of the road with
    gaps, poles and short walls near the kerb, a ground plane. Deterministic for a seed.
    ``tunnel_s``: over these path parameters (s of the forward drive) the road runs through a
    featureless tunnel instead (the town's objects there left out, the rest as without it)."""
    rng = np.random.default_rng(seed)
    (ground_x, ground_y), (ground_w, ground_h) = road.ground_box()
    parts = [_box((ground_x, ground_y, -0.05), (ground_w, ground_h, 0.1), 0.0)]
    samples = road.path_position(np.linspace(0, road.period_s, 400, endpoint=False))
    tangents = road.path_velocity(np.linspace(0, road.period_s, 400, endpoint=False))
    normals = np.stack([-tangents[:, 1], tangents[:, 0]], axis=1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)

    def clear_of_road(xy: np.ndarray, radius: float) -> bool:
        return bool(np.min(np.linalg.norm(samples[:, :2] - xy, axis=1)) > radius)

    landmarks = []
    sample_u = np.linspace(0, road.period_s, 400, endpoint=False)

    def in_tunnel(i: int) -> bool:  # objects placed from this road sample would stand in it
        return tunnel_s is not None and tunnel_s[0] - 3.0 <= sample_u[i] <= tunnel_s[1] + 3.0

    for i in range(0, 400, 6):
        kept_parts, kept_landmarks = len(parts), len(landmarks)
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
        if in_tunnel(i):  # drawn as without the tunnel (the rest of the town the same), left out
            del parts[kept_parts:], landmarks[kept_landmarks:]
    if tunnel_s is not None:
        parts.append(_tunnel(road, tunnel_s))
        landmarks.append(_tunnel_landmarks(road, tunnel_s, np.random.default_rng(seed + 1)))
    merged = parts[0]
    for part in parts[1:]:
        merged += part
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(merged)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    return World(mesh, np.vstack(landmarks) if landmarks else np.empty((0, 3)), scene)
