"""GPS factors on keyframes (exact math): the error is zero at the truth, its Jacobians are the
derivatives of the error, and the final batch with them recovers the GPS frame; a fix between
keyframes is carried onto the one before it by the odometry, also where the vehicle stopped."""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from scipy.spatial.transform import Rotation

from slam_app.graph.gps_factors import T_GPS_WORLD, GpsLink, fix_factor, gps_factors
from slam_app.sim.world import RoadLoop
from slam_app.trajectory import Trajectory
from slam_app.types import GpsFixes

LEVER = np.array([0.4, -0.2, 1.1])  # the antenna in the lidar frame


def _truth(stop: bool = False):
    """Every-10-ms poses of the road (with a 6 s stop at 10 s: ``stop``), keyframes every 0.5 s
    but none during the stop, fixes at 1 Hz from the exact antenna track in a GPS frame."""
    t = np.arange(0.0, 40.0, 0.01)
    road_time = np.where(t < 10.0, t, np.maximum(t - 6.0, 10.0)) if stop else t
    dense = Trajectory(t, RoadLoop().T_world_body(road_time))
    keyframe_stamps = np.arange(0.0, 40.0, 0.5)
    if stop:
        keyframe_stamps = keyframe_stamps[(keyframe_stamps <= 10.0) | (keyframe_stamps >= 16.5)]
    keyframes = dense.interpolated(keyframe_stamps).poses
    T_gps_world = np.eye(4)
    T_gps_world[:3, :3] = Rotation.from_euler("zyx", [-48.0, 0.4, 0.2], degrees=True).as_matrix()
    T_gps_world[:3, 3] = [120.0, -35.0, 2.0]
    fix_stamps = np.arange(0.3, 39.0, 1.0)
    poses = dense.interpolated(fix_stamps).poses
    antenna = poses[:, :3, :3] @ LEVER + poses[:, :3, 3]
    fixes = GpsFixes(fix_stamps, antenna @ T_gps_world[:3, :3].T + T_gps_world[:3, 3])
    return dense, keyframe_stamps, keyframes, T_gps_world, fixes


def test_the_error_is_zero_at_the_truth_and_its_jacobians_are_its_derivatives():
    _, _, keyframes, T_gps_world, fixes = _truth()
    lever = np.array([1.3, 0.2, -0.7])
    factor = fix_factor(3, fixes.positions[0] + [0.5, -0.2, 0.1], lever, gtsam.noiseModel.Isotropic.Sigma(3, 1.0))
    values = gtsam.Values()
    values.insert(X(3), gtsam.Pose3(keyframes[3]))
    values.insert(T_GPS_WORLD, gtsam.Pose3(T_gps_world))
    e0 = factor.unwhitenedError(values)
    jacobians = factor.linearize(values).jacobian()[0]
    step = 1e-6
    numeric = []
    for key in (X(3), T_GPS_WORLD):
        for d in range(6):
            delta = np.zeros(6)
            delta[d] = step
            moved = gtsam.Values(values)
            moved.update(key, values.atPose3(key).retract(delta))
            numeric.append((factor.unwhitenedError(moved) - e0) / step)
    assert np.allclose(jacobians, np.array(numeric).T, atol=1e-4), (jacobians, np.array(numeric).T)
    # fix 0, at 0.3 s, 0.3 s after keyframe 0: the antenna moved there by the exact motion
    T_keyframe_fix = np.linalg.inv(keyframes[0]) @ Trajectory(np.arange(0.0, 1.0, 0.01), RoadLoop().T_world_body(
        np.arange(0.0, 1.0, 0.01))).interpolated(np.array([0.3])).poses[0]
    exact = fix_factor(0, fixes.positions[0], T_keyframe_fix[:3, :3] @ LEVER + T_keyframe_fix[:3, 3],
                       gtsam.noiseModel.Isotropic.Sigma(3, 1.0))
    values.insert(X(0), gtsam.Pose3(keyframes[0]))
    assert np.linalg.norm(exact.unwhitenedError(values)) < 1e-6


def _solve(stop: bool):
    dense, stamps, keyframes, T_gps_world, fixes = _truth(stop)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(keyframes[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
    odometry = gtsam.noiseModel.Isotropic.Sigma(6, 0.01)
    for k in range(len(stamps) - 1):
        graph.add(gtsam.BetweenFactorPose3(X(k), X(k + 1), gtsam.Pose3(np.linalg.inv(keyframes[k]) @ keyframes[k + 1]),
                                           odometry))
    drifted = keyframes.copy()  # a start with 0.05 deg of yaw drift per keyframe
    for k in range(len(stamps)):
        drift = np.eye(4)
        drift[:3, :3] = Rotation.from_euler("z", 0.05 * k, degrees=True).as_matrix()
        drifted[k] = drift @ keyframes[k]
    made = gps_factors(stamps, list(range(len(stamps))), keyframes, drifted, dense, GpsLink(fixes, LEVER, 0.3))
    for factor in made.factors:
        graph.add(factor)
    values = gtsam.Values()
    for k, T in enumerate(drifted):
        values.insert(X(k), gtsam.Pose3(T))
    values.insert(T_GPS_WORLD, gtsam.Pose3(made.T_gps_world))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    found = result.atPose3(T_GPS_WORLD).matrix()
    positions = np.array([result.atPose3(X(k)).translation() for k in range(len(stamps))])
    return made, fixes, found, T_gps_world, positions, keyframes


def test_the_batch_with_gps_factors_recovers_the_gps_frame_from_a_drifted_start():
    made, fixes, found, T_gps_world, positions, keyframes = _solve(stop=False)
    assert len(made.factors) == len(fixes) and made.gated.size == 0
    assert np.linalg.norm(found[:3, 3] - T_gps_world[:3, 3]) < 1e-4
    assert Rotation.from_matrix(found[:3, :3] @ T_gps_world[:3, :3].T).magnitude() < 1e-6
    assert np.abs(positions - keyframes[:, :3, 3]).max() < 1e-4


def test_fixes_during_a_stop_are_placed_by_the_odometry_not_by_time():
    """Six fixes while the vehicle stands between two keyframes 6.5 s apart: carried there by
    the odometry they are consistent (none gated, the frame recovered); halfway in time they
    would lie metres along the road."""
    made, fixes, found, T_gps_world, positions, keyframes = _solve(stop=True)
    assert len(made.factors) == len(fixes) and made.gated.size == 0
    assert np.linalg.norm(found[:3, 3] - T_gps_world[:3, 3]) < 1e-4
    assert np.abs(positions - keyframes[:, :3, 3]).max() < 1e-4
