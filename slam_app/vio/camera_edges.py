"""The camera's motion as relative-pose edges for the lidar pose graph: a stereo VO smoother's
estimate between consecutive frames, each with the covariance of their joint marginal, moved
into the lidar frame and composed between the frames at two keyframes' stamps. Built once from
a finished smoother (``camera_motion``); the lidar back-end asks for the edge between two
keyframe stamps (``CameraMotion.edge``). Plain arrays, so that a checkpoint of the core pickles
it."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace

import gtsam
import numpy as np

from slam_app.datasets.tracks import StereoTrackStream
from slam_app.errors import InputError
from slam_app.trajectory import Trajectory
from slam_app.vio.estimator import VioEstimator
from slam_app.vio.stereo_smoother import INIT_FRAMES, SmoothedStereo, smooth_stereo, stereo_options

log = logging.getLogger(__name__)
#: Consecutive frames sharing fewer landmarks than this: the tracks were lost (a new VO stretch).
MIN_SHARED_TRACKS = 10


@dataclass(frozen=True, eq=False)
class CameraMotion:
    """``stamps``: the camera keyframes' stamps (recording clock). ``T_step[i]`` and
    ``covariance_step[i]``: the lidar's motion from camera keyframe i to i + 1 as the camera saw
    it, and its 6x6 covariance (gtsam order: rotation, translation; right tangent) from the
    smoother's joint marginal of the two (NaN where the tracks were lost between them). A lidar
    stamp is matched to the camera keyframe within ``stamp_tolerance_s`` of it; keyframes more
    than ``max_span_s`` apart get no edge."""

    stamps: np.ndarray  # (N,)
    T_step: np.ndarray  # (N - 1, 4, 4)
    covariance_step: np.ndarray  # (N - 1, 6, 6)
    stamp_tolerance_s: float
    max_span_s: float

    def frame_at(self, stamp: float) -> int | None:
        """The camera keyframe within the tolerance of ``stamp``, else None."""
        i = int(np.searchsorted(self.stamps, stamp))
        near = [j for j in (i - 1, i) if 0 <= j < len(self.stamps)]
        best = min(near, key=lambda j: abs(self.stamps[j] - stamp), default=None)
        if best is None or abs(self.stamps[best] - stamp) > self.stamp_tolerance_s:
            return None
        return best

    def edge(self, stamp_a: float, stamp_b: float) -> tuple[np.ndarray, np.ndarray] | None:
        """``T_lidar_a_lidar_b`` and its 6x6 information between the lidar poses at the two
        stamps, or None where either has no camera keyframe, ``b`` is not after ``a`` or they lie
        more than ``max_span_s`` apart. The steps between are composed as independent: their
        correlation in the smoother (landmarks seen over several steps) is left out, unmeasured."""
        a, b = self.frame_at(stamp_a), self.frame_at(stamp_b)
        if a is None or b is None or b <= a or self.stamps[b] - self.stamps[a] > self.max_span_s:
            return None
        if not np.isfinite(self.T_step[a:b]).all():  # the tracks were lost in between
            return None
        T_a_b, covariance = self.T_step[a], self.covariance_step[a]
        for T_step, step_covariance in zip(self.T_step[a + 1:b], self.covariance_step[a + 1:b]):
            # T exp(xi) T_s exp(xi_s) = T T_s exp(Ad(T_s^-1) xi) exp(xi_s)
            to_new = gtsam.Pose3(T_step).inverse().AdjointMap()
            covariance = to_new @ covariance @ to_new.T + step_covariance
            T_a_b = T_a_b @ T_step
        return T_a_b, np.linalg.inv(0.5 * (covariance + covariance.T))


class CameraUnusable(Exception):
    """The camera's VO cannot give the lidar graph its motion (too few frames in the span, no
    initialisation, a system gtsam cannot solve); the lidar maps without it."""


def camera_motion(estimator: VioEstimator, T_lidar_cam: np.ndarray, stamp_tolerance_s: float,
                  max_span_s: float) -> CameraMotion:
    """From a finished vision-only smoother (its body frame is the left camera, full backend):
    each step between consecutive keyframes as its ``vio`` edge (``VioEstimator.export_edges``:
    the estimated motion with the information of the two poses' joint marginal), moved into the
    lidar frame (``T_lidar_cam``: the camera in the lidar frame). CameraUnusable where gtsam
    could not compute the marginals."""
    if estimator.smoother.marginalises:
        raise ValueError("camera_motion needs the full smoother (no joint marginals of a fixed-lag one)")
    edges = [edge for edge in estimator.export_edges() if edge.kind == "vio"]
    stamps = np.asarray(estimator.stamps, dtype=np.float64)
    if len(edges) != len(stamps) - 1 or not edges:
        raise CameraUnusable("the VO smoother's joint marginals could not be computed")
    T_cam_lidar = np.linalg.inv(T_lidar_cam)
    to_lidar = gtsam.Pose3(T_lidar_cam).AdjointMap()  # xi_lidar = Ad(T_lidar_cam) xi_cam
    T_step = np.stack([T_lidar_cam @ edge.T_i_j @ T_cam_lidar for edge in edges])
    covariance = np.stack([to_lidar @ np.linalg.inv(edge.information) @ to_lidar.T for edge in edges])
    return CameraMotion(stamps, T_step, covariance, stamp_tolerance_s, max_span_s)


@dataclass(frozen=True)
class CameraOdometry:
    """The camera's motion for the lidar graph and what made it, for metrics.json."""

    motion: CameraMotion
    trajectory: Trajectory  # the lidar's poses as the camera saw them, in their first pose's frame
    summary: dict


def track_segments(frames: list[dict[int, tuple[float, ...]]], min_shared: int = MIN_SHARED_TRACKS
                   ) -> list[tuple[int, int]]:
    """[start, stop) index ranges of ``frames`` (each a frame's observations) between the places
    where consecutive frames share fewer than ``min_shared`` landmarks (the tracks were lost)."""
    breaks = [k for k in range(1, len(frames)) if len(frames[k].keys() & frames[k - 1].keys()) < min_shared]
    edges = [0, *breaks, len(frames)]
    return list(zip(edges[:-1], edges[1:]))


def _smoothed(tracks: StereoTrackStream, frames: list[int]) -> tuple[SmoothedStereo, str]:
    """The VO over ``frames`` (indices into ``tracks.recording.frames``) and its factorization:
    Cholesky, QR where gtsam calls that system indeterminate. CameraUnusable where neither
    solves or the first frames do not initialise."""
    options = stereo_options(False)
    for factorization in ("CHOLESKY", "QR"):
        try:
            result = smooth_stereo(tracks.recording, tracks.stamps, frames, None, None, None,
                                   measurement_sigma_px=tracks.sigma_px,
                                   options=replace(options, factorization=factorization))
            return result, factorization
        except InputError as exc:  # too few stereo inliers to initialise
            raise CameraUnusable(str(exc)) from None
        except RuntimeError as exc:
            if "Indeterminate" not in str(exc):
                raise
            log.info("camera VO with %s: gtsam calls the system indeterminate", factorization)
    raise CameraUnusable("gtsam calls the VO's system indeterminate (Cholesky and QR)")


def stereo_camera_motion(tracks: StereoTrackStream, T_lidar_base: np.ndarray, first_s: float, last_s: float,
                         stamp_tolerance_s: float, max_span_s: float) -> CameraOdometry:
    """Stereo VO (vision only, the full smoother of ``smooth_stereo``) over the frames of
    ``tracks`` stamped within [first_s, last_s] (the lidar's span, widened by the tolerance), as a
    :class:`CameraMotion` in the lidar frame (``T_lidar_base``: the base frame, in which
    ``tracks.T_base_cam`` places the camera, in the lidar frame). Where the tracks were lost
    (``track_segments``) each stretch gets its own VO, and no edge spans the break; a stretch
    too short to initialise or that gtsam cannot solve is left out (``summary["segments"]``).
    The trajectory (the lidar's poses as the VO saw them) is the longest stretch's. CameraUnusable
    when no stretch is left."""
    frame_stamps = tracks.frame_stamps()
    low, high = first_s - stamp_tolerance_s, last_s + stamp_tolerance_s
    inside = np.flatnonzero((frame_stamps >= low) & (frame_stamps <= high)).tolist()
    started = time.perf_counter()
    T_lidar_cam = T_lidar_base @ tracks.T_base_cam
    observations = [tracks.recording.frames[i][1] for i in inside]
    motions, segments, best = [], [], None
    for begin, end in track_segments(observations):
        frames = inside[begin:end]
        entry = {"first_s": float(frame_stamps[frames[0]]), "last_s": float(frame_stamps[frames[-1]]),
                 "frames": len(frames)}
        segments.append(entry)
        if len(frames) <= INIT_FRAMES:
            entry["unused"] = f"fewer than {INIT_FRAMES + 1} frames"
            continue
        try:
            smoothed, entry["factorization"] = _smoothed(tracks, frames)
            motions.append(camera_motion(smoothed.estimator, T_lidar_cam, stamp_tolerance_s, max_span_s))
        except CameraUnusable as exc:
            entry["unused"] = str(exc)
            continue
        entry["ms_per_keyframe"] = round(1e3 * smoothed.seconds_per_keyframe, 2)
        if best is None or len(frames) > len(best.trajectory):
            best = smoothed
    if not motions:
        reasons = "; ".join(f"{e['first_s']:.3f}-{e['last_s']:.3f} s: {e['unused']}" for e in segments) or "none"
        raise CameraUnusable(f"{len(inside)} camera frames between {first_s:.3f} and {last_s:.3f} s (the lidar's "
                             f"span), no stretch the VO could use ({reasons})")
    motion = joined(motions)
    summary = {"source": tracks.source, "frames": len(inside), "keyframes": len(motion.stamps),
               "seconds": round(time.perf_counter() - started, 3), "segments": segments}
    return CameraOdometry(motion, best.trajectory.transformed(T_lidar_cam, np.linalg.inv(T_lidar_cam)), summary)


def joined(motions: list[CameraMotion]) -> CameraMotion:
    """Consecutive stretches' motions as one, with a break (no step) between each two."""
    first = motions[0]
    broken_T, broken_covariance = np.full((1, 4, 4), np.nan), np.full((1, 6, 6), np.nan)
    T_step, covariance = [first.T_step], [first.covariance_step]
    for motion in motions[1:]:
        T_step += [broken_T, motion.T_step]
        covariance += [broken_covariance, motion.covariance_step]
    return CameraMotion(np.concatenate([m.stamps for m in motions]), np.concatenate(T_step),
                        np.concatenate(covariance), first.stamp_tolerance_s, first.max_span_s)
