# Livox Avia style solid-state lidar: 70 deg FoV, sparse scans, hand-held.
# Odometry: LOAM features (kNN neighbourhoods: no rings) seed KISS-ICP. The self-check
# (lidar/self_check.py) registers a scan whose inliers collapse or whose motion jumps again
# from other starts: hand-held motion breaks the constant-velocity guess. It replaced a second
# start from the last pose with a margin picked on this data (still_hypothesis_margin 1.1). On
# the one Livox recording here (livox_avia_hku_loop) this is the sensor profile's choice too;
# its figures are in the README (bench/any_lidar.py).
lidar:
  odometry: hybrid
  loam:
    hybrid_order: loam_then_kiss
keyframes:
  distance_m: 0.5
  angle_deg: 10.0
loop:
  submap_keyframes: 10   # a 70 deg FoV needs several keyframes for a place descriptor
  sc_max_radius_m: 40.0
map:
  voxel_size: 0.1
