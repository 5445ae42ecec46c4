"""The odometry's self-check (``lidar/self_check.py``) and the last-scan measure it uses for
backends that report no matches (``lidar/last_scan.py``): exact geometry."""

import numpy as np
from scipy.spatial.transform import Rotation


def test_the_self_check_flags_collapsed_inliers_and_motion_jumps():
    from slam_app.lidar.self_check import Registered, SelfCheck, motion_jump

    step = np.eye(4)
    step[:3, 3] = [1.0, 0.0, 0.0]  # the predicted motion: 1 m forward
    small, large = np.eye(4), np.eye(4)
    small[:3, 3], large[:3, 3] = [0.05, 0.0, 0.0], [1.2, 0.0, 0.0]
    turned = np.eye(4)
    turned[:3, :3] = Rotation.from_euler("z", 3.0, degrees=True).as_matrix()
    assert not motion_jump(step, small, 1.0) and motion_jump(step, large, 1.0)
    assert motion_jump(step, turned, 1.0)  # 3 deg against a straight step (at least 2 deg)
    still_drift = np.eye(4)
    still_drift[:3, 3] = [0.0, 0.11, 0.0]
    assert motion_jump(np.eye(4), still_drift, 1.0)  # standing still: 0.1 m at least
    check = SelfCheck(inlier_drop=0.85, jump=1.0, starts=("no motion", "scan to scan"))
    assert check.why(0.6, 1.0, step, small) == ["first scans"]
    for share in (0.60, 0.62, 0.58):  # the first scans are checked whatever they look like
        check.run(Registered(step, share, 1.0), step, step, lambda T: Registered(T, 0.0, 1.0),
                  {"no motion": lambda: step, "scan to scan": lambda: step})
        check.commit()
    assert check.why(0.55, 1.0, step, small) == []  # within 85 % of the median 0.60
    assert check.why(0.45, 1.0, step, large) == ["inlier drop", "motion jump"]
    assert check.why(0.60, 0.1, step, small) == ["degenerate"]  # below 20 % of the recent 1.0
    # a collapsed registration: the other start with more inliers wins; a worse one does not;
    # a start the check does not use is never made
    def unused() -> np.ndarray:
        raise AssertionError("a start the check does not use was made")

    starts = {"no motion": lambda: np.eye(4), "scan to scan": lambda: large, "coarse voxel": unused}
    kept = check.run(Registered(step, 0.45, 1.0), step, step,
                     lambda T: Registered(T, 0.61 if T is large else 0.30, 1.0), starts)
    assert kept.T_world_lidar is large and kept.inlier_share == 0.61
    check.discard()  # the scan was not kept: nothing recorded
    assert check.summary()["checked"] == 3
    check.run(Registered(step, 0.45, 1.0), step, step, lambda T: Registered(T, 0.61, 1.0), starts)
    check.commit()
    assert check.summary() == {"checked": 4, "reasons": {"first scans": 3, "inlier drop": 1},
                               "kept": {"prediction": 3, "no motion": 1}}


def test_a_corridor_is_degenerate_along_its_axis():
    """Point-to-plane residuals on the walls, floor and ceiling of a corridor along x (normals
    along y and z only): the Hessian holds no translation along x, whatever the rotation
    terms; a box room holds every direction."""
    from slam_app.lidar.self_check import weakest_translation

    def hessian(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        J = np.concatenate([np.cross(points, normals), normals], axis=1)  # as LOAM's planes
        return J.T @ J

    rng = np.random.default_rng(5)
    x = rng.uniform(-20, 20, 400)
    walls = np.stack([x, np.where(np.arange(400) % 2, 2.0, -2.0), rng.uniform(-1, 1, 400)], axis=1)
    floor = np.stack([x, rng.uniform(-2, 2, 400), np.where(np.arange(400) % 2, 1.5, -1.5)], axis=1)
    corridor = np.vstack([walls, floor])
    normals = np.vstack([np.tile([0.0, 1.0, 0.0], (400, 1)), np.tile([0.0, 0.0, 1.0], (400, 1))])
    assert weakest_translation(hessian(corridor, normals), 800) < 1e-9
    end_wall = np.stack([np.full(200, 20.0), rng.uniform(-2, 2, 200), rng.uniform(-1.5, 1.5, 200)], axis=1)
    room = np.vstack([corridor, end_wall])
    room_normals = np.vstack([normals, np.tile([1.0, 0.0, 0.0], (200, 1))])
    assert weakest_translation(hessian(room, room_normals), 1000) > 0.05


def grid(x: np.ndarray, y: np.ndarray, plane: str, at: float) -> np.ndarray:
    """Points on a grid over two axes, the third fixed at ``at``."""
    u, v = (a.ravel() for a in np.meshgrid(x, y))
    w = np.full_like(u, at)
    return {"x": np.stack([w, u, v], 1), "y": np.stack([u, w, v], 1), "z": np.stack([u, v, w], 1)}[plane]


def test_the_last_scan_measures_inliers_and_the_worst_held_direction():
    """A scan of a corridor along x (walls at y = +-2, floor and ceiling, 0.5 m apart where they
    would meet), measured against itself: every point an inlier and no translation along x held;
    with an end wall, every direction held. Moved 1 m across the corridor, the walls leave the
    match distance, and so does the floor's strip beyond its far edge."""
    from slam_app.lidar.last_scan import LastScan

    along, across, up = np.arange(-20, 20, 0.25), np.arange(-1.5, 1.51, 0.25), np.arange(0.5, 2.51, 0.25)
    corridor = np.vstack([grid(along, up, "y", -2.0), grid(along, up, "y", 2.0),
                          grid(along, across, "z", 0.0), grid(along, across, "z", 3.0)])
    last = LastScan(corridor, np.eye(4))
    same = last.measure(corridor, np.eye(4), distance=0.3)
    assert same.inlier_share == 1.0 and abs(same.weakest) < 1e-12
    room = np.vstack([corridor, grid(across, up, "x", 20.0)])
    held = LastScan(room, np.eye(4)).measure(room, np.eye(4), distance=0.3)
    assert held.inlier_share == 1.0 and held.weakest > 1e-3
    moved = np.eye(4)
    moved[:3, 3] = [0.0, 1.0, 0.0]
    # floor and ceiling rows at y + 1 <= 1.75 lie within 0.25 m of them; every wall point is 0.5 m away
    inliers = 2 * len(along) * int(np.sum(across + 1.0 <= 1.75 + 1e-9))
    assert np.isclose(last.measure(corridor, moved, distance=0.3).inlier_share, inliers / len(corridor))


def test_each_backend_checks_from_its_own_starts_unless_the_config_names_them():
    """``lidar.self_check.starts`` unset: all four starts for LOAM and KISS-ICP, the two made from
    the last scan for GenZ-ICP; set, the same for every backend; a start listed twice is refused.
    A checkpoint's check keeps its history and takes this run's settings."""
    import pytest

    from slam_app.config import load_config
    from slam_app.errors import InputError
    from slam_app.lidar.genz import GenzOdometry
    from slam_app.lidar.kiss import KissOdometry
    from slam_app.lidar.loam.odometry import LoamOdometry
    from slam_app.lidar.self_check import ALL_STARTS, SCAN_STARTS, Registered, restored_self_check

    lidar = load_config().lidar
    assert KissOdometry(lidar).check.starts == ALL_STARTS == LoamOdometry(lidar).check.starts
    assert GenzOdometry(lidar).check.starts == SCAN_STARTS == ("no motion", "scan to scan")
    named = load_config(settings={"lidar.self_check.starts": ["coarse voxel", "no motion"]}).lidar
    for odometry in (KissOdometry(named), GenzOdometry(named), LoamOdometry(named)):
        assert odometry.check.starts == ("coarse voxel", "no motion")
    with pytest.raises(InputError, match="listed twice"):
        load_config(settings={"lidar.self_check.starts": ["no motion", "no motion"]})
    saved = KissOdometry(lidar).check
    saved.run(Registered(np.eye(4), 0.5, 1.0), np.eye(4), np.eye(4), lambda T: Registered(T, 0.1, 1.0),
              {name: (lambda: np.eye(4)) for name in ALL_STARTS})
    saved.commit()
    restored = restored_self_check(saved, KissOdometry(named).check)
    assert restored.starts == ("coarse voxel", "no motion") and list(restored.recent) == [0.5]
    assert restored_self_check(saved, None) is None
