"""One full-smoothing factor graph over every keyframe of a run (no marginalisation).

Updated incrementally with iSAM2 while mapping; a batch Levenberg-Marquardt pass at the end.
Poses are 4x4 arrays at the boundary, ``gtsam.Pose3`` inside. Information matrices are in
gtsam order (rotation, translation). Nodes use the key ``X(id)``; other factor kinds (IMU,
VIO) add their own keys to the same graph.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from slam_app.graph.initialization import InitializationError, chordal, shonan

log = logging.getLogger(__name__)

EDGE_KINDS = ("odometry", "loop", "imu", "vio", "camera", "inter_session")
#: Edge kinds that may be wrong (place recognition): GNC decides them, a solver failure drops them.
UNCERTAIN_KINDS = ("loop", "inter_session")
INDETERMINATE = "Indeterminate linear system"  # in the message of the error gtsam raises for one


@dataclass
class Edge:
    """A relative-pose measurement ``T_i_j`` between nodes i and j (pose of j in i's frame)."""

    i: int
    j: int
    kind: str
    T_i_j: np.ndarray
    information: np.ndarray  # 6x6, rotation first
    robust: str | None = None  # "cauchy" | "dcs" | None
    robust_param: float = 1.0
    accepted: bool = True
    info: dict = field(default_factory=dict)


def noise_model(edge: Edge) -> gtsam.noiseModel.Base:
    gaussian = gtsam.noiseModel.Gaussian.Information(edge.information)
    if edge.robust is None:
        return gaussian
    if edge.robust == "cauchy":
        kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(edge.robust_param)
    elif edge.robust == "dcs":
        kernel = gtsam.noiseModel.mEstimator.DCS.Create(edge.robust_param)
    else:
        raise ValueError(f"unknown robust kernel {edge.robust!r}")
    return gtsam.noiseModel.Robust.Create(kernel, gaussian)


def between_factor(edge: Edge) -> gtsam.BetweenFactorPose3:
    return gtsam.BetweenFactorPose3(X(edge.i), X(edge.j), gtsam.Pose3(edge.T_i_j), noise_model(edge))


class PoseGraph:
    """Keyframe pose graph: nodes, a prior on the first, odometry / loop / ... edges."""

    def __init__(self, prior_sigma_rot: float = 1e-4, prior_sigma_trans: float = 1e-4,
                 relinearize_threshold: float = 0.1, qr: bool = False, isam_qr: bool = False,
                 gnc_inlier_probability: float = 0.99) -> None:
        """``qr``: QR factorisation in the whole batch, else Cholesky (many times faster on a long
        graph), and with extra (IMU) factors a QR LM pass from where Cholesky's stopped, since
        their bias random-walk information (~1e10) can stop it short (``_polish``); ``isam_qr``: QR in
        iSAM2 from the start, else Cholesky (several times faster on a long graph) until an
        update finds a graph with extra (IMU) factors indeterminate, then QR for the rest of the run
        (``isam_switched_to_qr``: the node count then); ``relinearize_threshold``: iSAM2
        relinearises a variable whose delta's largest element exceeds it;
        ``gnc_inlier_probability``: GNC keeps a loop whose cost is below this quantile of the
        chi-square distribution (its dimension)."""
        self.prior_sigmas = np.array([prior_sigma_rot] * 3 + [prior_sigma_trans] * 3)
        self.nodes: dict[int, float] = {}  # id -> stamp
        self.initial: dict[int, np.ndarray] = {}
        self.edges: list[Edge] = []
        self.rejected: list[Edge] = []
        self._prior: tuple[int, np.ndarray] | None = None
        self.relinearize_threshold = relinearize_threshold
        self.qr = qr
        self._isam_first_qr = isam_qr
        self.isam_switched_to_qr: int | None = None  # the node count when iSAM2 went on with QR
        self.isam = gtsam.ISAM2(self._make_isam_params(isam_qr))
        # every call into iSAM2 (None: on the solver as it is, else a fresh solver, QR or not;
        # factors, values), so that a checkpoint can rebuild the solver exactly by making them again
        self._isam_calls: list[tuple[bool | None, gtsam.NonlinearFactorGraph, gtsam.Values]] = []
        self._pending_factors = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
        # the node poses and extra variables as of the last full read of the solver, and since
        # then (``_stale``) the single reads of :meth:`pose` / :meth:`extra_value` after the last
        # update: a full read costs the whole graph, which a new keyframe does not need
        self._estimate: dict[int, np.ndarray] = {}
        self._stale = False
        self._read_since_update: dict[int, object] = {}  # gtsam key -> value
        self.failures: list[str] = []
        # the final batch's steps as they ran (``optimize_batch``): name, and for an LM step its
        # iterations, final damping and error
        self.batch_steps: list[dict] = []
        self.gnc_inlier_probability = gnc_inlier_probability
        # factors that are not pose-to-pose edges (IMU preintegration), with the extra variables
        # (velocities, biases) they bring: always inliers, kept whole like the edges
        self.extra_factors: list[tuple[str, gtsam.NonlinearFactor]] = []
        self._extra_estimate: dict[int, object] = {}

    def _make_isam_params(self, qr: bool) -> gtsam.ISAM2Params:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.relinearize_threshold)
        params.setFactorization("QR" if qr else "CHOLESKY")
        return params

    def __getstate__(self) -> dict:
        """For a checkpoint: everything but the solver, which ``__setstate__`` rebuilds."""
        state = dict(self.__dict__)
        del state["isam"]
        return state

    def __setstate__(self, state: dict) -> None:
        """iSAM2 rebuilt by repeating every call made into it, in order: the same solver state
        (linearisation points, estimate) as before the checkpoint."""
        self.batch_steps = []  # a checkpoint from before the log of the batch's steps
        self.__dict__.update(state)
        self.isam = gtsam.ISAM2(self._make_isam_params(self._isam_first_qr))
        for fresh_qr, factors, values in self._isam_calls:
            if fresh_qr is not None:
                self.isam = gtsam.ISAM2(self._make_isam_params(fresh_qr))
            try:
                self.isam.update(factors, values)
            except RuntimeError:
                pass  # it failed the first time too; what followed is in the calls after it

    @property
    def isam_qr(self) -> bool:
        """Whether iSAM2 uses QR now: from the start, or since it switched."""
        return self._isam_first_qr or self.isam_switched_to_qr is not None

    @property
    def isam_calls(self) -> tuple[tuple[bool | None, gtsam.NonlinearFactorGraph, gtsam.Values], ...]:
        """Every call made into iSAM2, in order: (None, or a fresh solver's QR flag; factors;
        values). What a checkpoint makes again; a bench replays them under other settings."""
        return tuple(self._isam_calls)

    def _isam_update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, fresh: bool = False) -> None:
        """``isam.update`` (on a new solver, QR or not as ``isam_qr`` says, when ``fresh``),
        recorded for ``__setstate__``."""
        self._isam_calls.append((self.isam_qr if fresh else None, factors, values))
        if fresh:
            self.isam = gtsam.ISAM2(self._make_isam_params(self.isam_qr))
        self.isam.update(factors, values)

    # building -------------------------------------------------------------------------
    def add_node(self, node_id: int, stamp: float, T_world_node: np.ndarray) -> None:
        """A new node with its initial guess (world frame)."""
        self.nodes[node_id] = stamp
        self.initial[node_id] = T_world_node.copy()
        self._estimate[node_id] = T_world_node.copy()
        self._read_since_update[X(node_id)] = self._estimate[node_id]
        self._pending_values.insert(X(node_id), gtsam.Pose3(T_world_node))
        if self._prior is None:
            self._prior = (node_id, T_world_node.copy())
            self._pending_factors.add(self._prior_factor())

    def _prior_factor(self) -> gtsam.PriorFactorPose3:
        node_id, T = self._prior
        return gtsam.PriorFactorPose3(X(node_id), gtsam.Pose3(T), gtsam.noiseModel.Diagonal.Sigmas(self.prior_sigmas))

    def add_edge(self, edge: Edge) -> None:
        if edge.kind not in EDGE_KINDS:
            raise ValueError(f"edge kind {edge.kind!r} not in {EDGE_KINDS}")
        self.edges.append(edge)
        self._pending_factors.add(between_factor(edge))

    def add_factor(self, kind: str, factor: gtsam.NonlinearFactor, new_values: dict[int, object]) -> None:
        """A non-edge factor (``kind`` e.g. ``imu``) and initial values of the variables it adds
        (gtsam keys -> numpy vectors, imuBias.ConstantBias or Pose3)."""
        self.extra_factors.append((kind, factor))
        self._pending_factors.add(factor)
        for key, value in new_values.items():
            self._extra_estimate[key] = value
            self._read_since_update[key] = value
            _insert(self._pending_values, key, value)

    def extra_value(self, key: int) -> object:
        """The current estimate of an extra variable."""
        if not self._stale:
            return self._extra_estimate[key]
        if key not in self._read_since_update:
            kind = self._extra_estimate[key]
            if isinstance(kind, gtsam.imuBias.ConstantBias):
                value = self.isam.calculateEstimateConstantBias(key)
            elif isinstance(kind, gtsam.Pose3):
                value = self.isam.calculateEstimatePose3(key)
            else:
                value = self.isam.calculateEstimateVector(key)
            self._read_since_update[key] = value
        return self._read_since_update[key]

    def predict(self, T_prev_node: np.ndarray, prev_id: int) -> np.ndarray:
        """Initial guess for a new node: the current estimate of ``prev_id`` composed with
        the odometry step."""
        return self.pose(prev_id) @ T_prev_node

    # solving --------------------------------------------------------------------------
    def full_graph(self, edges: list[Edge] | None = None) -> gtsam.NonlinearFactorGraph:
        graph = gtsam.NonlinearFactorGraph()
        if self._prior is not None:
            graph.add(self._prior_factor())
        for edge in self.edges if edges is None else edges:
            graph.add(between_factor(edge))
        for _, factor in self.extra_factors:
            graph.add(factor)
        return graph

    def values_at(self, poses: dict[int, np.ndarray]) -> gtsam.Values:
        """gtsam Values with these node poses and the current estimate of the extra variables."""
        values = gtsam.Values()
        for node_id, T in poses.items():
            values.insert(X(node_id), gtsam.Pose3(T))
        for key, value in self._extra_estimate.items():
            _insert(values, key, value)
        return values

    def _read(self, values: gtsam.Values) -> dict[int, np.ndarray]:
        """The node poses in ``values`` (the extra variables' estimates updated too)."""
        for key, value in list(self._extra_estimate.items()):
            if values.exists(key):
                if isinstance(value, gtsam.imuBias.ConstantBias):
                    self._extra_estimate[key] = values.atConstantBias(key)
                elif isinstance(value, gtsam.Pose3):
                    self._extra_estimate[key] = values.atPose3(key)
                else:
                    self._extra_estimate[key] = values.atVector(key)
        poses = gtsam.utilities.allPose3s(values)
        keys = np.array(poses.keys(), dtype=np.uint64)
        rows = gtsam.utilities.extractPose3(poses)  # key order: R row-major, then t
        T = np.zeros((len(rows), 4, 4))
        T[:, :3, :3] = rows[:, :9].reshape(-1, 3, 3)
        T[:, :3, 3] = rows[:, 9:]
        T[:, 3, 3] = 1.0
        node_rows = dict(zip(keys.tolist(), T))
        # a node added since the last update is not in the solver yet: its initial guess
        return {node_id: node_rows.get(X(node_id), self._estimate.get(node_id)) for node_id in self.nodes}

    def _current(self) -> dict[int, np.ndarray]:
        """Every node's current estimate (a full read of the solver when it was updated since)."""
        if self._stale:
            self._estimate = self._read(self.isam.calculateEstimate())
            self._stale = False
        return self._estimate

    def update(self) -> None:
        """Feed new nodes and edges to iSAM2; never raises. A failure rebuilds the solver from
        the whole graph: with QR from then on when Cholesky called a graph with extra (IMU)
        factors indeterminate (``_switch_to_qr``), else (or when the rebuild fails too) without
        the newest loop edges."""
        try:
            self._isam_update(self._pending_factors, self._pending_values)
            self._stale = True
            self._read_since_update = {}
        except RuntimeError as exc:
            message = f"iSAM2 update failed: {_first_line(exc)}"
            if self._switch_to_qr(exc):
                message += " (Cholesky; QR from here on)"
            self._recover(message)
        self._pending_factors = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()

    def _switch_to_qr(self, exc: RuntimeError) -> bool:
        """Whether ``exc`` is Cholesky's indeterminate system on a graph with extra (IMU)
        factors, whose bias walks QR takes: then iSAM2 goes on with QR. A lidar-only graph made
        indeterminate by a loop drops that loop instead, as it did before."""
        if self.isam_qr or not self.extra_factors or INDETERMINATE not in str(exc):
            return False
        self.isam_switched_to_qr = len(self.nodes)
        return True

    def _drop_newest_loop(self) -> bool:
        for index in range(len(self.edges) - 1, -1, -1):
            if self.edges[index].kind in UNCERTAIN_KINDS:
                edge = self.edges.pop(index)
                edge.accepted = False
                edge.info["dropped"] = "solver failure"
                self.rejected.append(edge)
                log.warning("dropped loop edge %d-%d after a solver failure", edge.i, edge.j)
                return True
        return False

    def _recover(self, message: str) -> None:
        log.warning("%s; falling back", message)
        self.failures.append(message)
        guess = {**self._estimate}  # the last full read and the nodes added since
        try:  # better: the solver's linearisation point, within the relinearisation threshold of its estimate
            guess = self._read(self.isam.getLinearizationPoint())
        except RuntimeError:
            pass
        self._stale = False
        while True:
            try:
                self._isam_update(self.full_graph(), self.values_at(guess), fresh=True)
                self._estimate = self._read(self.isam.calculateEstimate())
                return
            except RuntimeError as exc:
                switched = self._switch_to_qr(exc)
                self.failures.append(f"rebuild failed: {_first_line(exc)}"
                                     + (" (Cholesky; QR from here on)" if switched else ""))
                if not switched and not self._drop_newest_loop():
                    log.error("pose graph unsolvable without loops; keeping the odometry estimate")
                    self._estimate = guess
                    return

    def pose(self, node_id: int) -> np.ndarray:
        """Current estimate of one node (not a copy: do not modify)."""
        if not self._stale:
            return self._estimate[node_id]
        key = X(node_id)
        if key not in self._read_since_update:
            self._read_since_update[key] = self.isam.calculateEstimatePose3(key).matrix()
        return self._read_since_update[key]

    def marginal_covariance(self, key: int) -> np.ndarray | None:
        """iSAM2's marginal covariance of one variable (its own factorization), None on failure."""
        try:
            return np.asarray(self.isam.marginalCovariance(key))
        except RuntimeError:
            return None

    def values(self) -> gtsam.Values:
        """The current estimate as gtsam Values (poses and the extra variables)."""
        return self.values_at(self._current())

    def estimate(self) -> dict[int, np.ndarray]:
        """Every node's current estimate (a copy); a full read of the solver."""
        return {k: v.copy() for k, v in self._current().items()}

    def error(self, poses: dict[int, np.ndarray] | None = None) -> float:
        current = self._current()
        return float(self.full_graph().error(self.values_at(poses or current)))

    def global_guess(self, initialization: str = "auto") -> dict:
        """Replace the iSAM2 estimate by a global guess of the node poses before the batch:
        ``chordal`` / ``shonan`` from the pose edges alone (``graph/initialization.py``), ``auto``
        the chordal guess only when its graph error is lower, ``file`` keeps the estimate. Returns
        what was done (for metrics.json)."""
        report: dict = {"requested": initialization, "used": "estimate", "estimate_error": self.error()}
        if initialization == "file" or len(self.nodes) < 3:
            return report
        graph = gtsam.NonlinearFactorGraph()
        for edge in self.edges:  # Gaussian: the guess must not depend on kernel weights
            graph.add(between_factor(Edge(edge.i, edge.j, edge.kind, edge.T_i_j, edge.information)))
        values = gtsam.Values()
        for node_id, T in self._current().items():
            values.insert(X(node_id), gtsam.Pose3(T))
        try:
            guess = shonan(graph, values) if initialization == "shonan" else chordal(graph, values, True)
        except InitializationError as exc:
            report["note"] = str(exc)
            log.warning("global initial guess not used: %s", exc)
            return report
        poses = {node_id: guess.values.atPose3(X(node_id)).matrix() for node_id in self.nodes}
        report["guess_error"] = self.error(poses)
        report.update({f"certificate_{k}": v for k, v in guess.certificate.items()})
        if initialization == "auto" and report["guess_error"] >= report["estimate_error"]:
            return report
        self._estimate = poses
        report["used"] = guess.method
        return report

    def optimize_batch(self, max_iterations: int = 100,
                       step_done: Callable[[str], None] | None = None) -> dict[int, np.ndarray]:
        """Batch optimisation of the whole graph from the current estimate (iSAM2's, or the
        guess ``global_guess`` put there).

        Without loops: Levenberg-Marquardt. With loops: graduated non-convexity (GNC, truncated
        least squares) over the Gaussian versions of all factors, prior and odometry known
        inliers, so that a large but true loop is not down-weighted the way a fixed robust
        kernel would, while a false one is switched off. Loops GNC rejects move to
        ``rejected``. With extra (IMU) factors an LM pass over the kept loops follows, since
        GNC's own LM stops short there. A solver failure drops the newest loop and retries.
        Each step is logged in ``batch_steps`` (with this batch's number, from 1, and the
        attempt's; a failed attempt as ``failed``), and ``step_done(name)``, when given, is
        called after it (``gnc``, ``lm_cholesky``, ``lm_qr``; ``_attempt<n>`` appended after a
        retry), so that the caller can measure each.
        """
        self._current()
        batch = 1 + max((step["batch"] for step in self.batch_steps), default=0)
        attempt = 0
        while True:
            attempt += 1
            first = len(self.batch_steps)
            done = step_done if step_done is None or attempt == 1 else \
                (lambda name, suffix=f"_attempt{attempt}": step_done(name + suffix))
            try:
                if any(e.kind in UNCERTAIN_KINDS for e in self.edges):
                    self._estimate = self._read(self._gnc(max_iterations))
                    self._log_step("gnc", done)
                    if not self.extra_factors:
                        return self.estimate()
                    # with IMU factors GNC's LM stops short of the optimum (measured on the
                    # simulator: keyframes left 0.35 m off): GNC decides the loops, LM polishes
                self._estimate = self._read(self._polish(max_iterations, done))
                return self.estimate()
            except RuntimeError as exc:
                message = f"batch optimisation failed: {_first_line(exc)}"
                log.warning("%s", message)
                self.failures.append(message)
                self.batch_steps.append({"failed": message})
                if not self._drop_newest_loop():
                    return self.estimate()
            finally:
                for step in self.batch_steps[first:]:
                    step.update(batch=batch, attempt=attempt)

    def _log_step(self, name: str, step_done: Callable[[str], None] | None,
                  optimizer: gtsam.LevenbergMarquardtOptimizer | None = None) -> dict:
        """A step that just ended, logged in ``batch_steps`` (an LM step with its optimiser's
        iterations, final damping and error), then ``step_done(name)``; the log's entry."""
        step: dict = {"step": name}
        if optimizer is not None:
            step.update(iterations=int(optimizer.iterations()), final_lambda=float(optimizer.lambda_()),
                        error=float(optimizer.error()))
        self.batch_steps.append(step)
        if step_done is not None:
            step_done(name)
        return step

    def _polish(self, max_iterations: int, step_done: Callable[[str], None] | None = None) -> gtsam.Values:
        """LM over the whole graph from the current estimate. With extra (IMU) factors a Cholesky
        LM is followed by a QR LM from where it stopped: on their bias walks' conditioning
        (~1e10) Cholesky's LM can stop short of the optimum without failing (it raises its
        damping at each step it finds indeterminate); QR then goes on, and where Cholesky
        reached the optimum QR stops after one iteration, so it is left out where the Cholesky
        LM shows it converged: within its iterations with its damping back at or below where it
        started (each indeterminate step it met raised the damping tenfold)."""
        graph, values = self.full_graph(), self.values_at(self._estimate)
        if not self.qr:
            params = self._lm_params(max_iterations, False)
            optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
            values = optimizer.optimize()
            step = self._log_step("lm_cholesky", step_done, optimizer)
            step["converged"] = (step["iterations"] < max_iterations
                                 and step["final_lambda"] <= params.getlambdaInitial())
            if step["converged"]:
                return values
        if self.qr or self.extra_factors:
            optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, self._lm_params(max_iterations, True))
            values = optimizer.optimize()
            self._log_step("lm_qr", step_done, optimizer)
        return values

    def gnc_estimate(self, max_iterations: int = 100) -> dict[int, np.ndarray]:
        """GNC alone over the whole graph: loops it rejects move to ``rejected``; returns its
        estimate of the node poses (the extra variables' estimates are updated)."""
        self._current()
        return self._read(self._gnc(max_iterations))

    def _lm_params(self, max_iterations: int, qr: bool) -> gtsam.LevenbergMarquardtParams:
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        if qr:
            params.setLinearSolverType("MULTIFRONTAL_QR")
        return params

    def _gnc(self, max_iterations: int) -> gtsam.Values:
        graph = gtsam.NonlinearFactorGraph()
        graph.add(self._prior_factor())
        known_inliers = [0]
        loop_edges = []
        for edge in self.edges:
            if edge.kind in UNCERTAIN_KINDS:  # GNC needs the Gaussian version; other edges keep their kernel
                loop_edges.append((graph.size(), edge))
                graph.add(between_factor(Edge(edge.i, edge.j, edge.kind, edge.T_i_j, edge.information)))
            else:
                known_inliers.append(graph.size())
                graph.add(between_factor(edge))
        for _, factor in self.extra_factors:
            known_inliers.append(graph.size())
            graph.add(factor)
        params = gtsam.GncLMParams(self._lm_params(max_iterations, self.qr))
        params.setLossType(gtsam.GncLossType.TLS)
        params.setKnownInliers(known_inliers)
        optimizer = gtsam.GncLMOptimizer(graph, self.values_at(self._estimate), params)
        optimizer.setInlierCostThresholdsAtProbability(self.gnc_inlier_probability)
        result = optimizer.optimize()
        weights = np.asarray(optimizer.getWeights())
        for index, edge in loop_edges:
            edge.info["gnc_weight"] = float(weights[index])
            if weights[index] < 0.5:
                self.edges.remove(edge)
                edge.accepted = False
                edge.info["rejected_by"] = "gnc"
                self.rejected.append(edge)
                log.info("GNC rejected %s edge %d-%d", edge.kind, edge.i, edge.j)
        return result


def _first_line(exc: Exception) -> str:
    """An exception's first non-empty line (gtsam's messages start with a newline)."""
    return next((line.strip() for line in str(exc).splitlines() if line.strip()), type(exc).__name__)


def _insert(values: gtsam.Values, key: int, value: object) -> None:
    if isinstance(value, (gtsam.imuBias.ConstantBias, gtsam.Pose3)):
        values.insert(key, value)
    else:
        values.insert(key, np.asarray(value, dtype=np.float64))
