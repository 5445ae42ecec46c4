"""`slam-app localize` and `slam-app merge` on real KITTI scans (kitti_hdl64_101 = KITTI 00
frames 0-100) and the real Livox loop (livox_avia_hku_loop), the localiser's exact geometry, and
the bad inputs they refuse."""

from __future__ import annotations

import json
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest

from slam_app.core.localizer import MapPoints, distance_past_path
from slam_app.core.merge import Session, consensus_alignment, moved_with_keyframes
from slam_app.datasets.derived import derive_scan_folder
from slam_app.errors import InputError
from slam_app.graph.pose_graph import Edge
from slam_app.lidar.field_of_view import field_of_view, sensor_mismatch
from slam_app.pipelines.localize import parse_initial_pose, read_map_run
from slam_app.pipelines.merge import read_sessions
from slam_app.trajectory import read_tum
from slam_app.viewer.app import RunViewer
from tests.helpers import run_cli


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]

# -- exact geometry (unit tier) ------------------------------------------------------------------


def test_distance_past_path_ends_and_sides() -> None:
    path = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    assert distance_past_path(path, np.array([1.0, 0.5, 0])) == pytest.approx((0.5, 0.0))
    assert distance_past_path(path, np.array([3.0, 0, 0])) == pytest.approx((1.0, 1.0))  # past the end
    assert distance_past_path(path, np.array([-0.25, 0, 0])) == pytest.approx((0.25, 0.25))  # before the start
    distance, past = distance_past_path(path, np.array([2.0, 3.0, 0]))  # beside the end, not past it
    assert distance == pytest.approx(3.0) and past == pytest.approx(0.0)
    standing = np.array([[0.0, 0, 0], [0, 0, 0], [1, 0, 0], [1, 0, 0]])  # zero-length steps at both ends
    assert distance_past_path(standing, np.array([1.5, 0, 0])) == pytest.approx((0.5, 0.5))
    assert distance_past_path(standing[:2], np.array([0.0, 2, 0])) == pytest.approx((2.0, 2.0))


def test_map_points_give_the_cut_mean_distance_and_the_inlier_share() -> None:
    grid = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), [0.0]), axis=-1).reshape(-1, 3)
    points = MapPoints(grid)
    up = np.eye(4)
    up[2, 3] = 0.1
    assert points.mean_distance(grid, up, 0.5) == pytest.approx(0.1) and points.inlier_share(grid, up, 0.5) == 1.0
    up[2, 3] = 0.7  # every point beyond the inlier distance: each counts as that distance
    assert points.mean_distance(grid, up, 0.5) == 0.5 and points.inlier_share(grid, up, 0.5) == 0.0
    points.extend(grid + [0.0, 0.0, 0.7])  # an extended map's points count as the map's
    assert points.mean_distance(grid, up, 0.5) == pytest.approx(0.0, abs=1e-12)
    assert points.inlier_share(grid, up, 0.5) == 1.0


def test_initial_pose_parsing() -> None:
    T = parse_initial_pose("1,2,3,90")
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    for bad in ("1,2,3", "a,b,c,d", "1,2,3,nan"):
        with pytest.raises(InputError, match="initial-pose"):
            parse_initial_pose(bad)


def test_field_of_view_tells_spinning_from_forward_looking() -> None:
    rng = np.random.default_rng(0)
    azimuth = rng.uniform(-np.pi, np.pi, 20000)
    elevation = rng.uniform(np.radians(-24), np.radians(2), 20000)
    spinning = 20 * np.column_stack([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation),
                                     np.sin(elevation)])
    forward = spinning[np.abs(azimuth) < np.radians(35)]
    a, b = field_of_view(spinning), field_of_view(forward)
    assert a.horizontal_deg == 360.0 and 65 <= b.horizontal_deg <= 75
    assert sensor_mismatch(a, field_of_view(spinning[::2])) is None  # half the points: the same sensor
    assert "azimuth" in sensor_mismatch(a, b)


def test_scans_move_with_their_keyframe() -> None:
    stamps = np.array([0.0, 0.5, 1.0, 1.5, 2.0])
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, 0, 3] = stamps
    keyframe_stamps = np.array([0.0, 1.0])
    before = poses[[0, 2]]
    after = before.copy()
    after[1, 1, 3] = 3.0  # keyframe 1 moved 3 m along y
    moved = moved_with_keyframes(stamps, poses, keyframe_stamps, before, after)
    np.testing.assert_allclose(moved[:2], poses[:2])
    np.testing.assert_allclose(moved[2:, 1, 3], 3.0)
    np.testing.assert_allclose(moved[:, 0, 3], stamps)


def test_the_alignment_most_places_agree_on_wins_over_a_false_one() -> None:
    T_a_b = np.eye(4)
    T_a_b[:3, 3] = [10.0, -2.0, 0.5]
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, 0, 3] = np.arange(4.0)
    a = Session(poses, [np.zeros((1, 3))] * 4, np.zeros((4, 2, 4)), np.arange(4.0), [])
    b = Session(poses, [np.zeros((1, 3))] * 4, np.zeros((4, 2, 4)), np.arange(4.0), [])
    edges = []
    for k in range(4):  # T_k_j = inv(T_a(k)) T_a_b T_b(j), the last one 5 m off
        T = np.linalg.inv(poses[k]) @ T_a_b @ poses[k]
        if k == 3:
            T[1, 3] += 5.0
        edges.append(Edge(k, 4 + k, "inter_session", T, np.eye(6), info={"fitness": 0.9}))
    found, support = consensus_alignment(a, b, edges, offset=4)
    np.testing.assert_allclose(found, T_a_b, atol=1e-12)
    assert support == 3


def test_the_live_localisation_view_shows_each_status() -> None:
    from slam_app.core.localizer import LocalizationStep, PriorMap, Status
    from slam_app.types import LidarScan
    from slam_app.viewer.live import LiveLocalizationViewer

    rng = np.random.default_rng(0)
    scan = rng.uniform(-10, 10, (500, 3))
    prior = PriorMap(np.eye(4)[None], [scan], np.zeros((1, 20, 60)), [np.zeros((1, 3))])
    viewer = LiveLocalizationViewer("127.0.0.1", _free_port(), prior, min_interval_s=0.0)
    try:
        for index, status in enumerate(Status):
            T = np.eye(4)
            T[0, 3] = index
            step = LocalizationStep(index, float(index), status, T, 0.9)
            viewer(step, LidarScan(index, float(index), scan))
            assert viewer.status.value == f"scan {index}: {status.value} (fitness 0.90)"
        viewer(LocalizationStep(3, 3.0, Status.lost, None, None, "searching"), LidarScan(3, 3.0, scan))
        assert viewer.status.value == "scan 3: lost (fitness -)"
    finally:
        viewer.stop()


# -- real data ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def runs(kitti_scans: Path, tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("localize")


@pytest.fixture(scope="module")
def map_0_70(kitti_scans: Path, runs: Path) -> Path:
    out = runs / "map_0_70"
    result = run_cli("map", kitti_scans, "--out", out, "--max-frames", 71)
    assert result.returncode == 0, result.stderr
    return out


@pytest.fixture(scope="module")
def scans_30_100_half(kitti_scans: Path, runs: Path) -> Path:
    """KITTI scans 30-100 with half of each scan's points dropped (seeded)."""
    return derive_scan_folder(kitti_scans, runs / "scans_30_100_half", range(30, 101), drop_fraction=0.5, seed=7)


@pytest.fixture(scope="module")
def map_85_100(kitti_scans: Path, runs: Path) -> Path:
    out = runs / "map_85_100"
    result = run_cli("map", kitti_scans, "--out", out, "--start", 85)
    assert result.returncode == 0, result.stderr
    return out


def _localization(out: Path) -> tuple[list[dict], dict]:
    return json.loads((out / "localization.json").read_text())["scans"], json.loads((out / "metrics.json").read_text())


def _rmse_against(run: Path, out: Path, first_stamp: float, last_stamp: float) -> float:
    """Position RMSE of the localised poses against the map run's own poses of the same scans
    (same stamps), in the map's frame, no alignment."""
    mapped, localised = read_tum(run / "trajectory_tum.txt"), read_tum(out / "trajectory_tum.txt")
    by_stamp = {round(s, 6): T for s, T in zip(mapped.stamps, mapped.poses)}
    errors = [np.linalg.norm(T[:3, 3] - by_stamp[round(s, 6)][:3, 3]) for s, T in zip(localised.stamps, localised.poses)
              if first_stamp <= s <= last_stamp]
    assert errors
    return float(np.sqrt(np.mean(np.square(errors))))


def test_localize_from_the_identity_guess(map_0_70: Path, scans_30_100_half: Path, runs: Path) -> None:
    """Scans 30-70 in the map within 0.05 m of the mapping run's own poses (the identity guess
    does not register 25 m away, so the map is searched); 71-100 reported outside the map."""
    out = runs / "loc_identity"
    result = run_cli("localize", map_0_70, scans_30_100_half, "--out", out)
    assert result.returncode == 0, result.stderr
    scans, metrics = _localization(out)
    status = [s["status"] for s in scans]
    assert status[:41] == ["localised"] * 41, status[:41]
    assert status[41:] == ["outside map"] * 30
    stamps = np.loadtxt(scans_30_100_half / "times.txt")
    assert _rmse_against(map_0_70, out, stamps[0], stamps[40]) <= 0.05
    assert metrics["localization"]["first_localised_scan"] == 0
    assert len(read_tum(out / "trajectory_tum.txt").stamps) == 71
    viewer = RunViewer(out, "127.0.0.1", _free_port())
    try:  # a localisation run is shown on its map run's map
        assert viewer.mapped.path == map_0_70.resolve() and "trajectory: optimised" in viewer.layers
    finally:
        viewer.stop()


def test_localize_global_from_scan_50(map_0_70: Path, scans_30_100_half: Path, runs: Path) -> None:
    out = runs / "loc_global"
    result = run_cli("localize", map_0_70, scans_30_100_half, "--out", out, "--global", "--start", 20,
                     "--max-frames", 21)
    assert result.returncode == 0, result.stderr
    scans, metrics = _localization(out)
    assert metrics["localization"]["scans_until_localised"] <= 5
    assert all(s["status"] == "localised" for s in scans[metrics["localization"]["scans_until_localised"] - 1:])
    stamps = np.loadtxt(scans_30_100_half / "times.txt")
    assert _rmse_against(map_0_70, out, stamps[20], stamps[40]) <= 0.05


def test_localize_livox_every_second_scan_from_150_global(livox_run: Path, shared_data: Path,
                                                          tmp_path: Path) -> None:
    """The issue's Livox check: the whole loop mapped, every 2nd scan from 150 with half of
    its points dropped (seeded), found with --global and tracked hand-held: within 0.10 m RMSE
    of the mapping run's own poses, in the map's frame."""
    scans = shared_data / "livox_avia_hku_loop"
    half = derive_scan_folder(scans, tmp_path / "half", range(150, 314, 2), drop_fraction=0.5, seed=7,
                              poses_file="optimized_poses.txt")
    out = tmp_path / "loc"
    result = run_cli("localize", livox_run, half, "--out", out, "--global")
    assert result.returncode == 0, result.stderr
    scans_out, metrics = _localization(out)
    assert metrics["localization"]["scans_until_localised"] <= 5
    assert sum(s["status"] == "localised" for s in scans_out) >= 0.95 * len(scans_out)
    stamps = np.loadtxt(half / "times.txt")
    # 0.10 m is the bound; 0.050 m measured, 0.099 m without the local search (bench)
    assert _rmse_against(livox_run, out, stamps[0], stamps[-1]) <= 0.07


def test_localize_extend_maps_the_new_part(map_0_70: Path, scans_30_100_half: Path, kitti_run: Path,
                                           runs: Path) -> None:
    """With --extend the scans past the map are mapped (keyframes, map.ply) and the whole
    trajectory's ATE is within 1.2x that of the default run over all 101 scans (the map
    run's odometry carries the scans past the map)."""
    out = runs / "loc_extend"
    result = run_cli("localize", map_0_70, scans_30_100_half, "--out", out, "--extend")
    assert result.returncode == 0, result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    single = json.loads((kitti_run / "metrics.json").read_text())["evaluation"]["ate"]["rmse"]
    assert metrics["evaluation"]["ate"]["rmse"] <= 1.2 * single
    assert metrics["frames"]["keyframes"] > 5 and (out / "map.ply").is_file()
    index = json.loads((out / "keyframes" / "index.json").read_text())["keyframes"]
    assert len(index) == metrics["frames"]["keyframes"]


def test_a_recording_that_never_enters_the_map_stays_lost(kitti_scans: Path, map_85_100: Path, runs: Path) -> None:
    """Map scans 85-100, localise scans 0-5 (about 70 m before the map begins): every scan
    lost, no pose written, exit 0."""
    out = runs / "loc_never"
    result = run_cli("localize", map_85_100, kitti_scans, "--out", out, "--global", "--max-frames", 6)
    assert result.returncode == 0, result.stderr
    scans, metrics = _localization(out)
    assert [s["status"] for s in scans] == ["lost"] * 6 and not any(s["has_pose"] for s in scans)
    assert (out / "trajectory_tum.txt").read_text() == ""
    assert metrics["localization"]["first_localised_scan"] is None


def test_localize_refuses_unusable_map_runs(map_0_70: Path, kitti_scans: Path, shared_data: Path,
                                            runs: Path) -> None:
    incomplete = runs / "incomplete"
    shutil.copytree(map_0_70, incomplete)
    (incomplete / "INCOMPLETE").write_text("")
    old = runs / "old_format"
    shutil.copytree(map_0_70, old)
    metrics = json.loads((old / "metrics.json").read_text())
    metrics.pop("run_format")
    (old / "metrics.json").write_text(json.dumps(metrics))
    for map_run, message in ((incomplete, "not complete"), (old, "run format"), (runs / "missing", "not a directory")):
        with pytest.raises(InputError, match=message):
            read_map_run(map_run)
    # through the command line: a recording of another kind of sensor, one line and exit 2
    out = runs / "refused_sensor"
    result = run_cli("localize", map_0_70, shared_data / "livox_avia_hku_loop", "--out", out)
    assert result.returncode == 2 and "another kind of sensor" in result.stderr, result.stderr
    assert "Traceback" not in result.stderr and json.loads((out / "metrics.json").read_text())["status"] == "failed"


def test_merge_two_sessions(kitti_scans: Path, kitti_run: Path, map_0_70: Path, map_85_100: Path,
                            runs: Path) -> None:
    """Scans 0-70 and 40-100 mapped as two sessions, each from its own origin (the bench merges
    0-60 and 40-100): the merge finds inter-session edges in the overlap, each one true, keeps
    the first session's frame, and its ATE is within 1.2x that of the single run."""
    a, b, out = map_0_70, runs / "session_b", runs / "merged"
    assert run_cli("map", kitti_scans, "--out", b, "--start", 40).returncode == 0
    result = run_cli("merge", a, b, "--out", out)
    assert result.returncode == 0, result.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    single = json.loads((kitti_run / "metrics.json").read_text())["evaluation"]["ate"]["rmse"]
    assert metrics["evaluation"]["ate"]["rmse"] <= 1.2 * single
    graph = json.loads((out / "graph.json").read_text())
    stamps = {n["id"]: n["stamp"] for n in graph["nodes"]}
    inter = [e for e in graph["edges"] if e["kind"] == "inter_session" and e["accepted"]]
    times = np.loadtxt(kitti_scans / "times.txt")
    assert sum(times[40] <= stamps[e["to"]] <= times[70] for e in inter) >= 5
    reference = read_tum(a / "groundtruth_tum.txt")
    at = {round(s, 6): T for s, T in zip(reference.stamps, reference.poses)}
    for edge in inter:  # each one true: the relative pose of its two scans in the reference
        T_ref = np.linalg.inv(at[round(stamps[edge["from"]], 6)]) @ at[round(stamps[edge["to"]], 6)]
        assert np.linalg.norm(T_ref[:3, 3] - np.asarray(edge["T_from_to"])[:3, 3]) < 0.3, edge["details"]
    assert {n["session"] for n in graph["nodes"]} == {"a", "b"}
    first_a = json.loads((a / "keyframes" / "index.json").read_text())["keyframes"][0]["T_world_lidar"]
    np.testing.assert_allclose(graph["nodes"][0]["T_world_node"], first_a, atol=1e-3)
    index = json.loads((out / "keyframes" / "index.json").read_text())["keyframes"]
    assert [e["session"] for e in index].count("b") == metrics["frames"]["keyframes_b"]
    viewer = RunViewer(out, "127.0.0.1", _free_port())
    try:  # the viewer shows both sessions in two colours
        assert {"trajectory: session a", "trajectory: session b", "graph: inter_session"} <= set(viewer.layers)
        assert "session" in viewer.map_colors
    finally:
        viewer.stop()
    # the merged run is a map run of its own
    assert len(read_map_run(out).prior.scans) == len(index)
    # bad input: the same run twice; sessions with no place in common (one line, exit 2)
    with pytest.raises(InputError, match="same run"):
        read_sessions(a, a)
    apart = run_cli("merge", map_85_100, a, "--out", runs / "merged_apart")
    assert apart.returncode == 2 and "share no place" in apart.stderr, apart.stderr
