"""Per-point times of a spinning sweep from azimuth, with the turning direction and start read
from the point order; none for scans that do not go round."""

import numpy as np
import pytest

from slam_app.lidar.sweep_times import sweep_order, sweep_point_times


def _spinning_scan(direction: int, start_deg: float, rings: int = 16, per_ring: int = 900) -> np.ndarray:
    """Ring after ring, each a full turn from ``start_deg`` in ``direction``, ranges 5-25 m."""
    turn = np.radians(start_deg) + direction * np.linspace(0.0, 2 * np.pi, per_ring, endpoint=False)
    rng = np.random.default_rng(1)
    scans = []
    for ring in range(rings):
        r = rng.uniform(5.0, 25.0, per_ring)
        elevation = np.radians(-15.0 + 2.0 * ring)
        scans.append(np.c_[r * np.cos(turn), r * np.sin(turn), r * np.tan(elevation)])
    return np.vstack(scans)


@pytest.mark.parametrize("direction,start_deg", [(1, 0.0), (-1, 0.0), (-1, 180.0), (1, -90.0)])
def test_the_point_order_gives_the_turning_direction_and_the_start(direction, start_deg):
    points = _spinning_scan(direction, start_deg)
    order = sweep_order(points)
    assert order is not None and order.direction == direction
    assert abs(np.angle(np.exp(1j * (order.start_azimuth - np.radians(start_deg))))) < 1e-9
    times = sweep_point_times(points, order, period_s=0.1, stamp_fraction=0.5)
    per_ring = times[:900]
    np.testing.assert_allclose(per_ring, np.linspace(0.0, 0.1, 900, endpoint=False) - 0.05, atol=1e-9)
    np.testing.assert_allclose(times[900:1800], per_ring, atol=1e-9)  # every ring the same sweep


def test_scans_that_do_not_go_round_get_no_sweep_order():
    points = _spinning_scan(1, 0.0)
    azimuth = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    assert sweep_order(points[np.abs(azimuth) < 35.0]) is None  # a 70 deg field of view
    assert sweep_order(points[np.random.default_rng(0).permutation(len(points))]) is None  # no order
    assert sweep_order(np.zeros((50, 3))) is None
