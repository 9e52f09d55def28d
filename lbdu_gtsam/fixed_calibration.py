"""A model's fixed calibration: effects the diagnosis found, folded into the model.

``lbdu diagnose --model M --write-model M2`` writes M2 = M plus the accepted
effects as a :class:`FixedCalibration`, in ``config.json``'s ``meta.calibration``.
It is applied to the *raw* samples before anything the model computes (Linear,
bias ODE, uncertainty net), each term removed with its catalogue candidate's
``correct`` in the stored order, by :func:`lbdu_gtsam.imu_model.calibrated_imu`,
the one place every consumer goes through (``bind``: run, experiment, the
estimators; ``lbdu integrate``; the diagnosis; training with ``--init``).
``gravity_magnitude`` is not a property of the samples: it becomes the model's
gravity constant (:attr:`FixedCalibration.gravity_mps2`), which the estimators and
the open-loop integration use instead of 9.81.

Each effect keeps its value, its standard error and where it was fitted (the
sequences and the split), so a chain M -> M2 -> M3 stays documented. A model
directory from before this record has no ``meta.calibration``: the empty
calibration, which leaves the samples untouched.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.types import GRAVITY_MPS2, ImuSamples

META_KEY = "calibration"
GRAVITY_TERM = "gravity_magnitude"


@dataclass(frozen=True)
class FoldedEffect:
    """One folded effect: ``value`` and ``stderr`` in the candidate's units (its labels'
    order), fitted on the ``sequences`` named, ``split`` saying how (in words)."""

    name: str
    value: tuple[float, ...]
    stderr: tuple[float, ...]
    sequences: tuple[str, ...]
    split: str

    def to_json(self) -> dict:
        from lbdu_gtsam.diagnose.candidates import CANDIDATES

        c = CANDIDATES[self.name]
        return {"name": self.name, "value": list(self.value), "stderr": list(self.stderr),
                "labels": list(c.labels), "unit": c.unit,
                "fitted_on": {"sequences": list(self.sequences), "split": self.split}}


@dataclass(frozen=True)
class FixedCalibration:
    """Ordered folded effects (empty: a model without a calibration)."""

    effects: tuple[FoldedEffect, ...] = ()

    @property
    def gravity_mps2(self) -> float:
        return GRAVITY_MPS2 + sum(e.value[0] for e in self.effects if e.name == GRAVITY_TERM)

    @property
    def sample_terms(self) -> list[tuple[str, np.ndarray]]:
        return [(e.name, np.asarray(e.value)) for e in self.effects if e.name != GRAVITY_TERM]

    def apply(self, imu: ImuSamples) -> ImuSamples:
        """Raw samples with every sample term removed, in order (gravity excluded)."""
        from lbdu_gtsam.diagnose.candidates import CANDIDATES

        for name, value in self.sample_terms:
            imu = CANDIDATES[name]().correct(imu, value)
        return imu

    def then(self, more: "FixedCalibration") -> "FixedCalibration":
        """This calibration followed by ``more`` (fitted on samples this one corrected)."""
        return FixedCalibration(self.effects + more.effects)

    def to_json(self) -> dict:
        return {"effects": [e.to_json() for e in self.effects],
                "gravity_mps2": self.gravity_mps2,
                "applied": "to the raw samples, in order, before Linear, bias ODE and noise "
                           "net; gravity_magnitude as the gravity constant"}

    @classmethod
    def from_meta(cls, meta: dict, where: object) -> "FixedCalibration":
        """The calibration recorded in a model directory's ``meta`` (none: empty)."""
        doc = meta.get(META_KEY)
        if doc is None:
            return cls()
        try:
            return cls(tuple(_effect(e, i, where) for i, e in enumerate(doc["effects"])))
        except (KeyError, TypeError) as e:
            raise DataError(where, f"expected meta.calibration {{effects: [{{name, value, "
                            f"stderr, fitted_on}}]}} ({e!r})", field="meta.calibration") from None


def _effect(doc: dict, i: int, where: object) -> FoldedEffect:
    from lbdu_gtsam.diagnose.candidates import CANDIDATES

    name, at = doc["name"], f"meta.calibration.effects[{i}]"
    if name not in CANDIDATES:
        raise DataError(where, f"unknown effect {name!r}; expected one of {', '.join(CANDIDATES)}",
                        field=f"{at}.name")
    q = len(CANDIDATES[name].labels)
    value, stderr = (np.asarray(doc[k], float).ravel() for k in ("value", "stderr"))
    for key, v in (("value", value), ("stderr", stderr)):
        if v.shape != (q,) or not np.all(np.isfinite(v)):
            raise DataError(where, f"expected {q} finite numbers ({', '.join(CANDIDATES[name].labels)})",
                            field=f"{at}.{key}")
    fit = doc["fitted_on"]
    return FoldedEffect(name, tuple(value.tolist()), tuple(stderr.tolist()),
                        tuple(str(s) for s in fit["sequences"]), str(fit["split"]))
