"""The settings that follow from a sensor profile (``lidar/sensor_profile.py``), each with the
reason and the recording that chose it. A value the configuration sets always wins
(``config.with_unset``); presets stay as named overrides.

What does not follow from the profile, and why:
- ``lidar.max_range`` and the KISS-ICP voxel (max range / 100) stay at kiss-icp's 100 m / 1 m:
  no recording here chose another rule (kitti_hdl64_101 reaches 74 m at its 99.9th percentile,
  the Livox loop 61 m, the simulator 90 m).
- ``lidar.sweep_times``: the file's point order does not say which way the sensor turns
  (kitti_hdl64_101's files run counter-clockwise; the sweep that fits the official KITTI 00
  poses turns clockwise), so azimuth times stay a named choice (the kitti preset).
- KISS-ICP's point-to-plane start follows from the scans themselves (``lidar.kiss_start``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from slam_app.lidar.sensor_profile import SensorProfile

PLACE_PATH_M = 5.0        # a sensor that does not see all around: one place descriptor per this much path
SPARSE_SCAN_POINTS = 10_000  # fewer points per scan: a finer global map


@dataclass(frozen=True)
class DerivedSetting:
    key: str
    value: Any
    why: str


def sensor_settings(profile: SensorProfile) -> list[DerivedSetting]:
    """The sensor-dependent settings for ``profile``, in the order they apply."""
    out: list[DerivedSetting] = []
    keyframe_distance_m = 1.0
    if profile.pattern == "multi_beam":
        out.append(DerivedSetting("lidar.odometry", "loam", "a multi-beam sensor: LOAM's edge and plane features "
                                  "along its rings (kitti_hdl64_101: 0.059 m against KISS-ICP's 0.123 m and "
                                  "GenZ-ICP's 0.098 m, and its 32 / 16 ring and 2 Hz derivations agree; the "
                                  "simulator's 64 beams: 0.005 m against KISS-ICP's 0.023 m)"))
    if profile.pattern == "non_repetitive" and profile.regular_stamps:
        out.append(DerivedSetting("lidar.odometry", "loam", "a non-repetitive sensor's own scans, one period apart: "
                                  "LOAM's kNN features, self-checked (chosen on the simulator's rosette: 0.0049 m "
                                  "against GenZ-ICP's 0.0080 m and KISS-ICP's 0.072 m; no such real recording here)"))
    if profile.pattern == "non_repetitive" and not profile.regular_stamps:
        why = ("a non-repetitive sensor's scans at uneven spacing (keyframes): LOAM's kNN features, self-checked, "
               "seed KISS-ICP (chosen on livox_avia_hku_loop, the one such recording here; GenZ-ICP diverges there)")
        out += [DerivedSetting("lidar.odometry", "hybrid", why),
                DerivedSetting("lidar.loam.hybrid_order", "loam_then_kiss", why)]
    if profile.pattern == "non_repetitive":
        out.append(DerivedSetting("lidar.loam.sensor", "livox", "no rings: LOAM's curvature from kNN neighbourhoods"))
        keyframe_distance_m = 0.5
        out.append(DerivedSetting("keyframes.distance_m", keyframe_distance_m,
                                  "sparse narrow scans overlap less: keyframes twice as often (livox_avia_hku_loop)"))
    elif profile.ring_source in ("point order", "elevations"):
        out.append(DerivedSetting("lidar.loam.ring_elevations_deg", profile.ring_elevations_deg,
                                  f"LOAM's rings: the {profile.rings} ring elevations measured from the "
                                  f"{profile.ring_source}"))
    if not profile.all_around:
        submap = max(1, math.ceil(PLACE_PATH_M / keyframe_distance_m))
        out.append(DerivedSetting("loop.submap_keyframes", submap,
                                  f"a {profile.azimuth_deg:.0f} deg view: a place descriptor from the keyframes over "
                                  f"{PLACE_PATH_M:g} m of path"))
    p99 = profile.range_percentiles_m["p99"]
    radius = float(min(80.0, max(20.0, 10.0 * round(p99 / 10.0))))
    out.append(DerivedSetting("loop.sc_max_radius_m", radius,
                              f"Scan Context out to the range 99 % of the returns lie within ({p99:.0f} m; at most "
                              "80 m: 40 m on livox_avia_hku_loop, 80 m on the simulator)"))
    if profile.points_per_scan < SPARSE_SCAN_POINTS:
        out.append(DerivedSetting("map.voxel_size", 0.1, f"sparse scans ({profile.points_per_scan} points): a finer "
                                                         "global map"))
    return out
