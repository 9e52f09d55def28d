"""Error-state MSCKF with learned bias dynamics and IMU noise (paper Sec. IV-D)."""

from lbdu_gtsam.msckf.filter import MsckfOptions, run_msckf

__all__ = ["MsckfOptions", "run_msckf"]
