# KISS-ICP's voxel size on the real lidar recordings, full SLAM (pose graph and loops on):
#   slam-app batch bench/plans/voxel_sweep.yaml --out /tmp/voxel_sweep
# bench/batch_scaling.py runs the same sweep (plus the simulator) with 1 and 2 workers.
recordings:
  - name: kitti
    path: ../../../shared/data/kitti_hdl64_101
  - name: livox
    path: ../../../shared/data/livox_avia_hku_loop
    gt: ../../../shared/data/livox_avia_hku_loop/optimized_poses.txt
configurations:
  - name: default
    recordings: [kitti]
    sweep: {lidar.kiss.mapping.voxel_size: [0.75, 1.0, 1.25]}
  - name: livox
    preset: livox
    recordings: [livox]
    sweep: {lidar.kiss.mapping.voxel_size: [0.4, 0.5, 0.6]}
resources: {num_cpus: 1, memory_gb: 3}
