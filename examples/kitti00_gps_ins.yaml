# KITTI odometry sequence 00 (raw 2011_10_03_drive_0027): the whole drive's IMU and GPS, no lidar
# (GPS-INS, like gtsam's IMUKittiExampleGPS). The recording's clock is KITTI 00's times.txt.
#   slam-app map examples/kitti00_gps_ins.yaml --out runs/kitti00_gps_ins
# Paths are relative to this file and point into the data bundle beside the repository.
slam_app_recording: 1
description: KITTI 00, 100 Hz IMU + 1 Hz GPS (gtsam's example files), 470 s, official GT
imu:
  path: ../../shared/data/kitti00_imu_gps_gt/KittiEquivBiasedImu.txt
  format: gtsam_kitti
  # the calibration file's time alignment: IMU/GPS Time = 46534.47837579 + 0.51 + t
  clock_offset_s: 46534.98837579
  noise_file: ../../shared/data/kitti00_imu_gps_gt/KittiEquivBiasedImu_metadata.txt
gps:
  path: ../../shared/data/kitti00_imu_gps_gt/KittiGps_converted.txt
  clock_offset_s: 46534.98837579
  lever_arm_m: [0.0, 0.0, 0.0]
  sigma_m: 0.3
ground_truth:
  path: ../../shared/data/kitti00_imu_gps_gt/KITTI_00_gt.txt
  format: kitti
  stamps: ../../shared/data/kitti00_imu_gps_gt/KITTI_00_gt_times.txt
  # the IMU in the rectified cam0 frame of the poses: Tr (calib_odometry_seq00.txt) @ imu_to_velo
  T_pose_imu:
    - [0.0011966899, -0.9999765779, 0.0067380368, -0.3254105333]
    - [-0.0092412434, -0.0067488084, -0.9999345309, 0.7540497766]
    - [0.9999564932, 0.0011343429, -0.0092491032, -1.0949327907]
    - [0.0, 0.0, 0.0, 1.0]
