"""Simulated visual-inertial recordings (no download needed): see :func:`simulate`."""

from lbdu_gtsam.sim.simulate import simulate

__all__ = ["simulate"]
