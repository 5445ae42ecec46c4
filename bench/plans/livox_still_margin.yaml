# The sweep that picked the livox preset's lidar.loam.still_hypothesis_margin (1.1), on the one
# Livox recording here, as a batch (null = the second, no-motion start off):
#   slam-app batch bench/plans/livox_still_margin.yaml --out /tmp/livox_margin
# Pose graph off: this compares odometry front-ends; results.csv has ATE and scans/s per margin.
recordings:
  - name: livox
    path: ../../../shared/data/livox_avia_hku_loop
    gt: ../../../shared/data/livox_avia_hku_loop/optimized_poses.txt
configurations:
  - name: hybrid
    preset: livox
    set: {graph.enabled: false}
    sweep: {lidar.loam.still_hypothesis_margin: [null, 1.0, 1.05, 1.1, 1.15, 1.2, 1.25]}
resources: {num_cpus: 1, memory_gb: 3}
