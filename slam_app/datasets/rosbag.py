"""rosbag1 (``.bag``) and rosbag2 (sqlite3 ``.db3`` or ``.mcap``, file or folder) through the
``rosbags`` library: PointCloud2, Imu, Image / CompressedImage, stamped by message headers."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from functools import partial
from pathlib import Path

import numpy as np

from slam_app.config import DatasetConfig
from slam_app.datasets.base import Dataset, StreamItem
from slam_app.datasets.pointcloud_io import RawCloud, raw_cloud_from_fields
from slam_app.datasets.scan_checks import make_scan
from slam_app.errors import InputError, ScanError
from slam_app.types import CameraFrame, ImuBatch

log = logging.getLogger(__name__)

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def _is_bag(path: Path) -> bool:
    if path.is_file():
        return path.suffix.lower() in (".bag", ".mcap", ".db3")
    return path.is_dir() and (path / "metadata.yaml").is_file()


def _bag_paths(path: Path) -> list[Path]:
    """AnyReader wants the rosbag2 folder, or the rosbag1 file."""
    if path.is_file() and path.suffix.lower() in (".mcap", ".db3") and (path.parent / "metadata.yaml").is_file():
        return [path.parent]
    return [path]


def header_stamp(msg) -> float:
    return float(msg.header.stamp.sec) + float(msg.header.stamp.nanosec) * 1e-9


def topic_list(topics: dict[str, tuple[str, int]]) -> str:
    """``topic (type, messages), ...`` for an error message."""
    return ", ".join(f"{t} ({k}, {n})" for t, (k, n) in sorted(topics.items())) or "none"


def choose_topic(path: Path, topics: dict[str, tuple[str, int]], msgtype: str, wanted: str | None,
                 what: str) -> str | None:
    """``wanted`` when the bag has it with ``msgtype`` (InputError otherwise), else the topic of
    that type with the most messages (None: there is none)."""
    candidates = {t: n for t, (k, n) in topics.items() if k == msgtype}
    if wanted is not None:
        if wanted not in topics:
            raise InputError(path, f"{what} topic {wanted!r} not in bag; topics: {topic_list(topics)}")
        if topics[wanted][0] != msgtype:
            raise InputError(path, f"topic {wanted!r} is {topics[wanted][0]}, not {msgtype}")
        return wanted
    if not candidates:
        return None
    chosen = max(sorted(candidates), key=lambda t: candidates[t])
    if len(candidates) > 1:
        log.info("%s: %d %s topics, using %s (most messages); choose with the topic option",
                 path, len(candidates), what, chosen)
    return chosen


def imu_sample(msg) -> tuple[float, np.ndarray, np.ndarray]:
    """A ``sensor_msgs/Imu`` message as (header stamp, gyro, accel)."""
    w, a = msg.angular_velocity, msg.linear_acceleration
    return header_stamp(msg), np.array([w.x, w.y, w.z]), np.array([a.x, a.y, a.z])


def read_imu_topic(path: Path, topic: str | None = None) -> tuple[ImuBatch, str]:
    """Every ``sensor_msgs/Imu`` message of ``topic`` in the bag at ``path`` (the topic with the
    most IMU messages when None) as one batch, header stamps; and the topic read. InputError
    for a bag that cannot be read, a missing or mistyped topic, stamps that go backwards."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    try:
        with AnyReader(_bag_paths(Path(path)), default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            topics = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
            topic = choose_topic(path, topics, IMU, topic, "IMU")
            if topic is None:
                raise InputError(path, f"no sensor_msgs/Imu topic in the bag; topics: {topic_list(topics)}")
            connections = [c for c in reader.connections if c.topic == topic]
            samples = [imu_sample(reader.deserialize(rawdata, connection.msgtype))
                       for connection, _, rawdata in reader.messages(connections=connections)]
    except InputError:
        raise
    except Exception as exc:  # rosbags raises ReaderError, AnyReaderError, OSError...
        raise InputError(path, f"cannot read bag: {exc}".splitlines()[0]) from None
    stamps = np.array([stamp for stamp, _, _ in samples], dtype=np.float64)
    bad = np.flatnonzero(np.diff(stamps) <= 0)
    if bad.size:
        raise InputError(path, f"{topic}: IMU header stamps go backwards or repeat at message {int(bad[0]) + 1}")
    return ImuBatch(stamps, np.array([g for _, g, _ in samples]).reshape(-1, 3),
                    np.array([a for _, _, a in samples]).reshape(-1, 3)), topic


def pointcloud2_to_raw(msg, source: str) -> RawCloud:
    """sensor_msgs/PointCloud2 -> RawCloud (x, y, z; intensity, time and ring fields if present,
    picked by :func:`~slam_app.datasets.pointcloud_io.raw_cloud_from_fields`)."""
    endian = ">" if msg.is_bigendian else "<"
    formats, offsets, labels = [], [], []
    for field in msg.fields:
        code = _FIELD_TYPES.get(int(field.datatype))
        if code is None:
            raise ScanError(source, f"PointCloud2 field {field.name!r} has unknown datatype {field.datatype}")
        labels.append(field.name if field.name != "_" else f"_pad{len(labels)}")
        formats.append((endian + code, (int(field.count),)) if int(field.count) > 1 else endian + code)
        offsets.append(int(field.offset))
    repeated = sorted({name for name in labels if name != "_" and labels.count(name) > 1})
    if repeated:
        raise ScanError(source, f"PointCloud2 lists field {repeated[0]!r} more than once")
    try:
        dtype = np.dtype({"names": labels, "formats": formats, "offsets": offsets, "itemsize": int(msg.point_step)})
    except ValueError as exc:
        raise ScanError(source, f"PointCloud2 fields do not fit its point_step: {exc}") from None
    width, height = int(msg.width), int(msg.height)
    data = np.asarray(msg.data, dtype=np.uint8)
    expected = int(msg.row_step) * height
    if data.size < expected or int(msg.row_step) < width * int(msg.point_step):
        raise ScanError(source, f"truncated PointCloud2: {data.size} bytes, header says {expected}")
    rows = data[:expected].reshape(height, int(msg.row_step))[:, : width * int(msg.point_step)]
    table = np.frombuffer(np.ascontiguousarray(rows).tobytes(), dtype=dtype)
    return raw_cloud_from_fields({name: table[name] for name in labels}, source, "PointCloud2")


def image_to_array(msg, msgtype: str) -> np.ndarray:
    """sensor_msgs/Image (mono8, mono16, rgb8, bgr8, rgba8, bgra8) or CompressedImage -> gray."""
    import cv2

    if msgtype == "sensor_msgs/msg/CompressedImage":
        image = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise InputError(None, "CompressedImage could not be decoded")
        return image
    encoding = msg.encoding.lower()
    channels = {"mono8": 1, "8uc1": 1, "mono16": 1, "16uc1": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}
    if encoding not in channels:
        raise InputError(None, f"image encoding {msg.encoding!r} not supported")
    dtype = np.uint16 if "16" in encoding else np.uint8
    data = np.frombuffer(np.asarray(msg.data, dtype=np.uint8).tobytes(), dtype=dtype)
    image = data.reshape(int(msg.height), int(msg.step) // np.dtype(dtype).itemsize)
    image = image[:, : int(msg.width) * channels[encoding]].reshape(int(msg.height), int(msg.width), -1)
    if channels[encoding] == 1:
        return image[:, :, 0]
    code = {"rgb8": cv2.COLOR_RGB2GRAY, "bgr8": cv2.COLOR_BGR2GRAY, "rgba8": cv2.COLOR_RGBA2GRAY,
            "bgra8": cv2.COLOR_BGRA2GRAY}[encoding]
    return cv2.cvtColor(np.ascontiguousarray(image), code)


class RosbagDataset(Dataset):
    name = "rosbag"
    description = "rosbag1 .bag, rosbag2 folder / .db3 / .mcap: PointCloud2, Imu, Image (header stamps)"

    @classmethod
    def accepts(cls, path: Path) -> bool:
        return _is_bag(path)

    def __init__(self, path: Path, config: DatasetConfig) -> None:
        super().__init__(path, config)
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self._paths = _bag_paths(self.path)
        self._typestore = get_typestore(Stores.ROS2_HUMBLE)
        try:
            with AnyReader(self._paths, default_typestore=self._typestore) as reader:
                self.topics = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        except Exception as exc:  # rosbags raises ReaderError, AnyReaderError, OSError...
            raise InputError(self.path, f"cannot open bag: {exc}".splitlines()[0]) from None
        self.lidar_topic = self._choose(POINTCLOUD2, config.lidar_topic, "lidar")
        self.imu_topic = self._choose(IMU, config.imu_topic, "IMU")
        self.streams_imu = self.imu_topic is not None
        self.image_topics = sorted(t for t, (kind, _) in self.topics.items() if kind in IMAGE_TYPES)
        if self.lidar_topic is None and self.imu_topic is None and not self.image_topics:
            raise InputError(self.path, f"no PointCloud2, Imu or Image topic; topics: {self._topic_list()}")

    def _topic_list(self) -> str:
        return topic_list(self.topics)

    def _choose(self, msgtype: str, wanted: str | None, what: str) -> str | None:
        return choose_topic(self.path, self.topics, msgtype, wanted, what)

    def lidar_count(self) -> int:
        return 0 if self.lidar_topic is None else int(self.topics[self.lidar_topic][1])

    def no_lidar_reason(self) -> str:
        return f"no sensor_msgs/PointCloud2 topic in the bag; topics: {self._topic_list()}"

    def stream(self, start: int = 0, max_frames: int | None = None) -> Iterator[StreamItem]:
        from rosbags.highlevel import AnyReader

        wanted = [t for t in [self.lidar_topic, self.imu_topic, *self.image_topics] if t]
        cam_ids = {topic: f"cam{i}" for i, topic in enumerate(self.image_topics)}
        imu_buffer: list[tuple[float, np.ndarray, np.ndarray]] = []
        lidar_index = -1
        last_lidar_stamp = -np.inf

        def flush_imu() -> Iterator[ImuBatch]:
            if imu_buffer:
                stamps = np.array([s for s, _, _ in imu_buffer])
                yield ImuBatch(stamps, np.array([g for _, g, _ in imu_buffer]), np.array([a for _, _, a in imu_buffer]))
                imu_buffer.clear()

        with AnyReader(self._paths, default_typestore=self._typestore) as reader:
            connections = [c for c in reader.connections if c.topic in wanted]
            for connection, _, rawdata in reader.messages(connections=connections):
                topic = connection.topic
                if topic == self.lidar_topic:
                    lidar_index += 1
                    if lidar_index < start:
                        continue
                    if max_frames is not None and lidar_index >= start + max_frames:
                        break
                    source = f"{self.path}[{topic} #{lidar_index}]"
                    yield from flush_imu()
                    try:
                        msg = reader.deserialize(rawdata, connection.msgtype)
                    except Exception as exc:
                        yield ScanError(source, f"cannot deserialize PointCloud2: {exc}".splitlines()[0])
                        continue
                    stamp = header_stamp(msg)
                    if stamp <= last_lidar_stamp:
                        raise InputError(self.path, f"{topic}: header stamps go backwards or repeat at message "
                                                    f"{lidar_index}: {last_lidar_stamp!r} then {stamp!r}")
                    last_lidar_stamp = stamp
                    try:
                        yield make_scan(pointcloud2_to_raw(msg, source), lidar_index, stamp, source)
                    except ScanError as error:
                        yield error
                elif lidar_index < start and self.lidar_topic is not None:
                    continue
                elif topic == self.imu_topic:
                    imu_buffer.append(imu_sample(reader.deserialize(rawdata, connection.msgtype)))
                else:
                    msg = reader.deserialize(rawdata, connection.msgtype)
                    yield from flush_imu()
                    # a partial, not a lambda: records cross to the reader process pickled
                    yield CameraFrame(stamp=header_stamp(msg), cam_id=cam_ids[topic], path=None,
                                      load=partial(image_to_array, msg, connection.msgtype))
            yield from flush_imu()

    def summary(self) -> dict:
        info = super().summary()
        info.update(lidar_topic=self.lidar_topic, imu_topic=self.imu_topic, image_topics=self.image_topics,
                    topics={t: {"type": k, "messages": n} for t, (k, n) in self.topics.items()})
        return info
