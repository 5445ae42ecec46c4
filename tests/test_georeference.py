"""A mapped trajectory placed in the GPS frame from the fixes (exact math on the simulator's road)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam_app.graph.georeference import georeference
from slam_app.sim.world import RoadLoop
from slam_app.trajectory import Trajectory
from slam_app.types import GpsFixes


def test_a_known_transform_is_recovered_and_an_outlier_gated():
    road = RoadLoop()
    stamps = np.arange(0.0, 40.0, 0.1)
    trajectory = Trajectory(stamps, road.T_world_body(stamps))
    T_gps_world = np.eye(4)
    T_gps_world[:3, :3] = Rotation.from_euler("zyx", [63.0, 0.5, -0.3], degrees=True).as_matrix()
    T_gps_world[:3, 3] = [-6.8, -11.9, 0.04]
    lever = np.array([0.3, 0.0, 1.2])  # the antenna in the body frame
    fix_stamps = np.arange(0.45, 39.0, 1.0)
    poses = trajectory.interpolated(fix_stamps).poses
    antenna = poses[:, :3, :3] @ lever + poses[:, :3, 3]
    positions = antenna @ T_gps_world[:3, :3].T + T_gps_world[:3, 3]
    positions += np.random.default_rng(0).normal(scale=0.3, size=positions.shape)
    positions[20] += [0.0, 25.0, 0.0]
    found = georeference(trajectory, GpsFixes(fix_stamps, positions), lever, sigma_m=0.3)
    assert found.gated.tolist() == [20] and found.used.size == fix_stamps.size - 1
    assert np.linalg.norm(found.T_gps_world[:3, 3] - T_gps_world[:3, 3]) < 0.15
    angle = np.degrees(Rotation.from_matrix(found.T_gps_world[:3, :3] @ T_gps_world[:3, :3].T).magnitude())
    assert angle < 0.5  # 38 fixes of 0.3 m over a flat 140 x 80 m half loop
    assert 0.2 < found.summary()["residual_rms_m"] < 0.7  # the fixes' own noise, about 0.3 * sqrt(3)


def test_fixes_on_one_line_or_too_few_are_refused():
    stamps = np.arange(0.0, 10.0, 0.1)
    poses = np.tile(np.eye(4), (stamps.size, 1, 1))
    poses[:, 0, 3] = 10.0 * stamps
    trajectory = Trajectory(stamps, poses)
    fix_stamps = np.arange(0.5, 9.5, 1.0)
    line = np.column_stack([10.0 * fix_stamps, np.zeros((fix_stamps.size, 2))])
    with pytest.raises(ValueError, match="one line"):
        georeference(trajectory, GpsFixes(fix_stamps, line), np.zeros(3))
    with pytest.raises(ValueError, match="at least 3"):
        georeference(trajectory, GpsFixes(fix_stamps[:2], line[:2]), np.zeros(3))
