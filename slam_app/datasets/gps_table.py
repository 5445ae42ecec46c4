"""GPS fixes as gtsam's KITTI example ships them (``KittiGps_converted.txt``): a ``Time,X,Y,Z``
header, then one comma-separated fix a line (s, and metres in a local Cartesian frame, z up)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slam_app.errors import InputError
from slam_app.types import GpsFixes


def read_gps_table(path: str | Path, time_offset_s: float = 0.0) -> GpsFixes:
    """The fixes, stamped ``Time - time_offset_s`` (to share another stream's clock)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "GPS file not found")
    try:
        table = np.loadtxt(path, delimiter=",", skiprows=1, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise InputError(path, f"not a numeric table: {str(exc).splitlines()[0]}") from None
    if table.shape[0] == 0 or table.shape[1] != 4:
        raise InputError(path, "expected rows 'Time,X,Y,Z' after a header line")
    if not np.isfinite(table).all():
        raise InputError(path, f"non-finite value in row {int(np.flatnonzero(~np.isfinite(table).all(axis=1))[0]) + 2}")
    steps = np.diff(table[:, 0])
    if (steps <= 0).any():
        row = int(np.flatnonzero(steps <= 0)[0])
        raise InputError(path, f"fix times do not increase at line {row + 3}: {table[row, 0]!r} then "
                               f"{table[row + 1, 0]!r}")
    return GpsFixes(table[:, 0] - time_offset_s, table[:, 1:4].copy())
