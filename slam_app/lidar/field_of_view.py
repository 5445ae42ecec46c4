"""A lidar's field of view measured from its points: how much of the azimuth it covers and
which elevations, to tell whether two recordings come from the same kind of sensor."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam_app.pointcloud import elevation_deg

AZIMUTH_BIN_DEG = 5.0
ALL_AROUND_MIN_DEG = 330.0  # a sensor that sees all around: a spinning one (a Livox Avia sees 70 deg)


@dataclass(frozen=True)
class FieldOfView:
    """``horizontal_deg``: the azimuth covered (in 5 deg bins holding points); elevations
    (deg, 1st and 99th percentile) in the lidar frame, z up."""

    horizontal_deg: float
    elevation_min_deg: float
    elevation_max_deg: float

    def describe(self) -> str:
        return (f"{self.horizontal_deg:.0f} deg around, elevations {self.elevation_min_deg:.0f} to "
                f"{self.elevation_max_deg:.0f} deg")


def horizontal_coverage_deg(azimuth_rad: np.ndarray) -> float:
    """The azimuth covered by points at these azimuths (rad), in 5 deg bins; bins with fewer
    than 0.1 % of the points (a stray return) do not count."""
    bins = int(360 / AZIMUTH_BIN_DEG)
    index = np.minimum(((np.degrees(azimuth_rad) + 180.0) / AZIMUTH_BIN_DEG).astype(int), bins - 1)
    counts = np.bincount(index, minlength=bins)
    return float(np.count_nonzero(counts > 0.001 * len(azimuth_rad)) * AZIMUTH_BIN_DEG)


def sees_all_around(points: np.ndarray) -> bool:
    """Whether a scan covers (nearly) the whole azimuth circle, as a spinning lidar's does."""
    return horizontal_coverage_deg(np.arctan2(points[:, 1], points[:, 0])) >= ALL_AROUND_MIN_DEG


def field_of_view(points: np.ndarray) -> FieldOfView:
    """The field of view of one or more scans' points (lidar frame)."""
    points = points[np.linalg.norm(points, axis=1) > 0.5]
    if len(points) == 0:
        return FieldOfView(0.0, 0.0, 0.0)
    covered = horizontal_coverage_deg(np.arctan2(points[:, 1], points[:, 0]))
    elevation = elevation_deg(points)
    low, high = np.percentile(elevation, [1, 99])
    return FieldOfView(covered, float(low), float(high))


def sensor_mismatch(expected: FieldOfView, seen: FieldOfView, horizontal_tolerance_deg: float = 45.0,
                    elevation_tolerance_deg: float = 10.0) -> str | None:
    """Why ``seen`` cannot come from the sensor that gave ``expected``, or None when it can."""
    if abs(expected.horizontal_deg - seen.horizontal_deg) > horizontal_tolerance_deg:
        return f"it covers {seen.horizontal_deg:.0f} deg of azimuth, the map's sensor {expected.horizontal_deg:.0f}"
    for name, a, b in (("lowest", expected.elevation_min_deg, seen.elevation_min_deg),
                       ("highest", expected.elevation_max_deg, seen.elevation_max_deg)):
        if abs(a - b) > elevation_tolerance_deg:
            return f"its {name} elevation is {b:.0f} deg, the map's sensor's {a:.0f}"
    return None
