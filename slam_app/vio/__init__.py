"""Visual-inertial subsystem: IMU preintegration and initialisation, the keyframe smoother
(IMU + smart factors) on feature tracks; the camera front-end is not built yet."""
