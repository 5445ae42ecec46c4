"""Trajectory metrics: ATE after SE(3) / Sim(3) alignment, RPE over frame deltas."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from slam_app.trajectory import Trajectory


@dataclass(frozen=True)
class ErrorStats:
    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    count: int

    @staticmethod
    def of(errors: np.ndarray) -> ErrorStats:
        e = np.asarray(errors, dtype=np.float64)
        return ErrorStats(float(np.sqrt(np.mean(e**2))), float(e.mean()), float(np.median(e)),
                          float(e.std()), float(e.min()), float(e.max()), int(e.size))

    def as_dict(self) -> dict:
        return asdict(self)


def associate(stamps_a: np.ndarray, stamps_b: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j): for each a, the nearest b within ``max_diff`` s (ties go to the
    earlier b). Like evo's association, a b may serve two a's with equal stamps."""
    if len(stamps_a) == 0 or len(stamps_b) == 0:
        return np.empty(0, int), np.empty(0, int)
    order = np.argsort(stamps_b)
    b_sorted = stamps_b[order]
    pos = np.searchsorted(b_sorted, stamps_a)
    lo = np.clip(pos - 1, 0, len(b_sorted) - 1)
    hi = np.clip(pos, 0, len(b_sorted) - 1)
    nearest = np.where(np.abs(stamps_a - b_sorted[lo]) <= np.abs(stamps_a - b_sorted[hi]), lo, hi)
    keep = np.abs(stamps_a - b_sorted[nearest]) <= max_diff
    return np.flatnonzero(keep), order[nearest[keep]]


def align_umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, float]:
    """Least-squares ``target ~ s R source + t`` for (N, 3) point sets; returns (4x4 [R t], s)."""
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    src, tgt = source - mu_s, target - mu_t
    rotation, _ = Rotation.align_vectors(tgt, src)
    R = rotation.as_matrix()
    scale = float(np.sum(tgt * (src @ R.T)) / np.sum(src**2)) if with_scale else 1.0
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = mu_t - scale * R @ mu_s
    return T, scale


@dataclass(frozen=True)
class AteResult:
    stats: ErrorStats
    alignment: str
    T_gt_est: np.ndarray
    scale: float
    pairs: int


def ate(estimate: Trajectory, reference: Trajectory, alignment: str = "se3", max_diff: float = 0.01) -> AteResult:
    """Absolute trajectory error (position, metres) of ``estimate`` against ``reference``
    after ``alignment`` in {se3, sim3, none}; stamps associated within ``max_diff`` s."""
    i, j = associate(estimate.stamps, reference.stamps, max_diff)
    if i.size < 3:
        raise ValueError(f"only {i.size} poses could be associated by stamp (max diff {max_diff} s)")
    est, ref = estimate.positions[i], reference.positions[j]
    if alignment == "none":
        T, scale = np.eye(4), 1.0
    elif alignment in ("se3", "sim3"):
        T, scale = align_umeyama(est, ref, with_scale=alignment == "sim3")
    else:
        raise ValueError(f"unknown alignment {alignment!r}")
    aligned = scale * est @ T[:3, :3].T + T[:3, 3]
    return AteResult(ErrorStats.of(np.linalg.norm(aligned - ref, axis=1)), alignment, T, scale, int(i.size))


def rpe(estimate: Trajectory, reference: Trajectory, delta: int = 1, max_diff: float = 0.01) -> dict:
    """Relative pose error over ``delta`` associated frames: translation (m), rotation (deg)."""
    i, j = associate(estimate.stamps, reference.stamps, max_diff)
    if i.size <= delta:
        raise ValueError(f"only {i.size} associated poses for RPE with delta {delta}")
    E, G = estimate.poses[i], reference.poses[j]
    est_rel = np.linalg.inv(E[:-delta]) @ E[delta:]
    ref_rel = np.linalg.inv(G[:-delta]) @ G[delta:]
    err = np.linalg.inv(ref_rel) @ est_rel
    trans = np.linalg.norm(err[:, :3, 3], axis=1)
    cos = np.clip((np.trace(err[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    rot = np.degrees(np.arccos(cos))
    return {"delta_frames": delta, "translation_m": ErrorStats.of(trans).as_dict(),
            "rotation_deg": ErrorStats.of(rot).as_dict()}


def evaluate(estimate: Trajectory, reference: Trajectory, max_diff: float = 0.01) -> dict:
    """ATE (SE3) and RPE (1 frame) as a JSON-ready dict."""
    result = ate(estimate, reference, "se3", max_diff)
    return {
        "ate": {**result.stats.as_dict(), "alignment": "se3", "pairs": result.pairs},
        "rpe": rpe(estimate, reference, 1, max_diff),
        "path_length_m": {"estimate": estimate.path_length(), "reference": reference.path_length()},
    }
