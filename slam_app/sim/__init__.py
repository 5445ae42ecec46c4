"""The built-in simulated world and sensors: the demo's data and exact ground truth for tests."""
