"""The rings of a scan file that stores one ring after the other, each a sweep in azimuth (as
KITTI's Velodyne files do): a new ring starts where the azimuth jumps back against the sweep."""

from __future__ import annotations

import numpy as np

from slam_app.pointcloud import elevation_deg

MIN_RINGS = 4                # fewer "rings" than this are no multi-beam pattern
MIN_SEGMENT_SHARE = 0.2      # a ring holds at least this share of the median ring's points
RING_START_JUMP_DEG = 20.0   # the azimuth jumps back at least this much where a new ring starts
MAX_RING_SPREAD_SHARE = 0.15  # a ring's elevations (interquartile range): less than this share of the rings' span


def point_order_rings(points: np.ndarray) -> tuple[list[np.ndarray], str] | None:
    """The rings of a file that stores one ring after the other, each a sweep in azimuth that
    starts at the azimuth wrap or at the edge of a cropped view: the indices of each ring's points
    and the direction the azimuth runs (``ccw`` / ``cw``); None when the point order is no such
    pattern (too few rings, or points not in azimuth order)."""
    if len(points) < 100:
        return None
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    step = np.diff(azimuth)
    step = (step + np.pi) % (2 * np.pi) - np.pi  # a wrap through +-180 deg is a small step
    small = step[np.abs(step) < np.radians(5.0)]
    if len(small) < 0.5 * len(step) or np.count_nonzero(small) == 0:
        return None  # not stored in azimuth order
    direction = 1.0 if np.median(np.sign(small[small != 0])) > 0 else -1.0
    raw = np.diff(azimuth) * direction
    # a new ring starts where the azimuth jumps back against the sweep: at the wrap through
    # +-180 deg (KITTI's rings start there) or, in a cropped view, at the crop's edge
    starts = np.r_[0, np.flatnonzero(raw < -np.radians(RING_START_JUMP_DEG)) + 1, len(points)]
    segments = [np.arange(a, b) for a, b in zip(starts[:-1], starts[1:]) if b > a]
    lengths = np.array([len(s) for s in segments])
    median = np.median(lengths)
    segments = [s for s in segments if len(s) >= MIN_SEGMENT_SHARE * median]
    if len(segments) < MIN_RINGS:
        return None
    # a piece shorter than half a ring right after a ring at the same elevation (closer than a
    # third of the typical ring spacing) is that ring's tail, cut off where the azimuth wrapped
    elevation = elevation_deg(points)
    medians = np.array([np.median(elevation[s]) for s in segments])
    spacing = np.median(np.abs(np.diff(medians)))
    # a ring keeps nearly one elevation (a tilted sensor's varies with azimuth, KITTI's by about
    # 0.7 deg): its spread is a small share of the scan's span of elevations; the petals of a
    # non-repetitive pattern go back and forth in azimuth too, but each over many elevations
    spread = np.median([np.subtract(*np.percentile(elevation[s], [75, 25])) for s in segments])
    if not spread < MAX_RING_SPREAD_SHARE * np.ptp(medians):
        return None
    rings = [segments[0]]
    for previous, current, segment in zip(medians[:-1], medians[1:], segments[1:]):
        if abs(current - previous) < spacing / 3 and len(segment) < 0.5 * median:
            rings[-1] = np.r_[rings[-1], segment]
        else:
            rings.append(segment)
    if len(rings) < MIN_RINGS:
        return None
    return rings, "ccw" if direction > 0 else "cw"


