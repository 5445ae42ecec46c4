"""What a run holds in memory, measured by the run itself: the resident set size (RSS) when
the first keyframe is made and when the scans end (its growth per keyframe is what the
live estimate costs), and the peak RSS reached by the end of each phase (``stream``; each step
of the final batch that ran, ``batch_gnc``, ``batch_lm_cholesky``, ``batch_lm_qr``, then
``batch``, the whole batch and the scans' corrected poses, where there is a pose graph;
``optimise``, up to the graph and descriptor files written, the IMU factors as edges included;
``map``), so that ``metrics.json`` says which phase set the peak. MB: MiB."""

from __future__ import annotations

import os
import resource
import sys
from dataclasses import dataclass, field


def peak_rss_mb() -> float:
    """The process's peak RSS so far (MB; getrusage gives KiB on Linux, bytes on macOS)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024.0


def current_rss_mb() -> float:
    """The process's RSS now (MB): Linux's /proc/self/statm, else the peak so far."""
    try:
        with open("/proc/self/statm") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return peak_rss_mb()


@dataclass
class MemoryLog:
    """RSS at the first keyframe and at the end of the scans, and the peak reached by the end
    of each phase (this process only: a forked reader's is not counted)."""

    first_keyframe_rss_mb: float | None = None
    keyframes_at_first: int = 0
    stream_end_rss_mb: float | None = None
    keyframes_since_first: int = 0
    peak_after_mb: dict[str, float] = field(default_factory=dict)

    def keyframe_made(self, keyframes: int) -> None:
        """After each keyframe, ``keyframes`` held in all: the first call (of this process,
        for a resumed run) takes the reading the growth is measured from."""
        if self.first_keyframe_rss_mb is None:
            self.first_keyframe_rss_mb = current_rss_mb()
            self.keyframes_at_first = keyframes

    def stream_ended(self, keyframes: int) -> None:
        self.stream_end_rss_mb = current_rss_mb()
        self.keyframes_since_first = max(keyframes - self.keyframes_at_first, 0)
        self.phase_ended("stream")

    def phase_ended(self, phase: str) -> None:
        self.peak_after_mb[phase] = max(peak_rss_mb(), current_rss_mb())

    def summary(self) -> dict:
        """``rss_per_keyframe_mb``: the RSS growth from the first keyframe to the end of the
        scans over the keyframes made meanwhile (None before two keyframes)."""
        per_keyframe = None
        if self.first_keyframe_rss_mb is not None and self.stream_end_rss_mb is not None \
                and self.keyframes_since_first > 0:
            per_keyframe = (self.stream_end_rss_mb - self.first_keyframe_rss_mb) / self.keyframes_since_first
        return {"first_keyframe_rss_mb": self.first_keyframe_rss_mb, "stream_end_rss_mb": self.stream_end_rss_mb,
                "rss_per_keyframe_mb": per_keyframe, "peak_rss_mb_after": dict(self.peak_after_mb)}
