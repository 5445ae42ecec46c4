"""GPS factors between keyframes (exact math): the error is zero at the truth, its Jacobians
are the derivatives of the error, and the final batch with them recovers the GPS frame."""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from scipy.spatial.transform import Rotation

from slam_app.graph.gps_factors import T_GPS_WORLD, GpsLink, gps_factors, interpolated_fix_factor
from slam_app.sim.world import RoadLoop
from slam_app.types import GpsFixes

LEVER = np.array([0.4, -0.2, 1.1])  # the antenna in the lidar frame


def _truth():
    stamps = np.arange(0.0, 40.0, 0.5)
    poses = RoadLoop().T_world_body(stamps)
    T_gps_world = np.eye(4)
    T_gps_world[:3, :3] = Rotation.from_euler("zyx", [-48.0, 0.4, 0.2], degrees=True).as_matrix()
    T_gps_world[:3, 3] = [120.0, -35.0, 2.0]
    fix_stamps = np.arange(0.3, 39.0, 1.0)
    j = np.searchsorted(stamps, fix_stamps, side="right")
    alpha = (fix_stamps - stamps[j - 1]) / (stamps[j] - stamps[j - 1])
    antenna = poses[:, :3, :3] @ LEVER + poses[:, :3, 3]
    at_fix = (1 - alpha)[:, None] * antenna[j - 1] + alpha[:, None] * antenna[j]
    return stamps, poses, T_gps_world, GpsFixes(fix_stamps, at_fix @ T_gps_world[:3, :3].T + T_gps_world[:3, 3])


def test_the_error_is_zero_at_the_truth_and_its_jacobians_are_its_derivatives():
    stamps, poses, T_gps_world, fixes = _truth()
    factor = interpolated_fix_factor(3, 4, 0.3, fixes.positions[0] + [0.5, -0.2, 0.1], LEVER,
                                     gtsam.noiseModel.Isotropic.Sigma(3, 1.0))
    values = gtsam.Values()
    values.insert(X(3), gtsam.Pose3(poses[3]))
    values.insert(X(4), gtsam.Pose3(poses[4]))
    values.insert(T_GPS_WORLD, gtsam.Pose3(T_gps_world))
    # (a fix 0.3 of the way from keyframe 3 to 4, off the truth: any point serves the derivative check)
    e0 = factor.unwhitenedError(values)
    jacobians = factor.linearize(values).jacobian()[0]
    step = 1e-6
    numeric = []
    for key in (X(3), X(4), T_GPS_WORLD):
        for d in range(6):
            delta = np.zeros(6)
            delta[d] = step
            moved = gtsam.Values(values)
            moved.update(key, values.atPose3(key).retract(delta))
            numeric.append((factor.unwhitenedError(moved) - e0) / step)
    assert np.allclose(jacobians, np.array(numeric).T, atol=1e-4), (jacobians, np.array(numeric).T)
    # fix 0, at 0.3 s, lies 0.6 of the way from keyframe 0 (0 s) to keyframe 1 (0.5 s)
    exact = interpolated_fix_factor(0, 1, 0.6, fixes.positions[0], LEVER, gtsam.noiseModel.Isotropic.Sigma(3, 1.0))
    values.insert(X(0), gtsam.Pose3(poses[0]))
    values.insert(X(1), gtsam.Pose3(poses[1]))
    assert np.linalg.norm(exact.unwhitenedError(values)) < 1e-9


def test_the_batch_with_gps_factors_recovers_the_gps_frame_from_a_drifted_start():
    stamps, poses, T_gps_world, fixes = _truth()
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(poses[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
    odometry = gtsam.noiseModel.Isotropic.Sigma(6, 0.01)
    for k in range(len(stamps) - 1):
        graph.add(gtsam.BetweenFactorPose3(X(k), X(k + 1), gtsam.Pose3(np.linalg.inv(poses[k]) @ poses[k + 1]),
                                           odometry))
    drifted = poses.copy()  # a start with 0.05 deg of yaw drift per keyframe
    for k in range(len(stamps)):
        drift = np.eye(4)
        drift[:3, :3] = Rotation.from_euler("z", 0.05 * k, degrees=True).as_matrix()
        drifted[k] = drift @ poses[k]
    made = gps_factors(stamps, list(range(len(stamps))), drifted, GpsLink(fixes, LEVER, 0.3))
    assert len(made.factors) == len(fixes) and made.gated.size == 0
    for factor in made.factors:
        graph.add(factor)
    values = gtsam.Values()
    for k, T in enumerate(drifted):
        values.insert(X(k), gtsam.Pose3(T))
    values.insert(T_GPS_WORLD, gtsam.Pose3(made.T_gps_world))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    found = result.atPose3(T_GPS_WORLD).matrix()
    assert np.linalg.norm(found[:3, 3] - T_gps_world[:3, 3]) < 1e-4
    assert Rotation.from_matrix(found[:3, :3] @ T_gps_world[:3, :3].T).magnitude() < 1e-6
    positions = np.array([result.atPose3(X(k)).translation() for k in range(len(stamps))])
    assert np.abs(positions - poses[:, :3, 3]).max() < 1e-4
