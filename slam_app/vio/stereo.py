"""Rectified stereo geometry: triangulation of (u_left, u_right, v) pixel triples and a
PnP-RANSAC motion guess between two frames' common landmarks."""

from __future__ import annotations

import cv2
import numpy as np

from slam_app.types import StereoCalibration


def triangulate(calib: StereoCalibration, measurements: np.ndarray) -> np.ndarray:
    """(N, 3) ``u_left, u_right, v`` px -> (N, 3) points in the left camera frame, metres
    (z forward). Rows with disparity <= 0 come back as NaN."""
    m = np.asarray(measurements, float).reshape(-1, 3)
    disparity = m[:, 0] - m[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(disparity > 0, calib.fx * calib.baseline / disparity, np.nan)
    y = (m[:, 2] - calib.cy) * z / calib.fy
    x = ((m[:, 0] - calib.cx) * z - calib.skew * y) / calib.fx
    return np.column_stack([x, y, z])


def motion_guess(calib: StereoCalibration, previous: dict[int, tuple[float, float, float]],
                 current: dict[int, tuple[float, float, float]], max_depth_m: float = 60.0,
                 reprojection_px: float = 2.0, min_inliers: int = 12) -> np.ndarray | None:
    """``T_previous_current`` (left camera frames) from the landmarks both frames see: the
    previous frame's stereo points against the current left-image pixels, PnP in RANSAC
    (OpenCV, seeded: deterministic) and a Levenberg-Marquardt refit on the inliers. None with
    too few inliers."""
    common = [landmark for landmark in current if landmark in previous]
    if len(common) < min_inliers:
        return None
    points = triangulate(calib, np.array([previous[landmark] for landmark in common]))
    pixels = np.array([current[landmark][0::2] for landmark in common])  # (u_left, v)
    ok = np.isfinite(points).all(axis=1) & (points[:, 2] < max_depth_m)
    points, pixels = points[ok], pixels[ok]
    if len(points) < min_inliers:
        return None
    K = np.array([[calib.fx, calib.skew, calib.cx], [0.0, calib.fy, calib.cy], [0.0, 0.0, 1.0]])
    cv2.setRNGSeed(0)
    found, rvec, tvec, inliers = cv2.solvePnPRansac(points, pixels, K, None, iterationsCount=200,
                                                    reprojectionError=reprojection_px, confidence=0.999,
                                                    flags=cv2.SOLVEPNP_EPNP)
    if not found or inliers is None or len(inliers) < min_inliers:
        return None
    inliers = inliers.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(points[inliers], pixels[inliers], K, None, rvec, tvec)
    T_current_previous = np.eye(4)
    T_current_previous[:3, :3] = cv2.Rodrigues(rvec)[0]
    T_current_previous[:3, 3] = tvec.ravel()
    return np.linalg.inv(T_current_previous)


def estimate_disparity_offset(calib: StereoCalibration, frames: list[dict[int, tuple[float, float, float]]],
                              bounds_px: tuple[float, float] = (-5.0, 5.0), max_pairs: int = 50,
                              max_depth_m: float = 80.0) -> float:
    """A constant disparity offset (px; a principal-point mismatch between the rectified images
    and the calibration) from the tracks alone: the offset whose stereo points, after a PnP
    per consecutive frame pair, reproject best (truncated squared error) into the next frame.
    Near and far points only agree on the motion when the offset is right, so no reference is
    needed. Add it to ``u_left - u_right``."""
    from scipy.optimize import minimize_scalar

    K = np.array([[calib.fx, calib.skew, calib.cx], [0.0, calib.fy, calib.cy], [0.0, 0.0, 1.0]])
    pairs = []
    for a, b in list(zip(frames[:-1], frames[1:]))[:max_pairs]:
        common = [i for i in b if i in a]
        if len(common) >= 20:
            pairs.append((np.array([a[i] for i in common]), np.array([b[i] for i in common])[:, [0, 2]]))
    if not pairs:
        return 0.0

    def cost(offset: float) -> float:
        errors = []
        for measured, pixels in pairs:
            shifted = measured.copy()
            shifted[:, 1] -= offset  # disparity + offset
            points = triangulate(calib, shifted)
            ok = np.isfinite(points).all(axis=1) & (points[:, 2] > 0) & (points[:, 2] < max_depth_m)
            if ok.sum() < 12:
                continue
            cv2.setRNGSeed(0)
            found, rvec, tvec, _ = cv2.solvePnPRansac(points[ok], pixels[ok], K, None, iterationsCount=100,
                                                      reprojectionError=2.0, flags=cv2.SOLVEPNP_EPNP)
            if not found:
                continue
            rvec, tvec = cv2.solvePnPRefineLM(points[ok], pixels[ok], K, None, rvec, tvec)
            projected, _ = cv2.projectPoints(points[ok], rvec, tvec, K, None)
            residual = np.linalg.norm(projected.reshape(-1, 2) - pixels[ok], axis=1)
            errors.append(np.minimum(residual, 3.0) ** 2)
        return float(np.concatenate(errors).mean()) if errors else float("inf")

    result = minimize_scalar(cost, bounds=bounds_px, method="bounded", options={"xatol": 0.02})
    return float(result.x)


def apply_disparity_offset(frames: list[dict[int, tuple[float, float, float]]], offset_px: float
                           ) -> list[dict[int, tuple[float, float, float]]]:
    """``u_right - offset`` in every stereo observation (disparity + offset)."""
    return [{i: (u_left, u_right - offset_px, v) for i, (u_left, u_right, v) in frame.items()} for frame in frames]
