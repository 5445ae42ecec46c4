"""LOAM's self-check: a registration that looks wrong is done again from other starts.

A scan is checked when its registration's inlier share collapses against the recent ones (below
``self_check_inlier_drop`` of the median of the last ``HISTORY`` scans), when its Hessian turns
degenerate (the information of its worst-held direction of motion below ``DEGENERATE_DROP`` of
the recent median: a corridor, an open field), or when it moved the constant-velocity prediction
by more than the recent motion allows (``self_check_jump`` of the predicted step, at least
``MIN_JUMP_M`` / ``MIN_JUMP_DEG``). It is then registered again from
no motion since the last scan and from the motion a coarse-to-fine point-to-plane ICP of the
scan against the last one finds (``lidar/first_motion.py``), and the result with the most
inliers is kept. A sensor's first steps are always checked: there is no history to trust yet.

Chosen on livox_avia_hku_loop, where LOAM's basin is small (sparse 70 deg scans, hand-held
motion at uneven spacing): from the constant-velocity guess it diverged (odometry ATE 6 m). There
it checks 222 of 314 scans (``slam-app map ... --lidar-odometry loam``, ``metrics.json``
``odometry.self_check``); kitti_hdl64_101 is checked on its first scans only. The degenerate rule
is a guess: no recording here has a degenerate stretch; it flags none of kitti_hdl64_101's scans
and 4 of the Livox loop's.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from slam_app.lidar.keyframes import rotation_angle_deg

HISTORY = 10  # scans whose inlier shares make the "recent" median
MIN_HISTORY = 3  # fewer: every scan is checked
MIN_JUMP_M = 0.1
MIN_JUMP_DEG = 2.0
DEGENERATE_DROP = 0.2


def weakest_translation(hessian: np.ndarray, matches: int) -> float:
    """The smallest eigenvalue of the translation information per match: the Schur complement
    of the rotation block of the 6x6 registration Hessian (rotation first), so that a direction
    held only through the rotation counts as held. How well the worst-held direction is held."""
    H = hessian / max(matches, 1)
    rotation = H[:3, :3] + 1e-12 * np.eye(3)
    schur = H[3:, 3:] - H[3:, :3] @ np.linalg.solve(rotation, H[:3, 3:])
    return float(np.linalg.eigvalsh(schur)[0])


def motion_jump(T_predicted: np.ndarray, T_correction: np.ndarray, relative: float) -> bool:
    """Whether the registration's ``T_correction`` of the prediction (4x4) exceeds ``relative``
    times the predicted step ``T_predicted`` (at least ``MIN_JUMP_M`` / ``MIN_JUMP_DEG``)."""
    step_m = float(np.linalg.norm(T_predicted[:3, 3]))
    step_deg = rotation_angle_deg(T_predicted[:3, :3])
    return (float(np.linalg.norm(T_correction[:3, 3])) > max(MIN_JUMP_M, relative * step_m)
            or rotation_angle_deg(T_correction[:3, :3]) > max(MIN_JUMP_DEG, relative * step_deg))


@dataclass
class SelfCheck:
    """The recent inlier shares and what the checks did (for ``metrics.json``)."""

    inlier_drop: float
    jump: float
    recent: deque = field(default_factory=lambda: deque(maxlen=HISTORY))
    recent_weakest: deque = field(default_factory=lambda: deque(maxlen=HISTORY))
    reasons: Counter = field(default_factory=Counter)
    kept: Counter = field(default_factory=Counter)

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

    def record(self, inlier_share: float, weakest: float, reasons: list[str], kept: str | None) -> None:
        """One scan's outcome: its kept inlier share and weakest direction, and the check's
        reasons and the start kept when it was checked."""
        self.recent.append(inlier_share)
        self.recent_weakest.append(weakest)
        self.reasons.update(reasons)
        if kept is not None:
            self.kept[kept] += 1

    def summary(self) -> dict:
        return {"checked": int(sum(self.kept.values())), "reasons": dict(self.reasons), "kept": dict(self.kept)}
