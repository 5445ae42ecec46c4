"""Explicit landmarks for the fixed-lag smoother: a 3-D point variable and one projection factor
per observation (mono: ``GenericProjectionFactor``; stereo: ``GenericStereoFactor3D``), under a
Huber kernel.

gtsam's fixed-lag smoother cannot marginalise structureless smart factors (the variable index
asserts, gtsam issue 1976). So a track stays a smart
factor while all its keyframes are in the window, where the smart factor's own triangulation
and outlier checks keep a badly placed point out of the estimate, and turns into a landmark
with the smart factor's point just before its first keyframe leaves the window. The landmark's
factors are then marginalised with the keyframes, and the landmark once its last observation
(for a track that had already ended, the window's oldest keyframe when it turned) has left the
window: what the camera saw of it stays in the estimate. (A track still too short for a
factor loses its observations that leave.)
"""

from __future__ import annotations

import gtsam
import numpy as np

L = gtsam.symbol_shorthand.L
X = gtsam.symbol_shorthand.X


class LandmarkFactors:
    """Projection factors of one camera rig (``slam_app.vio.estimator.CameraRig``): the left
    camera of a stereo rig with the pair's baseline, tracks in the rig's measurement units."""

    def __init__(self, rig, prior_sigma_m: float, huber_k: float = 1.345) -> None:
        self.is_stereo = rig.is_stereo
        self.K = rig.K
        T_body_cam0 = np.asarray(rig.T_body_cams[0], float)
        self.body_P_cam0 = gtsam.Pose3(T_body_cam0)
        dim = 3 if rig.is_stereo else 2
        huber = gtsam.noiseModel.mEstimator.Huber.Create(huber_k)
        self.noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(dim, rig.measurement_sigma))
        if rig.is_stereo:
            self.K_stereo = gtsam.Cal3_S2Stereo(rig.K.fx(), rig.K.fy(), rig.K.skew(), rig.K.px(), rig.K.py(),
                                                rig.baseline_m)
        self.made = 0  # landmarks made so far
        # a mono landmark seen with little parallax is nearly free along its ray: a weak prior
        # keeps the window's system determinate
        self.prior = gtsam.noiseModel.Isotropic.Sigma(3, prior_sigma_m)

    def new_key(self) -> int:
        self.made += 1
        return L(self.made - 1)

    def weak_prior(self, key: int, point: np.ndarray) -> gtsam.NonlinearFactor:
        return gtsam.PriorFactorPoint3(key, point, self.prior)

    def factor(self, k: int, key: int, measured: np.ndarray) -> gtsam.NonlinearFactor:
        """Keyframe ``k``'s observation of landmark ``key``: (u, v), or (u_left, u_right, v)."""
        if self.is_stereo:
            u_left, u_right, v = measured
            return gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(u_left, u_right, v), self.noise, X(k), key,
                                               self.K_stereo, self.body_P_cam0)
        return gtsam.GenericProjectionFactorCal3_S2(np.asarray(measured, float), self.noise, X(k), key, self.K,
                                                    self.body_P_cam0)
