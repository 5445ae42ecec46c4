"""The two smoothers behind ``VioEstimator``: iSAM2 over the whole history (``full``) and gtsam's
``IncrementalFixedLagSmoother`` over the last ``lag_s`` seconds of keyframes (``fixed_lag``).

Both take one update per keyframe (new factors, new values with their stamps, factor slots to
remove) and answer the current estimate. The fixed-lag smoother marginalises every variable
older than ``newest stamp - lag_s`` at the end of each update (with ``marginalise_step_s``, a step's worth
at a time); ``first_kept`` says which keyframes an update will marginalise, so that the caller
can take its smart factors off them first: gtsam's smart factors cannot be marginalised (the
variable index asserts, gtsam issue 1976).
"""

from __future__ import annotations

import math
from typing import Protocol

import gtsam
import numpy as np


class Smoother(Protocol):
    marginalises: bool  # whether updates marginalise old variables
    holding: bool  # whether marginalising is held back for now

    def update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, stamps: dict[int, float],
               remove: list[int]) -> list[int]:
        """Adds ``graph`` / ``values`` (``stamps``: key -> seconds for each new variable), removes
        the factor slots ``remove``; returns the new factors' slots in their order."""

    def estimate(self) -> gtsam.Values:
        """Every variable the smoother holds now."""

    def pose(self, key: int) -> gtsam.Pose3: ...

    def vector(self, key: int): ...

    def bias(self, key: int) -> gtsam.imuBias.ConstantBias: ...

    def factors(self) -> gtsam.NonlinearFactorGraph:
        """The factors the smoother holds (removed slots are empty)."""

    def marginal_covariance(self, key: int) -> np.ndarray: ...

    def first_kept(self, stamps: list[float], stamp: float) -> int:
        """Of the keyframes at ``stamps`` (ascending), the index of the first one an update at
        ``stamp`` keeps (the ones before it are marginalised by that update)."""


class _Estimates:
    """The estimate's accessors, the same on gtsam's ISAM2 and IncrementalFixedLagSmoother
    (``self._core``)."""

    _core: gtsam.ISAM2 | gtsam.IncrementalFixedLagSmoother

    def estimate(self) -> gtsam.Values:
        return self._core.calculateEstimate()

    def pose(self, key: int) -> gtsam.Pose3:
        return self._core.calculateEstimatePose3(key)

    def vector(self, key: int) -> np.ndarray:
        return self._core.calculateEstimateVector(key)

    def bias(self, key: int) -> gtsam.imuBias.ConstantBias:
        return self._core.calculateEstimateConstantBias(key)

    def marginal_covariance(self, key: int) -> np.ndarray:
        return self._core.marginalCovariance(key)


class FullSmoother(_Estimates):
    """iSAM2 over every keyframe: nothing is marginalised."""

    marginalises = False
    holding = False

    def __init__(self, params: gtsam.ISAM2Params) -> None:
        self.isam = self._core = gtsam.ISAM2(params)

    def update(self, graph, values, stamps, remove):
        return list(self.isam.update(graph, values, remove).getNewFactorsIndices())

    def factors(self):
        return self.isam.getFactorsUnsafe()

    def first_kept(self, stamps, stamp):
        return 0


class FixedLagSmoother(_Estimates):
    """gtsam's ``IncrementalFixedLagSmoother`` (iSAM2 inside) keeping ``lag_s`` seconds."""

    marginalises = True

    def __init__(self, params: gtsam.ISAM2Params, lag_s: float, marginalise_step_s: float = 0.0) -> None:
        if not lag_s > 0 or not 0 <= marginalise_step_s < lag_s:
            raise ValueError(f"the fixed-lag window (lag_s {lag_s!r} s) must be positive and longer than its "
                             f"marginalisation step (marginalise_step_s {marginalise_step_s!r} s)")
        self.lag_s, self.step_s = lag_s, marginalise_step_s
        self.holding = False
        self.smoother = self._core = gtsam.IncrementalFixedLagSmoother(lag_s, params)

    def hold(self) -> None:
        """Marginalise nothing until ``release`` (the window grows): for the start, until the
        state is observable."""
        self.holding = True
        self.smoother.setSmootherLag(1e12)

    def release(self) -> None:
        self.holding = False
        self.smoother.setSmootherLag(self.lag_s)

    def held_stamps(self) -> dict[int, float]:
        """Key -> the stamp the smoother has for it (a step's start with a step), every key held."""
        return dict(self.smoother.timestamps())

    def _epoch(self, stamp: float) -> float:
        """The stamp the smoother is given: with a step, the start of the step it falls in, so
        that variables are marginalised a step at a time (one long update, the others short)."""
        return math.floor(stamp / self.step_s) * self.step_s if self.step_s > 0 else stamp

    def update(self, graph, values, stamps, remove):
        self.smoother.update(graph, values, {key: self._epoch(t) for key, t in stamps.items()}, remove)
        return list(self.smoother.getISAM2Result().getNewFactorsIndices())

    def factors(self):
        return self.smoother.getFactors()

    def first_kept(self, stamps, stamp):
        if self.holding:
            return 0
        cutoff = self._epoch(stamp) - self.lag_s
        return int(np.searchsorted([self._epoch(t) for t in stamps], cutoff))
