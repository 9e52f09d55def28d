"""lbdu-gtsam: learned IMU bias dynamics and uncertainty for visual-inertial odometry."""

__version__ = "0.1.0"
