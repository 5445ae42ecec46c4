"""Loop candidates for a new keyframe: by descriptor (works when the estimate has drifted)
and by radius in the current estimate, both skipping the most recent stretch of path."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam_app.loop.descriptors import ScanContextParams, ring_key, scan_context, scan_context_distance, shift_to_yaw


@dataclass(frozen=True)
class Candidate:
    old: int
    new: int
    source: str  # "descriptor" | "radius"
    T_old_new_guess: np.ndarray
    descriptor_distance: float | None = None


def yaw_transform(yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


class PlaceDatabase:
    """Scan Context descriptors, ring keys and path lengths of all keyframes so far."""

    def __init__(self, params: ScanContextParams, min_path_gap_m: float, ring_key_candidates: int,
                 max_descriptor_distance: float, radius_m: float) -> None:
        self.params = params
        self.min_path_gap_m = min_path_gap_m
        self.ring_key_candidates = ring_key_candidates
        self.max_descriptor_distance = max_descriptor_distance
        self.radius_m = radius_m
        self.descriptors: list[np.ndarray] = []
        self.ring_keys: list[np.ndarray] = []
        self.path_length: list[float] = []

    def add(self, submap_points: np.ndarray, path_length_m: float) -> int:
        descriptor = scan_context(submap_points, self.params)
        self.descriptors.append(descriptor)
        self.ring_keys.append(ring_key(descriptor))
        self.path_length.append(path_length_m)
        return len(self.descriptors) - 1

    def _eligible(self, new: int) -> np.ndarray:
        lengths = np.asarray(self.path_length[:new])
        return np.flatnonzero(lengths <= self.path_length[new] - self.min_path_gap_m)

    def candidates(self, new: int, positions: np.ndarray, T_world: dict[int, np.ndarray]) -> list[Candidate]:
        """At most one descriptor candidate and one radius candidate for keyframe ``new``."""
        eligible = self._eligible(new)
        if eligible.size == 0:
            return []
        found: list[Candidate] = []
        keys = np.stack([self.ring_keys[i] for i in eligible])
        order = np.argsort(np.linalg.norm(keys - self.ring_keys[new], axis=1))[: self.ring_key_candidates]
        best = None
        for i in eligible[order]:
            distance, shift = scan_context_distance(self.descriptors[new], self.descriptors[i])
            if best is None or distance < best[0]:
                best = (distance, int(i), shift)
        if best is not None and best[0] <= self.max_descriptor_distance:
            yaw = shift_to_yaw(best[2], self.params.sectors)
            # the best shift rolls the old descriptor onto the new one: R_new_old = Rz(yaw)
            found.append(Candidate(best[1], new, "descriptor", yaw_transform(-yaw), best[0]))
        near = eligible[np.linalg.norm(positions[eligible] - positions[new], axis=1) <= self.radius_m]
        if near.size:
            i = int(near[np.argmin(np.linalg.norm(positions[near] - positions[new], axis=1))])
            if not found or found[0].old != i:
                found.append(Candidate(i, new, "radius", np.linalg.inv(T_world[i]) @ T_world[new]))
        return found
