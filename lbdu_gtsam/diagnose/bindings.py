"""The diagnosis's :class:`~lbdu_gtsam.diagnose.residuals.InputModel` of a model directory.

Modes (``lbdu diagnose --model DIR --mode``), the same as ``lbdu integrate``'s:

- ``raw``: the measurements, datasheet noise (:class:`~.residuals.RawInputs`; the
  model directory is not read).
- ``linear``: the directory's Linear calibration ``A u~ + c``, datasheet noise
  (the paper's Linear baseline has no noise model).
- ``learned``: what the estimators get from ``imu_model.bind(bias='learned',
  noise='learned')``: the bias ODE rolled from ``b0`` over the whole sequence and
  subtracted from the model's measurements (Linear-calibrated for
  ``ode_input='linear'``), whitened by the learned densities.

The learned bias enters the residual as a function of time, held fixed when the
input Jacobian is taken (:func:`~.residuals.input_jacobian`): its response to an
input perturbation is integrated at the ODE's rate scale (1e-5 rad/s^2), orders
below the perturbation's direct effect over one window.

A model with folded effects (``lbdu diagnose --write-model``,
:mod:`lbdu_gtsam.fixed_calibration`): its fixed calibration is applied to the raw
samples of every sequence first (:meth:`ModelBinding.calibrate`, the path ``bind``
takes), then the modes above read them; a folded ``gravity_magnitude`` is the
binding's :attr:`ModelBinding.gravity_mps2`.

``b0``: the training rule (:func:`lbdu_gtsam.training.data.initial_bias`) on the
first sample. A stretch cut out of a longer sequence (the pipeline's second
halves) does not start at rest; it starts from the full sequence's rolled bias at
its first sample, when the full sequence was registered (``sequences``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Iterable

import numpy as np
import torch

from lbdu_gtsam.choices import Integration, ModelMode
from lbdu_gtsam.diagnose.residuals import InputModel, RawInputs
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.fixed_calibration import FixedCalibration
from lbdu_gtsam.imu_model import BoundImuModel, bind, calibrated_imu, fixed_noise_psd
from lbdu_gtsam.types import Sequence


class ModelInputs:
    """Corrected inputs ``measure(u) - b[idx]`` and per-sample noise ``psd[idx]``.

    ``measure`` maps raw ``[gyro rad/s, accel m/s^2]`` (..., 6) float64 to the
    model's measurements, differentiably; ``b`` (N,6) the bias subtracted (or None),
    ``psd`` (N,6) densities squared, (rad/s)^2/Hz and (m/s^2)^2/Hz; ``walk_psd`` (6,)
    the bias-walk densities squared; ``gt_var`` (9,) the GT floor or None
    (:class:`~.residuals.InputModel`).
    """

    def __init__(self, measure, b: np.ndarray | None, psd: np.ndarray,
                 integration: Integration, walk_psd: np.ndarray,
                 gt_var: np.ndarray | None = None) -> None:
        self.integration = integration
        self.walk_psd = np.asarray(walk_psd, dtype=float)
        self.gt_var = gt_var
        self._measure = measure
        self._b = None if b is None else torch.as_tensor(b, dtype=torch.float64)
        self._psd = torch.as_tensor(psd, dtype=torch.float64)

    def corrected(self, u: torch.Tensor, idx: np.ndarray) -> torch.Tensor:
        uc = self._measure(u)
        return uc if self._b is None else uc - self._b[torch.as_tensor(idx)]

    def noise_psd(self, idx: np.ndarray) -> torch.Tensor:
        return self._psd[torch.as_tensor(idx)]


def _gt_floor(model_dir: str | Path) -> np.ndarray | None:
    """(9,) the GT floor variances [phi, v, p] stage 3 fitted (``meta.gt_noise_sigma``),
    or None for a directory without them: the learned claims are tested as trained."""
    from lbdu_gtsam.model_dir import read_meta

    sigma = read_meta(model_dir).get("gt_noise_sigma")
    if sigma is None:
        return None
    try:
        var = np.square(np.concatenate([np.asarray(sigma[k], float) for k in ("phi", "v", "p")]))
    except (KeyError, TypeError, ValueError):
        var = None
    if var is None or var.shape != (9,) or not np.all(np.isfinite(var)):
        raise DataError(model_dir, "expected 3 finite sigmas each for phi, v, p",
                        field="meta.gt_noise_sigma")
    return var


def _in_dtype(module, dtype: torch.dtype):
    """``module`` applied to float64 inputs in the model's dtype, result back in float64."""
    return lambda u: module(u.to(dtype)).to(torch.float64)


class ModelBinding:
    """A :data:`~lbdu_gtsam.diagnose.pipeline.ModelFactory` for one model directory.

    Binding is cached per sample array (the pipeline asks for the same sequence's
    model once per window length), so the ODE rollout and the uncertainty net run
    once per distinct sequence. ``integration``: the residuals' scheme; None: the model
    directory's (:func:`~lbdu_gtsam.model_dir.resolve_integration`).
    """

    def __init__(self, model_dir: str | Path | None, mode: str = "learned",
                 sequences: Iterable[Sequence] = (),
                 integration: Integration | None = None) -> None:
        from lbdu_gtsam.model_dir import resolve_integration

        self.mode = mode = ModelMode.parse(mode, "--mode")
        self.integration = resolve_integration(integration, model_dir)
        self.model = None
        if mode != "raw":
            if model_dir is None:
                raise DataError("--mode", f"mode '{mode}' needs --model (a model directory)")
            from lbdu_gtsam.model_dir import load_model
            self.model = load_model(model_dir)
            # Only the inputs are differentiated; the weights are constants here.
            self.model.requires_grad_(False)
            # The residuals read the samples the model's Linear, ODE and noise net read:
            # the fixed calibration goes on the sequence first (:meth:`calibrate`), and
            # the binding is the model's stages alone.
            self.calibration, self.model.calibration = self.model.calibration, FixedCalibration()
            self.gt_var = _gt_floor(model_dir) if mode == "learned" else None
        # Raw samples id -> (those samples, their calibration): the raw samples are kept
        # with the entry so the id is never reused; calibrating the same samples again
        # (the callers do) returns the same calibrated samples, which the cache knows.
        self._calibrated: dict[int, tuple[object, object]] = {}
        self._full = {s.name: self.calibrate(s) for s in sequences}
        self._cache: dict[int, tuple[object, InputModel]] = {}
        self._full_bias: dict[str, np.ndarray] = {}

    calibration: FixedCalibration = FixedCalibration()
    gt_var: np.ndarray | None = None

    @property
    def gravity_mps2(self) -> float:
        """The model's gravity magnitude (a folded ``gravity_magnitude``, else 9.81)."""
        return self.calibration.gravity_mps2

    def calibrate(self, seq: Sequence) -> Sequence:
        """``seq`` with the model's fixed calibration removed from its raw samples (the
        path of :func:`lbdu_gtsam.imu_model.calibrated_imu`); call it on every sequence
        before the pipeline (raw mode: the model is not used, ``seq`` itself)."""
        if self.model is None or not self.calibration.effects:
            return seq
        hit = self._calibrated.get(id(seq.imu))
        if hit is None:
            self.model.calibration = self.calibration
            try:
                hit = (seq.imu, calibrated_imu(self.model, seq.imu))
            finally:
                self.model.calibration = FixedCalibration()
            self._calibrated[id(seq.imu)] = hit
        return dataclasses.replace(seq, imu=hit[1])

    def __call__(self, seq: Sequence) -> InputModel:
        hit = self._cache.get(id(seq.imu))
        if hit is None:
            # The samples object is kept with the entry, so its id is never reused.
            hit = (seq.imu, self._bind(seq))
            self._cache[id(seq.imu)] = hit
        return hit[1]

    def _bind(self, seq: Sequence) -> InputModel:
        if self.mode == "raw":
            return RawInputs(seq.noise, self.integration)
        dtype = self.model.cfg.torch_dtype
        if self.mode == "linear":
            return ModelInputs(_in_dtype(self.model.linear, dtype), None,
                               fixed_noise_psd(seq.noise, len(seq.imu)), self.integration,
                               seq.noise.walk_psd())
        bound = self._bound(seq)
        b = bound.bias.trajectory(self._b0(seq, bound))
        return ModelInputs(_in_dtype(self.model.ode_measurements, dtype), b, bound.noise_psd,
                           self.integration, bound.bias_walk_psd, self.gt_var)

    def _bound(self, seq: Sequence) -> BoundImuModel:
        return bind(seq.imu, self.model, bias="learned", noise="learned", noise_params=seq.noise,
                    integration=self.integration)

    def _b0(self, seq: Sequence, bound: BoundImuModel) -> np.ndarray:
        from lbdu_gtsam.training.data import initial_bias

        full = self._full.get(seq.name)
        t_first = int(seq.imu.t_ns[0])
        if full is None or int(full.imu.t_ns[0]) == t_first:
            return initial_bias(bound.imu, seq.dataset)
        k0 = int(np.searchsorted(full.imu.t_ns, t_first))
        if k0 >= len(full.imu) or int(full.imu.t_ns[k0]) != t_first:
            return initial_bias(bound.imu, seq.dataset)
        if seq.name not in self._full_bias:
            fb = self._bound(full)
            self._full_bias[seq.name] = fb.bias.trajectory(initial_bias(fb.imu, full.dataset))
        return self._full_bias[seq.name][k0]
