"""Loop candidates for a new keyframe: by descriptor (works when the estimate has drifted)
and by radius in the current estimate, both skipping the most recent stretch of path."""

from __future__ import annotations

from collections.abc import Callable, Sequence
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


def nearest_places(descriptor: np.ndarray, descriptors: Sequence[np.ndarray], ring_keys: np.ndarray,
                   ring_key_candidates: int, among: np.ndarray | None = None) -> list[tuple[int, float, int]]:
    """The ``ring_key_candidates`` places (indices into ``descriptors``, only those in ``among``
    when given) nearest to ``descriptor`` by ring key, as (index, Scan Context distance, column
    shift), nearest by distance first (ties in ring-key order)."""
    ids = np.arange(len(ring_keys)) if among is None else np.asarray(among)
    if ids.size == 0:
        return []
    order = ids[np.argsort(np.linalg.norm(ring_keys[ids] - ring_key(descriptor), axis=1))[:ring_key_candidates]]
    scored = [(int(i), *scan_context_distance(descriptor, descriptors[i])) for i in order]
    return sorted(scored, key=lambda place: place[1])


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

    def replace(self, index: int, submap_points: np.ndarray) -> None:
        """The descriptor and ring key of place ``index`` from new points (same path length)."""
        descriptor = scan_context(submap_points, self.params)
        self.descriptors[index] = descriptor
        self.ring_keys[index] = ring_key(descriptor)

    def _eligible(self, new: int) -> np.ndarray:
        lengths = np.asarray(self.path_length[:new])
        return np.flatnonzero(lengths <= self.path_length[new] - self.min_path_gap_m)

    def candidates(self, new: int, positions: np.ndarray, T_world: Callable[[int], np.ndarray]) -> list[Candidate]:
        """At most one descriptor candidate and one radius candidate for keyframe ``new``
        (``positions`` of keyframes 0..new for the radius, ``T_world(id)`` the pose estimate)."""
        eligible = self._eligible(new)
        if eligible.size == 0:
            return []
        found: list[Candidate] = []
        places = nearest_places(self.descriptors[new], self.descriptors, np.asarray(self.ring_keys),
                                self.ring_key_candidates, among=eligible)
        if places and places[0][1] <= self.max_descriptor_distance:
            old, distance, shift = places[0]
            yaw = shift_to_yaw(shift, self.params.sectors)
            # the best shift rolls the old descriptor onto the new one: R_new_old = Rz(yaw)
            found.append(Candidate(old, new, "descriptor", yaw_transform(-yaw), distance))
        near = eligible[np.linalg.norm(positions[eligible] - positions[new], axis=1) <= self.radius_m]
        if near.size:
            i = int(near[np.argmin(np.linalg.norm(positions[near] - positions[new], axis=1))])
            if not found or found[0].old != i:
                found.append(Candidate(i, new, "radius", np.linalg.inv(T_world(i)) @ T_world(new)))
        return found
