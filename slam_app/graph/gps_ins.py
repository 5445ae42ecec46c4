"""GPS-INS with no lidar: one state (IMU pose, velocity, bias) per GPS fix, the IMU's
``CombinedImuFactor`` between consecutive states (the lidar-inertial chain's parameters), and a
position factor per fix with the antenna lever arm, robust (Huber) and gated (chi-square on the
fix's innovation against the IMU's prediction), solved with iSAM2 as fixes arrive.

Frames: ``world`` is the GPS frame (local Cartesian, z up, gravity along -z); the body is the
IMU. The first state comes from :func:`align_to_gps` over the first fixes (attitude and velocity
searched, not assumed).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X
from scipy.stats import chi2

from slam_app.imu.gps_alignment import GpsImuAlignment, align_to_gps
from slam_app.imu.preintegration import bias_prior_noise, combined_params, preintegrate
from slam_app.imu.samples import covered_without_gap
from slam_app.types import GpsFixes, ImuBatch, ImuNoise

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GpsInsSettings:
    """``gps_sigma_m``: each fix's position noise (per axis); ``huber_k``: the robust kernel's
    threshold in sigmas; ``gate_probability``: a fix whose innovation is less likely than this
    under the predicted covariance is left out, unless ``max_gated_in_a_row`` were left out just
    before it (then it is taken: the prediction, not the fixes, has gone wrong);
    ``fix_every``: a state at every fix, a position factor at every n-th (1: all; gtsam's
    IMUKittiExampleGPS uses 10); ``align_fixes``: factor-carrying fixes of the first attitude fit;
    ``max_attitude_sigma_rad``: the fit's attitude standard deviation (any axis, for fixes of
    ``gps_sigma_m``) above which it waits for more fixes (up to ``max_align_fixes``); the first
    state's attitude prior is the fit's covariance; ``max_align_rms_m``: a fit with a larger position residual is
    not taken (the fit takes the biases as zero, which fails over long windows), and the window
    starts again one fix later."""

    gps_sigma_m: float = 0.3
    huber_k: float = 1.345
    gate_probability: float = 0.9999
    max_gated_in_a_row: int = 5
    fix_every: int = 1
    align_fixes: int = 4
    max_align_fixes: int = 30
    max_attitude_sigma_rad: float = 0.02
    max_align_rms_m: float = 1.0
    velocity_prior_sigma: float = 0.5
    first_bias_sigmas: tuple[float, float] = (0.1, 5e-3)  # accel m/s^2, gyro rad/s
    lever_arm: tuple[float, float, float] = (0.0, 0.0, 0.0)  # antenna in the IMU frame, m


@dataclass
class GpsInsResult:
    """States at the used fixes' stamps: ``T_world_imu`` (N, 4, 4), ``velocity`` (N, 3),
    ``bias`` (N, 6: accel, gyro); which fixes were gated; the alignment; ms per state."""

    stamps: np.ndarray
    T_world_imu: np.ndarray
    velocity: np.ndarray
    bias: np.ndarray
    gated: list[int] = field(default_factory=list)
    nis: list[float] = field(default_factory=list)
    retaken: list[int] = field(default_factory=list)
    first_fix: int = 0
    alignment: GpsImuAlignment | None = None
    ms_per_state: float = 0.0

    def mean_clipped_nis(self, clip: float) -> float:
        """The innovations' mean normalised square, each clipped at ``clip`` (a real outlier
        then weighs as one gate's worth): about 3 (the fix's dimension) when the IMU and GPS
        noise models are consistent with the data, larger when the prediction is overconfident."""
        return float(np.minimum(np.asarray(self.nis), clip).mean()) if self.nis else float("nan")

    def summary(self) -> dict:
        return {"states": int(len(self.stamps)), "first_fix": self.first_fix, "gated_fixes": len(self.gated),
                "retaken_fixes": len(self.retaken), "ms_per_state": round(self.ms_per_state, 3),
                "alignment_attitude_sigma_deg": None if self.alignment is None
                else round(float(np.degrees(self.alignment.attitude_sigma_rad)), 3),
                "final_bias": {"accel": self.bias[-1, :3].round(5).tolist(),
                               "gyro": self.bias[-1, 3:].round(6).tolist()}}


def gps_ins(imu: ImuBatch, fixes: GpsFixes, noise: ImuNoise, settings: GpsInsSettings = GpsInsSettings(),
            max_imu_gap_s: float = 0.1) -> GpsInsResult:
    """Fuse the whole of ``imu`` and ``fixes`` (one clock). States start at the first fix from
    which the IMU covers the alignment window without a gap; one state per fix from there."""
    t_start = time.perf_counter()
    every = settings.fix_every
    if every < 1:
        raise ValueError(f"fix_every must be >= 1, got {every}")
    first, alignment, window_end = _aligned_start(imu, fixes, every, settings, max_imu_gap_s)
    end = int(np.searchsorted(fixes.stamps, imu.stamps[-1], side="right"))  # fixes after the IMU: no states
    if end < len(fixes):
        log.warning("GPS-INS: %d fixes after the IMU's last sample (%.3f s) are left out", len(fixes) - end,
                    imu.stamps[-1])
    states = np.arange(first, end)
    params = combined_params(noise)
    lever = np.asarray(settings.lever_arm, dtype=np.float64)
    gps_noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(settings.huber_k),
                                               gtsam.noiseModel.Isotropic.Sigma(3, settings.gps_sigma_m))
    gate = chi2.ppf(settings.gate_probability, 3)
    isam_params = gtsam.ISAM2Params()
    isam_params.setFactorization("QR")  # (Cholesky finds the tight bias walks with sparse fixes indeterminate)
    isam = gtsam.ISAM2(isam_params)
    factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()

    pose = gtsam.Pose3(gtsam.Rot3(alignment.R_world_imu), alignment.position)
    velocity, bias = alignment.velocity, gtsam.imuBias.ConstantBias()
    prior = np.zeros((6, 6))  # gtsam's Pose3 tangent: body-frame rotation, then translation
    R0 = alignment.R_world_imu
    prior[:3, :3] = R0.T @ alignment.attitude_covariance @ R0
    prior[3:, 3:] = settings.gps_sigma_m**2 * np.eye(3)
    factors.add(gtsam.PriorFactorPose3(X(0), pose, gtsam.noiseModel.Gaussian.Covariance(prior)))
    factors.add(gtsam.PriorFactorVector(V(0), velocity,
                                        gtsam.noiseModel.Isotropic.Sigma(3, settings.velocity_prior_sigma)))
    factors.add(gtsam.PriorFactorConstantBias(B(0), bias, bias_prior_noise(settings.first_bias_sigmas[1],
                                                                            settings.first_bias_sigmas[0])))
    values.insert(X(0), pose)
    values.insert(V(0), velocity)
    values.insert(B(0), bias)
    _add_fix(factors, 0, fixes.positions[first], lever, gps_noise)
    gated, retaken, nis, in_a_row = [], [], [], 0
    for k in range(1, len(states)):
        fix_index = int(states[k])
        t0, t1 = fixes.stamps[fix_index - 1], fixes.stamps[fix_index]
        if not covered_without_gap(imu.stamps, t0, t1, max_imu_gap_s):
            log.warning("GPS-INS: IMU gap between fixes at %.3f and %.3f s (bridged by zero-order hold)", t0, t1)
        step = preintegrate(imu, t0, t1, bias, params)
        predicted = step.predict(gtsam.NavState(pose, velocity), bias)
        factors.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), step))
        values.insert(X(k), predicted.pose())
        values.insert(V(k), predicted.velocity())
        values.insert(B(k), bias)
        has_fix = (fix_index - first) % every == 0
        in_window = fix_index <= window_end  # the alignment window goes in as one batch
        if has_fix:
            fix = fixes.positions[fix_index]
            outlier, score = False, 0.0
            if not in_window:  # (the window's fixes made the first state: no prediction to gate by)
                innovation = fix - (predicted.position() + predicted.pose().rotation().matrix() @ lever)
                covariance = _predicted_position_covariance(isam, k - 1, pose, step, t1 - t0)
                if covariance is not None:
                    covariance += settings.gps_sigma_m**2 * np.eye(3)
                    score = float(innovation @ np.linalg.solve(covariance, innovation))
                    nis.append(score)
                    outlier = score > gate
            if outlier and in_a_row < settings.max_gated_in_a_row:
                gated.append(fix_index)
                in_a_row += 1
                log.info("GPS-INS: fix %d gated (innovation %.2f m, chi-square %.1f)", fix_index,
                         np.linalg.norm(innovation), score)
            else:
                if outlier:
                    retaken.append(fix_index)
                in_a_row = 0
                _add_fix(factors, k, fix, lever, gps_noise)
        if fix_index >= window_end:
            isam.update(factors, values)
            factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            estimate = isam.calculateEstimate()
            pose, velocity, bias = estimate.atPose3(X(k)), estimate.atVector(V(k)), estimate.atConstantBias(B(k))
        else:
            pose, velocity = predicted.pose(), predicted.velocity()
    if values.size():
        isam.update(factors, values)
    estimate = isam.calculateEstimate()
    n = len(states)
    result = GpsInsResult(
        stamps=fixes.stamps[states].copy(),
        T_world_imu=np.stack([estimate.atPose3(X(k)).matrix() for k in range(n)]),
        velocity=np.stack([estimate.atVector(V(k)) for k in range(n)]),
        bias=np.stack([estimate.atConstantBias(B(k)).vector() for k in range(n)]),
        gated=gated, nis=nis, retaken=retaken, first_fix=first, alignment=alignment,
        ms_per_state=1000.0 * (time.perf_counter() - t_start) / n)
    log.info("GPS-INS: %d states from fix %d, %d fixes gated, %.2f ms a state", n, first, len(gated),
             result.ms_per_state)
    return result


def _add_fix(factors: gtsam.NonlinearFactorGraph, k: int, fix: np.ndarray, lever: np.ndarray,
             noise: gtsam.noiseModel.Base) -> None:
    if np.any(lever):
        factors.add(gtsam.GPSFactorArm(X(k), fix, lever, noise))
    else:
        factors.add(gtsam.GPSFactor(X(k), fix, noise))


def _predicted_position_covariance(isam: gtsam.ISAM2, previous: int, pose: gtsam.Pose3,
                                   pim: gtsam.PreintegratedCombinedMeasurements, dt: float) -> np.ndarray | None:
    """World-frame covariance of the predicted position: the last state's position and
    velocity (iSAM2 marginals; gtsam's pose covariance is in the body frame) and the
    preintegration's own, cross terms left out. None where gtsam finds the marginals too
    poorly conditioned to compute (the fix then goes in ungated)."""
    R = pose.rotation().matrix()
    try:
        pose_covariance = isam.marginalCovariance(X(previous))
        velocity = isam.marginalCovariance(V(previous))
    except RuntimeError:
        log.debug("GPS-INS: marginals of state %d not computable; its next fix is not gated", previous)
        return None
    position = R @ pose_covariance[3:6, 3:6] @ R.T
    # an attitude error e (body frame) turns the preintegrated displacement: d(R dP) = -R [dP]x e
    skew = np.cross(np.eye(3), pim.deltaPij())  # [dP]x
    attitude = R @ skew @ pose_covariance[:3, :3] @ skew.T @ R.T
    return position + attitude + dt * dt * velocity + R @ pim.preintMeasCov()[3:6, 3:6] @ R.T


def _aligned_start(imu: ImuBatch, fixes: GpsFixes, every: int, settings: GpsInsSettings,
                   max_imu_gap_s: float) -> tuple[int, GpsImuAlignment, int]:
    """The first fix whose alignment window (every ``every``-th fix from it) the IMU covers and
    makes the attitude observable, its alignment and the window's last fix (the window grows up
    to ``max_align_fixes``; a start that fails moves on: one fix after an IMU gap or a poor fit,
    half a window when the attitude stays unobservable, as in a parked start)."""
    if not 3 <= settings.align_fixes <= settings.max_align_fixes:
        raise ValueError(f"GPS-INS: align_fixes ({settings.align_fixes}) must be >= 3 and <= max_align_fixes "
                         f"({settings.max_align_fixes})")
    lever = np.asarray(settings.lever_arm, dtype=np.float64)
    reason = "no stretch of fixes covered by the IMU without a gap"
    first = 0
    while first < len(fixes):
        candidates = np.arange(first, len(fixes), every)
        step = 1
        for count in range(settings.align_fixes, settings.max_align_fixes + 1):
            window = candidates[:count]
            if len(window) < count:
                raise ValueError(f"GPS-INS: could not align the IMU to the GPS ({reason}); "
                                 f"{len(candidates)} fixes are left from fix {first}")
            if not covered_without_gap(imu.stamps, fixes.stamps[window[0]], fixes.stamps[window[-1]], max_imu_gap_s):
                break
            alignment = align_to_gps(GpsFixes(fixes.stamps[window], fixes.positions[window]), imu,
                                     position_sigma_m=settings.gps_sigma_m, lever_arm=lever)
            if alignment.rms_m > settings.max_align_rms_m:
                reason = f"fit residual {alignment.rms_m:.2f} m over fixes {window[0]}-{window[-1]}"
                break  # the zero-bias model no longer holds over this window
            if alignment.attitude_sigma_rad <= settings.max_attitude_sigma_rad:
                log.info("GPS-INS: aligned on fixes %d-%d (attitude sigma %.2f deg, rms %.2f m)", window[0],
                         window[-1], np.degrees(alignment.attitude_sigma_rad), alignment.rms_m)
                return first, alignment, int(window[-1])
        else:
            reason = (f"the attitude is not observable over fixes {first}-{window[-1]} (sigma "
                      f"{np.degrees(alignment.attitude_sigma_rad):.1f} deg; straight at constant speed, or parked?)")
            step = max(1, settings.max_align_fixes * every // 2)
        first += step
    raise ValueError(f"GPS-INS: could not align the IMU to the GPS ({reason})")


@dataclass(frozen=True)
class BiasWalkCalibration:
    """The bias random-walk factor chosen and each factor's clipped mean NIS (tried in order)."""

    factor: float
    mean_nis: dict[float, float]


def calibrate_bias_walk(imu: ImuBatch, fixes: GpsFixes, noise: ImuNoise, settings: GpsInsSettings = GpsInsSettings(),
                        factors: tuple[float, ...] = (1.0, 3.0, 10.0, 30.0, 100.0, 300.0),
                        max_gated_fraction: float = 0.01) -> tuple[BiasWalkCalibration, GpsInsResult]:
    """Data-sheet bias random walks are often optimistic on a vehicle (vibration, temperature,
    scale and misalignment errors the model leaves out); the prediction then overrules the fixes
    and the gate rejects good ones. Run :func:`gps_ins` with the random walks times each of
    ``factors`` in turn and keep the first the GPS innovations are consistent with: a clipped
    mean NIS within two standard errors of 3 (the fix's dimension; a chi-square(3) mean over n
    fixes has a standard error of sqrt(6 / n)) and at most ``max_gated_fraction`` of the fixes
    gated (a gate that rejects more is rejecting the model's own errors, not outliers). Uses the
    fixes only, no reference. Returns the choice and its run (the last factor's if none is
    consistent, with a warning)."""
    clip = chi2.ppf(settings.gate_probability, 3) if settings.gate_probability < 1 else chi2.ppf(0.9999, 3)
    tried: dict[float, float] = {}
    result = None
    for factor in factors:
        scaled = dataclasses.replace(noise, accel_random_walk=noise.accel_random_walk * factor,
                                     gyro_random_walk=noise.gyro_random_walk * factor)
        result = gps_ins(imu, fixes, scaled, settings)
        tried[factor] = result.mean_clipped_nis(clip)
        checked = max(len(result.nis), 1)
        bound = 3.0 + 2.0 * np.sqrt(6.0 / checked)
        log.info("GPS-INS: bias walk x%g: mean NIS %.2f (bound %.2f), %d of %d fixes gated", factor, tried[factor],
                 bound, len(result.gated), checked)
        if tried[factor] <= bound and len(result.gated) <= max_gated_fraction * checked:
            return BiasWalkCalibration(factor, tried), result
    log.warning("GPS-INS: no bias random walk up to x%g of the data sheet's makes the GPS innovations consistent "
                "(mean NIS %.1f); the fixes or their noise (gps_sigma_m) may be wrong", factors[-1], tried[factors[-1]])
    return BiasWalkCalibration(factors[-1], tried), result
