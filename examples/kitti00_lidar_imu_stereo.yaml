# KITTI odometry sequence 00, frames 0-100: the HDL-64 scans of kitti_hdl64_101, the same drive's
# IMU and GPS, and gtsam's stereo tracks of its rectified camera pair (frames 0-153, shipped in the
# gtsam wheel's Data folder), on one clock (KITTI 00's real frame times; the IMU resumes at frame 14).
#   slam-app map examples/kitti00_lidar_imu_stereo.yaml --out runs/kitti00_one_graph --start 14
# Paths are relative to this file and point into the data bundle beside the repository.
slam_app_recording: 1
description: KITTI 00 frames 0-100, HDL-64 + 100 Hz IMU + 1 Hz GPS + stereo tracks, official GT
lidar:
  path: ../../shared/data/kitti_hdl64_101
  # the real scan times (the folder's times.txt is nominal): the first 101 lines
  stamps: ../../shared/data/kitti00_imu_gps_gt/KITTI_00_gt_times.txt
imu:
  path: ../../shared/data/kitti00_imu_gps_gt/KittiEquivBiasedImu.txt
  format: gtsam_kitti
  clock_offset_s: 46534.98837579
  noise_file: ../../shared/data/kitti00_imu_gps_gt/KittiEquivBiasedImu_metadata.txt
gps:
  path: ../../shared/data/kitti00_imu_gps_gt/KittiGps_converted.txt
  clock_offset_s: 46534.98837579
  lever_arm_m: [0.0, 0.0, 0.0]
  sigma_m: 0.3
camera:
  format: gtsam_stereo_factors
  path: gtsam_data:VO_stereo_factors00.txt
  calibration: gtsam_data:VO_calibration00.txt
  # frame n's stamp on line n: the same times as the scans'
  stamps: ../../shared/data/kitti00_imu_gps_gt/KITTI_00_gt_times.txt
  sigma_px: 1.0
# the rectified left camera (cam0) in the IMU frame: inv of IMU -> velo -> cam0 -> rectified cam0 of
# calib_2011_10_03_imu_velo_cam.txt and calib_odometry_seq00.txt (slam_app.datasets.kitti_raw.T_camrect_imu)
T_imu_camera:
  - [0.0011966892, -0.0092412442, 0.9999566722, 1.1022431231]
  - [-0.9999765883, -0.0067488126, 0.0011343438, -0.3190719440]
  - [0.0067380326, -0.9999345178, -0.0092491040, 0.7460658793]
  - [0.0, 0.0, 0.0, 1.0]
# the velodyne in the IMU frame: inv(imu_to_velo) of calib_2011_10_03_imu_velo_cam.txt
T_imu_lidar:
  - [0.9999976849, -0.0007854028, 0.0020244058, 0.810543972]
  - [0.0007553071, 0.9998898503, 0.0148245438, -0.3070543723]
  - [-0.0020358262, -0.0148229758, 0.9998880222, 0.8027239946]
  - [0.0, 0.0, 0.0, 1.0]
ground_truth:
  path: ../../shared/data/kitti00_imu_gps_gt/KITTI_00_gt.txt
  format: kitti
  stamps: ../../shared/data/kitti00_imu_gps_gt/KITTI_00_gt_times.txt
  T_pose_imu:
    - [0.0011966899, -0.9999765779, 0.0067380368, -0.3254105333]
    - [-0.0092412434, -0.0067488084, -0.9999345309, 0.7540497766]
    - [0.9999564932, 0.0011343429, -0.0092491032, -1.0949327907]
    - [0.0, 0.0, 0.0, 1.0]
