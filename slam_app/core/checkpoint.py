"""A lidar SLAM core's whole state as bytes and back, so that a killed run can go on from its
last checkpoint with the same result as a run that was never stopped.

Everything the core holds is pickled (the KISS-ICP map and threshold and the iSAM2 solver
through their own ``__getstate__``) except the keyframe scans: the run directory stores those
already, so a scan the core holds is written as its keyframe's id, and its points come back from
``keyframe_points(id)``. Keyframe points are float32 values (``LidarSlam`` rounds
them so), so the float32 files give them back exactly. No files are read or written here.

The bytes are a pickle: load only checkpoints this program wrote (a run directory you own).
"""

from __future__ import annotations

import io
import pickle
from collections.abc import Callable

import numpy as np

from slam_app.core.keyframe_scans import KeyframeScan
from slam_app.core.slam import LidarSlam
from slam_app.errors import InputError
from slam_app.pointcloud import as_stored

FORMAT = 4  # 2: the pipeline's progress has each scan's keyframe-stage ms; 3: keyframe scans by id; 4: a
# fresh iSAM2 solver in the pose graph's recorded calls names its factorisation


class _OtherFormat(Exception):
    """A reference this format does not write."""


class _Pickler(pickle.Pickler):
    def persistent_id(self, obj: object) -> tuple | None:
        if isinstance(obj, KeyframeScan):
            return ("keyframe_scan", obj.id)
        return None


class _Unpickler(pickle.Unpickler):
    def __init__(self, data: bytes, keyframe_points: Callable[[int], np.ndarray]) -> None:
        super().__init__(io.BytesIO(data))
        self.keyframe_points = keyframe_points

    def persistent_load(self, pid: tuple) -> KeyframeScan:
        if len(pid) != 2 or pid[0] != "keyframe_scan":  # format 2 wrote whole keyframes
            raise _OtherFormat
        _, keyframe_id = pid
        return KeyframeScan(keyframe_id, as_stored(self.keyframe_points(keyframe_id)))


def dumps(slam: LidarSlam, progress: dict) -> bytes:
    """The core and the caller's ``progress`` (counters it needs to go on) as bytes."""
    buffer = io.BytesIO()
    _Pickler(buffer, protocol=pickle.HIGHEST_PROTOCOL).dump({"format": FORMAT, "slam": slam, "progress": progress})
    return buffer.getvalue()


def loads(data: bytes, keyframe_points: Callable[[int], np.ndarray]) -> tuple[LidarSlam, dict]:
    """``dumps``' core and progress back; ``keyframe_points(id)`` gives a keyframe's scan.
    Raises ValueError for bytes that are not a checkpoint of this format."""
    try:
        state = _Unpickler(data, keyframe_points).load()
    except InputError:
        raise  # a keyframe scan it needs is missing or unreadable: that file's own message
    except _OtherFormat:
        raise ValueError(f"not a checkpoint of format {FORMAT}") from None
    except Exception as exc:  # a damaged pickle fails anywhere: in pickle, numpy, gtsam's deserialiser
        message = f"{type(exc).__name__}: {exc}".splitlines()[0][:200]
        raise ValueError(f"not a readable checkpoint ({message})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT or not isinstance(state.get("slam"), LidarSlam):
        raise ValueError(f"not a checkpoint of format {FORMAT}")
    return state["slam"], state["progress"]
