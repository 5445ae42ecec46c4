"""IMU samples as they arrive: time-ordered batches read back as one ImuBatch."""

from __future__ import annotations

import numpy as np

from slam_app.types import ImuBatch

EMPTY = ImuBatch(np.empty(0), np.empty((0, 3)), np.empty((0, 3)))


class ImuSamples:
    """Appendable store of IMU samples (one clock); ``batch`` joins them (cached)."""

    def __init__(self, first: ImuBatch | None = None) -> None:
        self._parts: list[ImuBatch] = []
        self._joined: ImuBatch | None = None
        if first is not None:
            self.append(first)

    def append(self, batch: ImuBatch) -> None:
        """Add samples later than every sample so far; raises ValueError when they are not."""
        if len(batch) == 0:
            return
        if self._parts and batch.stamps[0] <= self._parts[-1].stamps[-1]:
            raise ValueError(f"IMU samples at {batch.stamps[0]!r} s do not follow the last one at "
                             f"{self._parts[-1].stamps[-1]!r} s")
        self._parts.append(batch)
        self._joined = None

    def __len__(self) -> int:
        return sum(len(part) for part in self._parts)

    @property
    def batch(self) -> ImuBatch:
        if self._joined is None:
            if not self._parts:
                self._joined = EMPTY
            elif len(self._parts) == 1:
                self._joined = self._parts[0]
            else:
                self._joined = ImuBatch(np.concatenate([p.stamps for p in self._parts]),
                                        np.concatenate([p.gyro for p in self._parts]),
                                        np.concatenate([p.accel for p in self._parts]))
        return self._joined

    def covers(self, t0: float, t1: float) -> bool:
        """Whether the samples span ``[t0, t1]``."""
        stamps = self.batch.stamps
        return bool(stamps.size) and stamps[0] <= t0 and stamps[-1] >= t1
