"""Open-loop integration of one sequence from its ground-truth initial state (no vision).

Modes and their initial gyro bias ``b0`` (one rule, :func:`lbdu_gtsam.training.data.initial_bias`,
so every mode that takes a b0 gets the same one):

- ``raw``: the measurements as they are (b = 0).
- ``raw-static``: constant ``b0`` (EuRoC: mean gyro of the first 1 s at rest).
- ``linear``: the model directory's Linear calibration ``A u~ + c`` (no b0).
- a model's fixed calibration (folded effects, :mod:`lbdu_gtsam.fixed_calibration`)
  goes first in ``linear`` and ``learned``, and its gravity replaces 9.81
  (:func:`gravity_of`).
- ``learned``: the bias ODE rolled from ``b0`` at the first IMU sample, sample by
  sample as an estimator does (:class:`lbdu_gtsam.imu_model.LearnedBiasDynamics`),
  subtracted from the model's measurements (Linear-calibrated for ``ode_input``
  'linear'; b0 is then the rule applied to the calibrated gyro).

Integration starts at the first IMU sample the ground truth covers and uses the
torch preintegration (float64), the same recursion the models were trained with, on
the step inputs of ``integration`` (:mod:`lbdu_gtsam.integration`).
AOE_k = ``|Log(R^_k^T R_k)|`` in degrees at every covered IMU sample.
"""

from __future__ import annotations

import numpy as np

from lbdu_gtsam.choices import Integration, OpenLoopMode
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.imu_gaps import ImuGapOptions, check_gaps
from lbdu_gtsam.imu_model import LearnedBiasDynamics, calibrated_imu, ode_measurements
from lbdu_gtsam.integration import interval_inputs
from lbdu_gtsam.training.data import STARTS_AT_REST, gt_at_imu, initial_bias
from lbdu_gtsam.types import GRAVITY_MPS2, Sequence, seconds


def gravity_of(mode: str, model=None) -> float:
    """The gravity magnitude (m/s^2) ``mode`` integrates with: the model's (a folded
    ``gravity_magnitude``) in the modes that use the model, else 9.81."""
    uses_model = OpenLoopMode.parse(mode, "--mode") in ("linear", "learned")
    return model.calibration.gravity_mps2 if uses_model and model is not None else GRAVITY_MPS2


def corrected_imu(seq: Sequence, mode: str, model=None) -> tuple[np.ndarray, np.ndarray]:
    """Corrected gyro (N,3) rad/s and accel (N,3) m/s^2 of ``mode``."""
    import torch

    w, a = seq.imu.gyro_radps, seq.imu.accel_mps2
    mode = OpenLoopMode.parse(mode, "--mode")
    if mode == "raw":
        return w, a
    if mode == "raw-static":
        if seq.dataset not in STARTS_AT_REST:
            raise DataError(seq.path, "raw-static needs a sequence that starts at rest (EuRoC, "
                            "simulated); "
                            f"this one is {seq.dataset!r}")
        b0 = initial_bias(seq.imu, seq.dataset)
        return w - b0[:3], a - b0[3:]
    if model is None:
        raise DataError(seq.path, f"mode '{mode}' needs --model")
    imu = calibrated_imu(model, seq.imu)
    w, a = imu.gyro_radps, imu.accel_mps2
    if mode == "linear":
        with torch.no_grad():
            u = torch.as_tensor(np.c_[w, a], dtype=model.cfg.torch_dtype)
            c = model.linear(u).double().numpy()
        return c[:, :3], c[:, 3:]
    m = ode_measurements(model, imu)   # learned
    b = LearnedBiasDynamics(model, imu).trajectory(initial_bias(m, seq.dataset),
                                                        progress="learned bias ODE")
    return m.gyro_radps - b[:, :3], m.accel_mps2 - b[:, 3:]


def integrate_mode(seq: Sequence, mode: str, model=None, *, full: bool = False,
                   max_imu_gap_s: float | None = None,
                   integration: Integration | str | None = None) -> tuple[dict, Integration]:
    """``lbdu integrate``: ``mode``'s corrected samples (:func:`corrected_imu`) integrated
    open loop (:func:`open_loop`) by ``integration`` (None: the model's scheme,
    :func:`~lbdu_gtsam.model_dir.resolve_integration`) with the mode's gravity
    (:func:`gravity_of`); returns the result and the scheme used."""
    from lbdu_gtsam.model_dir import resolve_integration

    scheme = resolve_integration(integration, model)
    w, a = corrected_imu(seq, mode, model)
    return open_loop(seq, w, a, full=full, max_imu_gap_s=max_imu_gap_s, integration=scheme,
                     gravity_mps2=gravity_of(mode, model)), scheme


def open_loop(seq: Sequence, w: np.ndarray, a: np.ndarray, full: bool = False,
              max_imu_gap_s: float | None = None,
              integration: Integration = Integration.MIDPOINT,
              gravity_mps2: float = GRAVITY_MPS2) -> dict:
    """Integrate from the GT state at the first covered sample; errors against GT.
    ``gravity_mps2``: the gravity magnitude (:func:`gravity_of`).

    An IMU gap longer than ``max_imu_gap_s`` (:mod:`lbdu_gtsam.imu_gaps`; nothing
    bridges one without vision) is a :class:`DataError` naming it.

    ``w``, ``a``: the corrected samples (:func:`corrected_imu`).
    Returns ``t_s`` (M,) since that sample, ``aoe_deg`` (M,), summary ``mean``/``max``/``rms``
    (deg), and with ``full`` position/velocity error norms (m, m/s) and their summaries.
    """
    import torch

    from lbdu_gtsam import torch_so3
    from lbdu_gtsam.preintegration import predict, preintegrate

    R_gt, v_gt, p_gt, _ = gt_at_imu(seq)
    ok = np.isfinite(R_gt).all((1, 2)) & np.isfinite(p_gt).all(1)
    if not ok.any():
        raise DataError(seq.path, "ground truth covers no IMU sample")
    k0 = int(np.argmax(ok))
    check_gaps(seq.imu.t_ns, seq.t0_ns, ImuGapOptions(max_imu_gap_s),
               (int(seq.imu.t_ns[k0]), int(seq.imu.t_ns[-1])), bridgeable=False)
    if full and not np.isfinite(v_gt[k0]).all():
        raise DataError(seq.path, "no ground-truth velocity at the start for --full")
    dt = np.diff(seconds(seq.imu.t_ns, seq.t0_ns))[k0:]
    T = torch.float64
    with torch.no_grad():
        dt_t = torch.as_tensor(dt, dtype=T)
        ws, as_ = interval_inputs(torch.as_tensor(w[k0:], dtype=T),
                                  torch.as_tensor(a[k0:], dtype=T), dt_t, integration)
        pre = preintegrate(ws, as_, dt_t)
        R, v, p = predict(torch.as_tensor(R_gt[k0], dtype=T), torch.as_tensor(v_gt[k0], dtype=T),
                          torch.as_tensor(p_gt[k0], dtype=T), pre, gravity_mps2)
        m = ok[k0:]
        err = torch_so3.log(torch.as_tensor(R_gt[k0:][m], dtype=T).transpose(-1, -2) @ R[m])
    aoe = np.degrees(np.linalg.norm(err.numpy(), axis=1))
    out = {"sequence": seq.name, "t_s": seconds(seq.imu.t_ns[k0:][m], int(seq.imu.t_ns[k0])),
           "aoe_deg": aoe, "aoe_mean_deg": float(aoe.mean()), "aoe_max_deg": float(aoe.max()),
           "aoe_rms_deg": float(np.sqrt(np.mean(aoe ** 2)))}
    if full:
        mv = m & np.isfinite(v_gt[k0:]).all(1)
        pe = np.linalg.norm(p.numpy()[m] - p_gt[k0:][m], axis=1)
        ve = np.linalg.norm(v.numpy()[mv] - v_gt[k0:][mv], axis=1)
        out.update(pos_err_m=pe, vel_err_mps=ve, pos_mean_m=float(pe.mean()),
                   pos_max_m=float(pe.max()), vel_mean_mps=float(ve.mean()),
                   vel_max_mps=float(ve.max()))
    return out
