"""Argument types shared by the commands: argparse rejects a bad number with a one-line
error (exit 2) before any work starts; NaN and inf are never accepted."""

from __future__ import annotations

import argparse
import math


def _number(text: str, cast: type) -> float | int:
    try:
        v = cast(text)
    except ValueError:
        kind = "an integer" if cast is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def positive_float(text: str) -> float:
    """A finite float > 0 (durations, windows, lengths, noise levels)."""
    v = _number(text, float)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return v


def nonneg_float(text: str) -> float:
    """A finite float >= 0 (start times, tolerances)."""
    v = _number(text, float)
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return v


def fraction(text: str) -> float:
    """A finite float in [0, 1]."""
    v = _number(text, float)
    if not 0 <= v <= 1:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}")
    return v


def held_fraction(text: str) -> float:
    """A finite float in [0, 0.5): a share of the data held out (the rest is trained on)."""
    v = _number(text, float)
    if not 0 <= v < 0.5:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 0.5), got {text!r}")
    return v


def probability(text: str) -> float:
    """A finite float in (0, 1) (a test level)."""
    v = _number(text, float)
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), got {text!r}")
    return v


def positive_int(text: str) -> int:
    """An integer >= 1 (counts: workers, threads, repeats, windows)."""
    v = _number(text, int)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return v


def nonneg_int(text: str) -> int:
    """An integer >= 0 (random seeds)."""
    v = _number(text, int)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return v


def add_overwrite(p: argparse.ArgumentParser) -> None:
    p.add_argument("--overwrite", action="store_true",
                   help="empty a non-empty --out first (default: refuse it, exit 2)")


def model_dir(text: str):
    """``--model``: a model directory, or the name of a shipped model (``euroc``, ``tumvi``;
    :func:`lbdu_gtsam.pretrained.resolve_model`)."""
    from lbdu_gtsam.errors import DataError
    from lbdu_gtsam.pretrained import resolve_model

    try:
        return resolve_model(text)
    except DataError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_camera_path(p: argparse.ArgumentParser) -> None:
    """``--camera-path``: what the semi-synthetic camera follows
    (:mod:`lbdu_gtsam.vision.camera_path`)."""
    from lbdu_gtsam.choices import CameraPath

    p.add_argument("--camera-path", default=None, choices=CameraPath.values(),
                   help="--vision simulate: the camera follows the ground truth as recorded "
                        "(ground-truth, the default) or with the reference's attitude jitter "
                        "and glitches replaced by the gyro's increments and its position "
                        "smoothed (smoothed); metrics stay against the recorded ground truth")


def add_integration(p: argparse.ArgumentParser) -> None:
    """``--integration``: the IMU integration scheme (:mod:`lbdu_gtsam.integration`)."""
    from lbdu_gtsam.choices import Integration

    p.add_argument("--integration", default=None, choices=Integration.values(),
                   help="how consecutive IMU samples are integrated: midpoint rule or the "
                        "paper's zero-order hold (eq. 11); default: the --model's recorded "
                        "scheme (zoh for a model from before the record), else midpoint")
