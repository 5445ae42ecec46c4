# Velodyne HDL-64E on a car (KITTI): KISS-ICP's published settings.
lidar:
  max_range: 100.0
  min_range: 0.0
keyframes:
  distance_m: 1.0
  angle_deg: 10.0
