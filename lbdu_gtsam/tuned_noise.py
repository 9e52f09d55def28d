"""The tuned-constant IMU noise (``--noise tuned``): 12 densities fitted on a train split.

What a practitioner tunes by hand, fitted instead by the multi-horizon NLL
(:mod:`lbdu_gtsam.training.horizons`, ``lbdu train --stages ...,tuned``): per axis,
the white densities ``white_psd`` (6,) gyro (rad/s)^2/Hz then accel (m/s^2)^2/Hz and
the bias-walk densities ``walk_psd`` (6,) (rad/s^2)^2/Hz then (m/s^3)^2/Hz, all
continuous-time densities squared (the units of ``ImuNoise.white_psd``/``walk_psd``).
They live in the model directory's ``config.json`` under ``meta.tuned_noise``, with
what the fit saw beside them (horizons, start-bias error, GT floor, final NLL).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lbdu_gtsam.errors import DataError

META_KEY = "tuned_noise"


@dataclass(frozen=True)
class TunedNoise:
    white_psd: np.ndarray
    walk_psd: np.ndarray

    def to_json(self) -> dict:
        return {"white_psd": np.asarray(self.white_psd, float).tolist(),
                "walk_psd": np.asarray(self.walk_psd, float).tolist()}

    @classmethod
    def from_json(cls, doc: object, where: str | Path) -> "TunedNoise":
        """From ``meta.tuned_noise``; a DataError naming the field when it is malformed."""
        if not isinstance(doc, dict):
            raise DataError(where, "expected an object", field=META_KEY)
        vals = {}
        for key in ("white_psd", "walk_psd"):
            try:
                v = np.asarray(doc[key], dtype=float)
            except (KeyError, TypeError, ValueError):
                v = None
            if v is None or v.shape != (6,) or not np.all(np.isfinite(v) & (v > 0)):
                raise DataError(where, "expected 6 positive finite densities",
                                field=f"{META_KEY}.{key}")
            vals[key] = v
        return cls(**vals)


def read_tuned_noise(model_dir: str | Path) -> TunedNoise:
    """The tuned noise of a model directory; a one-line DataError when it has none."""
    from lbdu_gtsam.model_dir import CONFIG, read_meta

    meta = read_meta(model_dir)
    if META_KEY not in meta:
        raise DataError(model_dir, "this model directory has no tuned noise (--noise tuned): fit "
                        "it with `lbdu train --stages tuned --init DIR` (or add 'tuned' to "
                        "--stages)")
    return TunedNoise.from_json(meta[META_KEY], Path(model_dir) / CONFIG)
