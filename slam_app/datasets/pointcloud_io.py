"""Read single point-cloud files: KITTI ``.bin``, ``.pcd`` (ascii / binary /
binary_compressed), ``.ply`` and ``.las`` / ``.laz``.

Every reader returns a :class:`RawCloud` in the file's own frame, or raises
:class:`~slam_app.errors.ScanError` naming the file and what is wrong with it. The readers of
formats with named fields (PCD, PLY, LAS / LAZ, and sensor_msgs/PointCloud2 in
:mod:`slam_app.datasets.rosbag`) build a mapping from field name to column and hand it to
:func:`raw_cloud_from_fields`, which picks x / y / z, intensity, time and ring by the tables below.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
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


def _find_field(fields: Mapping[str, np.ndarray], names: Sequence[str]) -> str | None:
    """The first of ``names`` (in order of preference) that the reader has, spelled exactly."""
    return next((name for name in names if name in fields), None)


def _column(fields: Mapping[str, np.ndarray], name: str, n: int | None, source: str | Path, kind: str) -> np.ndarray:
    """One field as a 1-D array of ``n`` values ((N, 1) is flattened)."""
    values = np.asarray(fields[name])
    if values.ndim == 2 and values.shape[1] == 1:
        values = values[:, 0]
    if values.ndim != 1 or (n is not None and len(values) != n):
        expected = "one value per point" if n is None else f"({n},) like x"
        raise ScanError(source, f"{kind} field {name!r} has shape {values.shape}, expected {expected}")
    return values


def raw_cloud_from_fields(fields: Mapping[str, np.ndarray], source: str | Path, kind: str = "point cloud") -> RawCloud:
    """Build a :class:`RawCloud` from a reader's columns (field name -> array of N values, or
    (N, 1)); ``kind`` names the format in errors.

    x / y / z are required; intensity, time and ring are the first present of
    ``INTENSITY_FIELDS``, ``TIME_FIELDS`` and ``RING_FIELDS``. Points and intensity come out
    float64, rings int64, and the time values keep the field's own dtype (in native byte order:
    :func:`point_times_seconds` reads integers as nanoseconds). Columns that are not picked are
    not looked at. Raises ScanError naming ``source`` for a missing axis or a picked column
    whose shape is not one value per point.
    """
    axes: list[np.ndarray] = []
    for axis in ("x", "y", "z"):
        name = _find_field(fields, (axis,))
        if name is None:
            raise ScanError(source, f"{kind} has no {axis!r} field (fields: {' '.join(fields)})")
        axes.append(_column(fields, name, len(axes[0]) if axes else None, source, kind))
    n = len(axes[0])
    points = np.column_stack([np.asarray(values, dtype=np.float64) for values in axes])

    name = _find_field(fields, INTENSITY_FIELDS)
    intensity = None if name is None else np.array(_column(fields, name, n, source, kind), dtype=np.float64)
    time_field = _find_field(fields, TIME_FIELDS)
    time_values = None
    if time_field is not None:
        time_values = np.array(_column(fields, time_field, n, source, kind))
        if not time_values.dtype.isnative:
            time_values = time_values.astype(time_values.dtype.newbyteorder("="))
    name = _find_field(fields, RING_FIELDS)
    rings = None if name is None else _column(fields, name, n, source, kind).astype(np.int64)
    return RawCloud(points, intensity, time_values, time_field, rings)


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
    """PCD: ascii and binary parsed here, binary_compressed (LZF) through open3d's tensor
    reader, which keeps every scalar field with its type."""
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
    repeated = sorted({name for name in fields if name != "_" and fields.count(name) > 1})
    if repeated:
        raise ScanError(path, f"PCD header lists field {repeated[0]!r} more than once")
    _check_points(path, n_points)
    if n_points < 0 or min(sizes + counts, default=1) <= 0:
        raise ScanError(path, f"PCD header has a negative or zero count (POINTS {n_points}, SIZE / COUNT "
                              f"{' '.join(map(str, sizes + counts))})")
    if "WIDTH" in header and "POINTS" in header:
        try:
            width, height = int(header["WIDTH"][0]), int(header.get("HEIGHT", ["1"])[0])
        except (ValueError, IndexError):
            raise ScanError(path, "PCD header WIDTH / HEIGHT are not integers") from None
        if width * height != n_points:
            raise ScanError(path, f"PCD header says POINTS {n_points} but WIDTH x HEIGHT = {width * height}")
    dtype_fields = []
    for i, (name, size, kind, count) in enumerate(zip(fields, sizes, types, counts)):
        code = _PCD_TYPES.get((kind.upper(), size))
        if code is None:
            raise ScanError(path, f"PCD field {name!r} has unsupported TYPE {kind} SIZE {size}")
        label = name if name != "_" else f"_pad{i}"
        dtype_fields.append((label, "<" + code, (count,)) if count > 1 else (label, "<" + code))
    dtype = np.dtype(dtype_fields)
    named = [(name, label) for name, label in zip(fields, dtype.names) if name != "_"]

    if encoding == "binary":
        needed = n_points * dtype.itemsize
        available = len(raw) - data_offset
        if available < needed:
            raise ScanError(path, f"truncated PCD: header says {n_points} points ({needed} bytes), "
                                  f"file holds {available} bytes of data")
        table = np.frombuffer(raw, dtype=dtype, count=n_points, offset=data_offset)
        columns = {name: table[label] for name, label in named}
    elif encoding == "ascii":
        columns = _pcd_ascii_columns(path, raw[data_offset:], fields, counts, dtype, n_points)
    elif encoding == "binary_compressed":
        columns = _pcd_compressed_columns(path, named, dtype, n_points)
    else:
        raise ScanError(path, f"unknown PCD DATA encoding {encoding!r}")
    return raw_cloud_from_fields(columns, path, "PCD")


def _check_points(path: Path, n_points: int) -> None:
    if n_points == 0:
        raise ScanError(path, "empty scan: the PCD header says 0 points")


def _pcd_ascii_columns(path: Path, data: bytes, fields: list[str], counts: list[int], dtype: np.dtype,
                       n_points: int) -> dict[str, np.ndarray]:
    """Float fields as float64 (the text may hold more digits than the declared SIZE); integer
    fields parsed exactly in their declared type (nanosecond times), or left float64 where the
    text does not fit that type."""
    text = data.decode("ascii", errors="replace").split("\n")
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
    columns = {}
    column = 0
    for name, count, label in zip(fields, counts, dtype.names):
        if name != "_":
            values = flat[:, column] if count == 1 else flat[:, column:column + count]
            base = dtype[label].base
            if base.kind in "iu":
                try:
                    exact = np.array([r[column:column + count] for r in rows[:n_points]], dtype=base)
                    values = exact[:, 0] if count == 1 else exact
                except (ValueError, OverflowError):
                    pass
            columns[name] = values
        column += count
    return columns


def _pcd_compressed_columns(path: Path, named: list[tuple[str, str]], dtype: np.dtype,
                            n_points: int) -> dict[str, np.ndarray]:
    """binary_compressed through ``open3d.t.io``: x / y / z come back as its ``positions``, the
    other fields under their own names and types (``rgb`` and ``normal_*`` it turns into colors
    and normals, which no table names). Fields of COUNT > 1 are left out: open3d keeps only
    their first value."""
    import open3d as o3d

    names = [name for name, _ in named]
    if not {"x", "y", "z"} <= set(names):
        if {"x", "y", "z"} <= {name.lower() for name in names}:
            raise ScanError(path, f"open3d reads binary_compressed PCD only with fields named x y z "
                                  f"(fields: {' '.join(names)})")
        return {name: np.empty(0) for name in names}  # no data to read: raw_cloud_from_fields names the missing axis
    cloud = o3d.t.io.read_point_cloud(str(path))
    attributes = {key: cloud.point[key].numpy() for key in cloud.point}
    if not attributes:
        if n_points == 0:  # open3d reads no header-only file; an empty cloud, like the other encodings
            return {name: np.empty(0, dtype[label].base) for name, label in named if not dtype[label].shape}
        raise ScanError(path, "open3d read no points from binary_compressed PCD (truncated or corrupt data)")
    columns: dict[str, np.ndarray] = {}
    positions = attributes.get("positions")
    for name, label in named:
        if name in ("x", "y", "z") and positions is not None:
            columns[name] = positions[:, "xyz".index(name)]
        elif name in attributes and not dtype[label].shape:
            columns[name] = attributes[name].astype(dtype[label].base, copy=False)
    lengths = {len(values) for values in columns.values()}
    if lengths and lengths != {n_points}:
        raise ScanError(path, f"binary_compressed PCD: header says {n_points} points, open3d read "
                              f"{' / '.join(map(str, sorted(lengths)))}")
    return columns


def read_ply(path: Path) -> RawCloud:
    """PLY (ascii or binary): the scalar properties of its ``vertex`` element, read by plyfile
    with their declared types (open3d's reader skips ushort / uint / short / char properties)."""
    from plyfile import PlyData, PlyListProperty

    with open(path, "rb") as handle:
        if handle.read(3) != b"ply":
            raise ScanError(path, "not a PLY file (no 'ply' magic)")
    try:
        ply = PlyData.read(str(path), mmap=False)
    except Exception as exc:  # plyfile raises PlyHeaderParseError, PlyElementParseError, ValueError...
        raise ScanError(path, f"unreadable PLY: {exc}".splitlines()[0]) from None
    if "vertex" not in ply:
        raise ScanError(path, f"PLY has no 'vertex' element (elements: {' '.join(e.name for e in ply.elements)})")
    vertex = ply["vertex"]
    columns = {p.name: vertex.data[p.name] for p in vertex.properties if not isinstance(p, PlyListProperty)}
    return raw_cloud_from_fields(columns, path, "PLY vertex")


def _check_las_header(path: Path) -> None:
    """The point count of an uncompressed file's header against the file's size, before laspy
    reads (and allocates) what a damaged header claims. (LAZ can pack constant fields to almost
    nothing: no size bound holds for it.)"""
    import laspy

    try:
        with laspy.open(path) as reader:
            header = reader.header
            count, record, offset = int(header.point_count), int(header.point_format.size), int(
                header.offset_to_point_data)
            compressed = bool(header.are_points_compressed)
    except Exception as exc:  # laspy raises many kinds (LaspyException, ValueError, OSError)
        raise ScanError(path, f"unreadable LAS/LAZ header: {exc}".splitlines()[0]) from None
    size = path.stat().st_size
    needed = offset + count * record
    if not compressed and needed > size:
        raise ScanError(path, f"LAS/LAZ header says {count} points ({count * record} bytes), the file holds "
                              f"{size} bytes (truncated or damaged)")


def read_las(path: Path) -> RawCloud:
    """LAS / LAZ: scaled x / y / z, intensity unless all zero (point formats always carry it),
    and the extra-bytes dimensions by name (``ring``, ``time``, ... as the tables pick them).
    ``gps_time`` is not a time field: it is GPS week seconds or adjusted GPS time, not the
    epoch of the scan stamps."""
    import laspy

    _check_las_header(path)
    try:
        # lazrs' single-threaded decoder: its parallel one keeps a thread pool that a forked
        # reader (pipelines/prefetch.py) inherits without its threads, and waits on forever
        las = laspy.read(path, laz_backend=laspy.LazBackend.Lazrs)
        columns = {"x": np.asarray(las.x), "y": np.asarray(las.y), "z": np.asarray(las.z)}
        for name in las.point_format.extra_dimension_names:
            columns.setdefault(name, np.asarray(las[name]))
    except Exception as exc:  # laspy raises many kinds (LaspyException, ValueError, OSError)
        raise ScanError(path, f"unreadable LAS/LAZ: {exc}".splitlines()[0]) from None
    intensity = np.asarray(las.intensity)
    if not (intensity.size and not intensity.any()):
        columns["intensity"] = intensity
    return raw_cloud_from_fields(columns, path, "LAS")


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
