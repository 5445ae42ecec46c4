"""Pose-graph optimisation and g2o I/O on the SE-Sync benchmark graphs, and the graph's
robustness to a false loop."""

import pickle

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, X

from slam_app.graph.io import graph_to_edges, info_g2o_to_gtsam, info_gtsam_to_g2o, values_to_poses, write_g2o
from slam_app.graph.optimize import PRIOR_SIGMA, load_g2o, optimize_g2o
from slam_app.graph.pose_graph import Edge, PoseGraph
from tests.helpers import run_cli

GRAPHS = ["tinyGrid3D", "smallGrid3D", "parking-garage", "sphere2500"]


def _direct_gtsam_lm(path):
    """Independent reference: gtsam's own reader, a prior on node 0, default LM."""
    graph, initial = gtsam.readG2o(str(path), True)
    first = min(initial.keys())
    graph.add(gtsam.PriorFactorPose3(first, initial.atPose3(first), gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA)))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    return graph.error(result)


@pytest.mark.parametrize("name", GRAPHS)
def test_optimize_matches_direct_gtsam(shared_data, tmp_path, name):
    path = shared_data / "pose_graphs" / f"{name}.g2o"
    result = optimize_g2o(path, tmp_path / "out.g2o")
    reference = _direct_gtsam_lm(path)
    assert abs(result.final_error - reference) / reference < 1e-6
    assert result.final_error < result.initial_error


def test_optimize_cli_and_published_optimum(shared_data, tmp_path):
    out = tmp_path / "garage_opt.g2o"
    result = run_cli("optimize", shared_data / "pose_graphs" / "parking-garage.g2o", "--out", out)
    assert result.returncode == 0, result.stderr
    graph, optimum, _ = load_g2o(out)
    # the data README's regression value for gtsam LM on this file: 0.6342
    original, _ = gtsam.readG2o(str(shared_data / "pose_graphs" / "parking-garage.g2o"), True)
    assert original.error(optimum) == pytest.approx(0.6342, abs=1e-3)


def test_optimize_2d_kitti(shared_data, tmp_path):
    result = optimize_g2o(shared_data / "pose_graphs" / "kitti_00.g2o", tmp_path / "k.g2o")
    assert not result.is3d and result.vertices == 4541 and result.factors == 4677
    assert result.final_error == pytest.approx(49.16, abs=0.01)


@pytest.mark.parametrize("name", GRAPHS)
def test_g2o_round_trip(shared_data, tmp_path, name):
    graph, initial = gtsam.readG2o(str(shared_data / "pose_graphs" / f"{name}.g2o"), True)
    edges, skipped = graph_to_edges(graph)
    assert not skipped
    write_g2o(tmp_path / "rt.g2o", values_to_poses(initial), edges)
    graph2, initial2 = gtsam.readG2o(str(tmp_path / "rt.g2o"), True)
    assert initial2.size() == initial.size() and graph2.size() == graph.size()
    for key in initial.keys():
        np.testing.assert_allclose(initial2.atPose3(key).matrix(), initial.atPose3(key).matrix(), atol=1e-9)
    edges2, _ = graph_to_edges(graph2)
    for a, b in zip(edges, edges2):
        assert (a.i, a.j) == (b.i, b.j)
        np.testing.assert_allclose(b.T_i_j, a.T_i_j, atol=1e-9)
        np.testing.assert_allclose(b.information, a.information, rtol=1e-9, atol=1e-9)


def test_information_order_conversion():
    info = np.diag([1.0, 2.0, 3.0, 10.0, 20.0, 30.0])  # rotation first
    info[0, 3] = info[3, 0] = 0.5
    g2o = info_gtsam_to_g2o(info)
    np.testing.assert_array_equal(np.diag(g2o), [10.0, 20.0, 30.0, 1.0, 2.0, 3.0])
    assert g2o[3, 0] == 0.5
    np.testing.assert_array_equal(info_g2o_to_gtsam(g2o), info)


def _chain_graph(n: int = 20, **options) -> tuple[PoseGraph, list[np.ndarray]]:
    """A square-ish loop with exact odometry; node 0 and node n-1 coincide (``options``: the
    PoseGraph's)."""
    truth = []
    for k in range(n):
        T = np.eye(4)
        angle = 2 * np.pi * k / (n - 1)
        T[:3, 3] = [10 * np.cos(angle), 10 * np.sin(angle), 0.0]
        c, s = np.cos(angle + np.pi / 2), np.sin(angle + np.pi / 2)
        T[:2, :2] = [[c, -s], [s, c]]
        truth.append(T)
    graph = PoseGraph(**options)
    info = np.diag([1e4] * 3 + [1e2] * 3)
    for k, T in enumerate(truth):
        if k == 0:
            graph.add_node(0, 0.0, T)
        else:
            rel = np.linalg.inv(truth[k - 1]) @ T
            drift = np.eye(4)  # odometry error per step: 5 cm and 0.5 deg of yaw
            drift[0, 3] = 0.05
            c, s = np.cos(np.radians(0.5)), np.sin(np.radians(0.5))
            drift[:2, :2] = [[c, -s], [s, c]]
            graph.add_node(k, float(k), graph.predict(rel @ drift, k - 1))
            graph.add_edge(Edge(k - 1, k, "odometry", rel @ drift, info))
        graph.update()
    return graph, truth


def test_true_loop_corrects_drift_and_false_loop_is_downweighted():
    graph, truth = _chain_graph()
    n = len(truth)
    before = np.linalg.norm(graph.estimate()[n - 1][:3, 3] - truth[n - 1][:3, 3])
    graph.add_edge(Edge(0, n - 1, "loop", np.linalg.inv(truth[0]) @ truth[n - 1], np.diag([1e4] * 3 + [1e3] * 3),
                        robust="cauchy"))
    graph.update()
    after = np.linalg.norm(graph.optimize_batch()[n - 1][:3, 3] - truth[n - 1][:3, 3])
    assert before > 0.5 and after < 0.2 * before
    good = graph.estimate()
    wrong = np.linalg.inv(truth[5]) @ truth[14]
    wrong[:3, 3] += [5.0, 0.0, 0.0]  # 5 m off
    graph.add_edge(Edge(5, 14, "loop", wrong, np.diag([1e4] * 3 + [1e3] * 3), robust="cauchy"))
    graph.update()
    with_false = graph.optimize_batch()
    shift = max(np.linalg.norm(with_false[k][:3, 3] - good[k][:3, 3]) for k in range(n))
    assert shift < 0.1


def test_single_reads_after_an_update_are_the_solvers_estimate():
    """``pose`` after an update reads iSAM2 itself (the whole estimate is read only when asked),
    a node added since gives its prediction, and the full read agrees with both."""
    graph, truth = _chain_graph()
    n = len(truth)
    graph.add_edge(Edge(0, n - 1, "loop", np.linalg.inv(truth[0]) @ truth[n - 1], np.diag([1e4] * 3 + [1e3] * 3)))
    graph.update()
    single = {k: graph.pose(k).copy() for k in (0, n // 2, n - 1)}
    prediction = graph.predict(np.eye(4), n - 1)
    graph.add_node(n, float(n), prediction)
    np.testing.assert_array_equal(graph.pose(n), prediction)
    full = graph.estimate()
    for k, T in single.items():
        np.testing.assert_array_equal(full[k], T)
    np.testing.assert_array_equal(full[n], prediction)
    assert np.linalg.norm(single[n - 1][:3, 3] - truth[n - 1][:3, 3]) < 1.0  # the loop pulled it in


def _add_tight_bias_walk(graph: PoseGraph, n: int) -> None:
    """Bias variables on every node, their random walk as tight as an IMU's over a keyframe."""
    bias = gtsam.imuBias.ConstantBias()
    graph.add_factor("imu_prior", gtsam.PriorFactorConstantBias(B(0), bias, gtsam.noiseModel.Isotropic.Sigma(6, 1.0)),
                     {B(0): bias})
    walk = gtsam.noiseModel.Isotropic.Sigma(6, 1e-5)
    for k in range(1, n):
        graph.add_factor("imu", gtsam.BetweenFactorConstantBias(B(k - 1), B(k), bias, walk), {B(k): bias})
    graph.update()


def test_an_update_cholesky_calls_indeterminate_goes_on_with_qr_and_keeps_the_loop():
    """A bias walk of sigma 1e-5 against a prior of 1 is indeterminate to iSAM2's Cholesky, not
    to its QR: the graph goes on with QR, its loop kept, to the estimate of a graph that used QR
    from the start; a checkpoint's rebuilt solver (the recorded calls) is that solver."""
    graphs = []
    for isam_qr in (False, True):
        graph, truth = _chain_graph(isam_qr=isam_qr)
        n = len(truth)
        graph.add_edge(Edge(0, n - 1, "loop", np.linalg.inv(truth[0]) @ truth[n - 1], np.diag([1e4] * 3 + [1e3] * 3)))
        graph.update()
        _add_tight_bias_walk(graph, n)
        graphs.append(graph)
    switched, qr = graphs
    assert (switched.isam_switched_to_qr, qr.isam_switched_to_qr) == (n, None)
    assert len(switched.failures) == 1 and not qr.failures
    assert switched.failures[0].startswith("iSAM2 update failed: Indeterminate linear system")
    assert switched.failures[0].endswith("(Cholesky; QR from here on)")
    assert [e.kind for e in switched.edges].count("loop") == 1
    for k in range(n):
        np.testing.assert_allclose(switched.pose(k), qr.pose(k), atol=1e-9)
    restored = pickle.loads(pickle.dumps(switched))
    assert restored.isam.params().getFactorization() == "QR"
    solved = switched.isam.calculateEstimate()
    rebuilt = restored.isam.calculateEstimate()  # the solver itself, not the pickled estimate
    for k in range(n):
        np.testing.assert_array_equal(rebuilt.atPose3(X(k)).matrix(), solved.atPose3(X(k)).matrix())


def test_a_rebuild_cholesky_calls_indeterminate_goes_on_with_qr_and_drops_only_the_bad_loop():
    """A loop to a node that does not exist fails the update; the rebuild without it meets the
    tight bias walk that came in the same update: QR from there, the true loop kept."""
    graph, truth = _chain_graph()
    n = len(truth)
    graph.add_edge(Edge(0, n - 1, "loop", np.linalg.inv(truth[0]) @ truth[n - 1], np.diag([1e4] * 3 + [1e3] * 3)))
    graph.add_edge(Edge(0, 99, "loop", np.eye(4), np.eye(6)))  # node 99 does not exist
    _add_tight_bias_walk(graph, n)
    assert graph.isam_switched_to_qr == n
    assert [(e.i, e.j) for e in graph.edges if e.kind == "loop"] == [(0, n - 1)]
    assert [(e.i, e.j) for e in graph.rejected] == [(0, 99)]
    assert np.linalg.norm(graph.estimate()[n - 1][:3, 3] - truth[n - 1][:3, 3]) < 1.0


def test_a_batch_cholesky_would_stop_short_on_a_tight_bias_walk_ends_at_the_optimum():
    """The same bias walk stops a Cholesky LM short of the optimum (graph error 6.88649 against
    6.88476, without failing): a batch whose GNC runs with Cholesky ends with a QR LM pass and
    reaches the optimum of a batch that used QR throughout, and of the graph without the walk."""
    errors, poses = [], []
    for qr, walk in ((False, True), (True, True), (False, False)):
        graph, truth = _chain_graph(isam_qr=True, qr=qr)
        n = len(truth)
        graph.add_edge(Edge(0, n - 1, "loop", np.linalg.inv(truth[0]) @ truth[n - 1], np.diag([1e4] * 3 + [1e3] * 3)))
        graph.update()
        if walk:
            _add_tight_bias_walk(graph, n)
        poses.append(graph.optimize_batch())
        errors.append(graph.error())
        assert not graph.failures and [e.kind for e in graph.edges].count("loop") == 1
        if walk and not qr:  # the Cholesky LM stopped short on the walk (it raised its damping): QR went on
            assert [step["step"] for step in graph.batch_steps] == ["gnc", "lm_cholesky", "lm_qr"]
            assert graph.batch_steps[1]["converged"] is False
    np.testing.assert_allclose(errors[0], errors[1:], rtol=1e-9)
    for k in range(n):
        np.testing.assert_allclose(poses[0][k], poses[1][k], atol=1e-9)


def test_a_batch_whose_cholesky_lm_converged_leaves_the_qr_pass_out():
    """With extra factors the Cholesky LM is followed by a QR LM only where it stopped short: on
    a loose bias walk it converges (damping lowered), no QR pass runs, and the estimate is a
    QR-throughout batch's."""
    poses = []
    for qr in (False, True):
        graph, truth = _chain_graph(isam_qr=True, qr=qr)
        n = len(truth)
        graph.add_edge(Edge(0, n - 1, "loop", np.linalg.inv(truth[0]) @ truth[n - 1], np.diag([1e4] * 3 + [1e3] * 3)))
        bias, prior, walk = gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Isotropic.Sigma(6, 1.0), \
            gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
        graph.add_factor("imu_prior", gtsam.PriorFactorConstantBias(B(0), bias, prior), {B(0): bias})
        for k in range(1, n):
            graph.add_factor("imu", gtsam.BetweenFactorConstantBias(B(k - 1), B(k), bias, walk), {B(k): bias})
        graph.update()
        poses.append(graph.optimize_batch())
        assert not graph.failures
        assert [step["step"] for step in graph.batch_steps] == (["gnc", "lm_qr"] if qr else ["gnc", "lm_cholesky"])
        assert qr or graph.batch_steps[1]["converged"] is True
    for k in range(n):
        np.testing.assert_allclose(poses[0][k], poses[1][k], atol=1e-6)


def test_solver_failure_drops_the_offending_loop():
    graph, _ = _chain_graph(6)
    graph.add_edge(Edge(0, 99, "loop", np.eye(4), np.eye(6), robust="cauchy"))  # node 99 does not exist
    graph.update()
    assert graph.failures and not any(e.kind == "loop" for e in graph.edges)
    assert graph.isam_switched_to_qr is None  # not an indeterminate system: Cholesky goes on
    assert len(graph.estimate()) == 6
    assert np.isfinite(graph.error())


def test_a_batch_retried_after_a_failure_logs_each_attempt():
    """A loop to a node the batch does not have fails the first attempt; the retry without it is
    logged as attempt 2 and reported under its own name, so a caller's per-step figures do not
    mix the attempts."""
    graph, _ = _chain_graph(6)
    graph.add_edge(Edge(0, 99, "loop", np.eye(4), np.eye(6)))  # not in iSAM2 yet: the batch meets it first
    done: list[str] = []
    graph.optimize_batch(step_done=done.append)
    assert done == ["lm_cholesky_attempt2"]
    failed, solved = graph.batch_steps
    assert failed["failed"].startswith("batch optimisation failed") and (failed["batch"], failed["attempt"]) == (1, 1)
    assert (solved["step"], solved["batch"], solved["attempt"]) == ("lm_cholesky", 1, 2)
    graph.optimize_batch(step_done=done.append)  # a second batch (as with GPS factors) counts on
    assert done[-1] == "lm_cholesky" and graph.batch_steps[-1]["batch"] == 2


def test_key_naming():
    assert gtsam.Symbol(X(7)).index() == 7
