"""Initial guesses for a pose-graph optimisation that do not depend on the guess already there:
chordal rotation averaging then translations (gtsam's ``InitializePose3`` / ``lago``), and
Shonan averaging (``ShonanAveraging3``), whose rotations come with a certificate of global
optimality for the rotation-averaging problem. LM from either reaches the global optimum of
graphs where LM from the file's (odometry) guess stops in a local one.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import gtsam
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import spsolve

log = logging.getLogger(__name__)


class InitializationError(ValueError):
    """A guess could not be made; the message says which part of the graph and why."""


@dataclass(frozen=True, eq=False)
class InitialGuess:
    """``values``: poses for every key; ``method``: what made them; ``certificate`` (Shonan):
    ``certified``, ``min_eigenvalue``, ``rank``."""

    values: gtsam.Values
    method: str
    certificate: dict = field(default_factory=dict)


def between_factors(graph: gtsam.NonlinearFactorGraph, is3d: bool) -> list:
    kind = gtsam.BetweenFactorPose3 if is3d else gtsam.BetweenFactorPose2
    return [graph.at(i) for i in range(graph.size()) if isinstance(graph.at(i), kind)]


def check_connected(graph: gtsam.NonlinearFactorGraph, keys: list[int], is3d: bool) -> None:
    """Raise InitializationError naming the parts when the edges do not join every pose."""
    index = {key: n for n, key in enumerate(keys)}
    rows, cols = [], []
    for factor in between_factors(graph, is3d):
        a, b = factor.keys()
        if a in index and b in index:
            rows.append(index[a])
            cols.append(index[b])
    adjacency = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(keys), len(keys)))
    count, labels = connected_components(adjacency, directed=False)
    if count > 1:
        sizes = np.bincount(labels)
        order = np.argsort(-sizes)
        parts = ", ".join(f"{sizes[c]} poses from key {keys[int(np.flatnonzero(labels == c)[0])]}"
                          for c in order[:4])
        raise InitializationError(f"the graph has {count} disconnected parts ({parts}"
                                  f"{', ...' if count > 4 else ''}): a global initialisation needs one")


def chordal(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, is3d: bool) -> InitialGuess:
    """Chordal relaxation of the rotations, then the translations that fit them (3D:
    ``InitializePose3``; 2D: ``lago``). The anchor (the lowest key) keeps its file pose."""
    keys = sorted(initial.keys())
    check_connected(graph, keys, is3d)
    anchor = keys[0]
    problem = _with_anchor(graph, initial, anchor, is3d)
    if not is3d:
        try:
            guess = gtsam.lago.initialize(problem)
        except RuntimeError as exc:
            raise InitializationError(f"chordal initialisation (lago) failed: {_first_line(exc)}") from None
        return InitialGuess(_moved_to_anchor(guess, initial, keys, anchor, is3d), "chordal")
    try:
        guess = gtsam.InitializePose3.initialize(problem)
        return InitialGuess(_moved_to_anchor(guess, initial, keys, anchor, is3d), "chordal")
    except RuntimeError as exc:
        # its pose step (one Gauss-Newton iteration on full poses) can be indeterminate where the
        # rotations are not: keep the chordal rotations, solve the translations linearly
        note = f"InitializePose3's pose step failed ({_first_line(exc)}); translations from a linear solve"
        log.info("%s", note)
    try:
        orientations = gtsam.InitializePose3.initializeOrientations(problem)
    except RuntimeError as exc:
        raise InitializationError(f"chordal rotation averaging failed: {_first_line(exc)}") from None
    R = {key: orientations.atRot3(key).matrix() for key in keys}
    values = _poses(graph, initial, keys, R)
    return InitialGuess(values, "chordal", {"note": note})


def _first_line(exc: Exception) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return " ".join(lines[:2]) if lines else type(exc).__name__


def _poses(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, keys: list[int],
           R: dict[int, np.ndarray]) -> gtsam.Values:
    """Poses from world rotations (gauge: the anchor keeps its file rotation) and the
    translations that fit them."""
    R_fix = initial.atPose3(keys[0]).rotation().matrix() @ R[keys[0]].T
    R = {key: R_fix @ value for key, value in R.items()}
    translations = _translations(between_factors(graph, True), R, keys, initial.atPose3(keys[0]).translation())
    if not all(np.isfinite(t).all() for t in translations.values()):
        raise InitializationError("the translations are not determined by the edges (a singular linear system)")
    values = gtsam.Values()
    for key in keys:
        values.insert(key, gtsam.Pose3(gtsam.Rot3(R[key]), translations[key]))
    return values


def shonan(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, max_rank: int = 10,
           optimality_threshold: float = -1e-4) -> InitialGuess:
    """Shonan averaging of the rotations (3D only), started from the chordal rotations (no
    random start: runs are deterministic): certified globally optimal for rotation averaging
    when the minimum eigenvalue of the certificate matrix is >= the threshold; then the
    translations by weighted linear least squares given those rotations. Shonan takes isotropic
    rotation noise: each edge's is the mean of its rotation information's diagonal, as SE-Sync's
    kappa (the certificate is for that problem; the optimisation after it uses the full one)."""
    keys = sorted(initial.keys())
    check_connected(graph, keys, True)
    factors = between_factors(graph, True)
    params = gtsam.ShonanAveragingParameters3(gtsam.LevenbergMarquardtParams.CeresDefaults())
    params.setOptimalityThreshold(optimality_threshold)
    index = {key: n for n, key in enumerate(keys)}  # Shonan wants keys 0..N-1
    edges = []  # (i, j, R_ij, kappa)
    try:
        measurements = []
        for factor in factors:
            kappa = float(np.trace(_information(factor)[:3, :3])) / 3.0
            a, b = factor.keys()
            rotation = factor.measured().rotation()
            edges.append((index[a], index[b], rotation.matrix(), kappa))
            measurements.append(gtsam.BinaryMeasurementRot3(index[a], index[b], rotation,
                                                            gtsam.noiseModel.Isotropic.Sigma(3, kappa ** -0.5)))
        averaging = gtsam.ShonanAveraging3(measurements, params)
        orientations = gtsam.InitializePose3.initializeOrientations(_with_anchor(graph, initial, keys[0], True))
        start = gtsam.Values()
        for key in keys:
            start.insert(index[key], orientations.atRot3(key))
    except (RuntimeError, ValueError) as exc:
        raise InitializationError(f"Shonan averaging failed: {_first_line(exc)}") from None
    certificate = {"threshold": optimality_threshold}
    try:
        rotations, min_eigenvalue = averaging.run(start, 3, max_rank)
        certificate.update(certified=bool(min_eigenvalue >= optimality_threshold), min_eigenvalue=float(min_eigenvalue))
    except ValueError as exc:
        raise InitializationError(f"Shonan averaging failed: {_first_line(exc)}") from None
    except RuntimeError as exc:
        if "MinimumEigenValue" not in str(exc):
            raise InitializationError(f"Shonan averaging failed: {_first_line(exc)}") from None
        # gtsam's eigenvalue solver gave up (cubicle): optimise at rank 3 and check the
        # certificate with scipy's Lanczos instead
        lifted = gtsam.Values()
        for n in range(len(keys)):
            lifted.insert(n, gtsam.SOn.FromMatrix(start.atRot3(n).matrix()))
        try:
            rotations = averaging.roundSolution(averaging.tryOptimizingAt(3, lifted))
        except RuntimeError as exc2:
            raise InitializationError(f"Shonan averaging failed: {_first_line(exc2)}") from None
        R = np.array([rotations.atRot3(n).matrix() for n in range(len(keys))])
        try:
            low, high = certificate_eigenvalues(edges, R)
        except (RuntimeError, ValueError) as exc3:  # ARPACK did not converge
            raise InitializationError(f"Shonan's certificate could not be computed: {_first_line(exc3)}") from None
        tolerance = abs(optimality_threshold) + CERTIFICATE_RELATIVE_TOL * high
        certificate.update(certified=bool(low >= -tolerance), min_eigenvalue=low, max_eigenvalue=high,
                           tolerance=tolerance, eigensolver="scipy (gtsam's SparseMinimumEigenValue failed)")
    values = _poses(graph, initial, keys, {key: rotations.atRot3(index[key]).matrix() for key in keys})
    return InitialGuess(values, "shonan", certificate)


CERTIFICATE_RELATIVE_TOL = 1e-9  # scipy eigsh's relative tolerance: the certificate's eigenvalues are known to it


def certificate_eigenvalues(edges: list[tuple[int, int, np.ndarray, float]], R: np.ndarray) -> tuple[float, float]:
    """The smallest and largest eigenvalue of the rotation-averaging certificate ``S = Q - Lambda``
    at the rotations ``R`` (N, 3, 3), for the cost ``sum kappa ||R_i R_ij - R_j||^2`` over
    ``edges`` (i, j, R_ij, kappa): ``Q`` the connection Laplacian, ``Lambda`` the symmetric
    block diagonal of ``Q Y^T Y`` (``Y`` the rotations side by side). ``R`` is a global optimum
    when ``S`` is positive semidefinite (Rosen et al., SE-Sync). The smallest comes from the
    largest of ``lambda_max I - S``, both by Lanczos (scipy's eigsh)."""
    from scipy.sparse.linalg import eigsh

    n = len(R)
    rows, cols, blocks = [], [], []
    degree = np.zeros(n)
    r3 = np.arange(3)
    for i, j, R_ij, kappa in edges:
        for a, b, block in ((i, j, -kappa * R_ij), (j, i, -kappa * R_ij.T)):
            rows.append(np.repeat(3 * a + r3, 3))
            cols.append(np.tile(3 * b + r3, 3))
            blocks.append(block.ravel())
        degree[i] += kappa
        degree[j] += kappa
    for i in range(n):
        rows.append(np.repeat(3 * i + r3, 3))
        cols.append(np.tile(3 * i + r3, 3))
        blocks.append((degree[i] * np.eye(3)).ravel())
    Q = sp.csr_matrix((np.concatenate(blocks), (np.concatenate(rows), np.concatenate(cols))), shape=(3 * n, 3 * n))
    QYt = (Q @ np.hstack(R).T).reshape(n, 3, 3)  # (Q Y^T)_i
    Lambda = np.einsum("nij,njk->nik", QYt, R)
    Lambda = 0.5 * (Lambda + np.transpose(Lambda, (0, 2, 1)))
    S = Q - sp.block_diag(list(Lambda), format="csr")
    v0 = np.ones(3 * n) / np.sqrt(3 * n)  # a fixed start vector: the same eigenvalues every run
    high = float(eigsh(S, k=1, which="LA", return_eigenvectors=False, tol=CERTIFICATE_RELATIVE_TOL, v0=v0)[0])
    shifted = high * sp.identity(3 * n, format="csr") - S
    top = float(eigsh(shifted, k=1, which="LA", return_eigenvectors=False, tol=CERTIFICATE_RELATIVE_TOL,
                      maxiter=50 * 3 * n, v0=v0)[0])
    return high - top, high


def _translations(factors: list, R: dict[int, np.ndarray], keys: list[int], anchor_t: np.ndarray) -> dict:
    """``t_j - t_i = R_i t_ij`` for every edge, weighted by its translation information rotated
    into the world, the anchor's translation fixed: one sparse linear solve."""
    index = {key: n for n, key in enumerate(keys)}
    ends = np.array([[index[k] for k in factor.keys()] for factor in factors])
    rot_a = np.stack([R[keys[i]] for i in ends[:, 0]])
    t_ab = np.stack([factor.measured().translation() for factor in factors])
    info = np.stack([_information(factor)[3:, 3:] for factor in factors])
    W = rot_a @ info @ rot_a.transpose(0, 2, 1)  # world-frame translation information per edge
    d = np.einsum("eij,ej->ei", rot_a, t_ab)  # t_b - t_a in the world
    a, b = ends[:, 0], ends[:, 1]
    r3 = np.arange(3)

    def block(row_nodes, col_nodes, values):
        rows = (3 * row_nodes[:, None, None] + r3[None, :, None]).repeat(3, axis=2)
        cols = (3 * col_nodes[:, None, None] + r3[None, None, :]).repeat(3, axis=1)
        return rows.ravel(), cols.ravel(), values.ravel()

    parts = [block(b, b, W), block(a, a, W), block(b, a, -W), block(a, b, -W)]
    rows, cols, vals = (np.concatenate(x) for x in zip(*parts))
    n = 3 * len(keys)
    H = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    g = np.zeros(n)
    Wd = np.einsum("eij,ej->ei", W, d)
    np.add.at(g, (3 * b[:, None] + r3).ravel(), Wd.ravel())
    np.add.at(g, (3 * a[:, None] + r3).ravel(), -Wd.ravel())
    free = np.arange(3, n)  # the anchor (keys[0]) is the first three unknowns
    t = np.empty(n)
    t[:3] = anchor_t
    t[3:] = spsolve(H[free][:, free].tocsc(), g[free] - H[free][:, :3] @ anchor_t)
    return {key: t[3 * index[key]:3 * index[key] + 3] for key in keys}


def _information(factor) -> np.ndarray:
    model = factor.noiseModel()
    R = model.R()  # square-root information
    return R.T @ R


def _with_anchor(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, anchor: int,
                 is3d: bool) -> gtsam.NonlinearFactorGraph:
    """The between factors and a prior on the anchor at its file pose (both initialisers need one).
    2D: lago takes diagonal noise only, so each edge gets the diagonal of its information (the
    guess only; the optimisation uses the full information)."""
    out = gtsam.NonlinearFactorGraph()
    for factor in between_factors(graph, is3d):
        if not is3d:
            sigmas = 1.0 / np.sqrt(np.diag(_information(factor)))
            noise = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
            factor = gtsam.BetweenFactorPose2(*factor.keys(), factor.measured(), noise)
        out.add(factor)
    if is3d:
        out.add(gtsam.PriorFactorPose3(anchor, initial.atPose3(anchor), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    else:
        out.add(gtsam.PriorFactorPose2(anchor, initial.atPose2(anchor), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    return out


def _moved_to_anchor(guess: gtsam.Values, initial: gtsam.Values, keys: list[int], anchor: int,
                     is3d: bool) -> gtsam.Values:
    """The guess with the gauge of the file: the anchor at its file pose."""
    values = gtsam.Values()
    if is3d:
        fix = initial.atPose3(anchor).compose(guess.atPose3(anchor).inverse())
        for key in keys:
            values.insert(key, fix.compose(guess.atPose3(key)))
    else:
        fix = initial.atPose2(anchor).compose(guess.atPose2(anchor).inverse())
        for key in keys:
            values.insert(key, fix.compose(guess.atPose2(key)))
    return values
