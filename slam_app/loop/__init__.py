"""Loop closure for lidar keyframes: place descriptors, candidate search, ICP verification."""
