"""Trajectory metrics, experiments and reports."""
