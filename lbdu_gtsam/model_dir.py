"""A model directory: ``config.json`` (architecture, scales, provenance) + ``state_dict.pt``.

``state_dict.pt`` holds tensors only (``torch.save`` of a state dict) and is read
with ``torch.load(..., weights_only=True)``, so loading never runs pickled code.
One directory serves training, ``lbdu integrate`` and both estimators.
"""

from __future__ import annotations

import json
from pathlib import Path

from lbdu_gtsam.errors import DataError

CONFIG = "config.json"
WEIGHTS = "state_dict.pt"


def save_model(model, path: str | Path, meta: dict | None = None) -> Path:
    """Write ``model`` (:class:`lbdu_gtsam.models.ImuModel`) to directory ``path``."""
    import torch

    from lbdu_gtsam.io.atomic import atomic_path, write_text

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    doc = {"model": model.cfg.to_json(), "meta": meta or {}}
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
        model.load_state_dict(torch.load(weights, weights_only=True, map_location="cpu"))
    except RuntimeError as e:
        raise DataError(weights, f"weights do not match config.json: {str(e).splitlines()[0]}") from None
    return model.eval()
