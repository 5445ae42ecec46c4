# Livox Avia style solid-state lidar: small FoV, sparse scans, hand-held or slow platform.
lidar:
  max_range: 100.0
  voxel_size: 0.5
keyframes:
  distance_m: 0.5
  angle_deg: 10.0
map:
  voxel_size: 0.1
