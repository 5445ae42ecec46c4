"""IMU and VIO factors as relative-pose edges, so that they can be written into the shared pose
graph files (graph.json / graph.g2o, kinds ``imu`` and ``vio``) beside lidar odometry and loops.

Both are summaries, not the factors themselves: a pose-graph file has no velocities, biases or
landmarks. Edges follow ``Edge``'s conventions: ``T_i_j`` is pose j in pose i's frame, and the
information is 6x6, rotation first, in the right (body-frame) tangent of ``T_i_j``.
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from slam_app.graph.pose_graph import Edge


def _symmetric_inverse(covariance: np.ndarray) -> np.ndarray:
    information = np.linalg.inv(0.5 * (covariance + covariance.T))
    return 0.5 * (information + information.T)


def imu_edge(i: int, j: int, pim: gtsam.PreintegratedCombinedMeasurements, state_i: gtsam.NavState,
             bias_i: gtsam.imuBias.ConstantBias, velocity_bias_covariance: np.ndarray | None = None) -> Edge:
    """The relative pose the preintegrated IMU predicts from state i (pose, velocity, bias) to
    j. Its covariance is the preintegration noise (``preintMeasCov``'s rotation and position
    blocks; gtsam's preintegrated position is in body frame i, the edge's translation tangent in
    frame j, hence the ``R_ij^T``) plus, when ``velocity_bias_covariance`` (9x9: world velocity,
    accel bias, gyro bias) is given, what the uncertainty of v_i and the bias does to the
    prediction (numerical Jacobian). Gravity is taken as known."""
    predicted = pim.predict(state_i, bias_i)
    T_i_j = np.linalg.inv(state_i.pose().matrix()) @ predicted.pose().matrix()
    A = np.eye(6)
    A[3:, 3:] = T_i_j[:3, :3].T
    covariance = A @ np.asarray(pim.preintMeasCov())[:6, :6] @ A.T
    if velocity_bias_covariance is not None:
        T_j_i = gtsam.Pose3(np.linalg.inv(T_i_j))
        J = np.zeros((6, 9))
        step = 1e-6
        for k in range(9):
            velocity = state_i.velocity() + (step * np.eye(3)[k] if k < 3 else 0.0)
            bias_vector = bias_i.vector() + (step * np.eye(6)[k - 3] if k >= 3 else 0.0)
            moved = pim.predict(gtsam.NavState(state_i.pose(), velocity),
                                gtsam.imuBias.ConstantBias(bias_vector[:3], bias_vector[3:]))
            T_moved = np.linalg.inv(state_i.pose().matrix()) @ moved.pose().matrix()
            J[:, k] = gtsam.Pose3.Logmap(T_j_i.compose(gtsam.Pose3(T_moved))) / step
        covariance = covariance + J @ velocity_bias_covariance @ J.T
    information = _symmetric_inverse(covariance)
    return Edge(i, j, "imu", T_i_j, information, info={"dt_s": float(pim.deltaTij())})


def imu_edges(steps: list[tuple[int, int, gtsam.PreintegratedCombinedMeasurements]], values: gtsam.Values,
              velocity_bias_covariances: dict[int, np.ndarray]) -> list[Edge]:
    """``imu_edge`` per IMU step (i, j, preintegrated measurement), from the X / V / B estimates in
    ``values``; a step without an entry in ``velocity_bias_covariances`` gets the preintegration
    noise alone."""
    return [imu_edge(i, j, pim, gtsam.NavState(values.atPose3(X(i)), values.atVector(V(i))),
                     values.atConstantBias(B(i)), velocity_bias_covariances.get(i))
            for i, j, pim in steps]


def joint_covariance(marginals: gtsam.Marginals, key_a: int, key_b: int) -> np.ndarray:
    """The joint marginal covariance of two variables as one matrix (a's block first)."""
    joint = marginals.jointMarginalCovariance(gtsam.KeyVector([key_a, key_b]))
    return np.block([[joint.at(key_a, key_a), joint.at(key_a, key_b)],
                     [joint.at(key_b, key_a), joint.at(key_b, key_b)]])


def velocity_bias_covariances(marginals: gtsam.Marginals, keyframes: list[int]) -> dict[int, np.ndarray]:
    """9x9 joint covariance of (V(k), B(k)) per keyframe k, as ``imu_edge`` takes it."""
    return {k: joint_covariance(marginals, V(k), B(k)) for k in keyframes}


def relative_pose_covariance(T_i: np.ndarray, T_j: np.ndarray, joint: np.ndarray) -> np.ndarray:
    """Covariance of ``T_i^-1 T_j`` from the 12x12 joint covariance of (T_i, T_j) in gtsam's
    right tangents: to first order ``xi_ij = -Ad(T_ij^-1) xi_i + xi_j``."""
    T_i_j = gtsam.Pose3(np.linalg.inv(T_i) @ T_j)
    A = np.hstack([-T_i_j.inverse().AdjointMap(), np.eye(6)])
    return A @ joint @ A.T


def marginal_edges(marginals: gtsam.Marginals, values: gtsam.Values, pairs: list[tuple[int, int]],
                   kind: str) -> list[Edge]:
    """One edge per keyframe pair (i, j): the estimate's relative pose with the information of
    its joint marginal (what the whole smoother, vision and IMU, knows about that motion)."""
    edges = []
    for i, j in pairs:
        covariance = joint_covariance(marginals, X(i), X(j))
        T_i, T_j = values.atPose3(X(i)).matrix(), values.atPose3(X(j)).matrix()
        information = _symmetric_inverse(relative_pose_covariance(T_i, T_j, covariance))
        edges.append(Edge(i, j, kind, np.linalg.inv(T_i) @ T_j, information))
    return edges
