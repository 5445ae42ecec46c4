"""Loop closure on real data: descriptors, verification, and what the pose graph does with
true, missing and false loops."""

import json

import laspy
import numpy as np
import pytest

from slam_app.config import DatasetConfig
from slam_app.datasets import open_dataset
from slam_app.evaluation import ate
from slam_app.graph.pose_graph import Edge, PoseGraph
from slam_app.loop.descriptors import ScanContextParams, scan_context, scan_context_distance, shift_to_yaw
from slam_app.loop.search import yaw_transform
from slam_app.loop.verify import VerifyParams, verify_loop
from slam_app.session import load_run
from slam_app.trajectory import Trajectory, read_tum


@pytest.fixture(scope="module")
def kitti_scan(kitti_scans):
    las = laspy.read(kitti_scans / "scans" / "000030.laz")
    return np.c_[las.x, las.y, las.z]


@pytest.mark.parametrize("yaw_deg", [30.0, -95.0, 180.0])
def test_scan_context_recovers_yaw_of_a_rotated_real_scan(kitti_scan, yaw_deg):
    params = ScanContextParams()
    old = scan_context(kitti_scan, params)
    R_new_old = yaw_transform(np.radians(yaw_deg))
    new_points = kitti_scan @ R_new_old[:3, :3].T  # the same place seen from a turned sensor
    distance, shift = scan_context_distance(scan_context(new_points, params), old)
    assert distance < 0.1
    sector = 360.0 / params.sectors
    error = (np.degrees(shift_to_yaw(shift, params.sectors)) - yaw_deg + 180) % 360 - 180
    assert abs(error) <= sector


def test_verification_recovers_a_known_offset_and_rejects_a_wrong_place(kitti_scans, kitti_scan):
    T_true = yaw_transform(np.radians(12.0))
    T_true[:3, 3] = [1.5, -0.8, 0.1]
    source = (kitti_scan - T_true[:3, 3]) @ T_true[:3, :3]  # = inv(T_true) applied
    result = verify_loop(source, kitti_scan, np.eye(4), VerifyParams())
    assert result.accepted
    np.testing.assert_allclose(result.T_target_source[:3, 3], T_true[:3, 3], atol=0.02)
    las = laspy.read(kitti_scans / "scans" / "000095.laz")  # 60 m further down the road
    other = verify_loop(np.c_[las.x, las.y, las.z], kitti_scan, np.eye(4), VerifyParams())
    assert not other.accepted


def test_kitti_no_revisit_no_loop_and_graph_keeps_odometry(kitti_run):
    metrics = json.loads((kitti_run / "metrics.json").read_text())
    assert metrics["loops"]["accepted"] == 0
    assert metrics["graph"]["edges"] == {"odometry": metrics["frames"]["keyframes"] - 1}
    optimized = read_tum(kitti_run / "trajectory_tum.txt")
    odometry = read_tum(kitti_run / "trajectory_odometry_tum.txt")
    assert np.abs(optimized.positions - odometry.positions).max() < 0.01
    graph = json.loads((kitti_run / "graph.json").read_text())
    assert len(graph["nodes"]) == metrics["frames"]["keyframes"]
    assert {e["kind"] for e in graph["edges"] if e["accepted"]} == {"odometry"}
    info = np.array(graph["edges"][0]["information_rot_trans"])
    assert not np.allclose(info, np.eye(6)) and np.all(np.linalg.eigvalsh(info) > 0)
    assert (kitti_run / "graph.g2o").read_text().count("EDGE_SE3:QUAT") == len(graph["nodes"]) - 1


def _rebuilt_graph(run_path) -> tuple[PoseGraph, list[dict]]:
    """A mapped run's final pose graph rebuilt from its outputs: the keyframes at their odometry
    poses and graph.json's accepted pose edges (odometry, loops), as the run's last step had it."""
    keyframes = load_run(run_path).keyframes
    graph = PoseGraph()
    for keyframe in keyframes:
        graph.add_node(keyframe["id"], keyframe["stamp"], np.array(keyframe["T_world_lidar_odometry"]))
    for e in json.loads((run_path / "graph.json").read_text())["edges"]:
        if e["accepted"] and e["kind"] in ("odometry", "loop"):
            graph.add_edge(Edge(e["from"], e["to"], e["kind"], np.array(e["T_from_to"]),
                                np.array(e["information_rot_trans"]), e["robust_kernel"], e["robust_param"] or 1.0))
    return graph, keyframes


def test_false_loop_does_not_bend_the_livox_map(livox_run, shared_data):
    """The real Livox loop's final graph optimised again (the batch GNC step every run ends
    with), as is and with a false loop 5 m off injected between keyframe 10 and the middle one."""
    reference = open_dataset(shared_data / "livox_avia_hku_loop",
                             DatasetConfig(gt_path=str(shared_data / "livox_avia_hku_loop" / "optimized_poses.txt")))
    reference = reference.ground_truth

    def keyframe_ate(graph: PoseGraph, keyframes: list[dict]) -> float:
        poses = graph.optimize_batch()
        stamps = np.array([k["stamp"] for k in keyframes])
        trajectory = Trajectory(stamps, np.stack([poses[k["id"]] for k in keyframes]))
        return ate(trajectory, reference, max_diff=0.05).stats.rmse

    plain_graph, keyframes = _rebuilt_graph(livox_run)
    assert any(e.kind == "loop" for e in plain_graph.edges)  # the run closed true loops
    plain = keyframe_ate(plain_graph, keyframes)
    graph, _ = _rebuilt_graph(livox_run)
    a, b = keyframes[10], keyframes[len(keyframes) // 2]
    T = np.linalg.inv(np.array(a["T_world_lidar_odometry"])) @ np.array(b["T_world_lidar_odometry"])
    T[:3, 3] += [5.0, 0.0, 0.0]
    false_loop = Edge(a["id"], b["id"], "loop", T, np.diag([1e4] * 3 + [1e3] * 3), robust="cauchy")
    graph.add_edge(false_loop)
    injected = keyframe_ate(graph, keyframes)
    assert injected <= 1.1 * plain, (injected, plain)
    assert false_loop in graph.rejected and false_loop.info["rejected_by"] == "gnc"
    assert all(e.kind != "loop" or e.accepted for e in graph.edges)


def test_livox_loop_counts_are_recorded(livox_run):
    metrics = json.loads((livox_run / "metrics.json").read_text())
    loops = metrics["loops"]
    assert loops["candidates"] == loops["verified"] == loops["accepted"] + loops["rejected"]
    assert "evaluation_odometry" in metrics and "evaluation" in metrics


def test_livox_loops_join_start_and_end_and_agree_with_the_reference(livox_run, shared_data):
    """Issue 3 on the real Livox loop: a loop joins the last 15 % of the run to its first 15 %;
    every accepted loop's relative pose is within 0.5 m / 2 deg of the reference's (a FAST-LIO2 +
    SC-PGO estimate, decimetre-level); the loops do not make the ATE worse than odometry only.
    (They improved it while the odometry drifted; with LOAM's self-check the odometry alone is
    within a few centimetres of 0.15 m, the reference's own accuracy, and loops move it by 1 %.)"""
    from scipy.spatial.transform import Rotation

    reference = open_dataset(shared_data / "livox_avia_hku_loop",
                             DatasetConfig(gt_path=str(shared_data / "livox_avia_hku_loop" / "optimized_poses.txt")))
    reference = reference.ground_truth
    graph = json.loads((livox_run / "graph.json").read_text())
    stamps = {n["id"]: n["stamp"] for n in graph["nodes"]}
    t0, t1 = min(stamps.values()), max(stamps.values())

    def reference_pose(stamp):
        index = int(np.argmin(np.abs(reference.stamps - stamp)))
        assert abs(reference.stamps[index] - stamp) < 1e-6
        return reference.poses[index]

    loops = [e for e in graph["edges"] if e["kind"] == "loop" and e["accepted"]]
    assert loops
    start_to_end = 0
    for edge in loops:
        i, j = edge["from"], edge["to"]
        T_ref = np.linalg.inv(reference_pose(stamps[i])) @ reference_pose(stamps[j])
        error = np.linalg.inv(T_ref) @ np.array(edge["T_from_to"])
        assert np.linalg.norm(error[:3, 3]) <= 0.5, (i, j)
        assert np.degrees(Rotation.from_matrix(error[:3, :3]).magnitude()) <= 2.0, (i, j)
        fractions = sorted(((stamps[i] - t0) / (t1 - t0), (stamps[j] - t0) / (t1 - t0)))
        start_to_end += fractions[0] <= 0.15 and fractions[1] >= 0.85
    assert start_to_end >= 1
    metrics = json.loads((livox_run / "metrics.json").read_text())
    assert metrics["evaluation"]["ate"]["rmse"] <= 1.05 * metrics["evaluation_odometry"]["ate"]["rmse"]
