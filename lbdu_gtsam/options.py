"""The estimators' options: one typed struct per part (OpenVINS' option-struct style)
and the strict conversion from and to plain dicts (JSON, YAML).

:class:`EstimatorOptions` holds every setting an estimator reads:

- ``msckf``: :class:`~lbdu_gtsam.msckf.filter.MsckfOptions`;
- ``smoother``: :class:`~lbdu_gtsam.smoother.graph.GraphOptions` (the fixed-lag
  smoother's and the batch's graph);
- ``batch``: :class:`BatchOptions`;
- ``rest``: :class:`~lbdu_gtsam.vision.motion.RestOptions` (rest test and
  zero-velocity constraint, one set for both estimators);
- ``camera``: :class:`CameraOptions` (feature noise, and overrides of the
  calibration's extrinsics / intrinsics; :mod:`lbdu_gtsam.vision.rig` resolves them).

:func:`from_mapping` builds any of these dataclasses from a nested dict: an unknown
key is a :class:`~lbdu_gtsam.errors.DataError` naming it (as a dotted path) and the
valid keys, a choice must be one of its Enum's words, and numbers, flags and strings
must have their type. :func:`to_mapping` is the inverse (plain types only).
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from types import NoneType, UnionType
from typing import Any, TypeVar

from lbdu_gtsam.choices import BatchInit
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.msckf.filter import MsckfOptions
from lbdu_gtsam.smoother.graph import GraphOptions
from lbdu_gtsam.vision.motion import RestOptions

T = TypeVar("T")


@dataclass(frozen=True)
class CameraOptions:
    """``sigma_px``: feature noise std in px (isotropic in the image), for both
    estimators and the rest test. ``T_BC`` (4x4 rows, camera pose in the body frame)
    and ``fx`` (px) override the sequence calibration; with ``fx`` the camera is a
    distortion-free pinhole (calibration-free tracks). The runner sets ``T_BC`` to a
    track file's own extrinsics (:func:`lbdu_gtsam.vision.rig.file_extrinsics`)."""

    sigma_px: float = 1.0
    T_BC: tuple[tuple[float, ...], ...] | None = None
    fx: float | None = None

    def __post_init__(self) -> None:
        if not self.sigma_px > 0:
            raise DataError("options", f"expected sigma_px > 0, got {self.sigma_px!r}",
                            field="camera.sigma_px")
        if self.fx is not None and not self.fx > 0:
            raise DataError("options", f"expected fx > 0 px, got {self.fx!r}", field="camera.fx")
        if self.T_BC is not None and (len(self.T_BC) != 4 or any(len(r) != 4 for r in self.T_BC)):
            raise DataError("options", "expected T_BC as 4 rows of 4 numbers", field="camera.T_BC")


@dataclass(frozen=True)
class BatchOptions:
    """``init``: the batch's initial values (:class:`~lbdu_gtsam.choices.BatchInit`);
    ``iterations``: Levenberg-Marquardt's iteration limit."""

    init: BatchInit = BatchInit.SMOOTHER
    iterations: int = 50


@dataclass(frozen=True)
class EstimatorOptions:
    """Every setting the estimators read (module doc)."""

    msckf: MsckfOptions = field(default_factory=MsckfOptions)
    smoother: GraphOptions = field(default_factory=GraphOptions)
    batch: BatchOptions = field(default_factory=BatchOptions)
    rest: RestOptions = field(default_factory=RestOptions)
    camera: CameraOptions = field(default_factory=CameraOptions)


def from_mapping(cls: type[T], data: Mapping | None, where: str = "options",
                 prefix: str = "") -> T:
    """``cls`` (a dataclass) from the nested dict ``data``; missing keys keep their
    defaults. ``prefix``: the dotted path of ``data`` itself, for the messages."""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise DataError(where, f"expected a mapping of {cls.__name__} settings, got "
                        f"{type(data).__name__}", field=prefix.rstrip(".") or None)
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = [k for k in data if k not in names]
    if unknown:
        raise DataError(where, f"unknown key '{unknown[0]}'; valid keys: "
                        f"{', '.join(names)}", field=f"{prefix}{unknown[0]}")
    return cls(**{k: _convert(hints[k], v, where, f"{prefix}{k}") for k, v in data.items()})


def _convert(tp: Any, value: Any, where: str, name: str) -> Any:
    """``value`` as type ``tp`` (the field ``name``), or a DataError saying what was expected."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, UnionType):
        if value is None and NoneType in args:
            return None
        (inner,) = [a for a in args if a is not NoneType]
        return _convert(inner, value, where, name)
    if dataclasses.is_dataclass(tp):
        return from_mapping(tp, value, where, f"{name}.")
    if isinstance(tp, type) and issubclass(tp, Enum):
        return tp.parse(value, where, name)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise DataError(where, f"expected a list, got {value!r}", field=name)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, where, name) for v in value)
        if len(value) != len(args):
            raise DataError(where, f"expected {len(args)} values, got {len(value)}", field=name)
        return tuple(_convert(a, v, where, name) for a, v in zip(args, value))
    if tp is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if tp is Path and isinstance(value, (str, Path)):
        return Path(value)
    if tp in (int, bool, str) and type(value) is tp:
        return value
    raise DataError(where, f"expected {getattr(tp, '__name__', tp)}, got {value!r}", field=name)


def to_mapping(obj: Any) -> Any:
    """A dataclass (or a value in one) as plain dicts, lists, strings and numbers."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if f.init}
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (tuple, list)):
        return [to_mapping(v) for v in obj]
    if hasattr(obj, "tolist"):   # numpy arrays and scalars
        return obj.tolist()
    return obj


def overrides(obj: Any, default: Any = None) -> dict:
    """The settings of dataclass ``obj`` that differ from ``default`` (its class's
    defaults), nested like :func:`to_mapping`; {} for a default ``obj``."""
    full, base = to_mapping(obj), to_mapping(default if default is not None else type(obj)())
    return _diff(full, base)


def _diff(full: dict, base: dict) -> dict:
    out = {}
    for k, v in full.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            sub = _diff(v, base[k])
            if sub:
                out[k] = sub
        elif v != base.get(k):
            out[k] = v
    return out
