"""Optimise any g2o pose-graph file (3D SE3:QUAT, or 2D SE2) with gtsam."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import gtsam

from slam_app.errors import InputError
from slam_app.graph.io import graph_to_edges, values_to_poses, write_g2o

PRIOR_SIGMA = 1e-6


@dataclass(frozen=True)
class OptimizeResult:
    is3d: bool
    vertices: int
    factors: int
    initial_error: float
    final_error: float
    iterations: int
    seconds: float


def detect_dimension(path: Path) -> bool:
    """True for a 3D file (SE3 vertices / edges), False for SE2; InputError for neither."""
    with open(path) as handle:
        for line in handle:
            tag = line.split(maxsplit=1)[0] if line.strip() else ""
            if tag.startswith(("VERTEX_SE3", "EDGE_SE3")):
                return True
            if tag.startswith(("VERTEX_SE2", "EDGE_SE2")):
                return False
    raise InputError(path, "no VERTEX_SE3/EDGE_SE3 or VERTEX_SE2/EDGE_SE2 lines: not a g2o pose graph")


def load_g2o(path: str | Path) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, bool]:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "g2o file not found")
    is3d = detect_dimension(path)
    try:
        graph, initial = gtsam.readG2o(str(path), is3d)
    except RuntimeError as exc:
        raise InputError(path, f"gtsam could not read it: {exc}".splitlines()[0]) from None
    if initial.size() == 0:
        raise InputError(path, "no poses in the file")
    return graph, initial, is3d


def anchored(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, is3d: bool) -> gtsam.NonlinearFactorGraph:
    """A copy of ``graph`` with a prior (sigma 1e-6) on the lowest key at its initial value."""
    out = gtsam.NonlinearFactorGraph(graph)
    first = min(initial.keys())
    if is3d:
        out.add(gtsam.PriorFactorPose3(first, initial.atPose3(first), gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA)))
    else:
        out.add(gtsam.PriorFactorPose2(first, initial.atPose2(first), gtsam.noiseModel.Isotropic.Sigma(3, PRIOR_SIGMA)))
    return out


def optimize_g2o(path: str | Path, out: str | Path | None = None, method: str = "lm",
                 max_iterations: int = 100) -> OptimizeResult:
    """Read ``path``, anchor the first pose, optimise (lm | dogleg | gn), write ``out``."""
    graph, initial, is3d = load_g2o(path)
    problem = anchored(graph, initial, is3d)
    start = time.perf_counter()
    if method == "lm":
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        optimizer = gtsam.LevenbergMarquardtOptimizer(problem, initial, params)
    elif method == "dogleg":
        params = gtsam.DoglegParams()
        params.setMaxIterations(max_iterations)
        optimizer = gtsam.DoglegOptimizer(problem, initial, params)
    elif method == "gn":
        params = gtsam.GaussNewtonParams()
        params.setMaxIterations(max_iterations)
        optimizer = gtsam.GaussNewtonOptimizer(problem, initial, params)
    else:
        raise InputError(None, f"unknown method {method!r} (lm, dogleg, gn)")
    try:
        result = optimizer.optimize()
    except RuntimeError as exc:
        raise InputError(path, f"optimisation failed: {exc}".splitlines()[0]) from None
    seconds = time.perf_counter() - start
    if out is not None:
        if is3d:
            edges, _ = graph_to_edges(graph)
            write_g2o(out, values_to_poses(result), edges)
        else:
            gtsam.writeG2o(graph, result, str(out))
    return OptimizeResult(is3d, int(initial.size()), int(graph.size()), float(problem.error(initial)),
                          float(problem.error(result)), int(optimizer.iterations()), seconds)
