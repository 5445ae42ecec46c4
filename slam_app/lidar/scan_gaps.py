"""Frame gaps: a scan that comes later (or sooner) after the last one than the scan before it
did gets a motion guess scaled to its own step, instead of one step of constant velocity."""

from __future__ import annotations

from collections.abc import Sequence

import gtsam
import numpy as np

HISTORY_STEPS = 10          # the period: the median of this many latest scan steps
REGULAR_SHARE = 0.8         # a regular recording: this share of those steps within 10 % of the period
SAME_STEP_SHARE = 0.25      # steps closer than this share of the period need no scaling


def gap_scale(stamps: Sequence[float], stamp: float) -> float | None:
    """The factor to scale the motion guess by for a scan at ``stamp`` after scans at
    ``stamps`` (in order): the ratio of its step to the last one, when the recording's steps are
    regular and the two differ (a gap, or the step after one); None otherwise (too little
    history, steps as uneven as a keyframe recording's, or no gap)."""
    if len(stamps) < 4:
        return None
    steps = np.diff(np.asarray(stamps[-(HISTORY_STEPS + 1):], dtype=np.float64))
    period = float(np.median(steps))
    if period <= 0 or np.mean(np.abs(steps - period) <= 0.1 * period) < REGULAR_SHARE:
        return None
    step, last_step = stamp - stamps[-1], float(steps[-1])
    if abs(step - last_step) <= SAME_STEP_SHARE * period or last_step <= 0:
        return None
    return step / last_step


def scaled_motion(T_delta: np.ndarray, factor: float) -> np.ndarray:
    """``Exp(factor * Log(T_delta))``: the same twist over ``factor`` times the time."""
    return gtsam.Pose3.Expmap(factor * gtsam.Pose3.Logmap(gtsam.Pose3(T_delta))).matrix()
