import numpy as np
from scipy.spatial.transform import Rotation

from slam_app.trajectory import Trajectory, format_kitti, format_tum, read_trajectory


def _random_trajectory(n: int = 20, seed: int = 0) -> Trajectory:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(scale=100.0, size=(n, 3))
    return Trajectory(1.6e9 + np.cumsum(rng.uniform(0.05, 0.15, n)), poses)


def test_tum_round_trip_keeps_full_precision(tmp_path):
    trajectory = _random_trajectory()
    path = tmp_path / "t.txt"
    path.write_text(format_tum(trajectory))
    back = read_trajectory(path)
    np.testing.assert_array_equal(back.stamps, trajectory.stamps)
    np.testing.assert_allclose(back.poses, trajectory.poses, atol=1e-12)


def test_kitti_round_trip_is_exact(tmp_path):
    trajectory = _random_trajectory()
    path = tmp_path / "k.txt"
    path.write_text(format_kitti(trajectory))
    back = read_trajectory(path, stamps=trajectory.stamps)
    np.testing.assert_array_equal(back.poses, trajectory.poses)


def test_transformed_changes_frames():
    trajectory = _random_trajectory(5)
    T = _random_trajectory(1, seed=3).poses[0]
    moved = trajectory.transformed(np.linalg.inv(T), T).transformed(T, np.linalg.inv(T))
    np.testing.assert_allclose(moved.poses, trajectory.poses, atol=1e-9)
