"""Camera front-end: contrast equalisation, grid-distributed corners, KLT tracking (optionally
seeded with the IMU-predicted rotation) with a forward-backward check, RANSAC on the essential
matrix, an ORB descriptor mode, undistortion (radial-tangential, equidistant) and rectified
stereo matching. Tracks leave as {track id: observation} per frame, the input of the VIO
estimator (``slam_app.vio.estimator``).

Pixels are (u, v) = (column, row); rotations ``R_b_a`` map frame-a vectors into frame b.
Random choices (RANSAC) are seeded: the same images give the same tracks.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from slam_app.types import CameraCalibration


@dataclass
class TrackerOptions:
    mode: str = "klt"  # klt | orb
    clahe: bool = True
    grid: tuple[int, int] = (8, 4)  # cells across, down
    max_features: int = 400
    quality: float = 0.01
    min_distance_px: int = 12
    klt_window: int = 21
    klt_levels: int = 3
    fb_threshold_px: float = 1.0  # forward-backward disagreement that rejects a track
    ransac_threshold_px: float = 1.0
    # below this median flow (px) the essential matrix is degenerate (no translation seen): skip RANSAC
    min_flow_for_ransac_px: float = 1.0
    orb_features: int = 1500
    orb_ratio: float = 0.8
    stereo_max_dv_px: float = 1.5  # rectified pair: rows must agree
    stereo_min_disparity_px: float = 0.5  # below it a point is too far for stereo depth
    # a small window for left-right matching: corners sit on depth edges, and a large window
    # there mixes in the background and shrinks the disparity (measured on KITTI 01)
    stereo_window: int = 21
    seed: int = 0


def equalize(image: np.ndarray, clahe: bool = True) -> np.ndarray:
    """8-bit gray image with CLAHE (tile 8x8, clip 2) or global histogram equalisation."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if clahe:
        return cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8)).apply(image)
    return cv2.equalizeHist(image)


def detect_grid(image: np.ndarray, options: TrackerOptions, existing: np.ndarray | None = None,
                wanted: int | None = None) -> np.ndarray:
    """Shi-Tomasi corners spread over a grid (the same share per cell), away from ``existing``
    points; (n, 2) float32 pixels."""
    wanted = options.max_features if wanted is None else wanted
    height, width = image.shape[:2]
    mask = np.full((height, width), 255, np.uint8)
    if existing is not None:
        for u, v in np.asarray(existing, float).reshape(-1, 2):
            cv2.circle(mask, (int(round(u)), int(round(v))), options.min_distance_px, 0, -1)
    columns, rows = options.grid
    per_cell = max(int(np.ceil(wanted / (columns * rows))), 1)
    found = []
    for i in range(rows):
        for j in range(columns):
            y0, y1 = i * height // rows, (i + 1) * height // rows
            x0, x1 = j * width // columns, (j + 1) * width // columns
            corners = cv2.goodFeaturesToTrack(image[y0:y1, x0:x1], per_cell, options.quality,
                                              options.min_distance_px, mask=mask[y0:y1, x0:x1])
            if corners is not None:
                found.append(corners.reshape(-1, 2) + [x0, y0])
    return np.concatenate(found).astype(np.float32) if found else np.empty((0, 2), np.float32)


def rotation_flow(points: np.ndarray, K: np.ndarray, R_cur_prev: np.ndarray) -> np.ndarray:
    """Where ``points`` move under a pure rotation (infinite homography ``K R K^-1``): the KLT
    initial flow from an IMU-predicted rotation."""
    H = K @ R_cur_prev @ np.linalg.inv(K)
    moved = cv2.perspectiveTransform(np.asarray(points, np.float32).reshape(-1, 1, 2), H)
    return moved.reshape(-1, 2)


def klt_track(previous: np.ndarray, current: np.ndarray, points: np.ndarray, options: TrackerOptions,
              predicted: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pyramidal Lucas-Kanade from ``previous`` to ``current`` and back; a track survives when
    both succeed and it returns within ``fb_threshold_px``. Returns (points in current, ok)."""
    if len(points) == 0:
        return np.empty((0, 2), np.float32), np.zeros(0, bool)
    p0 = np.asarray(points, np.float32).reshape(-1, 1, 2)
    params = dict(winSize=(options.klt_window, options.klt_window), maxLevel=options.klt_levels,
                  criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    if predicted is not None:
        p1 = np.asarray(predicted, np.float32).reshape(-1, 1, 2).copy()
        p1, status, _ = cv2.calcOpticalFlowPyrLK(previous, current, p0, p1, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                                 **params)
    else:
        p1, status, _ = cv2.calcOpticalFlowPyrLK(previous, current, p0, None, **params)
    back, status_back, _ = cv2.calcOpticalFlowPyrLK(current, previous, p1, p0.copy(),
                                                   flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **params)
    error = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
    height, width = current.shape[:2]
    p1 = p1.reshape(-1, 2)
    inside = (p1[:, 0] >= 0) & (p1[:, 0] < width - 1) & (p1[:, 1] >= 0) & (p1[:, 1] < height - 1)
    ok = status.ravel().astype(bool) & status_back.ravel().astype(bool) & (error < options.fb_threshold_px) & inside
    return p1, ok


@dataclass(frozen=True, eq=False)
class RelativePose:
    """Two-view geometry: ``R_b_a``, unit ``t_b_a`` (a's origin seen from b, up to scale),
    the RANSAC inlier mask and the triangulated inlier points in frame a (unit baseline)."""

    R_b_a: np.ndarray
    t_b_a: np.ndarray
    inliers: np.ndarray
    points_a: np.ndarray


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def refine_relative_pose(R: np.ndarray, t: np.ndarray, points_a: np.ndarray, points_b: np.ndarray,
                         K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least squares (Huber, 1 px) on the Sampson distance of the inliers over R and the unit t:
    the RANSAC model comes from a minimal sample, this uses every inlier."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    K_inv = np.linalg.inv(K)
    xa = np.column_stack([points_a, np.ones(len(points_a))]) @ K_inv.T
    xb = np.column_stack([points_b, np.ones(len(points_b))]) @ K_inv.T
    focal = float(K[0, 0])

    def sampson(x: np.ndarray) -> np.ndarray:
        E = _skew(x[3:] / np.linalg.norm(x[3:])) @ Rotation.from_rotvec(x[:3]).as_matrix()
        Ea, Eb = xa @ E.T, xb @ E
        numerator = np.einsum("ij,ij->i", xb, Ea)
        return focal * numerator / np.sqrt(Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Eb[:, 0] ** 2 + Eb[:, 1] ** 2)

    start = np.concatenate([Rotation.from_matrix(R).as_rotvec(), t])
    solution = least_squares(sampson, start, loss="huber", f_scale=1.0)
    return Rotation.from_rotvec(solution.x[:3]).as_matrix(), solution.x[3:] / np.linalg.norm(solution.x[3:])


def essential_ransac(points_a: np.ndarray, points_b: np.ndarray, K: np.ndarray, threshold_px: float = 1.0,
                     seed: int = 0, refine: bool = True) -> RelativePose | None:
    """RANSAC essential matrix + cheirality (``cv2.recoverPose`` with a large distance threshold:
    the default one flips the rotation on slow, nearly pure-rotation frames), then (``refine``)
    a Sampson-distance refinement over all inliers. None when fewer than 8 points or no model."""
    if len(points_a) < 8:
        return None
    a = np.asarray(points_a, np.float64).reshape(-1, 2)
    b = np.asarray(points_b, np.float64).reshape(-1, 2)
    cv2.setRNGSeed(seed)
    E, mask = cv2.findEssentialMat(a, b, K, method=cv2.RANSAC, prob=0.999, threshold=threshold_px)
    if E is None or E.shape != (3, 3):
        return None
    _, R, t, mask_pose, _ = cv2.recoverPose(E, a, b, K, distanceThresh=1e6, mask=mask.copy())
    inliers = mask_pose.ravel() > 0
    t = t.ravel()
    if refine and inliers.sum() >= 8:
        R, t = refine_relative_pose(R, t, a[inliers], b[inliers], K)
    # inlier points in frame a (unit baseline), triangulated with the final pose
    P_a = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P_b = K @ np.hstack([R, t[:, None]])
    homogeneous = cv2.triangulatePoints(P_a, P_b, a[inliers].T, b[inliers].T)
    points = (homogeneous[:3] / homogeneous[3]).T
    return RelativePose(R, t, inliers, points)


def camera_matrix(calibration: CameraCalibration) -> np.ndarray:
    fx, fy, cx, cy = calibration.intrinsics
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def undistort_normalized(points: np.ndarray, calibration: CameraCalibration) -> np.ndarray:
    """Pixels -> normalised image coordinates (x/z, y/z) for the ``radtan`` (OpenCV
    plumb-bob) and ``equidistant`` (Kannala-Brandt, cv2.fisheye) models, or plain pinhole."""
    p = np.asarray(points, np.float64).reshape(-1, 1, 2)
    K = camera_matrix(calibration)
    model = calibration.distortion_model
    if model in ("radtan", "radial-tangential", "plumb_bob"):
        return cv2.undistortPoints(p, K, np.asarray(calibration.distortion, np.float64)).reshape(-1, 2)
    if model in ("equidistant", "fisheye", "kannala_brandt"):
        return cv2.fisheye.undistortPoints(p, K, np.asarray(calibration.distortion, np.float64)).reshape(-1, 2)
    if model in ("none", "pinhole", ""):
        fx, fy, cx, cy = calibration.intrinsics
        return np.column_stack([(p[:, 0, 0] - cx) / fx, (p[:, 0, 1] - cy) / fy])
    raise ValueError(f"unknown distortion model {model!r}")


def stereo_match(left: np.ndarray, right: np.ndarray, points_left: np.ndarray, options: TrackerOptions
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Rectified pair: each left point's match in the right image by KLT (started at the same
    pixel, forward-backward checked), kept when the rows agree within ``stereo_max_dv_px``
    and the disparity is positive. Returns (right points, ok)."""
    right_points, ok = klt_track(left, right, points_left, replace(options, klt_window=options.stereo_window))
    if len(points_left) == 0:
        return right_points, ok
    dv = np.abs(right_points[:, 1] - np.asarray(points_left)[:, 1])
    disparity = np.asarray(points_left)[:, 0] - right_points[:, 0]
    return right_points, ok & (dv < options.stereo_max_dv_px) & (disparity > options.stereo_min_disparity_px)


@dataclass
class FeatureTracker:
    """Tracks with ids over a stream of (rectified, if stereo) images.

    ``step(left, right=None, R_cur_prev=None)`` returns {id: (u, v)} (mono) or
    {id: (u_left, u_right, v)} (stereo, v from the left image) for the tracks alive in this
    frame. Each new track passed the forward-backward check, and each frame-to-frame match the
    essential-matrix RANSAC."""

    K: np.ndarray
    options: TrackerOptions = field(default_factory=TrackerOptions)
    rejected_fb: int = 0
    rejected_ransac: int = 0

    def __post_init__(self) -> None:
        self._previous: np.ndarray | None = None
        self._points = np.empty((0, 2), np.float32)
        self._ids = np.empty(0, np.int64)
        self._next_id = 0
        self._frame = 0
        self._orb = cv2.ORB_create(self.options.orb_features) if self.options.mode == "orb" else None
        self._descriptors: np.ndarray | None = None

    def _new_ids(self, count: int) -> np.ndarray:
        ids = np.arange(self._next_id, self._next_id + count, dtype=np.int64)
        self._next_id += count
        return ids

    def _ransac_filter(self, before: np.ndarray, after: np.ndarray) -> np.ndarray:
        keep = np.ones(len(after), bool)
        flow = np.median(np.linalg.norm(after - before, axis=1)) if len(after) else 0.0
        if len(after) >= 8 and flow >= self.options.min_flow_for_ransac_px:
            pose = essential_ransac(before, after, self.K, self.options.ransac_threshold_px,
                                    self.options.seed + self._frame, refine=False)
            if pose is not None:
                keep = pose.inliers
        self.rejected_ransac += int((~keep).sum())
        return keep

    def step(self, left: np.ndarray, right: np.ndarray | None = None,
             R_cur_prev: np.ndarray | None = None) -> dict[int, tuple[float, ...]]:
        image = equalize(left, self.options.clahe)
        if self.options.mode == "orb":
            self._step_orb(image)
        else:
            self._step_klt(image, R_cur_prev)
        self._previous = image
        self._frame += 1
        if right is None:
            return {int(i): (float(u), float(v)) for i, (u, v) in zip(self._ids, self._points)}
        right_image = equalize(right, self.options.clahe)
        right_points, ok = stereo_match(image, right_image, self._points, self.options)
        return {int(i): (float(p[0]), float(r[0]), float(p[1]))
                for i, p, r, good in zip(self._ids, self._points, right_points, ok) if good}

    def _step_klt(self, image: np.ndarray, R_cur_prev: np.ndarray | None) -> None:
        if self._previous is not None and len(self._points):
            predicted = None if R_cur_prev is None else rotation_flow(self._points, self.K, R_cur_prev)
            moved, ok = klt_track(self._previous, image, self._points, self.options, predicted)
            self.rejected_fb += int((~ok).sum())
            before, moved, ids = self._points[ok], moved[ok], self._ids[ok]
            keep = self._ransac_filter(before, moved)
            self._points, self._ids = moved[keep], ids[keep]
        missing = self.options.max_features - len(self._points)
        if missing > self.options.max_features // 4:  # top up when a quarter is lost
            fresh = detect_grid(image, self.options, self._points, missing)
            self._points = np.concatenate([self._points, fresh]).astype(np.float32)
            self._ids = np.concatenate([self._ids, self._new_ids(len(fresh))])

    def _step_orb(self, image: np.ndarray) -> None:
        keypoints, descriptors = self._orb.detectAndCompute(image, None)
        points = np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2)
        ids = self._new_ids(len(points))
        if self._descriptors is not None and descriptors is not None and len(self._points):
            matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
            pairs = matcher.knnMatch(descriptors, self._descriptors, k=2)
            current, previous = [], []
            for pair in pairs:
                if len(pair) == 2 and pair[0].distance < self.options.orb_ratio * pair[1].distance:
                    current.append(pair[0].queryIdx)
                    previous.append(pair[0].trainIdx)
            current, previous = np.array(current, int), np.array(previous, int)
            if len(current):
                keep = self._ransac_filter(self._points[previous], points[current])
                ids[current[keep]] = self._ids[previous[keep]]
        self._points, self._ids, self._descriptors = points, ids, descriptors


def triangulate_normalized(x0: np.ndarray, x1: np.ndarray, T_cam0_cam1: np.ndarray) -> np.ndarray:
    """Points (cam0 frame, m) from normalised coordinates in two calibrated cameras, cam1 at
    ``T_cam0_cam1`` (linear DLT, as cv2.triangulatePoints)."""
    T_cam1_cam0 = np.linalg.inv(T_cam0_cam1)
    P0 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P1 = T_cam1_cam0[:3, :]
    homogeneous = cv2.triangulatePoints(P0, P1, np.asarray(x0, np.float64).T, np.asarray(x1, np.float64).T)
    return (homogeneous[:3] / homogeneous[3]).T


def stereo_match_calibrated(left: np.ndarray, right: np.ndarray, points_left: np.ndarray,
                            cam0: CameraCalibration, cam1: CameraCalibration, options: TrackerOptions,
                            max_epipolar_px: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Unrectified calibrated pair (e.g. EuRoC): KLT from cam0 to cam1 (forward-backward
    checked), undistortion, an epipolar check (distance to the epipolar line in cam1, px) and
    triangulation. Returns (points in the cam0 frame (n, 3), m; ok mask); depth must be positive."""
    right_points, ok = klt_track(left, right, points_left, options)
    if len(points_left) == 0:
        return np.empty((0, 3)), ok
    x0 = undistort_normalized(points_left, cam0)
    x1 = undistort_normalized(right_points, cam1)
    T_cam0_cam1 = np.linalg.inv(cam0.T_base_cam) @ cam1.T_base_cam
    T_cam1_cam0 = np.linalg.inv(T_cam0_cam1)
    E = _skew(T_cam1_cam0[:3, 3]) @ T_cam1_cam0[:3, :3]
    h0 = np.column_stack([x0, np.ones(len(x0))])
    h1 = np.column_stack([x1, np.ones(len(x1))])
    lines = h0 @ E.T
    distance_px = cam1.intrinsics[0] * np.abs(np.einsum("ij,ij->i", h1, lines)) / np.hypot(lines[:, 0], lines[:, 1])
    points = triangulate_normalized(x0, x1, T_cam0_cam1)
    return points, ok & (distance_px < max_epipolar_px) & (points[:, 2] > 0)
