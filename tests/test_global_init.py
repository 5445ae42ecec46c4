"""Global initial guesses for pose-graph optimisation, on exact math: a synthetic graph whose
odometry chain drifts by 120 deg where LM from the chain stops in a local optimum and LM from the
chordal guess reaches the optimum that Shonan averaging certifies; fallbacks say why."""

import gtsam
import numpy as np
import pytest

from slam_app.graph.initialization import InitializationError, chordal, shonan
from slam_app.graph.optimize import anchored, optimize_graph

ROT_SIGMA, TRANS_SIGMA = 0.2, 0.1


def drifting_loops(n: int = 60, seed: int = 1) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, float]:
    """Two laps of a rising circle: noisy odometry (0.2 rad, 0.1 m) and a loop edge every 5th
    pose to the other lap; the guess is the odometry chain. Returns graph, guess and the chain's
    rotation drift at its end (deg)."""
    rng = np.random.default_rng(seed)
    truth = [gtsam.Pose3(gtsam.Rot3.Yaw(4 * np.pi * k / n),
                         gtsam.Point3(10 * np.cos(4 * np.pi * k / n), 10 * np.sin(4 * np.pi * k / n), 0.02 * k))
             for k in range(n)]
    sigmas = np.array([ROT_SIGMA] * 3 + [TRANS_SIGMA] * 3)
    noise = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
    graph = gtsam.NonlinearFactorGraph()
    measured = {}
    pairs = [(k, k + 1) for k in range(n - 1)] + [(k, k + n // 2) for k in range(0, n // 2, 5)]
    for a, b in pairs:
        measured[a, b] = truth[a].between(truth[b]).compose(gtsam.Pose3.Expmap(rng.normal(size=6) * sigmas))
        graph.add(gtsam.BetweenFactorPose3(a, b, measured[a, b], noise))
    guess = gtsam.Values()
    T = truth[0]
    guess.insert(0, T)
    for k in range(1, n):
        T = T.compose(measured[k - 1, k])
        guess.insert(k, T)
    drift = np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(guess.atPose3(n - 1).rotation().between(truth[-1].rotation()))))
    return graph, guess, float(drift)


def test_chordal_reaches_the_certified_optimum_where_the_odometry_guess_does_not():
    graph, guess, drift = drifting_loops()
    assert 110 < drift < 130  # the chain's rotation at its end is 120 deg off
    _, from_file = optimize_graph(graph, guess, True, initialization="file")
    _, from_chordal = optimize_graph(graph, guess, True, initialization="chordal")
    _, from_shonan = optimize_graph(graph, guess, True, initialization="shonan")
    assert from_shonan.certificate["certified"]
    # chordal + LM ends at the optimum Shonan certifies; LM from the chain stops far above it
    assert from_chordal.final_error == pytest.approx(from_shonan.final_error, rel=1e-6)
    assert from_file.final_error > 5 * from_chordal.final_error
    _, auto = optimize_graph(graph, guess, True)  # the default: chordal, since it starts lower
    assert auto.initialization == "chordal" and auto.final_error == pytest.approx(from_chordal.final_error)


def test_auto_keeps_a_better_given_guess():
    graph, guess, _ = drifting_loops()
    optimum, _ = optimize_graph(graph, guess, True, initialization="chordal")
    _, result = optimize_graph(graph, optimum, True)  # the optimum itself as the file's guess
    assert result.final_error <= anchored(graph, optimum, True).error(optimum) * (1 + 1e-9)


def test_a_disconnected_graph_falls_back_and_names_its_parts():
    graph, guess, _ = drifting_loops(n=20)
    guess.insert(100, gtsam.Pose3())
    guess.insert(101, gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(1, 0, 0)))
    graph.add(gtsam.BetweenFactorPose3(100, 101, gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(1, 0, 0)),
                                       gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
    with pytest.raises(InitializationError, match="2 disconnected parts .20 poses from key 0, 2 poses from key 100"):
        chordal(graph, guess, True)
    with pytest.raises(InitializationError, match="disconnected"):
        shonan(graph, guess)
    _, result = optimize_graph(graph, guess, True, initialization="chordal")
    assert result.initialization == "file" and "disconnected parts" in result.note


def test_shonan_takes_any_key_numbering():
    graph, guess, _ = drifting_loops(n=20)
    shifted_graph, shifted_guess = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for i in range(graph.size()):
        factor = graph.at(i)
        a, b = factor.keys()
        shifted_graph.add(gtsam.BetweenFactorPose3(a + 7, b + 7, factor.measured(), factor.noiseModel()))
    for key in guess.keys():
        shifted_guess.insert(key + 7, guess.atPose3(key))
    _, plain = optimize_graph(graph, guess, True, initialization="shonan")
    _, shifted = optimize_graph(shifted_graph, shifted_guess, True, initialization="shonan")
    assert shifted.initialization == "shonan" and shifted.certificate["certified"]
    assert shifted.final_error == pytest.approx(plain.final_error, rel=1e-9)


def _rotation_edges(graph: gtsam.NonlinearFactorGraph) -> list:
    """(i, j, R_ij, kappa) of every between factor: its rotation, and the isotropic weight Shonan
    takes (here 1 / ROT_SIGMA^2)."""
    edges = []
    for index in range(graph.size()):
        factor = graph.at(index)
        a, b = factor.keys()
        edges.append((a, b, factor.measured().rotation().matrix(), ROT_SIGMA ** -2))
    return edges


def test_our_certificate_agrees_with_gtsams_where_gtsams_eigensolver_works():
    """The certificate computed with scipy (used when gtsam's SparseMinimumEigenValue gives up,
    as on cubicle): at Shonan's certified rotations its smallest eigenvalue is gtsam's (both
    zero to solver precision), and at rotations moved off the optimum it is clearly negative."""
    from slam_app.graph.initialization import certificate_eigenvalues

    graph, guess, _ = drifting_loops()
    certified = shonan(graph, guess)
    assert certified.certificate["certified"]
    R = np.array([certified.values.atPose3(k).rotation().matrix() for k in sorted(certified.values.keys())])
    low, high = certificate_eigenvalues(_rotation_edges(graph), R)
    assert high > 100 and abs(low - certified.certificate["min_eigenvalue"]) < 1e-6 * high
    rng = np.random.default_rng(3)
    moved = np.array([gtsam.Rot3.Expmap(rng.normal(size=3) * 0.3).matrix() @ r for r in R])
    assert certificate_eigenvalues(_rotation_edges(graph), moved)[0] < -1.0
