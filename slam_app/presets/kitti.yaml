# Velodyne HDL-64E on a car (KITTI): KISS-ICP's published settings, and per-point times from
# azimuth as kiss-icp's KITTI loader models the sweep (clockwise from behind the car, the scan
# stamp when the sensor faces forward). On kitti_hdl64_101 (KITTI 00 frames 0-100) the times
# lower the SE3 ATE against the official 00 poses, frames 17-100, from 0.127 to 0.096 m, and raise
# it against the bundle's own poses.txt from 0.123 to 0.187 m (python bench/sweep_times.py).
lidar:
  max_range: 100.0
  min_range: 0.0
  sweep_times:
    enabled: true
keyframes:
  distance_m: 1.0
  angle_deg: 10.0
