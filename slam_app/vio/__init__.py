"""Visual-inertial subsystem: IMU preintegration and initialisation (the estimator and the
camera front-end are not built yet)."""
