"""`slam-app map` for a recording with an IMU and GPS and no lidar (a manifest): GPS-INS
(:mod:`slam_app.graph.gps_ins`) into a run directory, through the lifecycle every pipeline
shares. Outputs: ``trajectory_enu_tum.txt`` / ``_kitti.txt`` (IMU poses in the GPS frame:
local Cartesian, z up), ``trajectory_tum.txt`` / ``_kitti.txt`` (the same in the first state's
frame, as the other pipelines write theirs), metrics.json (states, fixes gated, the bias walk
chosen, ms per state, ATE against the ground truth slerped onto the states)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from slam_app import __version__
from slam_app.config import GpsInsConfig, SlamConfig
from slam_app.datasets.base import Dataset
from slam_app.errors import InputError
from slam_app.evaluation import evaluate_interpolated
from slam_app.graph.gps_ins import GpsInsResult, GpsInsSettings, calibrate_bias_walk, gps_ins
from slam_app.imu.preintegration import check_imu
from slam_app.pipelines.lifecycle import run_lifecycle
from slam_app.session import RunDirectory
from slam_app.trajectory import Trajectory
from slam_app.types import Calibration

log = logging.getLogger(__name__)


def can_run_gps_ins(dataset: Dataset) -> bool:
    """An IMU with its noise and GPS fixes (the manifest loader declares both)."""
    return (dataset.imu is not None and dataset.gps is not None and dataset.calibration is not None
            and dataset.calibration.imu_noise is not None)


def gps_ins_settings(calibration: Calibration, options: GpsInsConfig) -> GpsInsSettings:
    """The GPS-INS settings of a recording: its lever arm and fix sigma (else the config's)."""
    lever_arm = np.zeros(3) if calibration.gps_lever_arm is None else calibration.gps_lever_arm
    return GpsInsSettings(gps_sigma_m=calibration.gps_sigma_m or options.gps_sigma_m,
                          lever_arm=tuple(float(v) for v in lever_arm), fix_every=options.fix_every,
                          gate_probability=options.gate_probability, huber_k=options.huber_k)


class GpsInsJob:
    def __init__(self, dataset: Dataset, config: SlamConfig, run: RunDirectory,
                 on_state: Callable[[int], None] | None = None) -> None:
        if not can_run_gps_ins(dataset):
            raise InputError(dataset.path, "GPS-INS needs an IMU with noise densities and GPS fixes")
        self.dataset = dataset
        self.config = config
        self.run = run
        self.on_state = on_state
        self.result: GpsInsResult | None = None

    def execute(self) -> dict:
        dataset, options = self.dataset, self.config.gps_ins
        check_imu(dataset.imu, str(dataset.path))
        calibration = dataset.calibration
        settings = gps_ins_settings(calibration, options)
        started = time.perf_counter()
        walk = None
        try:
            if options.calibrate_bias_walk:
                walk, self.result = calibrate_bias_walk(dataset.imu, dataset.gps, calibration.imu_noise, settings)
            else:
                self.result = gps_ins(dataset.imu, dataset.gps, calibration.imu_noise, settings)
        except ValueError as exc:  # too few fixes, an attitude the data leave unobservable, no IMU under them
            raise InputError(dataset.path, str(exc)) from None
        seconds = time.perf_counter() - started
        if self.on_state is not None:
            self.on_state(len(dataset.gps))
        enu = Trajectory(self.result.stamps, self.result.T_world_imu)
        self.run.write_trajectory(enu.transformed(np.linalg.inv(enu.poses[0])))
        self.run.write_trajectory(enu, prefix="trajectory_enu")
        metrics = {**self.metrics("complete"), "gps_ins": self.result.summary(), "run_s": seconds,
                   "bias_walk": None if walk is None else
                   {"factor": walk.factor, "mean_nis_tried": {str(k): v for k, v in walk.mean_nis.items()}}}
        if dataset.ground_truth is not None:
            try:
                metrics["evaluation"] = {**evaluate_interpolated(enu, dataset.ground_truth),
                                         "frame": dataset.ground_truth_frame}
            except ValueError as exc:
                metrics["evaluation"] = {"skipped": str(exc)}
        return metrics

    def write_partial(self) -> None:
        """Nothing is written before the end (a run takes seconds)."""

    def metrics(self, status: str, error: str | None = None) -> dict:
        data = {"status": status, "slam_app_version": __version__, "pipeline": "gps_ins",
                "dataset": self.dataset.summary()}
        if error is not None:
            data["error"] = error
        return data


def run_gps_ins(dataset: Dataset, config: SlamConfig, run: RunDirectory,
                on_state: Callable[[int], None] | None = None) -> dict:
    """GPS-INS over the whole recording into ``run``; returns metrics.json's content."""
    return run_lifecycle(lambda: GpsInsJob(dataset, config, run, on_state), config, run)
