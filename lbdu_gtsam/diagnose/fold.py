"""``lbdu diagnose --model M --write-model M2``: M plus the accepted effects, as a model.

M2 is M's weights and configuration with the diagnosis's fix appended to M's fixed
calibration (:mod:`lbdu_gtsam.fixed_calibration`; M's own folded effects, if any,
stay first: the new ones were fitted on samples they had corrected). With
``retrain``, the downstream stages (Linear, bias ODE, noise net) then continue on
the corrected measurements of M's training split, through the trainer's ``init``
path (:func:`lbdu_gtsam.training.trainer.train`, as ``lbdu train --init M2``), with
M's preset, stages and seed. M2 is written whole or not at all (one rename) and never
over an existing non-empty folder unless ``--overwrite``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.fixed_calibration import FixedCalibration


def check_new_model_dir(out: str | Path, model_dir: str | Path, overwrite: bool) -> Path:
    """Refuse (before any work) an ``out`` that holds anything, without ``overwrite``,
    and one that is, or holds, the input model ``model_dir``."""
    out, src = Path(out), Path(model_dir).resolve()
    if out.exists() and not out.is_dir():
        raise DataError(out, "exists and is not a folder (--write-model names a new model "
                        "directory)")
    real = out.resolve()
    if real == src or real in src.parents:
        raise DataError(out, f"--write-model would replace the input model {model_dir}; "
                        "choose another folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise DataError(out, "not empty (it holds an earlier model); pass --overwrite to "
                        "replace it, or choose another --write-model")
    return out


def write_model(model_dir: str | Path, out: str | Path, fix: FixedCalibration,
                retrain: bool = False) -> Path:
    """Write M2 = ``model_dir`` + ``fix`` to ``out`` (atomically); ``retrain``: continue
    M's stages on its training split, corrected (module doc)."""
    from lbdu_gtsam.io.atomic import atomic_path
    from lbdu_gtsam.model_dir import load_model, read_meta, save_model

    model = load_model(model_dir)
    model.calibration = model.calibration.then(fix)
    meta = {**read_meta(model_dir),
            "folded": {"from_model": str(model_dir), "by": "lbdu diagnose --write-model",
                       "effects": [e.name for e in fix.effects], "retrained": retrain}}
    with atomic_path(out) as tmp:
        if not retrain:
            save_model(model, tmp, meta)
        else:
            with tempfile.TemporaryDirectory(prefix=".fold-", dir=Path(out).parent) as folded:
                save_model(model, folded, meta)
                _retrain(folded, tmp, meta, model_dir)
    return Path(out)


def _retrain(folded: str | Path, out: Path, meta: dict, model_dir: str | Path) -> None:
    """M's stages again from ``folded`` (weights and calibration), into ``out``."""
    from lbdu_gtsam.choices import NoiseFloor
    from lbdu_gtsam.cli.train import find_split
    from lbdu_gtsam.io.asl import load_sequence
    from lbdu_gtsam.model_dir import domain_meta, load_model
    from lbdu_gtsam.training.data import prepare
    from lbdu_gtsam.training.trainer import preset_named_by, train

    cfg = load_model(folded).cfg
    try:
        data, stages, seed = Path(meta["data"]), list(meta["stages"]), int(meta.get("seed", 0))
        preset = preset_named_by(meta["preset"])
        if preset is None:
            raise KeyError("preset")
    except (KeyError, TypeError):
        raise DataError(model_dir, "--retrain needs a model from `lbdu train` (meta.data, "
                        "meta.stages and one of its presets in config.json)",
                        field="meta") from None
    seqs = [load_sequence(p) for p in find_split(data, cfg.dataset, "train")]
    train([prepare(s) for s in seqs], out, stages=stages, preset=preset, noise=seqs[0].noise,
          dataset=cfg.dataset, seed=seed, init=folded, ode_input=str(cfg.ode_input),
          val_fraction=float(meta.get("val_fraction", 0.0)),
          noise_floor=meta.get("noise_floor", NoiseFloor.DATASHEET),
          meta={"data": str(data), "folded": meta["folded"], **domain_meta(seqs),
                "init": f"{model_dir} + folded calibration"})
