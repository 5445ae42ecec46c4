"""The on-disk run directory.

While a run is in progress (or after it crashed / was interrupted) the directory holds the
marker file ``INCOMPLETE``; it is removed only after every output has been written, as the
very last step. Files are written to a temporary name and renamed, so none is half-written.

Layout::

    config.yaml  log.txt  metrics.json  trajectory_tum.txt  trajectory_kitti.txt
    keyframes/index.json  keyframes/NNNNNN.npy (float32 scans in the lidar frame)  map.ply

``LOCK`` holds the PID of the process writing the run; it goes when the run ends (complete,
failed or interrupted). A marker and a lock whose process is gone mean a killed run.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam_app.errors import InputError
from slam_app.jsonio import to_json
from slam_app.trajectory import Trajectory, format_kitti, format_tum, read_tum
from slam_app.types import Keyframe

log = logging.getLogger(__name__)

INCOMPLETE = "INCOMPLETE"
LOCK = "LOCK"


def lock_owner(path: Path) -> tuple[int, bool] | None:
    """The PID written in ``path/LOCK`` and whether a live process holds the lock (an flock the
    kernel drops when its process dies, so a reused PID does not look alive), or None without
    a lock."""
    lock = path / LOCK
    try:
        fd = os.open(lock, os.O_RDONLY)
    except OSError:
        return None
    try:
        text = os.read(fd, 64).decode(errors="replace").split()
        pid = int(text[0]) if text and text[0].isdigit() else -1
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return pid, True
        fcntl.flock(fd, fcntl.LOCK_UN)
        return pid, False
    finally:
        os.close(fd)


def write_atomic(path: Path, data: str | bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as handle:
        handle.write(data.encode() if isinstance(data, str) else data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def _looks_like_run(path: Path) -> bool:
    return (path / INCOMPLETE).exists() or (path / "metrics.json").exists()


class RunDirectory:
    """Writer for one run; see the module docstring for the layout."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.keyframe_dir = self.path / "keyframes"
        self._keyframe_index: list[dict] = []
        self._log_handler: logging.Handler | None = None
        self._lock_fd: int | None = None

    @classmethod
    def create(cls, path: str | Path, overwrite: bool = False, inputs: Sequence[str | Path] = ()) -> RunDirectory:
        """Make a fresh run directory. An existing non-empty one is an error unless
        ``overwrite`` and it is a slam_app run (never deletes foreign files), and a directory
        that is or holds one of ``inputs`` (the recording, its ground truth) is never replaced."""
        path = Path(path)
        if path.is_symlink() and not path.exists():
            raise InputError(path, "output path is a dangling symbolic link")
        if path.exists() and not path.is_dir():
            raise InputError(path, "output path exists and is not a directory")
        target = path.resolve()
        for source in inputs:
            source = Path(source).resolve()
            if target == source or target in source.parents:
                raise InputError(path, f"output directory is or contains the input {source}: refusing to write there")
        owner = lock_owner(path) if path.is_dir() else None
        if owner is not None and owner[1]:
            raise InputError(path, f"run directory is in use by process {owner[0]} (its LOCK): wait for it or pick "
                                   "another --out")
        if owner is not None:
            log.warning("%s: stale lock of process %d, which is gone (a killed run)", path, owner[0])
        try:
            if path.is_dir() and any(path.iterdir()):
                if not overwrite:
                    raise InputError(path, "output directory is not empty (pass --overwrite to replace a previous "
                                           "run)")
                if not _looks_like_run(path):
                    raise InputError(path, "output directory is not empty and is not a slam_app run: refusing to "
                                           "delete it")
                shutil.rmtree(path)
            path.mkdir(parents=True, exist_ok=True)
            run = cls(path)
            (path / INCOMPLETE).write_text("run in progress or aborted: outputs may be partial; see metrics.json\n")
            run.hold_lock()
            run.keyframe_dir.mkdir()
        except OSError as exc:
            raise InputError(path, f"cannot create the run directory: {exc.strerror or exc}") from None
        return run

    def start_log(self, level: int = logging.DEBUG) -> None:
        handler = logging.FileHandler(self.path / "log.txt")
        handler.setLevel(level)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        logging.getLogger("slam_app").addHandler(handler)
        self._log_handler = handler

    def stop_log(self) -> None:
        if self._log_handler is not None:
            logging.getLogger("slam_app").removeHandler(self._log_handler)
            self._log_handler.close()
            self._log_handler = None

    def write_text(self, name: str, text: str) -> None:
        write_atomic(self.path / name, text)

    def write_config(self, config_yaml: str) -> None:
        self.write_text("config.yaml", config_yaml)

    def add_keyframe(self, keyframe: Keyframe) -> None:
        name = f"{keyframe.id:06d}.npy"
        tmp = self.keyframe_dir / f".{name}.tmp.npy"
        np.save(tmp, keyframe.points.astype(np.float32))
        os.replace(tmp, self.keyframe_dir / name)
        self._keyframe_index.append({
            "id": keyframe.id, "scan_index": keyframe.scan_index, "stamp": keyframe.stamp,
            "file": name, "points": int(keyframe.points.shape[0]),
            "T_world_lidar": keyframe.T_world_lidar.tolist(),
        })

    def rewrite_keyframe_poses(self, T_world_lidar: dict[int, np.ndarray]) -> None:
        """Optimised poses into the index; the odometry poses stay as ``T_world_lidar_odometry``."""
        for entry in self._keyframe_index:
            entry.setdefault("T_world_lidar_odometry", entry["T_world_lidar"])
            entry["T_world_lidar"] = T_world_lidar[entry["id"]].tolist()
        self.write_keyframe_index()

    def write_keyframe_index(self) -> None:
        write_atomic(self.keyframe_dir / "index.json", to_json({"frame": "lidar", "keyframes": self._keyframe_index}))

    def write_trajectory(self, trajectory: Trajectory, prefix: str = "trajectory") -> None:
        self.write_text(f"{prefix}_tum.txt", format_tum(trajectory))
        self.write_text(f"{prefix}_kitti.txt", format_kitti(trajectory))

    def write_metrics(self, metrics: dict) -> None:
        self.write_text("metrics.json", to_json(metrics))

    def mark_complete(self) -> None:
        """Last step of a successful run."""
        (self.path / INCOMPLETE).unlink(missing_ok=True)

    def hold_lock(self) -> None:
        """Write ``LOCK`` (this PID) and hold an exclusive flock on it while the run lasts."""
        fd = os.open(self.path / LOCK, os.O_CREAT | os.O_RDWR | os.O_TRUNC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise InputError(self.path, "run directory is in use by another process (its LOCK)") from None
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd

    def release(self) -> None:
        """The run is over (complete, failed or interrupted): drop the lock."""
        if self._lock_fd is not None:
            (self.path / LOCK).unlink(missing_ok=True)
            os.close(self._lock_fd)
            self._lock_fd = None


@dataclass(frozen=True, eq=False)
class Run:
    """A run directory read back (for viewer, export, eval)."""

    path: Path
    trajectory: Trajectory
    keyframes: list[dict]
    metrics: dict
    complete: bool
    status: str = "complete"

    def keyframe_points(self, entry: dict) -> np.ndarray:
        path = self.path / "keyframes" / entry["file"]
        try:
            return np.load(path).astype(np.float64)
        except FileNotFoundError:
            raise InputError(path, "keyframe scan listed in keyframes/index.json is missing") from None
        except (OSError, ValueError) as exc:
            raise InputError(path, f"unreadable keyframe scan: {exc}".splitlines()[0]) from None


def load_run(path: str | Path) -> Run:
    path = Path(path)
    if not (path / "trajectory_tum.txt").is_file():
        if (path / INCOMPLETE).exists():
            status = run_status(path, {})
            raise InputError(path, f"a {status} run that has written no trajectory yet (nothing registered before "
                                   "the first flush)")
        raise InputError(path, "not a slam_app run directory (no trajectory_tum.txt)")
    index_path = path / "keyframes" / "index.json"
    keyframes = json.loads(index_path.read_text())["keyframes"] if index_path.is_file() else []
    metrics = json.loads((path / "metrics.json").read_text()) if (path / "metrics.json").is_file() else {}
    complete = not (path / INCOMPLETE).exists()
    return Run(path, read_tum(path / "trajectory_tum.txt"), keyframes, metrics, complete, run_status(path, metrics))


def run_status(path: Path, metrics: dict) -> str:
    """complete | failed | interrupted | running (its process holds the lock) | killed (the
    marker and the lock are there, the process is gone: kill -9, a crash of the machine)."""
    if not (path / INCOMPLETE).exists():
        return "complete"
    owner = lock_owner(path)
    if owner is not None:
        return "running" if owner[1] else "killed"
    return metrics.get("status", "killed")
