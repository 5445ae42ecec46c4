"""Helpers shared by the tests: the CLI in a fresh interpreter, exact synthetic scans, bags
written with the rosbags library."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import gtsam
import numpy as np
from rosbags.typesys import Stores, get_typestore

FLOAT32, FLOAT64 = 7, 8
ROOM = np.array([5.0, 4.0, 1.5])  # half extents (m) of a box room around the sensor


def example_manifest(name: str, shared_data: Path, folder: Path) -> Path:
    """A shipped ``examples/`` manifest with its data paths on the ``shared_data`` fixture's
    folder (which ``$SLAM_APP_DATA`` may move), written into ``folder``."""
    text = (Path(__file__).resolve().parents[1] / "examples" / name).read_text()
    assert "../../shared/data" in text, name
    out = folder / name
    out.write_text(text.replace("../../shared/data", str(shared_data)))
    return out


def write_manifest(folder: Path, data: dict, changes: dict) -> Path:
    """``data`` as ``folder/recording.yaml`` after ``changes``: ``section__key=value`` sets a key,
    ``section=None`` drops a section, ``section=value`` replaces it."""
    import yaml

    for key, value in changes.items():
        section, _, field = key.partition("__")
        if field:
            data[section][field] = value
        elif value is None:
            data.pop(section)
        else:
            data[section] = value
    path = folder / "recording.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def run_cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``slam-app`` in a fresh interpreter (exit codes, aborts and tracebacks are real)."""
    return subprocess.run([sys.executable, "-m", "slam_app.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, "COLUMNS": "200"})


def map_with_config(data: Path, out: Path, config_yaml: str) -> subprocess.CompletedProcess:
    """``slam-app map DATA --out OUT --config`` with ``config_yaml`` written beside ``out``."""
    config = out.parent / f"{out.name}_config.yaml"
    config.write_text(config_yaml)
    return run_cli("map", data, "--out", out, "--config", config)


def scan_room(beams: int = 32, columns: int = 1800, position: np.ndarray | None = None,
              half_extents: np.ndarray = ROOM) -> tuple[np.ndarray, np.ndarray]:
    """Exact ray casting from ``position`` (default the centre) inside an axis-aligned box room:
    points relative to the sensor, and their ring."""
    centre = np.zeros(3) if position is None else np.asarray(position, dtype=np.float64)
    elevation = np.radians(np.linspace(-25.0, 15.0, beams))
    azimuth = np.linspace(-np.pi, np.pi, columns, endpoint=False)
    el, az = np.meshgrid(elevation, azimuth, indexing="ij")
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)
    # distance to the wall each ray meets: per axis, to the face in the ray's direction
    faces = np.where(d > 0, half_extents - centre, -half_extents - centre)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.min(np.where(np.abs(d) > 1e-12, faces / d, np.inf), axis=1)
    rings = np.repeat(np.arange(beams), columns)
    return d * t[:, None], rings


def lzf_literals(data: bytes) -> bytes:
    """An LZF stream of literal runs only (control byte = run length - 1, at most 32 bytes):
    valid LZF that every decoder reads, without compressing."""
    return b"".join(bytes([len(data[i:i + 32]) - 1]) + data[i:i + 32] for i in range(0, len(data), 32))


def write_pcd(path: Path, fields: list[tuple[str, str, np.ndarray]], encoding: str) -> None:
    """encoding: ascii, binary, or binary_compressed (column-wise data behind the compressed and
    uncompressed sizes, LZF as literal runs)."""
    names = " ".join(f for f, _, _ in fields)
    sizes = " ".join(str(np.dtype(t).itemsize) for _, t, _ in fields)
    kinds = " ".join({"f": "F", "u": "U", "i": "I"}[np.dtype(t).kind] for _, t, _ in fields)
    n = len(fields[0][2])
    header = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {names}\nSIZE {sizes}\nTYPE {kinds}\n"
              f"COUNT {' '.join('1' for _ in fields)}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
              f"POINTS {n}\nDATA {encoding}\n")
    table = np.empty(n, dtype=[(f, t) for f, t, _ in fields])
    for f, _, v in fields:
        table[f] = v
    with open(path, "wb") as handle:
        handle.write(header.encode())
        if encoding == "binary":
            handle.write(table.tobytes())
        elif encoding == "binary_compressed":
            columns = b"".join(np.ascontiguousarray(table[f]).tobytes() for f, _, _ in fields)
            packed = lzf_literals(columns)
            handle.write(struct.pack("<II", len(packed), len(columns)) + packed)
        else:
            for row in table:
                handle.write((" ".join(repr(v.item()) for v in row) + "\n").encode())


def _pointcloud2(types, ros1: bool, stamp: float, points: np.ndarray, times: np.ndarray | None, seq: int):
    fields = [("x", FLOAT32), ("y", FLOAT32), ("z", FLOAT32), ("intensity", FLOAT32)]
    if times is not None:
        fields.append(("time", FLOAT32))
    table = np.zeros(len(points), dtype=[(n, "<f4") for n, _ in fields])
    table["x"], table["y"], table["z"] = points[:, 0], points[:, 1], points[:, 2]
    table["intensity"] = 0.5
    if times is not None:
        table["time"] = times
    PointField = types["sensor_msgs/msg/PointField"]
    sec = int(np.floor(stamp))
    nanosec = int(round((stamp - sec) * 1e9))
    time = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
    header_type = types["std_msgs/msg/Header"]
    ids = {"seq": seq} if ros1 else {}
    header = header_type(stamp=time, frame_id="velodyne", **ids)
    return types["sensor_msgs/msg/PointCloud2"](
        header=header, height=1, width=len(points),
        fields=[PointField(name=n, offset=4 * i, datatype=t, count=1) for i, (n, t) in enumerate(fields)],
        is_bigendian=False, point_step=4 * len(fields), row_step=4 * len(fields) * len(points),
        data=np.frombuffer(table.tobytes(), dtype=np.uint8), is_dense=True)


def _imu(types, ros1: bool, stamp: float, seq: int, gyro=(0.0, 0.0, 0.01), accel=(0.0, 0.0, 9.81)):
    sec = int(np.floor(stamp))
    time = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((stamp - sec) * 1e9)))
    header_type = types["std_msgs/msg/Header"]
    header = header_type(seq=seq, stamp=time, frame_id="imu") if ros1 else header_type(stamp=time, frame_id="imu")
    vec = types["geometry_msgs/msg/Vector3"]
    quat = types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    return types["sensor_msgs/msg/Imu"](
        header=header, orientation=quat, orientation_covariance=np.zeros(9),
        angular_velocity=vec(x=float(gyro[0]), y=float(gyro[1]), z=float(gyro[2])),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=vec(x=float(accel[0]), y=float(accel[1]), z=float(accel[2])),
        linear_acceleration_covariance=np.zeros(9))


def write_bag(path: Path, kind: str, scans: list[tuple[float, np.ndarray, np.ndarray | None]],
              lidar_topic: str | None = "/velodyne_points", imu_rate_hz: float = 0.0, imu=None) -> Path:
    """kind: 'ros1' (path.bag), 'sqlite3' or 'mcap' (rosbag2 folder). Receive time = header
    stamp + 5 ms, so that a loader using receive time would be caught. IMU messages: ``imu``'s
    samples (an ImuBatch), else a still placeholder at ``imu_rate_hz``."""
    ros1 = kind == "ros1"
    typestore = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    types = typestore.types
    messages = []
    for seq, (stamp, points, times) in enumerate(scans):
        if lidar_topic is not None:
            messages.append((stamp, lidar_topic, "sensor_msgs/msg/PointCloud2",
                             _pointcloud2(types, ros1, stamp, points, times, seq)))
    if imu is not None:
        for seq, (stamp, gyro, accel) in enumerate(zip(imu.stamps, imu.gyro, imu.accel)):
            messages.append((float(stamp), "/imu", "sensor_msgs/msg/Imu",
                             _imu(types, ros1, float(stamp), seq, gyro, accel)))
    elif imu_rate_hz > 0:
        t0, t1 = scans[0][0], scans[-1][0]
        for seq, stamp in enumerate(np.arange(t0, t1, 1.0 / imu_rate_hz)):
            messages.append((float(stamp), "/imu", "sensor_msgs/msg/Imu", _imu(types, ros1, float(stamp), seq)))
    messages.sort(key=lambda m: m[0])
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
        serialize = typestore.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
        serialize = typestore.serialize_cdr
    with writer:
        connections = {}
        for _, topic, msgtype, _ in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=typestore)
        for stamp, topic, msgtype, msg in messages:
            receive_ns = int(round((stamp + 0.005) * 1e9))
            writer.write(connections[topic], receive_ns, serialize(msg, msgtype))
    return path


def edge_chi2(graph: dict, truth, kind: str) -> np.ndarray:
    """``r^T I r`` of each kept edge of ``kind``, ``r = Log(Z^-1 T_i^-1 T_j)`` at the true poses."""
    stamp = {node["id"]: node["stamp"] for node in graph["nodes"]}

    def pose(node: int) -> np.ndarray:
        return truth.poses[int(np.argmin(np.abs(truth.stamps - stamp[node])))]

    out = []
    for edge in graph["edges"]:
        if edge["kind"] == kind and edge["accepted"]:
            Z = np.array(edge["T_from_to"])
            r = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(Z) @ np.linalg.inv(pose(edge["from"])) @ pose(edge["to"])))
            out.append(float(r @ np.array(edge["information_rot_trans"]) @ r))
    return np.array(out)
