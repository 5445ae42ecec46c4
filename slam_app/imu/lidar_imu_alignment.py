"""The lidar-IMU clock offset and rotation from the data: the gyro's rotation over each interval
between lidar poses against the lidar odometry's own rotation over it (the gyro-alignment idea of
``gyro_alignment``, now against lidar odometry, and a hand-eye fit of the rotation).

Rotation model: ``Log(R_gyro_k) = R_imu_lidar Log(R_lidar_k)`` for the rotation of interval k
(``R_lidar_k`` in the lidar frame, the gyro integrated with zero bias). Linearised about the
current estimate, ``R = Exp(d) R_0``: ``w_k - q_k = -[q_k]x d`` with ``q_k = R_0 Log(R_lidar_k)``,
least squares over the intervals. Rotations about one axis only (a car on flat ground turns about
its vertical) leave the rotation about that axis unobservable: directions of ``d`` whose standard
deviation (the fit's residual over its information) exceeds ``max_sigma_rad`` are not updated
(the given rotation is kept there) and are reported. The offset and the rotation are fitted in turn.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from slam_app.imu.gyro_alignment import GyroAlignment, align_gyro
from slam_app.imu.preintegration import GRAVITY, integrate_rotations
from slam_app.imu.samples import gap_free_since
from slam_app.trajectory import Trajectory
from slam_app.types import ImuBatch

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LidarImuAlignment:
    """``offset_s``: as :class:`GyroAlignment`'s (``imu.shifted(offset_s)`` puts the IMU on the
    lidar clock); ``R_imu_lidar``: the fitted rotation; ``rotation_change_deg``: its angle from
    the given one; ``unobserved_axes``: (M, 3) unit axes (IMU frame) about which the data did not
    determine the rotation (kept as given); ``gyro``: the final offset search."""

    offset_s: float
    R_imu_lidar: np.ndarray
    rotation_change_deg: float
    unobserved_axes: np.ndarray
    gyro: GyroAlignment


def _lidar_rotation_vectors(trajectory: Trajectory) -> np.ndarray:
    R = trajectory.poses[:, :3, :3]
    steps = np.einsum("nji,njk->nik", R[:-1], R[1:])  # R_k^T R_k+1, lidar frame
    return Rotation.from_matrix(steps).as_rotvec()


def _gyro_rotation_vectors(trajectory: Trajectory, imu: ImuBatch) -> np.ndarray:
    stamps = trajectory.stamps
    return Rotation.from_matrix(integrate_rotations(imu, stamps[:-1], stamps[1:])).as_rotvec()


def _accelerations(trajectory: Trajectory, imu: ImuBatch, baseline_s: float = 1.0
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At poses ``j`` of ``trajectory`` (``T_world_lidar``) with a pose ``baseline_s`` before
    and after: the acceleration in the world (the second difference of the positions over the
    baseline: a lidar's millimetres of position noise are 0.01 m/s^2 there, 1 m/s^2 over 0.1 s)
    and the accelerometer's specific force over the same span in the IMU frame at ``j`` (its
    samples rotated there by the gyro, weighted as the second difference weighs the
    acceleration: a triangle); and the indices ``j``. The lever arm's share (omega x (omega x
    r), a few mm/s^2 on a car) is left out."""
    t, p = trajectory.stamps, trajectory.positions
    span = np.flatnonzero((imu.stamps >= t[0]) & (imu.stamps <= t[-1]))
    stamps, gyro, accel_imu = imu.stamps[span], imu.gyro[span], imu.accel[span]
    # each sample's frame in the first one's, by the gyro (zero-order hold), once for all windows
    turns = Rotation.from_rotvec(gyro[:-1] * np.diff(stamps)[:, None]).as_matrix() if len(span) > 1 else []
    R_first = np.empty((len(span), 3, 3))
    if len(span):
        R_first[0] = np.eye(3)
    for n, turn in enumerate(turns):
        R_first[n + 1] = R_first[n] @ turn
    rows, accel, force = [], [], []
    for j in range(len(t)):
        i = int(np.searchsorted(t, t[j] - baseline_s, side="right")) - 1
        k = int(np.searchsorted(t, t[j] + baseline_s))
        if i < 0 or k >= len(t):
            continue
        h1, h2 = t[j] - t[i], t[k] - t[j]
        accel.append(2.0 * ((p[k] - p[j]) / h2 - (p[j] - p[i]) / h1) / (h1 + h2))
        inside = np.flatnonzero((stamps >= t[i]) & (stamps <= t[k]))
        s = stamps[inside]
        weight = np.where(s <= t[j], (s - t[i]) / h1, (t[k] - s) / h2)
        R_j = R_first[inside[min(int(np.searchsorted(s, t[j])), len(inside) - 1)]]  # the frame at t[j]
        rotated = np.einsum("ji,njk,nk->ni", R_j, R_first[inside], accel_imu[inside])
        force.append(weight @ rotated / max(weight.sum(), 1e-12))
        rows.append(j)
    return np.array(accel).reshape(-1, 3), np.array(force).reshape(-1, 3), np.array(rows, dtype=int)


def _plane_normal_gravity(accel_world: np.ndarray, down_hint: np.ndarray, min_spread: float = 0.1) -> np.ndarray | None:
    """Gravity as the normal of the plane the accelerations span (a ground vehicle's lie in the
    horizontal), 9.81 m/s^2 on the side of ``down_hint``; None when they span no plane."""
    _, spread, Vt = np.linalg.svd(accel_world, full_matrices=True)
    if len(spread) < 2 or spread[0] <= 0 or spread[1] < min_spread * spread[0]:
        return None
    normal = Vt[2] * GRAVITY
    return normal if normal @ down_hint >= 0 else -normal


def hand_eye_rotation(trajectory: Trajectory, imu: ImuBatch, rotation_sigma_rad: float = 1e-3,
                      force_sigma: float = 0.1, iterations: int = 500) -> np.ndarray:
    """A closed-form start for :func:`align_lidar_imu` with no prior guess, however the IMU is
    mounted (Kabsch, no bias, the clocks taken as one): ``R_imu_lidar`` carrying the lidar's
    rotation vectors onto the gyro's over the same intervals and the specific forces the lidar's
    motion implies onto the accelerometer's (:func:`_accelerations`), each pair weighted by its
    sigma. The forces need gravity in the lidar's world, which needs the rotation: the two are
    fitted in turn, gravity as the mean of ``a_k - R_world_lidar_k R^T f_k`` (9.81 m/s^2 long),
    starting from the normal of the accelerations' plane where they span one (the turn in turn
    converges slowly along the heading: hundreds of rounds on a steady turn). A vehicle that only
    turns about its vertical fixes that axis by its rotations; gravity fixes it too, and the
    accelerations of its turns and speed changes the heading about it."""
    w_lidar = _lidar_rotation_vectors(trajectory)
    w_imu = _gyro_rotation_vectors(trajectory, imu)

    def kabsch(M: np.ndarray) -> np.ndarray:
        U, _, Vt = np.linalg.svd(M)
        return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt

    M_rotations = w_imu.T @ w_lidar / rotation_sigma_rad**2
    R = kabsch(M_rotations)
    accel_world, f_imu, rows = _accelerations(trajectory, imu)
    if len(rows) < 4:
        return R
    R_world_lidar = trajectory.poses[rows, :3, :3]

    def gravity_given(R: np.ndarray) -> np.ndarray:
        """The mean of ``a_k - R_world_lidar_k R^T f_k``: gravity in the world, given the rotation."""
        return np.mean(accel_world - np.einsum("nij,nj->ni", R_world_lidar, f_imu @ R), axis=0)

    gravity = _plane_normal_gravity(accel_world, gravity_given(R))
    for n in range(iterations):
        if n or gravity is None:
            gravity = gravity_given(R)
            gravity *= GRAVITY / max(np.linalg.norm(gravity), 1e-9)
        f_lidar = np.einsum("nji,nj->ni", R_world_lidar, accel_world - gravity)
        R_next = kabsch(M_rotations + f_imu.T @ f_lidar / force_sigma**2)
        change = np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(R_next @ R.T)))
        R = R_next
        if change < 1e-7:
            break
    return R


def fit_rotation(w_imu: np.ndarray, w_lidar: np.ndarray, dt: np.ndarray, R_initial: np.ndarray,
                 max_sigma_rad: float = 0.005, iterations: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """``R_imu_lidar`` from paired rotation vectors (N, 3) over intervals ``dt`` (N,), with a
    constant gyro bias fitted beside it (``w_imu = R w_lidar + bias dt``); returns the rotation
    and the unobserved axes."""
    R = R_initial.copy()
    weak = np.zeros((0, 3))
    for _ in range(iterations):
        q = w_lidar @ R.T
        A = np.concatenate([-np.stack([np.cross(np.eye(3), q_k) for q_k in q]),  # d -> d x q_k
                            dt[:, None, None] * np.eye(3)[None]], axis=2)  # bias
        b = w_imu - q
        normal = np.einsum("nji,njk->ik", A, A)
        rhs = np.einsum("nji,nj->i", A, b)
        # the rotation's information once the bias is eliminated (Schur complement)
        rotation_info = normal[:3, :3] - normal[:3, 3:] @ np.linalg.solve(normal[3:, 3:], normal[3:, :3])
        values, vectors = np.linalg.eigh(rotation_info)
        residual = b.ravel() - A.reshape(-1, 6) @ np.linalg.lstsq(normal, rhs, rcond=None)[0]
        variance = float(residual @ residual) / max(residual.size - 6, 1)
        strong = np.sqrt(variance / np.maximum(values, 1e-300)) <= max_sigma_rad
        weak = vectors[:, ~strong].T
        # solve with the weak rotation directions held: parametrise d in the strong subspace
        basis = np.zeros((6, int(strong.sum()) + 3))
        basis[:3, :strong.sum()] = vectors[:, strong]
        basis[3:, strong.sum():] = np.eye(3)
        reduced = np.linalg.solve(basis.T @ normal @ basis, basis.T @ rhs)
        delta = (basis @ reduced)[:3]
        R = gtsam.Rot3.Expmap(delta).matrix() @ R
        if np.linalg.norm(delta) < 1e-9:
            break
    return R, weak


def align_lidar_imu(trajectory: Trajectory, imu: ImuBatch, R_imu_lidar: np.ndarray, search_s: float = 0.1,
                    rounds: int = 2) -> LidarImuAlignment:
    """Offset and rotation from lidar odometry poses ``T_world_lidar`` (``trajectory``, on the
    lidar clock) and the IMU (on the same clock up to the offset sought); ``R_imu_lidar`` is the
    starting rotation (the calibration's, or identity)."""
    R = np.asarray(R_imu_lidar, dtype=np.float64)
    w_lidar = _lidar_rotation_vectors(trajectory)
    weak = np.zeros((0, 3))
    gyro = None
    for _ in range(rounds):
        gyro = align_gyro(trajectory, imu, R, search_s=search_s)  # (R_imu_cam: any sensor's rotation)
        w_imu = _gyro_rotation_vectors(trajectory, imu.shifted(gyro.offset_s))
        R, weak = fit_rotation(w_imu, w_lidar, np.diff(trajectory.stamps), R)
    change = float(np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(R @ np.asarray(R_imu_lidar).T)))))
    log.info("lidar-IMU alignment: offset %+.4f s, rotation changed by %.3f deg, %d unobserved axis(es)",
             gyro.offset_s, change, len(weak))
    return LidarImuAlignment(gyro.offset_s, R, change, weak, gyro)


def align_over_gap_free_span(odometry: Trajectory, imu: ImuBatch, R_imu_lidar: np.ndarray, max_gap_s: float = 0.1,
                             margin_s: float = 0.2, min_poses: int = 20) -> tuple[LidarImuAlignment, Trajectory]:
    """:func:`align_lidar_imu` over the poses of ``odometry`` the IMU covers without a gap up to
    its last pose (``margin_s`` inside either end, for the offset search); returns the alignment
    and the poses used. Raises ValueError when fewer than ``min_poses`` are left."""
    resumed = gap_free_since(imu.stamps, float(odometry.stamps[-1]), max_gap_s)
    if resumed is None:
        raise ValueError("the IMU does not cover the end of the lidar odometry")
    inside = (odometry.stamps >= resumed + margin_s) & (odometry.stamps <= imu.stamps[-1] - margin_s)
    if inside.sum() < min_poses:
        raise ValueError(f"only {int(inside.sum())} poses inside the IMU's gap-free span")
    span = Trajectory(odometry.stamps[inside], odometry.poses[inside])
    return align_lidar_imu(span, imu, R_imu_lidar), span
