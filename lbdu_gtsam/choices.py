"""Every string choice of the estimators and the CLI, as str-valued Enums.

A member equals its value (``BiasMode.RAW == "raw"``) and prints (and reprs) as it, so JSON,
YAML and argparse keep reading the plain words. :meth:`Choice.parse` turns a word
into a member or raises a :class:`~lbdu_gtsam.errors.DataError` listing the valid
ones. A new choice (e.g. an IMU integration scheme) is one more class here.
"""

from __future__ import annotations

from enum import Enum

from lbdu_gtsam.errors import DataError


class Choice(str, Enum):
    """Base of the choices: a word from a fixed list."""

    def __str__(self) -> str:
        return self.value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)

    def __repr__(self) -> str:
        # Messages quote choices with !r: they read 'raw', as the word the user typed.
        return repr(self.value)

    @classmethod
    def values(cls) -> list[str]:
        return [m.value for m in cls]

    @classmethod
    def parse(cls, value: object, where: str = "options", field: str | None = None):
        """The member named by ``value`` (a member or its word)."""
        try:
            return cls(value)
        except ValueError:
            raise DataError(where, f"expected one of {', '.join(cls.values())}, got {value!r}",
                            field=field) from None


class EstimatorName(Choice):
    MSCKF = "msckf"
    SMOOTHER = "smoother"
    BATCH = "batch"


class ImuGapMode(Choice):
    """``--imu-gaps``: 'error' stops at an IMU gap, 'bridge' goes on across it
    (:mod:`lbdu_gtsam.imu_gaps`)."""
    ERROR = "error"
    BRIDGE = "bridge"


class BiasMode(Choice):
    """'raw': random-walk bias (f = 0); 'learned': the learned bias ODE."""
    RAW = "raw"
    LEARNED = "learned"


class NoiseMode(Choice):
    """'fixed': datasheet noise densities; 'learned': the learned uncertainty model;
    'tuned': the 12 constants fitted on the train split (:mod:`lbdu_gtsam.tuned_noise`);
    'learned-floored': the learned white densities, never below the tuned ones (the net
    may only add uncertainty to the tuned baseline), with the learned walk."""
    FIXED = "fixed"
    LEARNED = "learned"
    TUNED = "tuned"
    LEARNED_FLOORED = "learned-floored"


class CameraPath(Choice):
    """The path of the semi-synthetic camera (:mod:`lbdu_gtsam.vision.camera_path`):
    the ground truth as recorded, or with the reference's jitter taken out."""
    GROUND_TRUTH = "ground-truth"
    SMOOTHED = "smoothed"


class InitMode(Choice):
    """Initial state from the ground truth or from a static alignment."""
    GT = "gt"
    STATIC = "static"


class Distortion(Choice):
    """The ``--distortion`` pixel-shift ramps (:mod:`lbdu_gtsam.vision.protocols`)."""
    PAPER = "paper"


class OdeInput(Choice):
    """What the learned bias is subtracted from (:mod:`lbdu_gtsam.models`)."""
    RAW = "raw"
    LINEAR = "linear"


class ImuFactor(Choice):
    """The smoother's IMU factors (:mod:`lbdu_gtsam.smoother.graph`)."""
    AUTO = "auto"
    LEARNED = "learned"
    NATIVE = "native"
    COMBINED = "combined"


class BatchInit(Choice):
    """Initial values of the batch: the fixed-lag smoother's run or IMU dead reckoning."""
    SMOOTHER = "smoother"
    IMU = "imu"


class SmartLinearization(Choice):
    """``gtsam.LinearizationMode`` of the smart projection factors."""
    HESSIAN = "HESSIAN"
    IMPLICIT_SCHUR = "IMPLICIT_SCHUR"
    JACOBIAN_Q = "JACOBIAN_Q"
    JACOBIAN_SVD = "JACOBIAN_SVD"


class Executor(Choice):
    """Where ``lbdu experiment`` runs its cells: a local process pool or Ray."""
    LOCAL = "local"
    RAY = "ray"


class DistortionModel(Choice):
    """Camera distortion models (:mod:`lbdu_gtsam.vision.camera`)."""
    RADTAN = "radtan"
    EQUIDISTANT = "equidistant"


class ModelMode(Choice):
    """How ``lbdu diagnose`` binds a model directory (:mod:`lbdu_gtsam.diagnose.bindings`)."""
    RAW = "raw"
    LINEAR = "linear"
    LEARNED = "learned"


class OpenLoopMode(Choice):
    """The IMU corrections of ``lbdu integrate`` (:mod:`lbdu_gtsam.training.openloop`)."""
    RAW = "raw"
    RAW_STATIC = "raw-static"
    LINEAR = "linear"
    LEARNED = "learned"


class RolloutScheme(Choice):
    """How :meth:`lbdu_gtsam.models.BiasODE.rollout_half` evaluates the Euler recursion:
    batched fixed-point iteration (training's default) or sample by sample (the reference)."""
    PICARD = "picard"
    SEQUENTIAL = "sequential"


class Integration(Choice):
    """How consecutive IMU samples become the per-step inputs every integrator holds
    constant (:mod:`lbdu_gtsam.integration`): the midpoint rule (VINS-Mono, OpenVINS;
    the default) or the paper's zero-order hold (eq. 11)."""
    MIDPOINT = "midpoint"
    ZOH = "zoh"


class NoiseFloor(Choice):
    """The floor of a multi-horizon net's white densities (``lbdu train --noise-floor``):
    'datasheet' (the default, a hard bound), or 'tuned': the tuned constants that stage 3
    fits first, with the net fitted by the same NLL as the excess over them (what
    ``--noise learned-floored`` approximates after the fact for a datasheet-floored net)."""

    DATASHEET = "datasheet"
    TUNED = "tuned"


class WalkFit(Choice):
    """How the multi-horizon stage 3 sets the bias-walk densities the estimators get
    (``Preset.walk_fit``): 'nll' the multi-horizon NLL's own (it barely sees the walk
    within 5 s, so they stay near the datasheet floor), 'segments' fitted to the
    segment-to-segment bias steps (:mod:`lbdu_gtsam.training.segment_walk`)."""

    NLL = "nll"
    SEGMENTS = "segments"
