"""The simulator: track files, the car's motion, an expert driver, a pybullet world with an
RGB-D camera and a 2-D LiDAR, and the runtime devices for `edge-run --sim` (numpy, pybullet)."""
