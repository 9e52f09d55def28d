"""The fix: calibration terms applied to raw IMU samples before any model.

An :class:`ImuCalibration` is an ordered list of ``(effect name, value)`` terms,
each removed with its candidate's :meth:`~lbdu_gtsam.diagnose.candidates.Candidate.correct`
(the injection side run backwards). Estimators use it as
``calib.apply(seq.imu)`` before binding a model; the one term that is not a
property of the samples, ``gravity_magnitude``, is returned as
:attr:`ImuCalibration.gravity_mps2` for the estimator's gravity constant instead.
Saved as JSON (``calibration.json`` next to ``diagnosis.json``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lbdu_gtsam.diagnose.candidates import CANDIDATES
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import GRAVITY_MPS2, ImuSamples

GRAVITY_TERM = "gravity_magnitude"


@dataclass
class ImuCalibration:
    """``terms``: ``[(name, value array in the candidate's units)]``, applied in order."""

    terms: list[tuple[str, np.ndarray]] = field(default_factory=list)

    @property
    def gravity_mps2(self) -> float:
        return GRAVITY_MPS2 + sum(float(v[0]) for n, v in self.terms if n == GRAVITY_TERM)

    def apply(self, imu: ImuSamples) -> ImuSamples:
        """Raw samples with every sample-level term removed (gravity excluded)."""
        for name, value in self.terms:
            if name != GRAVITY_TERM:
                imu = CANDIDATES[name]().correct(imu, value)
        return imu

    def to_json(self) -> dict:
        return {"terms": [{"name": n, "value": np.asarray(v).tolist(),
                           "labels": list(CANDIDATES[n].labels), "unit": CANDIDATES[n].unit}
                          for n, v in self.terms],
                "gravity_mps2": self.gravity_mps2}

    def save(self, path: str | Path) -> None:
        from lbdu_gtsam.io.atomic import write_text
        write_text(path, json.dumps(self.to_json(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> "ImuCalibration":
        try:
            doc = json.loads(Path(path).read_text())
            terms = [(t["name"], np.asarray(t["value"], float)) for t in doc["terms"]]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise DataError(path, f"expected a calibration JSON with 'terms': [{{name, value}}] "
                            f"({e})") from None
        for i, (n, v) in enumerate(terms):
            if n not in CANDIDATES:
                raise DataError(path, f"unknown effect {n!r}; expected one of "
                                f"{', '.join(CANDIDATES)}", field=f"terms[{i}].name")
            if v.shape != (len(CANDIDATES[n].labels),):
                raise DataError(path, f"expected {len(CANDIDATES[n].labels)} values "
                                f"({', '.join(CANDIDATES[n].labels)}), got {v.size}",
                                field=f"terms[{i}].value")
        return cls(terms)
