"""Stereo geometry (exact math), the KITTI raw IMU / calibration readers, and stereo VO / VIO on
real KITTI 00 stereo tracks (gtsam's VO_stereo_factors00.txt) with the real KITTI IMU."""

from pathlib import Path

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam_app.datasets.kitti_raw import T_camrect_imu, read_imu_noise, read_imu_table
from slam_app.datasets.tracks import read_gtsam_stereo_factors
from slam_app.errors import InputError
from slam_app.evaluation import ate
from slam_app.imu.preintegration import combined_params
from slam_app.trajectory import Trajectory, read_kitti_poses
from slam_app.types import ImuBatch, StereoCalibration
from slam_app.vio.stereo import motion_guess, triangulate
from slam_app.vio.stereo_smoother import first_covered_frame, smooth_stereo

GTSAM_DATA = Path(gtsam.__file__).parent / "Data"
CALIB = StereoCalibration(718.856, 718.856, 0.0, 607.1928, 185.2157, 0.5371657189)


def project(calib: StereoCalibration, points: np.ndarray) -> np.ndarray:
    x, y, z = points.T
    u_left = calib.fx * x / z + calib.cx
    u_right = calib.fx * (x - calib.baseline) / z + calib.cx
    return np.column_stack([u_left, u_right, calib.fy * y / z + calib.cy])


def test_triangulate_inverts_projection():
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-10, 10, 50), rng.uniform(-3, 3, 50), rng.uniform(2, 60, 50)])
    assert triangulate(CALIB, project(CALIB, points)) == pytest.approx(points, abs=1e-9)
    assert np.isnan(triangulate(CALIB, np.array([[100.0, 100.0, 50.0]]))).all()  # zero disparity


def test_motion_guess_recovers_a_known_motion_with_outliers():
    rng = np.random.default_rng(2)
    points_prev = np.column_stack([rng.uniform(-10, 10, 200), rng.uniform(-3, 3, 200), rng.uniform(4, 40, 200)])
    T_prev_cur = np.eye(4)
    T_prev_cur[:3, :3] = Rotation.from_euler("xyz", [0.5, 3.0, -1.0], degrees=True).as_matrix()
    T_prev_cur[:3, 3] = [0.1, -0.05, 0.9]
    T_cur_prev = np.linalg.inv(T_prev_cur)
    points_cur = points_prev @ T_cur_prev[:3, :3].T + T_cur_prev[:3, 3]
    previous = dict(enumerate(map(tuple, project(CALIB, points_prev))))
    measured = project(CALIB, points_cur)
    measured[:40] += rng.uniform(-30, 30, (40, 3))  # 20 % gross outliers
    current = dict(enumerate(map(tuple, measured)))
    estimate = motion_guess(CALIB, previous, current)
    assert estimate is not None
    assert np.linalg.norm(estimate[:3, 3] - T_prev_cur[:3, 3]) < 1e-3
    angle = Rotation.from_matrix(estimate[:3, :3].T @ T_prev_cur[:3, :3]).magnitude()
    assert np.degrees(angle) < 1e-3
    assert motion_guess(CALIB, previous, {k: current[k] for k in range(5)}) is None


def test_stereo_reader_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_gtsam_stereo_factors(tmp_path / "f.txt", tmp_path / "c.txt")
    (tmp_path / "f.txt").write_text("0 1 300 290 100\n")
    (tmp_path / "c.txt").write_text("718 718 0 607\n")
    with pytest.raises(InputError, match="6 numbers"):
        read_gtsam_stereo_factors(tmp_path / "f.txt", tmp_path / "c.txt")
    (tmp_path / "c.txt").write_text("718 718 0 607 185 0.5\n")
    (tmp_path / "f.txt").write_text("0 1 300 nan 100\n")
    with pytest.raises(InputError, match="non-finite"):
        read_gtsam_stereo_factors(tmp_path / "f.txt", tmp_path / "c.txt")


def test_kitti_imu_readers(shared_data, tmp_path):
    folder = shared_data / "kitti00_imu_gps_gt"
    imu = read_imu_table(folder / "KittiEquivBiasedImu.txt")
    assert len(imu) == 46968 and imu.stamps[0] == pytest.approx(46534.478, abs=1e-3)
    assert np.median(imu.accel[:, 2]) == pytest.approx(9.8, abs=0.3)  # z up: gravity on +z
    noise = read_imu_noise(folder / "KittiEquivBiasedImu_metadata.txt")
    assert noise.accel_noise_density == 0.01 and noise.gyro_noise_density == 0.000175
    T = T_camrect_imu(folder / "calib_2011_10_03_imu_velo_cam.txt", folder / "calib_odometry_seq00.txt")
    # vehicle axes: IMU x forward = camera z, IMU z up = camera -y; the camera sits ~1.1 m ahead
    assert T[:3, :3] @ [1, 0, 0] == pytest.approx([0, 0, 1], abs=0.02)
    assert T[:3, :3] @ [0, 0, 1] == pytest.approx([0, -1, 0], abs=0.02)
    assert np.linalg.inv(T)[0, 3] == pytest.approx(1.1, abs=0.1)
    (tmp_path / "imu.txt").write_text("Time dt a b c\n1 2 3 4 5\n")
    with pytest.raises(InputError, match="expected rows"):
        read_imu_table(tmp_path / "imu.txt")


def _gt_path(reference: Trajectory, stamps: np.ndarray, trajectory: Trajectory) -> float:
    index = np.searchsorted(stamps, trajectory.stamps)
    return Trajectory(stamps[index], reference.poses[index]).path_length()


def test_gyro_alignment_recovers_a_known_offset_and_noise():
    """Exact math: a camera turning about a tilted axis at a varying rate, its gyro 0.035 s late
    and with white noise of a known density: the offset comes back within 3 ms and the density
    within 25 %; the data sheet's noise is only ever raised."""
    from slam_app.imu.gyro_alignment import align_gyro, rotation_residuals, with_measured_gyro_noise
    from slam_app.types import ImuNoise

    rng = np.random.default_rng(3)
    R_imu_cam = Rotation.from_euler("xyz", [90, 0, 90], degrees=True).as_matrix()
    rate = 200.0
    t = np.arange(0.0, 20.0, 1.0 / rate)
    omega_body = np.column_stack([0.1 * np.sin(0.7 * t), 0.05 * np.cos(1.3 * t), 0.6 * np.sin(1.0 * t)])
    R_world_imu = [np.eye(3)]
    for w in omega_body[:-1]:  # held for one sample, as the preintegration holds it
        R_world_imu.append(R_world_imu[-1] @ Rotation.from_rotvec(w / rate).as_matrix())
    R_world_imu = np.stack(R_world_imu)
    density = 1e-3
    gyro = omega_body + rng.normal(scale=density * np.sqrt(rate), size=omega_body.shape)
    late = 0.035
    imu = ImuBatch(t + late, gyro, np.zeros_like(gyro))  # sample i describes time t[i] but is stamped later
    frames = np.arange(1.0, 18.0, 0.1)
    index = np.round(frames * rate).astype(int)
    poses = np.tile(np.eye(4), (len(frames), 1, 1))
    poses[:, :3, :3] = R_world_imu[index] @ R_imu_cam
    camera = Trajectory(frames, poses)
    assert np.abs(rotation_residuals(camera, ImuBatch(t, omega_body, np.zeros_like(gyro)), R_imu_cam)).max() < 1e-9
    alignment = align_gyro(camera, imu, R_imu_cam)
    assert alignment.offset_s == pytest.approx(late, abs=0.003)
    assert alignment.gyro_noise_density == pytest.approx(density, rel=0.25)
    sheet = ImuNoise(1e-4, 1e-5, 1e-2, 1e-3)
    assert with_measured_gyro_noise(sheet, alignment).gyro_noise_density == alignment.gyro_noise_density
    assert with_measured_gyro_noise(ImuNoise(1.0, 1e-5, 1e-2, 1e-3), alignment).gyro_noise_density == 1.0


def test_calibrated_stereo_vio_beats_vo_on_real_kitti00(shared_data):
    """Frames 17-153 of KITTI 00 (97 m, a 90 deg turn), the real IMU: the camera-IMU offset and
    the gyro's effective noise measured against the VO (no ground truth) put the offset within
    30 ms of the data README's fit (0.51-0.52 s against the GT) and make the VIO's ATE lower than
    the VO's (bench/vio_kitti_stereo.py: 0.184 m VO, 0.191 m VIO with the data sheet's noise,
    0.171 m calibrated); both track the truth's path length within 2 % (0.995 of it) and its shape (Sim3 0.118 m)."""
    from slam_app.imu.gyro_alignment import align_gyro, with_measured_gyro_noise

    folder = shared_data / "kitti00_imu_gps_gt"
    recording = read_gtsam_stereo_factors(GTSAM_DATA / "VO_stereo_factors00.txt", GTSAM_DATA / "VO_calibration00.txt")
    stamps = np.loadtxt(folder / "KITTI_00_gt_times.txt")
    reference = Trajectory(stamps, read_kitti_poses(folder / "KITTI_00_gt.txt"))
    readme_offset = 46534.47837579 + 0.51
    imu = read_imu_table(folder / "KittiEquivBiasedImu.txt", time_offset_s=readme_offset)
    k0 = first_covered_frame(recording, stamps, imu)
    assert recording.frames[k0][0] == 17  # the IMU's 1.9 s gap ends 1.41 s into the sequence
    frames = list(range(k0, len(recording.frames)))
    T_imu_cam = np.linalg.inv(T_camrect_imu(folder / "calib_2011_10_03_imu_velo_cam.txt",
                                            folder / "calib_odometry_seq00.txt"))
    vo = smooth_stereo(recording, stamps, frames, None, None, None).trajectory
    alignment = align_gyro(vo, imu, T_imu_cam[:3, :3])
    assert -0.01 < alignment.offset_s < 0.03
    noise = read_imu_noise(folder / "KittiEquivBiasedImu_metadata.txt")
    assert alignment.gyro_noise_density > 3 * noise.gyro_noise_density  # the data sheet is over-confident here
    vio = smooth_stereo(recording, stamps, frames, imu.shifted(alignment.offset_s), T_imu_cam,
                        combined_params(with_measured_gyro_noise(noise, alignment))).trajectory
    vo_ate = ate(vo, reference, "se3", max_diff=0.005).stats.rmse
    vio_ate = ate(vio, reference, "se3", max_diff=0.005).stats.rmse
    assert len(vio) == len(vo) == len(frames)
    assert vio_ate < 0.95 * vo_ate
    for trajectory in (vo, vio):  # both track the truth, in scale too (the tracks' stereo depth)
        assert trajectory.path_length() == pytest.approx(_gt_path(reference, stamps, trajectory), rel=0.02)
        assert ate(trajectory, reference, "se3", max_diff=0.005).stats.rmse < 0.25
        assert ate(trajectory, reference, "sim3", max_diff=0.005).stats.rmse < 0.15
