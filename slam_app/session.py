"""The on-disk run directory.

While a run is in progress (or after it crashed / was interrupted) the directory holds the
marker file ``INCOMPLETE``; it is removed only after every output has been written, as the
very last step. Files are written to a temporary name and renamed, so none is half-written,
except the write-ahead files, which grow a line at a time while the run lasts: the trajectory
files (one pose per registered scan) and ``keyframes/index.jsonl`` (one keyframe per line).

Layout::

    config.yaml  invocation.json  log.txt  metrics.json  trajectory_tum.txt  trajectory_kitti.txt
    keyframes/index.json (index.jsonl while incomplete)  keyframes/NNNNNN.npy (float32 scans in
    the lidar frame)  keyframes/descriptors.npy (one Scan Context per keyframe)  map.ply
    checkpoint.pkl (while incomplete: what ``map --resume`` goes on from)

``RUN_FORMAT`` (in metrics.json and keyframes/index.json) is the version of this layout, what
``slam-app localize`` and ``merge`` check before they reuse a run's map.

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
CHECKPOINT = "checkpoint.pkl"
INVOCATION = "invocation.json"
WRITE_AHEAD_TRAJECTORIES = ("trajectory_tum.txt", "trajectory_kitti.txt")
DESCRIPTORS = "descriptors.npy"
RUN_FORMAT = 1

#: The LOCK files this process holds open. A forked child (the scan reader,
#: ``pipelines/prefetch.py``) closes its copies at once: an flock lasts while any copy of its file
#: is open, and a child that outlived a killed run would keep the run looking "running".
_held_locks: set[int] = set()


def _close_held_locks() -> None:
    for fd in _held_locks:
        try:
            os.close(fd)
        except OSError:
            pass
    _held_locks.clear()


os.register_at_fork(after_in_child=_close_held_locks)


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


def read_array(path: Path, missing: str, what: str) -> np.ndarray:
    """A ``.npy`` file of the run; InputError ``missing`` when it is not there, "unreadable
    ``what``" when numpy cannot read it."""
    try:
        return np.load(path)
    except FileNotFoundError:
        raise InputError(path, missing) from None
    except (OSError, ValueError) as exc:
        raise InputError(path, f"unreadable {what}: {exc}".splitlines()[0]) from None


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
        self._append_fds: dict[str, int] = {}

    @classmethod
    def create(cls, path: str | Path, overwrite: bool = False, inputs: Sequence[str | Path] = ()) -> RunDirectory:
        """Make a fresh run directory. An existing non-empty one is an error unless
        ``overwrite`` and it is a slam_app run (never deletes foreign files), and a directory
        that is or holds one of ``inputs`` (the recording, its ground truth) is never replaced."""
        path = Path(path)
        try:
            return cls._create(path, overwrite, inputs)
        except OSError as exc:  # e.g. a name too long for the file system, a path it cannot stat
            raise InputError(path, f"cannot create the run directory: {exc.strerror or exc}") from None

    @classmethod
    def _create(cls, path: Path, overwrite: bool, inputs: Sequence[str | Path]) -> RunDirectory:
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

    @classmethod
    def reopen(cls, path: str | Path) -> RunDirectory:
        """An unfinished run (killed or interrupted) taken over to go on with it (``map --resume``)."""
        path = Path(path)
        if not path.is_dir() or not _looks_like_run(path):
            raise InputError(path, "not a slam_app run directory: nothing to resume")
        metrics = read_metrics(path)
        status = run_status(path, metrics)
        if status == "killed" and metrics.get("status") == "complete":  # killed while marking itself complete
            cls(path).mark_complete()
            (path / LOCK).unlink(missing_ok=True)
            status = "complete"
        if status == "complete":
            raise InputError(path, "the run is complete: nothing to resume")
        if status == "running":
            raise InputError(path, f"run directory is in use by process {lock_owner(path)[0]} (its LOCK): it is "
                                   "still running")
        if status == "failed":
            raise InputError(path, f"the run failed ({metrics.get('error', 'no error recorded')}): a failed run is "
                                   "not resumed; fix the cause and map again with --overwrite")
        run = cls(path)
        try:
            run.hold_lock()
        except OSError as exc:
            raise InputError(path, f"cannot take the run over: {exc.strerror or exc}") from None
        return run

    def write_invocation(self, invocation: dict) -> None:
        """What was mapped (input, start, frames, pipeline), for ``map --resume``."""
        self.write_text(INVOCATION, to_json(invocation))

    # write-ahead and checkpoint ---------------------------------------------------------------
    def append_pose(self, stamp: float, T_world_lidar: np.ndarray) -> None:
        """One registered scan's pose onto both trajectory files (one write each, not buffered:
        a kill -9 loses nothing written before it)."""
        one = Trajectory(np.array([stamp]), T_world_lidar[None])
        self._append("trajectory_tum.txt", format_tum(one))
        self._append("trajectory_kitti.txt", format_kitti(one))

    def _append(self, name: str, text: str) -> None:
        fd = self._append_fds.get(name)
        if fd is None:
            fd = os.open(self.path / name, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            self._append_fds[name] = fd
        os.write(fd, text.encode())

    def close_write_ahead(self) -> None:
        """Stop appending (before a file is replaced whole)."""
        for fd in self._append_fds.values():
            os.close(fd)
        self._append_fds.clear()

    def write_checkpoint(self, data: bytes) -> None:
        write_atomic(self.path / CHECKPOINT, data)

    def read_checkpoint(self) -> bytes | None:
        """The last checkpoint's bytes, or None when the run wrote none."""
        try:
            return (self.path / CHECKPOINT).read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise InputError(self.path / CHECKPOINT, f"unreadable: {exc.strerror or exc}") from None

    def keyframe_scan(self, keyframe_id: int) -> np.ndarray:
        """A keyframe's stored scan (float32)."""
        path = self.keyframe_dir / f"{keyframe_id:06d}.npy"
        points = read_array(path, "keyframe scan of the checkpoint is missing", "keyframe scan")
        if points.ndim != 2 or points.shape[1] != 3 or not np.issubdtype(points.dtype, np.floating):
            raise InputError(path, f"not a keyframe scan (an N x 3 float array; this is {points.dtype} "
                                   f"{points.shape})")
        return points

    def rewind(self, scans: int, keyframes: int) -> None:
        """Back to a checkpoint of ``scans`` registered scans and ``keyframes`` keyframes: the
        write-ahead files cut to that many lines, later keyframe scans and partial outputs removed."""
        self.close_write_ahead()
        for name in WRITE_AHEAD_TRAJECTORIES:
            _keep_lines(self.path / name, scans)
        jsonl = self.keyframe_dir / "index.jsonl"
        _keep_lines(jsonl, keyframes)
        self._keyframe_index = _read_index_jsonl(jsonl)
        if len(self._keyframe_index) != keyframes:
            raise InputError(jsonl, f"holds {len(self._keyframe_index)} keyframes, the checkpoint {keyframes}")
        for path in self.keyframe_dir.glob("*.npy"):
            if path.stem.isdigit() and int(path.stem) >= keyframes:
                path.unlink()
        for name in ("keyframes/index.json", f"keyframes/{DESCRIPTORS}", "trajectory_odometry_tum.txt",
                     "trajectory_odometry_kitti.txt",
                     "scan_timing.csv", "graph.g2o", "graph.json", "map.ply"):
            (self.path / name).unlink(missing_ok=True)

    def remove_checkpoint(self) -> None:
        (self.path / CHECKPOINT).unlink(missing_ok=True)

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

    def add_keyframe(self, keyframe: Keyframe, session: str | None = None) -> None:
        """A keyframe's scan and index line (``session``: which merged session it came from)."""
        name = self._write_keyframe_scan(keyframe)
        entry = {"id": keyframe.id, "scan_index": keyframe.scan_index, "stamp": keyframe.stamp,
                 "file": name, "points": int(keyframe.points.shape[0]),
                 "T_world_lidar": keyframe.T_world_lidar.tolist(), **({"session": session} if session else {})}
        self._keyframe_index.append(entry)
        self._append("keyframes/index.jsonl", json.dumps(entry) + "\n")

    def replace_keyframe_scan(self, keyframe: Keyframe) -> None:
        """A keyframe's stored scan, written again; its point count follows in the index (the
        write-ahead ``index.jsonl`` is rewritten: it is done at the second scan, when it holds
        one line)."""
        self._write_keyframe_scan(keyframe)
        for entry in self._keyframe_index:
            if entry["id"] == keyframe.id:
                entry["points"] = int(keyframe.points.shape[0])
        jsonl = self.keyframe_dir / "index.jsonl"
        if jsonl.exists():  # the write-ahead index again, with the new count
            self.close_write_ahead()
            write_atomic(jsonl, "".join(json.dumps(entry) + "\n" for entry in self._keyframe_index))

    def _write_keyframe_scan(self, keyframe: Keyframe) -> str:
        name = f"{keyframe.id:06d}.npy"
        tmp = self.keyframe_dir / f".{name}.tmp.npy"
        np.save(tmp, keyframe.points.astype(np.float32))
        os.replace(tmp, self.keyframe_dir / name)
        return name

    def rewrite_keyframe_poses(self, T_world_lidar: dict[int, np.ndarray]) -> None:
        """Optimised poses into the index; the odometry poses stay as ``T_world_lidar_odometry``."""
        for entry in self._keyframe_index:
            entry.setdefault("T_world_lidar_odometry", entry["T_world_lidar"])
            entry["T_world_lidar"] = T_world_lidar[entry["id"]].tolist()
        self.write_keyframe_index()

    def write_keyframe_index(self) -> None:
        write_atomic(self.keyframe_dir / "index.json", to_json({"format": RUN_FORMAT, "frame": "lidar",
                                                                "keyframes": self._keyframe_index}))

    def write_descriptors(self, descriptors: np.ndarray) -> None:
        """The keyframes' place descriptors (K, rings, sectors), for localisation and merging."""
        tmp = self.keyframe_dir / f".{DESCRIPTORS}.tmp.npy"
        np.save(tmp, np.asarray(descriptors, dtype=np.float32))
        os.replace(tmp, self.keyframe_dir / DESCRIPTORS)

    def write_trajectory(self, trajectory: Trajectory, prefix: str = "trajectory") -> None:
        if prefix == "trajectory":
            self.close_write_ahead()
        self.write_text(f"{prefix}_tum.txt", format_tum(trajectory))
        self.write_text(f"{prefix}_kitti.txt", format_kitti(trajectory))

    def write_metrics(self, metrics: dict) -> None:
        self.write_text("metrics.json", to_json({**metrics, "run_format": RUN_FORMAT}))

    def mark_complete(self) -> None:
        """Last step of a successful run: the write-ahead index and the checkpoint go, then the marker."""
        self.close_write_ahead()
        self.remove_checkpoint()  # first: a kill from here on leaves nothing to go on from but the outputs
        (self.keyframe_dir / "index.jsonl").unlink(missing_ok=True)
        (self.path / INCOMPLETE).unlink(missing_ok=True)

    def hold_lock(self) -> None:
        """Write ``LOCK`` (this PID) and hold an exclusive flock on it while the run lasts."""
        fd = os.open(self.path / LOCK, os.O_CREAT | os.O_RDWR, 0o644)  # no O_TRUNC: the holder's PID stays
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise InputError(self.path, "run directory is in use by another process (its LOCK)") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd
        _held_locks.add(fd)

    def release(self) -> None:
        """The run is over (complete, failed or interrupted): drop the lock."""
        self.close_write_ahead()
        if self._lock_fd is not None:
            (self.path / LOCK).unlink(missing_ok=True)
            _held_locks.discard(self._lock_fd)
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
        return read_array(path, "keyframe scan listed in keyframes/index.json is missing",
                          "keyframe scan").astype(np.float64)


def load_run(path: str | Path) -> Run:
    path = Path(path)
    if not (path / "trajectory_tum.txt").is_file():
        if (path / INCOMPLETE).exists():
            status = run_status(path, {})
            raise InputError(path, f"a {status} run that has written no trajectory yet (nothing registered before "
                                   "the first scan)")
        raise InputError(path, "not a slam_app run directory (no trajectory_tum.txt)")
    complete = not (path / INCOMPLETE).exists()
    metrics = read_metrics(path)
    keyframes = _read_keyframe_index(path / "keyframes", complete)
    return Run(path, read_tum(path / "trajectory_tum.txt"), keyframes, metrics, complete, run_status(path, metrics))


def read_invocation(run: Path) -> dict:
    """``invocation.json`` of a run directory (what ``map --resume`` maps again)."""
    path = Path(run) / INVOCATION
    if not Path(run).is_dir() or not _looks_like_run(Path(run)):
        raise InputError(run, "not a slam_app run directory: nothing to resume")
    if not path.is_file():
        raise InputError(path, "missing: the run cannot say what it was mapping")
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(path, f"unreadable: {exc}".splitlines()[0]) from None
    types_ok = (isinstance(data, dict) and isinstance(data.get("data"), str) and isinstance(data.get("pipeline"), str)
                and isinstance(data.get("start"), int) and not isinstance(data.get("start"), bool)
                and data["start"] >= 0 and (data.get("max_frames") is None
                                            or (isinstance(data["max_frames"], int) and data["max_frames"] > 0)))
    if not types_ok or "max_frames" not in data:
        raise InputError(path, "not a slam_app invocation record (needs data and pipeline as text, start >= 0, "
                               "max_frames > 0 or null)")
    return data


def read_metrics(path: Path) -> dict:
    """A run directory's metrics.json ({} when there is none)."""
    file = Path(path) / "metrics.json"
    try:
        data = json.loads(file.read_text()) if file.is_file() else {}
    except (OSError, ValueError) as exc:
        raise InputError(file, f"unreadable: {exc}".splitlines()[0]) from None
    if not isinstance(data, dict):
        raise InputError(file, "not a slam_app metrics file (not a JSON object)")
    return data


def _read_keyframe_index(folder: Path, complete: bool) -> list[dict]:
    """index.json of a complete run; the write-ahead index.jsonl of an unfinished one (a line
    torn by a kill at the end is left out)."""
    index = folder / "index.json"
    jsonl = folder / "index.jsonl"
    try:
        if complete or not jsonl.is_file():
            return json.loads(index.read_text())["keyframes"] if index.is_file() else []
        return _read_index_jsonl(jsonl)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(index, f"unreadable keyframe index: {exc}".splitlines()[0]) from None


_INDEX_KEYS = ("id", "scan_index", "stamp", "file", "points", "T_world_lidar")


def _index_entry(path: Path, number: int, line: str) -> dict:
    """One line of keyframes/index.jsonl, checked."""
    try:
        entry = json.loads(line)
    except ValueError:
        entry = None
    if not isinstance(entry, dict) or not all(key in entry for key in _INDEX_KEYS):
        raise InputError(f"{path}:{number}", f"not a keyframe entry (needs {', '.join(_INDEX_KEYS)})")
    return entry


def _read_index_jsonl(path: Path) -> list[dict]:
    """The entries of a write-ahead keyframe index, each checked; a last line torn by a kill
    (no newline at its end) is left out."""
    try:
        text = path.read_text() if path.is_file() else ""
    except UnicodeDecodeError:
        raise InputError(path, "not a text file (a write-ahead file of this run is damaged)") from None
    lines = text.splitlines()
    if lines and not text.endswith("\n"):
        lines.pop()
    return [_index_entry(path, number, line) for number, line in enumerate(lines, 1)]


def _keep_lines(path: Path, count: int) -> None:
    """``path`` cut to its first ``count`` lines (a missing file is an empty one)."""
    try:
        lines = path.read_text().splitlines(keepends=True) if path.is_file() else []
    except UnicodeDecodeError:
        raise InputError(path, "not a text file (a write-ahead file of this run is damaged)") from None
    if len(lines) < count:
        raise InputError(path, f"holds {len(lines)} lines, the checkpoint needs {count}")
    write_atomic(path, "".join(lines[:count]))


def run_status(path: Path, metrics: dict) -> str:
    """complete | failed | interrupted | running (its process holds the lock) | killed (the
    marker and the lock are there, the process is gone: kill -9, a crash of the machine)."""
    if not (path / INCOMPLETE).exists():
        return "complete"
    owner = lock_owner(path)
    if owner is not None:
        return "running" if owner[1] else "killed"
    return metrics.get("status", "killed")
