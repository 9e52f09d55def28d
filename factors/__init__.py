"""GTSAM factors that bring the learned IMU models into factor graphs."""
