"""A lidar's profile measured from its first scans: rings or none, the field of view, the ranges,
points per scan and the scan period. What the settings take from it is ``lidar/sensor_defaults.py``.

Rings come from the best source a recording has: the scans' ring field; else the point order
(a spinning lidar's file stores one ring after the other, and a new ring starts where the
azimuth jumps back against the scan direction, as in KITTI's files); else the elevations (a
multi-beam sensor's points lie on a few discrete elevations with empty gaps between, a
non-repetitive one's fill the whole span).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from slam_app.datasets.ring_order import point_order_rings
from slam_app.errors import InputError
from slam_app.lidar.field_of_view import ALL_AROUND_MIN_DEG, field_of_view
from slam_app.pointcloud import elevation_deg
from slam_app.types import LidarScan

MIN_RINGS = 4                  # fewer "rings" than this are no multi-beam pattern
ELEVATION_BIN_DEG = 0.05       # histogram of elevations for rings without a ring field or point order
RING_GAP_SHARE = 0.2           # ring gaps: elevation bins holding less than this share of a typical ring bin
MIN_RING_SHARE_OF_POINTS = 0.8  # rings found in elevations must hold this share of the points
MIN_RANGE_M = 0.5              # returns closer than this (the vehicle, the sensor's housing) are not measured
STATISTICS_POINTS = 20_000     # field of view and ranges from at most this many points per scan


@dataclass(frozen=True)
class SensorProfile:
    """What the first scans say about the sensor.

    ``pattern``: ``multi_beam`` (rings: a spinning or a scanning multi-beam lidar) or
    ``non_repetitive`` (a Livox-style rosette, no rings). ``rings`` and ``ring_source`` (ring
    field, point order, elevations) are None without rings; ``ring_elevations_deg`` the rings'
    median elevations, low to high. ``azimuth_deg`` is the horizontal field of view covered (5 deg
    bins), ``all_around`` whether that is a whole turn. ``point_order`` is the direction the
    azimuth runs in each ring of the file (``ccw`` / ``cw``, None when the points are not stored
    in azimuth order): the file's order, which need not be the way the sensor turns.
    ``period_s`` is the median scan spacing and ``period_source`` where it came from;
    ``regular_stamps`` whether the scans come one period apart (within 1.5x), as a sensor's
    own scans do, unlike keyframes kept at uneven spacing.
    """

    scans: int
    pattern: str
    rings: int | None
    ring_source: str | None
    ring_elevations_deg: list[float] | None
    azimuth_deg: float
    all_around: bool
    elevation_min_deg: float
    elevation_max_deg: float
    point_order: str | None
    range_percentiles_m: dict[str, float]
    points_per_scan: int
    per_point_times: bool
    period_s: float | None
    period_source: str
    regular_stamps: bool = True
    warnings: list[str] = field(default_factory=list)

    def describe(self) -> str:
        """The one line printed at the start of a run."""
        if self.pattern == "multi_beam":
            kind = f"{self.rings}-beam (rings from the {self.ring_source})"
        else:
            kind = "non-repetitive (no rings)"
        fov = "all around" if self.all_around else f"{self.azimuth_deg:.0f} deg wide"
        ranges = self.range_percentiles_m
        period = f"{self.period_s:.3f} s ({self.period_source})" if self.period_s is not None else "unknown"
        line = (f"sensor: {kind}, {fov}, elevations {self.elevation_min_deg:.0f} to {self.elevation_max_deg:.0f} deg, "
                f"ranges {ranges['p50']:.0f} / {ranges['p99']:.0f} m (median / 99 %), "
                f"{self.points_per_scan} points per scan, period {period}")
        return line + "".join(f"; warning: {w}" for w in self.warnings)

    def as_dict(self) -> dict:
        return asdict(self)


def elevation_rings(elevations: np.ndarray) -> list[float] | None:
    """The ring elevations of a multi-beam sensor's points (deg, low to high): runs of elevation
    bins separated by empty gaps; None when the elevations fill their span (no rings)."""
    if len(elevations) < 100:
        return None
    low, high = np.percentile(elevations, [0.5, 99.5])
    edges = np.arange(low - ELEVATION_BIN_DEG, high + 2 * ELEVATION_BIN_DEG, ELEVATION_BIN_DEG)
    counts, edges = np.histogram(elevations, bins=edges)
    typical = np.percentile(counts[counts > 0], 90)
    occupied = counts >= RING_GAP_SHARE * typical
    change = np.diff(np.r_[0, occupied.astype(np.int8), 0])
    run_starts, run_ends = np.flatnonzero(change == 1), np.flatnonzero(change == -1)
    if len(run_starts) < MIN_RINGS:
        return None
    held = sum(counts[a:b].sum() for a, b in zip(run_starts, run_ends))
    # rings: most points sit in the runs, and the runs are narrower than the gaps between them
    widths = run_ends - run_starts
    gaps = run_starts[1:] - run_ends[:-1]
    if held < MIN_RING_SHARE_OF_POINTS * counts.sum() or np.median(widths) > np.median(gaps):
        return None
    centres = [float(np.average(0.5 * (edges[a:b] + edges[a + 1:b + 1]), weights=counts[a:b]))
               for a, b in zip(run_starts, run_ends)]
    return centres


def measure_profile(scans: Sequence[LidarScan], nominal_stamps: bool = False) -> SensorProfile:
    """The profile of the sensor that gave ``scans`` (the first few of a recording, in order).
    ``nominal_stamps``: the stamps are frame index x a nominal period, not measured. Raises
    InputError naming the scan when there is nothing to measure (no points, or every point at
    one azimuth)."""
    scans = [s for s in scans if len(s.points) > 0]
    if not scans:
        raise InputError(None, "the first scans hold no points: no sensor to measure")
    warnings: list[str] = []
    ranges = [np.linalg.norm(s.points, axis=1) for s in scans]
    first = scans[0].points[ranges[0] > MIN_RANGE_M]  # whole, in file order: the rings' order
    # the statistics from at most STATISTICS_POINTS evenly spaced points of each scan
    samples = [s.points[::max(1, len(s.points) // STATISTICS_POINTS)] for s in scans]
    sample_ranges = [r[::max(1, len(r) // STATISTICS_POINTS)] for r in ranges]
    points = [p[r > MIN_RANGE_M] for p, r in zip(samples, sample_ranges)]
    fov = field_of_view(np.vstack(points))
    if fov.horizontal_deg <= 5.0 and len(first) > 0:
        raise InputError(scans[0].source or None, f"scan {scans[0].index}: every point lies at one azimuth "
                                                  "(a single column: not a scan to map)")
    ring_source = None
    ring_elevations = None
    order = None
    if all(s.rings is not None for s in scans):
        rings_field = scans[0].rings[ranges[0] > MIN_RANGE_M]
        ids = np.unique(rings_field)
        elevation = elevation_deg(first)
        ring_elevations = sorted(float(np.median(elevation[rings_field == i])) for i in ids)
        ring_source = "ring field"
    else:
        by_order = point_order_rings(first)
        if by_order is not None:
            rings, order = by_order
            elevation = elevation_deg(first)
            ring_elevations = sorted(float(np.median(elevation[r])) for r in rings)
            ring_source = "point order"
        else:
            ring_elevations = elevation_rings(elevation_deg(first))
            ring_source = "elevations" if ring_elevations is not None else None
    pattern = "multi_beam" if ring_elevations is not None else "non_repetitive"
    if pattern == "non_repetitive" and fov.horizontal_deg >= ALL_AROUND_MIN_DEG:
        warnings.append("it sees all around but shows no rings (a spinning sensor's rings merged, or scans of "
                        "several sensors in one folder?)")
    fovs = [field_of_view(p) for p in points]
    spread = max(f.horizontal_deg for f in fovs) - min(f.horizontal_deg for f in fovs)
    if spread > 45.0:
        warnings.append(f"the scans' azimuth coverage varies by {spread:.0f} deg (several sensors in one folder?)")
    counts = np.array([len(s.points) for s in scans])
    if counts.max() > 3 * counts.min():
        warnings.append(f"points per scan vary from {counts.min()} to {counts.max()}")
    stamps = np.array([s.stamp for s in scans])
    # per scan step: a scan that could not be read leaves a gap of two steps, not an uneven one
    index_steps = np.maximum(np.diff([s.index for s in scans]), 1)
    period = float(np.median(np.diff(stamps) / index_steps)) if len(stamps) > 1 else None
    source = "nominal" if nominal_stamps else "stamps"
    regular = True
    if nominal_stamps:
        warnings.append("the scan stamps are nominal (frame index x a period), not measured")
    elif len(stamps) > 2:
        steps = np.diff(stamps) / index_steps
        regular = bool(steps.max() <= 1.5 * steps.min() + 1e-6)
        if not regular:
            warnings.append(f"the scan spacing varies from {steps.min():.3f} to {steps.max():.3f} s")
    valid = np.concatenate(sample_ranges)
    valid = valid[valid > MIN_RANGE_M]
    if valid.size == 0:
        raise InputError(scans[0].source or None, f"scan {scans[0].index} and the next: every return lies within "
                                                  f"{MIN_RANGE_M} m of the sensor (not a scan to map)")
    quantiles = (1, 50, 95, 99, 99.9)
    percentiles = {f"p{q:g}": float(v) for q, v in zip(quantiles, np.percentile(valid, quantiles))}
    return SensorProfile(
        scans=len(scans), pattern=pattern,
        rings=None if ring_elevations is None else len(ring_elevations), ring_source=ring_source,
        ring_elevations_deg=None if ring_elevations is None else [round(e, 3) for e in ring_elevations],
        azimuth_deg=fov.horizontal_deg, all_around=fov.horizontal_deg >= ALL_AROUND_MIN_DEG,
        elevation_min_deg=fov.elevation_min_deg, elevation_max_deg=fov.elevation_max_deg, point_order=order,
        range_percentiles_m=percentiles, points_per_scan=int(np.median(counts)),
        per_point_times=all(s.times is not None for s in scans), period_s=period, period_source=source,
        regular_stamps=regular,
        warnings=warnings)
