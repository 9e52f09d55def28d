"""Training of the learned IMU models (three stages, no bias labels)."""
