# Livox Avia style solid-state lidar: 70 deg FoV, sparse scans, hand-held.
# Odometry: LOAM features (kNN neighbourhoods: no rings) seed KISS-ICP. On the one Livox
# recording here (livox_avia_hku_loop) this gives ATE 1.16 m against the reference where
# KISS-ICP alone gives 3.89 m and LOAM alone 6.76 m (python bench/loam_vs_kiss.py --data livox).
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
