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


@dataclass(frozen=True, eq=False)
class AteResult:
    """Statistics plus the per-pose data behind them (for plots): aligned estimate and
    reference positions of the associated poses, and each pose's error (m)."""

    stats: ErrorStats
    alignment: str
    T_gt_est: np.ndarray
    scale: float
    pairs: int
    estimate_aligned: np.ndarray
    reference_positions: np.ndarray
    errors: np.ndarray


def ate(estimate: Trajectory, reference: Trajectory, alignment: str = "se3", max_diff: float = 0.01,
        n_align: int | None = None) -> AteResult:
    """Absolute trajectory error (position, metres) of ``estimate`` against ``reference``
    after ``alignment`` in {se3, sim3, none, origin}; stamps associated within ``max_diff`` s.
    ``n_align`` fits the alignment to the first n associated poses only; ``origin`` maps
    the first estimated pose onto the first reference pose."""
    i, j = associate(estimate.stamps, reference.stamps, max_diff)
    if i.size < 3:
        raise ValueError(f"only {i.size} poses could be associated by stamp (max diff {max_diff} s)")
    est, ref = estimate.positions[i], reference.positions[j]
    fit = slice(0, n_align) if n_align else slice(None)
    if alignment == "none":
        T, scale = np.eye(4), 1.0
    elif alignment == "origin":
        T, scale = reference.poses[j[0]] @ np.linalg.inv(estimate.poses[i[0]]), 1.0
    elif alignment in ("se3", "sim3"):
        T, scale = align_umeyama(est[fit], ref[fit], with_scale=alignment == "sim3")
    else:
        raise ValueError(f"unknown alignment {alignment!r}")
    aligned = scale * est @ T[:3, :3].T + T[:3, 3]
    errors = np.linalg.norm(aligned - ref, axis=1)
    return AteResult(ErrorStats.of(errors), alignment, T, scale, int(i.size), aligned, ref, errors)


def _rpe_pairs(trajectory: Trajectory, delta: float, unit: str) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (a, b): b the first pose ``delta`` frames / metres (of path) / seconds after a."""
    n = len(trajectory)
    if unit == "frames":
        step = int(delta)
        first = np.arange(max(n - step, 0))
        return first, first + step
    if unit == "m":
        along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(trajectory.positions, axis=0), axis=1))])
    elif unit == "s":
        along = trajectory.stamps - trajectory.stamps[0]
    else:
        raise ValueError(f"unknown RPE unit {unit!r} (frames, m, s)")
    second = np.searchsorted(along, along + delta - 1e-9, side="left")  # tolerate float rounding
    keep = second < n
    return np.flatnonzero(keep), second[keep]


def rpe(estimate: Trajectory, reference: Trajectory, delta: float = 1, max_diff: float = 0.01,
        unit: str = "frames") -> dict:
    """Relative pose error over ``delta`` frames, metres of reference path, or seconds:
    translation (m) and rotation (deg) of ``inv(G_a^-1 G_b) (E_a^-1 E_b)``."""
    i, j = associate(estimate.stamps, reference.stamps, max_diff)
    E, G = estimate.poses[i], reference.poses[j]
    a, b = _rpe_pairs(Trajectory(reference.stamps[j], G), delta, unit)
    if a.size == 0:
        raise ValueError(f"no pose pairs {delta} {unit} apart among {i.size} associated poses")
    est_rel = np.linalg.inv(E[a]) @ E[b]
    ref_rel = np.linalg.inv(G[a]) @ G[b]
    err = np.linalg.inv(ref_rel) @ est_rel
    trans = np.linalg.norm(err[:, :3, 3], axis=1)
    cos = np.clip((np.trace(err[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    rot = np.degrees(np.arccos(cos))
    return {"delta": delta, "unit": unit, "delta_frames": delta if unit == "frames" else None,
            "translation_m": ErrorStats.of(trans).as_dict(), "rotation_deg": ErrorStats.of(rot).as_dict()}


KITTI_LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)


def kitti_segment_errors(estimate: np.ndarray, reference: np.ndarray, step: int = 10,
                         lengths: tuple[int, ...] = KITTI_LENGTHS) -> list[tuple[int, int, float, float]]:
    """The KITTI odometry devkit's segment errors for poses of equal count (frame i = frame i):
    (first frame, length m, rotation error rad/m, translation error m/m) for every start
    ``step`` frames apart and every length the reference path covers."""
    steps = np.linalg.norm(np.diff(reference[:, :3, 3], axis=0), axis=1)
    dist = np.concatenate([[0.0], np.cumsum(steps)])
    errors = []
    for first in range(0, len(reference), step):
        for length in lengths:
            beyond = np.flatnonzero(dist[first:] > dist[first] + length)
            if beyond.size == 0:
                continue
            last = first + int(beyond[0])
            pose_delta_gt = np.linalg.inv(reference[first]) @ reference[last]
            pose_delta_est = np.linalg.inv(estimate[first]) @ estimate[last]
            err = np.linalg.inv(pose_delta_est) @ pose_delta_gt
            d = 0.5 * (err[0, 0] + err[1, 1] + err[2, 2] - 1.0)
            r_err = float(np.arccos(max(min(d, 1.0), -1.0)))
            t_err = float(np.linalg.norm(err[:3, 3]))
            errors.append((first, length, r_err / length, t_err / length))
    return errors


def kitti_metric(estimate: Trajectory, reference: Trajectory, max_diff: float = 0.01) -> dict:
    """KITTI segment metric on associated poses: translation % and rotation deg / 100 m,
    overall and per length (exact devkit math, true pi)."""
    i, j = associate(estimate.stamps, reference.stamps, max_diff)
    errors = kitti_segment_errors(estimate.poses[i], reference.poses[j])
    if not errors:
        return {"segments": 0, "note": "reference path shorter than 100 m: no KITTI segments"}
    table = np.array([(length, r, t) for _, length, r, t in errors])
    per_length = {}
    for length in KITTI_LENGTHS:
        rows = table[table[:, 0] == length]
        if len(rows):
            per_length[str(length)] = {"translation_pct": 100 * rows[:, 2].mean(),
                                       "rotation_deg_per_100m": 100 * np.degrees(rows[:, 1].mean()),
                                       "segments": int(len(rows))}
    return {"translation_pct": float(100 * table[:, 2].mean()),
            "rotation_deg_per_100m": float(100 * np.degrees(table[:, 1].mean())),
            "segments": int(len(table)), "per_length": per_length}


def evaluate(estimate: Trajectory, reference: Trajectory, max_diff: float = 0.01, alignment: str = "se3",
             n_align: int | None = None, rpe_delta: float = 1, rpe_unit: str = "frames") -> dict:
    """ATE, RPE and the KITTI segment metric as a JSON-ready dict (metres, degrees)."""
    return evaluate_with_ate(estimate, reference, max_diff, alignment, n_align, rpe_delta, rpe_unit)[0]


def evaluate_interpolated(estimate: Trajectory, reference: Trajectory, alignment: str = "se3") -> dict:
    """:func:`evaluate` with the reference slerped onto the estimate's stamps inside its span
    (for an estimate at other instants than the reference's: GPS fixes, say)."""
    inside = (estimate.stamps >= reference.stamps[0]) & (estimate.stamps <= reference.stamps[-1])
    if inside.sum() < 3:
        raise ValueError(f"only {int(inside.sum())} poses inside the reference's "
                         f"{reference.stamps[0]:.3f}-{reference.stamps[-1]:.3f} s")
    estimate = Trajectory(estimate.stamps[inside], estimate.poses[inside])
    return evaluate(estimate, reference.interpolated(estimate.stamps), max_diff=1e-6, alignment=alignment)


def evaluate_with_ate(estimate: Trajectory, reference: Trajectory, max_diff: float = 0.01, alignment: str = "se3",
                      n_align: int | None = None, rpe_delta: float = 1, rpe_unit: str = "frames"
                      ) -> tuple[dict, AteResult]:
    """:func:`evaluate`, and the :class:`AteResult` it computed (for plots)."""
    result = ate(estimate, reference, alignment, max_diff, n_align)
    return {
        "ate": {**result.stats.as_dict(), "alignment": alignment, "pairs": result.pairs,
                "scale": result.scale, "T_reference_estimate": result.T_gt_est.tolist()},
        "rpe": rpe(estimate, reference, rpe_delta, max_diff, rpe_unit),
        "kitti": kitti_metric(estimate, reference, max_diff),
        "path_length_m": {"estimate": estimate.path_length(), "reference": reference.path_length()},
    }, result
