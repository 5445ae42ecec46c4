"""The odometry's self-check: a registration that looks wrong is done again from other starts.

Every backend runs it (``lidar.self_check``). A scan is checked when its registration's inlier
share collapses against the recent ones (below ``inlier_drop`` of the median of the last
``HISTORY`` scans), when its Hessian turns degenerate (the information of its worst-held direction
of motion below ``DEGENERATE_DROP`` of the recent median: a corridor, an open field), or when it
moved the constant-velocity prediction by more than the recent motion allows (``jump`` of the
predicted step, at least ``MIN_JUMP_M`` / ``MIN_JUMP_DEG``). It is then registered again from
other starts, and the result with the most inliers is kept (the prediction's when another start
ends at the same pose: ``same_solution``). The starts (``other_starts``):

- no motion since the last scan;
- the motion a coarse-to-fine point-to-plane ICP of the scan against the last one finds
  (``lidar/first_motion.py``);
- the other backend's registration from the prediction, against this backend's map points
  (``lidar/other_backend.py``: GenZ-ICP's for KISS-ICP, KISS-ICP's for GenZ-ICP and LOAM);
- the backend's own registration from the prediction at ``COARSE_FACTOR`` its voxel and
  correspondence threshold (LOAM: its feature voxels and robust scale; a wider basin, fewer
  points).

Each start is a start only: the backend registers again from it, on its own map. Which starts a
backend uses is ``lidar.self_check.starts``, else its own default: ``ALL_STARTS`` for LOAM and
KISS-ICP, ``SCAN_STARTS`` for GenZ-ICP. The two starts made from the prediction took LOAM's
odometry on the Livox loop from 0.66 to 0.22 m, KISS-ICP's mapped run there from 0.78 to 0.58 m,
and made GenZ-ICP worse (the simulator's rosette 0.0080 -> 0.0101 m, the Livox loop at half its
points 1.24 -> 1.46 m; ``bench/self_check.py``, ``bench/any_lidar.py``,
``bench/sim_solid_state.py``). A sensor's first scans are always checked: there is no history to
trust yet.

LOAM measures its inliers and Hessian on its own feature matches; KISS-ICP and GenZ-ICP report
neither, so their registrations are measured against the last scan (``lidar/last_scan.py``).

Chosen on livox_avia_hku_loop, where the basins are small (sparse 70 deg scans, hand-held motion
at uneven spacing): from the constant-velocity guess LOAM's odometry diverged (6 m; 0.22 m
checked) and KISS-ICP's reached 3.9 m (0.70 m checked; ``tests/test_loam.py``). The degenerate
rule is a guess: no recording here has a degenerate stretch.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, get_args

import numpy as np

from slam_app.config import SelfCheckConfig, SelfCheckStart
from slam_app.lidar.first_motion import first_motion
from slam_app.lidar.keyframes import rotation_angle_deg

HISTORY = 10  # scans whose inlier shares make the "recent" median
MIN_HISTORY = 3  # fewer: every scan is checked
MIN_JUMP_M = 0.1
MIN_JUMP_DEG = 2.0
DEGENERATE_DROP = 0.2
SAME_M, SAME_DEG = 0.05, 1.0  # two starts that end this close found the same solution
KEPT_FIRST = "prediction"  # the registration from the prediction, when it stays
NO_MOTION, SCAN_TO_SCAN, OTHER_BACKEND, COARSE_VOXEL = get_args(SelfCheckStart)  # the last two: the backend's own
ALL_STARTS = (NO_MOTION, SCAN_TO_SCAN, OTHER_BACKEND, COARSE_VOXEL)
SCAN_STARTS = (NO_MOTION, SCAN_TO_SCAN)  # the starts made from the last scan
COARSE_FACTOR = 2.0  # the coarse-voxel start's voxel and correspondence scale, over the backend's


def weakest_translation(hessian: np.ndarray, matches: int) -> float:
    """The smallest eigenvalue of the translation information per match: the Schur complement
    of the rotation block of the 6x6 registration Hessian (rotation first), so that a direction
    held only through the rotation counts as held. How well the worst-held direction is held."""
    return translation_hold(hessian, matches)[0]


def translation_hold(hessian: np.ndarray, matches: int) -> tuple[float, np.ndarray]:
    """``weakest_translation`` and its direction (a unit vector in the Hessian's frame)."""
    H = hessian / max(matches, 1)
    rotation = H[:3, :3] + 1e-12 * np.eye(3)
    schur = H[3:, 3:] - H[3:, :3] @ np.linalg.solve(rotation, H[:3, 3:])
    values, vectors = np.linalg.eigh(schur)
    return float(values[0]), vectors[:, 0]


def motion_jump(T_predicted: np.ndarray, T_correction: np.ndarray, relative: float) -> bool:
    """Whether the registration's ``T_correction`` of the prediction (4x4) exceeds ``relative``
    times the predicted step ``T_predicted`` (at least ``MIN_JUMP_M`` / ``MIN_JUMP_DEG``)."""
    step_m = float(np.linalg.norm(T_predicted[:3, 3]))
    step_deg = rotation_angle_deg(T_predicted[:3, :3])
    return (float(np.linalg.norm(T_correction[:3, 3])) > max(MIN_JUMP_M, relative * step_m)
            or rotation_angle_deg(T_correction[:3, :3]) > max(MIN_JUMP_DEG, relative * step_deg))


def same_solution(a: Registered, b: Registered) -> bool:
    """Whether two registrations ended at the same pose (within ``SAME_M`` / ``SAME_DEG``): then
    their inlier shares differ by convergence noise, and the prediction's stays."""
    T = np.linalg.inv(a.T_world_lidar) @ b.T_world_lidar
    return float(np.linalg.norm(T[:3, 3])) < SAME_M and rotation_angle_deg(T[:3, :3]) < SAME_DEG


@dataclass(frozen=True, eq=False)
class Registered:
    """One registration as the self-check sees it: the pose it found, its inlier share, its
    ``weakest_translation`` and whatever the backend keeps of it (``detail``)."""

    T_world_lidar: np.ndarray
    inlier_share: float
    weakest: float
    detail: Any = None


@dataclass
class SelfCheck:
    """The recent inlier shares and weakest directions, and what the checks did (for
    ``metrics.json``). ``run`` checks one registration; its outcome is recorded by ``commit``
    once the backend keeps the scan (a backend whose registration changes no state may still
    reject it)."""

    inlier_drop: float
    jump: float
    starts: tuple[str, ...]  # the names of the starts a checked scan is registered again from, in order
    recent: deque = field(default_factory=lambda: deque(maxlen=HISTORY))
    recent_weakest: deque = field(default_factory=lambda: deque(maxlen=HISTORY))
    reasons: Counter = field(default_factory=Counter)
    kept: Counter = field(default_factory=Counter)
    pending: tuple | None = None

    def why(self, inlier_share: float, weakest: float, T_predicted: np.ndarray, T_correction: np.ndarray
            ) -> list[str]:
        """The reasons to check this registration (none: keep it), from its inlier share, its
        ``weakest_translation`` and its correction of the prediction."""
        reasons = []
        if len(self.recent) < MIN_HISTORY:
            reasons.append("first scans")
        else:
            if inlier_share < self.inlier_drop * float(np.median(self.recent)):
                reasons.append("inlier drop")
            if weakest < DEGENERATE_DROP * float(np.median(self.recent_weakest)):
                reasons.append("degenerate")
        if motion_jump(T_predicted, T_correction, self.jump):
            reasons.append("motion jump")
        return reasons

    def run(self, first: Registered, T_start: np.ndarray, T_predicted_step: np.ndarray,
            register: Callable[[np.ndarray], Registered], starts: dict[str, Callable[[], np.ndarray]]
            ) -> Registered:
        """Check ``first``, the registration from the prediction ``T_start`` (the predicted step:
        ``T_predicted_step``); when it looks wrong, ``register`` again from each of ``starts``
        this check uses (name -> the start pose, made only then) and keep the one with the most
        inliers. Pending until ``commit``."""
        result = first
        reasons = self.why(first.inlier_share, first.weakest, T_predicted_step,
                           np.linalg.inv(T_start) @ first.T_world_lidar)
        kept = None
        if reasons:
            kept = KEPT_FIRST
            for name in self.starts:
                other = register(starts[name]())
                if other.inlier_share > result.inlier_share and not same_solution(first, other):
                    result, kept = other, name
        self.pending = (result.inlier_share, result.weakest, reasons, kept)
        return result

    def commit(self) -> None:
        """Record the pending outcome (if any): the kept inlier share and weakest direction go
        into the history, the reasons and the start kept into the counts."""
        if self.pending is None:
            return
        inlier_share, weakest, reasons, kept = self.pending
        self.pending = None
        self.recent.append(inlier_share)
        self.recent_weakest.append(weakest)
        self.reasons.update(reasons)
        if kept is not None:
            self.kept[kept] += 1

    def discard(self) -> None:
        """Forget the pending outcome (the scan was not kept)."""
        self.pending = None

    def summary(self) -> dict:
        return {"checked": int(sum(self.kept.values())), "reasons": dict(self.reasons), "kept": dict(self.kept)}


def other_starts(T_world_last: np.ndarray, last_points: Callable[[], np.ndarray], points: np.ndarray, voxel: float,
                 backend_starts: dict[str, Callable[[], np.ndarray]], T_last_to_scan_frame: np.ndarray | None = None
                 ) -> dict[str, Callable[[], np.ndarray]]:
    """The starts a checked registration may be done again from (name -> a function making the
    pose of the scan's frame, called only when the start is used): no motion since the last
    scan (``T_last_to_scan_frame`` moves its pose to the frame the scan's points are in, e.g. the
    sweep's middle), the motion a coarse-to-fine point-to-plane ICP of ``points`` against
    ``last_points()`` (the last scan's, in its frame at ``T_world_last``, at half the voxel)
    finds, and the backend's own (``OTHER_BACKEND``, ``COARSE_VOXEL``)."""
    no_motion = T_world_last if T_last_to_scan_frame is None else T_world_last @ T_last_to_scan_frame
    return {NO_MOTION: lambda: no_motion,
            SCAN_TO_SCAN: lambda: T_world_last @ first_motion(last_points(), points, voxel),
            **backend_starts}


def build_self_check(config: SelfCheckConfig, backend_starts: tuple[str, ...]) -> SelfCheck:
    """The self-check ``lidar.self_check`` sets (``backend_starts`` where it names no starts),
    whether it is enabled or not."""
    starts = tuple(config.starts) if config.starts is not None else backend_starts
    return SelfCheck(config.inlier_drop, config.jump, starts)


def make_self_check(config: SelfCheckConfig, backend_starts: tuple[str, ...]) -> SelfCheck | None:
    """The self-check ``lidar.self_check`` configures, or None when it is off."""
    return build_self_check(config, backend_starts) if config.enabled else None


def restored_self_check(saved: SelfCheck | None, fresh: SelfCheck | None) -> SelfCheck | None:
    """A checkpoint's self-check: the history ``saved`` holds, the settings of this run's
    (``fresh``, None when the check is off)."""
    if saved is None or fresh is None:
        return fresh
    return replace(saved, inlier_drop=fresh.inlier_drop, jump=fresh.jump, starts=fresh.starts)
