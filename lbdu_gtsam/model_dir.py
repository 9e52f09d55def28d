"""A model directory: ``config.json`` (architecture, scales, provenance) + ``state_dict.pt``.

``state_dict.pt`` holds tensors only (``torch.save`` of a state dict) and is read
with ``torch.load(..., weights_only=True)``, so loading never runs pickled code,
and every tensor must be finite (a NaN weight would give NaN estimates with exit 0).
One directory serves training, ``lbdu integrate`` and both estimators.

The model's domain, ``meta.domain`` (written by ``lbdu train``): the dataset kind
(euroc, tumvi, sim), the IMU's name and its rate. A model applied to another kind,
sensor or rate warns once (:func:`check_domain`). Directories from before the
record give the kind of their ``config.json`` (``model.dataset``) only.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from lbdu_gtsam.choices import Integration
from lbdu_gtsam.errors import DataError

if TYPE_CHECKING:
    from lbdu_gtsam.models import ImuModel
    from lbdu_gtsam.types import Sequence

CONFIG = "config.json"
WEIGHTS = "state_dict.pt"


def save_model(model, path: str | Path, meta: dict | None = None) -> Path:
    """Write ``model`` (:class:`lbdu_gtsam.models.ImuModel`) to directory ``path``."""
    import torch

    from lbdu_gtsam.io.atomic import atomic_path, write_text

    from lbdu_gtsam.fixed_calibration import META_KEY

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    meta = dict(meta or {})
    if model.calibration.effects:  # the model carries its folded calibration
        meta[META_KEY] = model.calibration.to_json()
    doc = {"model": model.cfg.to_json(), "meta": meta}
    with atomic_path(path / WEIGHTS) as tmp:  # an interrupted save never leaves half a file
        torch.save(model.state_dict(), tmp)
    write_text(path / CONFIG, json.dumps(doc, indent=2) + "\n")
    return path


def read_meta(path: str | Path) -> dict:
    """The ``meta`` block of ``config.json`` (stages trained, b0 rule, splits...)."""
    return _read_config(Path(path))["meta"]


def _read_config(path: Path) -> dict:
    cfg = path / CONFIG
    if not cfg.is_file():
        raise DataError(path, f"not a model directory: {CONFIG} missing (make one with `lbdu train`)")
    try:
        doc = json.loads(cfg.read_text())
    except json.JSONDecodeError as e:
        raise DataError(cfg, f"invalid JSON: {e.msg}", line=e.lineno) from None
    if not isinstance(doc, dict) or "model" not in doc:
        raise DataError(cfg, "expected an object with a 'model' entry", field="model")
    doc.setdefault("meta", {})
    return doc


def load_model(path: str | Path):
    """Read a model directory into an :class:`~lbdu_gtsam.models.ImuModel` (eval mode)."""
    import torch

    from lbdu_gtsam.models import ImuModel, ModelConfig

    path = Path(path)
    doc = _read_config(path)
    try:
        cfg = ModelConfig.from_json(doc["model"])
    except (TypeError, KeyError) as e:
        raise DataError(path / CONFIG, f"bad model config: {e}", field="model") from None
    weights = path / WEIGHTS
    if not weights.is_file():
        raise DataError(path, f"{WEIGHTS} missing")
    model = ImuModel(cfg)
    try:
        state = torch.load(weights, weights_only=True, map_location="cpu")
        model.load_state_dict(state)
    except RuntimeError as e:
        raise DataError(weights, f"weights do not match config.json: {str(e).splitlines()[0]}") from None
    for name, tensor in state.items():
        bad = int((~torch.isfinite(tensor)).sum()) if tensor.is_floating_point() else 0
        if bad:
            raise DataError(weights, f"{bad} of {tensor.numel()} values are NaN or inf (expected "
                            "finite weights; retrain, or resume from an earlier checkpoint)",
                            field=name)
    from lbdu_gtsam.fixed_calibration import FixedCalibration

    model.calibration = FixedCalibration.from_meta(doc["meta"], path / CONFIG)
    return model.eval()


@dataclass(frozen=True)
class ModelDomain:
    """What a model was trained on: dataset kind, IMU name and rate (None: not recorded)."""

    dataset: str
    sensor: str | None = None
    rate_hz: float | None = None

    def describe(self) -> str:
        extra = [x for x in (self.sensor, f"{self.rate_hz:.4g} Hz" if self.rate_hz else None) if x]
        return self.dataset + (f" ({', '.join(extra)})" if extra else "")


def domain_of(seqs: "list[Sequence]") -> ModelDomain:
    """The domain of training sequences: their kind(s), IMU name(s) and median rate."""
    def one(values: list) -> str | None:
        known = sorted({str(v) for v in values if v is not None})
        return " + ".join(known) if known else None

    rate = float(np.median([s.imu.rate_hz for s in seqs]))
    return ModelDomain(one([s.dataset for s in seqs]) or "unknown",
                       one([s.imu_sensor for s in seqs]), round(rate, 3))


def domain_meta(seqs: "list[Sequence]") -> dict:
    """``{"domain": ...}`` for :func:`save_model`'s ``meta``."""
    return {"domain": asdict(domain_of(seqs))}


def read_domain(path: str | Path) -> ModelDomain:
    """The recorded domain; for older directories, the kind in ``config.json``."""
    doc = _read_config(Path(path))
    d = doc["meta"].get("domain")
    if isinstance(d, dict) and isinstance(d.get("dataset"), str):
        return ModelDomain(d["dataset"], d.get("sensor"), d.get("rate_hz"))
    return ModelDomain(str(doc["model"].get("dataset", "unknown")))


_WARNED: set[tuple[str, str]] = set()
_KNOWN_KINDS = ("euroc", "tumvi", "sim")


def domain_mismatch(model: ModelDomain, seq: "Sequence") -> str | None:
    """What differs between a model's domain and ``seq`` (kind, sensor, rate >10 %), or None."""
    here = ModelDomain(seq.dataset, seq.imu_sensor, round(float(seq.imu.rate_hz), 3))
    differs = []
    if model.dataset != here.dataset and here.dataset in _KNOWN_KINDS:
        differs.append("dataset")
    if model.sensor and here.sensor and model.sensor != here.sensor:
        differs.append("sensor")
    if model.rate_hz and abs(here.rate_hz / model.rate_hz - 1.0) > 0.1:
        differs.append("rate")
    if not differs:
        return None
    return (f"trained on {model.describe()}, applied to {here.describe()} data of {seq.name} "
            f"(other {', '.join(differs)}): its learned bias and noise may not transfer")


class DomainWarning(UserWarning):
    """A model applied outside the data it was trained on."""


def check_domain(path: str | Path, seq: "Sequence") -> None:
    """Warn (once per model directory and dataset kind) when ``seq`` is outside its domain."""
    why = domain_mismatch(read_domain(path), seq)
    key = (str(Path(path).resolve()), seq.dataset)
    if why is not None and key not in _WARNED:
        _WARNED.add(key)
        warnings.warn(f"model {path}: {why}", DomainWarning, stacklevel=2)


def read_integration(path: str | Path) -> Integration:
    """The integration scheme a model directory was trained with (``model.integration``
    in ``config.json``); a directory from before the field: 'zoh', as it was trained."""
    cfg = _read_config(Path(path))
    # The same default as ModelConfig.from_json.
    return Integration.parse(cfg["model"].get("integration", Integration.ZOH),
                             Path(path) / CONFIG, "model.integration")


class IntegrationWarning(UserWarning):
    """A model used under another integration scheme than it was trained with."""


_WARNED_SCHEME: set[tuple[str, str]] = set()


def resolve_integration(requested: "Integration | str | None",
                        model: "str | Path | ImuModel | None") -> Integration:
    """The scheme to integrate with: ``requested`` (``--integration``) if given, else the
    model's (a directory or a loaded model), else midpoint. A request that contradicts
    the model's scheme is honoured and warns once per model and scheme, naming both."""
    if model is None:
        return Integration.MIDPOINT if requested is None else Integration.parse(requested,
                                                                                "--integration")
    if isinstance(model, (str, Path)):
        own, name = read_integration(model), str(Path(model).resolve())
    else:
        own, name = model.cfg.integration, f"model {id(model)}"
    if requested is None:
        return own
    requested = Integration.parse(requested, "--integration")
    if requested != own and (name, requested.value) not in _WARNED_SCHEME:
        _WARNED_SCHEME.add((name, requested.value))
        warnings.warn(f"model {model if isinstance(model, (str, Path)) else 'given'} was "
                      f"trained with --integration {own}, used here with --integration "
                      f"{requested}: its learned bias and noise were fitted to the other "
                      "scheme's residuals", IntegrationWarning, stacklevel=2)
    return requested
