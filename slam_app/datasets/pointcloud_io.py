"""Read single point-cloud files: KITTI ``.bin``, ``.pcd`` (ascii / binary /
binary_compressed), ``.ply`` and ``.las`` / ``.laz``.

Every reader returns a :class:`RawCloud` in the file's own frame, or raises
:class:`~slam_app.errors.ScanError` naming the file and what is wrong with it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam_app.errors import ScanError

SCAN_SUFFIXES = (".bin", ".pcd", ".ply", ".las", ".laz")
TIME_FIELDS = ("t", "time", "timestamp", "timestamps", "offset_time", "time_stamp")
INTENSITY_FIELDS = ("intensity", "reflectivity", "i")
RING_FIELDS = ("ring", "line", "channel")


@dataclass(frozen=True, eq=False)
class RawCloud:
    """Points (N, 3) float64 plus optional per-point intensity, raw time field values and the
    laser index (``ring``) of spinning lidars."""

    points: np.ndarray
    intensity: np.ndarray | None = None
    time_values: np.ndarray | None = None
    time_field: str | None = None
    rings: np.ndarray | None = None


def read_cloud(path: str | Path) -> RawCloud:
    """Read one scan file, chosen by suffix."""
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise ScanError(path, "scan file not found")
    readers = {".bin": read_bin, ".pcd": read_pcd, ".ply": read_ply, ".las": read_las, ".laz": read_las}
    if suffix not in readers:
        raise ScanError(path, f"unsupported scan format {suffix!r} (supported: {', '.join(SCAN_SUFFIXES)})")
    return readers[suffix](path)


def read_bin(path: Path) -> RawCloud:
    """KITTI Velodyne binary: float32 x, y, z, intensity per point."""
    size = path.stat().st_size
    if size % 16 != 0:
        raise ScanError(path, f"truncated KITTI .bin: {size} bytes is not a multiple of 16 (4 x float32)")
    data = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    return RawCloud(points=data[:, :3].astype(np.float64), intensity=data[:, 3].astype(np.float64))


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
              ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _parse_pcd_header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], int]:
    header: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = raw.find(b"\n", offset)
        if end < 0:
            raise ScanError(path, "PCD header has no DATA line (truncated or not a PCD file)")
        line = raw[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            return header, offset


def read_pcd(path: Path) -> RawCloud:
    raw = path.read_bytes()
    header, data_offset = _parse_pcd_header(path, raw)
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        n_points = int(header["POINTS"][0]) if "POINTS" in header else (
            int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0]))
        encoding = header["DATA"][0].lower()
    except (KeyError, ValueError, IndexError):
        raise ScanError(path, "PCD header lacks FIELDS / SIZE / TYPE / POINTS") from None
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise ScanError(path, "PCD header FIELDS, SIZE, TYPE and COUNT differ in length")
    for axis in ("x", "y", "z"):
        if axis not in fields:
            raise ScanError(path, f"PCD has no {axis!r} field (fields: {' '.join(fields)})")
    dtype_fields = []
    for i, (name, size, kind, count) in enumerate(zip(fields, sizes, types, counts)):
        code = _PCD_TYPES.get((kind.upper(), size))
        if code is None:
            raise ScanError(path, f"PCD field {name!r} has unsupported TYPE {kind} SIZE {size}")
        label = name if name != "_" else f"_pad{i}"
        dtype_fields.append((label, "<" + code, (count,)) if count > 1 else (label, "<" + code))
    dtype = np.dtype(dtype_fields)

    if encoding == "binary":
        needed = n_points * dtype.itemsize
        available = len(raw) - data_offset
        if available < needed:
            raise ScanError(path, f"truncated PCD: header says {n_points} points ({needed} bytes), "
                                  f"file holds {available} bytes of data")
        table = np.frombuffer(raw, dtype=dtype, count=n_points, offset=data_offset)
    elif encoding == "ascii":
        text = raw[data_offset:].decode("ascii", errors="replace").split("\n")
        rows = [line.split() for line in text if line.strip()]
        width = sum(counts)
        if len(rows) < n_points:
            raise ScanError(path, f"truncated PCD: header says {n_points} points, file holds {len(rows)}")
        if any(len(r) != width for r in rows[:n_points]):
            raise ScanError(path, f"PCD ascii rows must have {width} values")
        try:
            flat = np.asarray(rows[:n_points], dtype=np.float64)
        except ValueError:
            raise ScanError(path, "PCD ascii data is not numeric") from None
        table = {}
        column = 0
        for name, count in zip(fields, counts):
            table[name] = flat[:, column] if count == 1 else flat[:, column:column + count]
            column += count
    elif encoding == "binary_compressed":
        return _read_with_open3d(path)
    else:
        raise ScanError(path, f"unknown PCD DATA encoding {encoding!r}")

    points = np.column_stack([np.asarray(table[a], dtype=np.float64) for a in ("x", "y", "z")])
    intensity = next((np.asarray(table[f], dtype=np.float64) for f in INTENSITY_FIELDS if f in fields), None)
    time_field = next((f for f in TIME_FIELDS if f in fields), None)
    time_values = None if time_field is None else np.array(table[time_field])
    rings = next((np.asarray(table[f]).astype(np.int64) for f in RING_FIELDS if f in fields), None)
    return RawCloud(points, intensity, time_values, time_field, rings)


def _read_with_open3d(path: Path) -> RawCloud:
    import open3d as o3d

    cloud = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in cloud.point or len(cloud.point["positions"]) == 0:
        raise ScanError(path, "open3d read no points (empty, truncated or unreadable file)")
    points = cloud.point["positions"].numpy().astype(np.float64)
    intensity = None
    for name in INTENSITY_FIELDS:
        if name in cloud.point:
            intensity = cloud.point[name].numpy().ravel().astype(np.float64)
            break
    time_field = next((f for f in TIME_FIELDS if f in cloud.point), None)
    time_values = None if time_field is None else cloud.point[time_field].numpy().ravel()
    return RawCloud(points, intensity, time_values, time_field)


def read_ply(path: Path) -> RawCloud:
    with open(path, "rb") as handle:
        if handle.read(3) != b"ply":
            raise ScanError(path, "not a PLY file (no 'ply' magic)")
    return _read_with_open3d(path)


def read_las(path: Path) -> RawCloud:
    import laspy

    try:
        las = laspy.read(path)
        points = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])
    except Exception as exc:  # laspy raises many kinds (LaspyException, ValueError, OSError)
        raise ScanError(path, f"unreadable LAS/LAZ: {exc}".splitlines()[0]) from None
    intensity = np.asarray(las.intensity, dtype=np.float64)
    if intensity.size and not intensity.any():
        intensity = None
    return RawCloud(points, intensity)


def point_times_seconds(values: np.ndarray, stamp: float) -> np.ndarray:
    """Per-point time field -> float64 seconds relative to the scan ``stamp``.

    Integer fields are nanoseconds (Ouster ``t``, Livox ``offset_time``); float fields are
    seconds, absolute (Hesai ``timestamp``, > 1e6 s) or relative (Velodyne ``time``).
    """
    values = np.asarray(values).ravel()
    if np.issubdtype(values.dtype, np.integer):
        return values.astype(np.float64) * 1e-9
    seconds = values.astype(np.float64)
    if seconds.size and np.nanmedian(np.abs(seconds)) > 1e6:
        return seconds - stamp
    return seconds
