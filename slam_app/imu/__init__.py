"""IMU math shared by the lidar-inertial graph and the VIO: preintegration, static
initialisation, gravity from keyframe positions, gyro-vs-rotation alignment."""
