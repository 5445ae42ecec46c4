"""Optimise any g2o pose-graph file (3D SE3:QUAT, or 2D SE2) with gtsam, from the file's
guess or a global one (``graph/initialization.py``)."""

from __future__ import annotations

import logging
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import gtsam

from slam_app.errors import InputError
from slam_app.graph.g2o_check import check_g2o
from slam_app.graph.initialization import InitializationError, chordal, shonan
from slam_app.graph.io import graph_to_edges, values_to_poses, write_g2o

log = logging.getLogger(__name__)

PRIOR_SIGMA = 1e-6


@dataclass(frozen=True)
class OptimizeResult:
    """``initial_error``: of the file's guess; ``start_error``: of the guess the optimiser
    started from (``initialization`` says which); ``note``: why a global guess was not used;
    ``certificate``: Shonan's (certified, min_eigenvalue); ``seconds``: guess and optimiser."""

    is3d: bool
    vertices: int
    factors: int
    initial_error: float
    final_error: float
    iterations: int
    seconds: float
    initialization: str = "file"
    start_error: float = float("nan")
    note: str = ""
    certificate: dict | None = None


def load_g2o(path: str | Path, information: str = "full") -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, bool]:
    """The whole file or an InputError: checked line by line first (``check_g2o``, which also
    reads the information as ``information`` says), then read by gtsam, whose factor and pose
    counts must match the check's."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "g2o file not found")
    summary = check_g2o(path, information)
    if summary.cross_terms_dropped:
        log.warning(
            "%s: %d of %d edges had translation-rotation terms in their information; read without them "
            "(--information blocks)", path, summary.cross_terms_dropped, summary.edges)
    with tempfile.TemporaryDirectory() as tmp:  # gtsam reads the pose lines alone (see G2oSummary)
        clean = Path(tmp) / "graph.g2o"
        clean.write_text("\n".join(summary.pose_lines) + "\n")
        try:
            graph, initial = gtsam.readG2o(str(clean), summary.is3d)
        except RuntimeError as exc:
            raise InputError(path, f"gtsam could not read it: {exc}".splitlines()[0]) from None
    if initial.size() == 0:
        raise InputError(path, "no poses in the file")
    if graph.size() != summary.edges or initial.size() < summary.vertices:
        raise InputError(path, f"gtsam read {graph.size()} of {summary.edges} edges and {initial.size()} of "
                               f"{summary.vertices} poses: refusing a partial graph")
    return graph, initial, summary.is3d


def anchored(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, is3d: bool) -> gtsam.NonlinearFactorGraph:
    """A copy of ``graph`` with a prior (sigma 1e-6) on the lowest key at its initial value."""
    out = gtsam.NonlinearFactorGraph(graph)
    first = min(initial.keys())
    if is3d:
        out.add(gtsam.PriorFactorPose3(first, initial.atPose3(first), gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA)))
    else:
        out.add(gtsam.PriorFactorPose2(first, initial.atPose2(first), gtsam.noiseModel.Isotropic.Sigma(3, PRIOR_SIGMA)))
    return out


RELATIVE_ERROR_TOL = 1e-9  # gtsam's default 1e-5 stops LM a few 1e-6 (relative) above the optimum


def _optimizer(problem: gtsam.NonlinearFactorGraph, initial: gtsam.Values, method: str, max_iterations: int):
    kinds = {"lm": (gtsam.LevenbergMarquardtParams, gtsam.LevenbergMarquardtOptimizer),
             "dogleg": (gtsam.DoglegParams, gtsam.DoglegOptimizer),
             "gn": (gtsam.GaussNewtonParams, gtsam.GaussNewtonOptimizer)}
    if method not in kinds:
        raise InputError(None, f"unknown method {method!r} (lm, dogleg, gn)")
    params_type, optimizer_type = kinds[method]
    params = params_type()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(RELATIVE_ERROR_TOL)
    return optimizer_type(problem, initial, params)


def optimize_graph(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, is3d: bool, method: str = "lm",
                   max_iterations: int = 100, initialization: str = "auto",
                   source: Path | None = None) -> tuple[gtsam.Values, OptimizeResult]:
    """Anchor the first pose, make the starting guess ``initialization`` asks for, optimise.

    ``auto``: the chordal guess, optimised; then the given guess too when it starts below the
    error that optimisation ended at (from there it can only end lower), and the lower end is
    kept. So the result is never above the given guess's own error, and a given guess far
    from the optimum (an odometry chain) costs no second optimisation. A global guess that
    cannot be made (disconnected graph, a failed solve) falls back to the given guess, and
    ``note`` says why."""
    problem = anchored(graph, initial, is3d)
    start = time.perf_counter()
    initial_error = float(problem.error(initial))
    global_guess = None  # (method, guess, its error)
    note, certificate = "", None
    if initialization in ("auto", "chordal", "shonan"):
        try:
            if initialization == "shonan":
                if not is3d:
                    raise InitializationError("Shonan averaging is built for 3D graphs here; 2D uses chordal")
                guess = shonan(graph, initial)
                certificate = guess.certificate
            else:
                guess = chordal(graph, initial, is3d)
            global_guess = (guess.method, guess.values, float(problem.error(guess.values)))
        except InitializationError as exc:
            note = f"{exc}; started from the file's guess"
            log.warning("%s: %s", source or "graph", note)
    def optimised(name: str, guess: gtsam.Values, guess_error: float) -> tuple:
        optimizer = _optimizer(problem, guess, method, max_iterations)
        try:
            values = optimizer.optimize()
        except RuntimeError as exc:
            raise InputError(source, f"optimisation failed: {exc}".splitlines()[0]) from None
        return name, float(problem.error(values)), values, int(optimizer.iterations()), guess_error

    best = optimised(*global_guess) if global_guess else optimised("file", initial, initial_error)
    if initialization == "auto" and best[0] != "file" and initial_error < best[1]:
        from_file = optimised("file", initial, initial_error)
        best = from_file if from_file[1] < best[1] else best
    name, final_error, values, iterations, start_error = best
    result = OptimizeResult(is3d, int(initial.size()), int(graph.size()), initial_error, final_error, iterations,
                            time.perf_counter() - start, name, start_error, note, certificate)
    return values, result


def optimize_g2o(path: str | Path, out: str | Path | None = None, method: str = "lm",
                 max_iterations: int = 100, initialization: str = "auto", information: str = "full") -> OptimizeResult:
    """Read ``path`` (its information as ``information`` says: ``full`` or ``blocks``), anchor
    the first pose, optimise (lm | dogleg | gn) from the guess ``initialization`` asks for (see
    ``optimize_graph``), write ``out``."""
    graph, initial, is3d = load_g2o(path, information)
    values, result = optimize_graph(graph, initial, is3d, method, max_iterations, initialization, Path(path))
    if out is not None:
        if is3d:
            edges, _ = graph_to_edges(graph)
            write_g2o(out, values_to_poses(values), edges)
        else:
            gtsam.writeG2o(graph, values, str(out))
    return result
