"""The keyframes' scans (points in the lidar frame) that the core needs: the newest for the
odometry edge and the place descriptor, an old one when it is a loop candidate, all of them for
the final map.

By default every scan stays in RAM. Once the caller says it stores them (``read_back_with``: a
run directory's keyframe files), only the newest ``newest_held`` stay, and an older one is read
back through a cache of ``cached`` scans when it is needed, so that RAM per keyframe is its pose,
descriptor and graph entries, not its points. Nothing here reads a file itself.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Iterator

import numpy as np

from slam_app.pointcloud import as_stored


class KeyframeScan:
    """One keyframe's points; a checkpoint writes it as a reference to the stored file."""

    __slots__ = ("id", "points")

    def __init__(self, keyframe_id: int, points: np.ndarray) -> None:
        self.id = keyframe_id
        self.points = points


class KeyframeScans:
    """Keyframe id -> points (float32 values as float64, as ``LidarSlam`` rounds and stores them)."""

    def __init__(self, newest_held: int, cached: int) -> None:
        if newest_held < 1 or cached < 0:
            raise ValueError(f"newest_held {newest_held} must be >= 1 and cached {cached} >= 0")
        self.newest_held = newest_held
        self.cached = cached
        self._held: dict[int, KeyframeScan] = {}  # insertion order: oldest first
        self._cache: OrderedDict[int, KeyframeScan] = OrderedDict()  # least recently used first
        self._read: Callable[[int], np.ndarray] | None = None
        self.reads = 0  # scans read back

    def __getstate__(self) -> dict:
        """For a checkpoint: the held scans (by reference), not the reader nor the cache; the
        restored core holds every scan it holds until ``read_back_with`` is called again."""
        state = dict(self.__dict__)
        state.update(_read=None, _cache=OrderedDict())
        return state

    def read_back_with(self, read: Callable[[int], np.ndarray]) -> None:
        """From now on ``read(id)`` gives back a keyframe's scan: keep only the newest
        ``newest_held`` in RAM. The caller stores each keyframe's scan before the next keyframe."""
        self._read = read
        self._drop_old()

    def add(self, keyframe_id: int, points: np.ndarray) -> None:
        self._held[keyframe_id] = KeyframeScan(keyframe_id, points)
        self._cache.pop(keyframe_id, None)
        self._drop_old()

    def replace(self, keyframe_id: int, points: np.ndarray) -> None:
        """New points for a held keyframe (keyframe 0 deskewed again)."""
        if keyframe_id not in self._held:
            raise KeyError(f"keyframe {keyframe_id} is not held")
        self._held[keyframe_id] = KeyframeScan(keyframe_id, points)

    def points(self, keyframe_id: int) -> np.ndarray:
        """The keyframe's points (do not modify)."""
        scan = self._held.get(keyframe_id)
        if scan is not None:
            return scan.points
        scan = self._cache.get(keyframe_id)
        if scan is not None:
            self._cache.move_to_end(keyframe_id)
            return scan.points
        points = self._read_back(keyframe_id)
        if self.cached:
            self._cache[keyframe_id] = KeyframeScan(keyframe_id, points)
            while len(self._cache) > self.cached:
                self._cache.popitem(last=False)
        return points

    def each(self, keyframe_ids: list[int]) -> Iterator[np.ndarray]:
        """The scans of ``keyframe_ids`` one at a time, read back without filling the cache
        (the final map reads them all once)."""
        for keyframe_id in keyframe_ids:
            held = self._held.get(keyframe_id) or self._cache.get(keyframe_id)
            yield held.points if held is not None else self._read_back(keyframe_id)

    def in_ram(self) -> int:
        """How many scans are in RAM now (held and cached)."""
        return len(self._held) + len(self._cache)

    def _read_back(self, keyframe_id: int) -> np.ndarray:
        if self._read is None:
            raise KeyError(f"keyframe {keyframe_id} has no scan")
        self.reads += 1
        return as_stored(self._read(keyframe_id))

    def _drop_old(self) -> None:
        if self._read is None:
            return
        while len(self._held) > self.newest_held:
            self._held.pop(next(iter(self._held)))
