"""IMU samples as they arrive: time-ordered batches read back as one ImuBatch."""

from __future__ import annotations

import numpy as np

from slam_app.types import ImuBatch


class ImuSamples:
    """Appendable store of IMU samples (one clock). ``batch`` is a view of everything so far;
    storage grows by doubling, so appending batch by batch stays linear in the samples."""

    def __init__(self, first: ImuBatch | None = None) -> None:
        self._stamps = np.empty(0)
        self._gyro = np.empty((0, 3))
        self._accel = np.empty((0, 3))
        self._size = 0
        self._batch = ImuBatch(self._stamps, self._gyro, self._accel)
        if first is not None and len(first):
            # the first batch is kept as it is (no copy)
            self._stamps, self._gyro, self._accel = first.stamps, first.gyro, first.accel
            self._size = len(first)
            self._batch = first

    def append(self, batch: ImuBatch) -> None:
        """Add samples later than every sample so far; raises ValueError when they are not."""
        n = len(batch)
        if n == 0:
            return
        if self._size and batch.stamps[0] <= self._stamps[self._size - 1]:
            raise ValueError(f"IMU samples at {float(batch.stamps[0])!r} s do not follow the last one at "
                             f"{float(self._stamps[self._size - 1])!r} s")
        needed = self._size + n
        if needed > self._stamps.shape[0]:  # (a first batch kept as it is always fills its storage)
            capacity = max(needed, 2 * self._stamps.shape[0], 1024)
            self._stamps = _grown(self._stamps[:self._size], capacity)
            self._gyro = _grown(self._gyro[:self._size], capacity)
            self._accel = _grown(self._accel[:self._size], capacity)
        self._stamps[self._size:needed] = batch.stamps
        self._gyro[self._size:needed] = batch.gyro
        self._accel[self._size:needed] = batch.accel
        self._size = needed
        self._batch = ImuBatch(self._stamps[:needed], self._gyro[:needed], self._accel[:needed])

    def __len__(self) -> int:
        return self._size

    @property
    def newest(self) -> float | None:
        """The last sample's stamp (None: no samples yet)."""
        return float(self._stamps[self._size - 1]) if self._size else None

    @property
    def batch(self) -> ImuBatch:
        return self._batch

    def covers(self, t0: float, t1: float) -> bool:
        """Whether the samples span ``[t0, t1]``."""
        return bool(self._size) and self._stamps[0] <= t0 and self._stamps[self._size - 1] >= t1


def _grown(values: np.ndarray, capacity: int) -> np.ndarray:
    out = np.empty((capacity, *values.shape[1:]), dtype=np.float64)
    out[:values.shape[0]] = values
    return out


def gap_free_since(stamps: np.ndarray, t_end: float, max_gap_s: float) -> float | None:
    """The first sample stamp from which the samples run to ``t_end`` with no gap over
    ``max_gap_s`` (None: no sample at or before ``t_end``, or none after it to cover it)."""
    if not stamps.size or stamps[-1] < t_end:
        return None
    before = stamps[stamps <= t_end]
    if not before.size:
        return None
    gaps = np.flatnonzero(np.diff(before) > max_gap_s)
    return float(before[gaps[-1] + 1]) if gaps.size else float(before[0])


def covered_without_gap(stamps: np.ndarray, t0: float, t1: float, max_gap_s: float) -> bool:
    """Whether samples at ``stamps`` span ``[t0, t1]`` with no gap over ``max_gap_s``: under the
    zero-order hold each moment of the interval takes the latest sample at or before it, and none
    of those may be older than ``max_gap_s`` (the one holding at ``t0`` counted from its own
    stamp, so an interval shorter than a gap that falls inside it is not covered either)."""
    first = int(np.searchsorted(stamps, t0, side="right")) - 1  # the sample holding at t0
    if first < 0 or stamps[-1] < t1:
        return False
    held = stamps[first:max(int(np.searchsorted(stamps, t1, side="left")), first + 1)]
    return bool(np.diff(np.concatenate([held, [t1]])).max() <= max_gap_s)
