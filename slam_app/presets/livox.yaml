# Livox Avia style solid-state lidar: 70 deg FoV, sparse scans, hand-held.
# Odometry: LOAM features (kNN neighbourhoods: no rings) seed KISS-ICP, with a second LOAM start
# from the last pose (hand-held motion breaks the constant-velocity guess). On the one Livox
# recording here (livox_avia_hku_loop) this gives ATE 0.28 m against the reference where
# KISS-ICP alone gives 3.89 m, LOAM alone 4.64 m and the hybrid without the second start 1.16 m
# (slam-app batch bench/plans/livox_still_margin.yaml; the margin was picked on this data).
lidar:
  odometry: hybrid
  loam:
    hybrid_order: loam_then_kiss
    still_hypothesis_margin: 1.1  # hand-held: the constant-velocity guess can be far off
keyframes:
  distance_m: 0.5
  angle_deg: 10.0
loop:
  submap_keyframes: 10   # a 70 deg FoV needs several keyframes for a place descriptor
  sc_max_radius_m: 40.0
map:
  voxel_size: 0.1
