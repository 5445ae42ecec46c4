# Livox Avia style solid-state lidar: 70 deg FoV, sparse scans, hand-held.
# Odometry keeps KISS-ICP's defaults: on the one Livox recording here every voxel /
# threshold variant tried was as bad or worse (see the closing note of the loop-closure work).
keyframes:
  distance_m: 0.5
  angle_deg: 10.0
loop:
  submap_keyframes: 10   # a 70 deg FoV needs several keyframes for a place descriptor
  sc_max_radius_m: 40.0
map:
  voxel_size: 0.1
