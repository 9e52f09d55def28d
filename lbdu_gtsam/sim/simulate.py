"""``simulate``: a visual-inertial recording without a download, in memory or as an ASL folder.

Pipeline per run: random trajectory (``trajectory``) -> exact ``w``, ``f`` ->
effects (``lbdu_gtsam.effects``, in the order given) -> + bias (motion-dependent
law + random walk) + white noise -> quantization (``imu_errors``). Ground truth
holds the true pose, velocity and the bias actually added.

Randomness: one ``numpy`` Generator per part, spawned from ``SeedSequence(seed)``,
so switching noise or bias off leaves the trajectory (and the rest) unchanged.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from lbdu_gtsam import __version__, so3
from lbdu_gtsam.effects import EFFECTS, apply_effects
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.sim import imu_errors
from lbdu_gtsam.sim.presets import CAM_EVERY, IMU_RATE_HZ, PRESETS, T0_NS, Preset
from lbdu_gtsam.sim.trajectory import MotionSamples, random_trajectory, sample
from lbdu_gtsam.sim.writer import write_asl
from lbdu_gtsam.types import GroundTruth, ImuSamples, Sequence

MAX_DURATION_S = 3600.0


def simulate(out_dir: str | Path | None = None, preset: str = "euroc-like",
             duration_s: float = 60.0, seed: int = 0,
             effects: Iterable[tuple[str, float | np.ndarray]] = (), *, noise: bool = True,
             bias: bool = True, quantize: bool = True,
             declare_effects: bool = False) -> Sequence:
    """Simulate ``duration_s`` s of IMU (200 Hz), ground truth (200 Hz) and camera stamps (20 Hz).

    ``effects``: ``(name, value)`` pairs of :data:`lbdu_gtsam.effects.EFFECTS`
    (see :func:`lbdu_gtsam.effects.parse_effect`). ``noise``/``bias``/``quantize``
    switch off the white noise, the bias (law and walk) and the LSB rounding.
    With ``out_dir`` (a new or empty folder) the run is also written in the ASL
    layout (:mod:`lbdu_gtsam.sim.writer`); effects are recorded only with
    ``declare_effects``. Returns the in-memory :class:`Sequence` (``dataset='sim'``,
    ``path=out_dir``, or ``Path('<memory>')`` when not written).
    """
    _check_settings(preset, duration_s, seed)
    effects = _checked_effects(effects)
    out_dir = _new_folder(out_dir)
    spec = PRESETS[preset]
    rng_traj, rng_turn_on, rng_walk, rng_noise = (
        np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(4))

    step_ns = 1_000_000_000 // IMU_RATE_HZ
    k = np.arange(int(round(duration_s * IMU_RATE_HZ)) + 1)
    t_ns = T0_NS + k.astype(np.int64) * step_ns
    dt_s = step_ns * 1e-9
    motion = sample(random_trajectory(spec.room, duration_s, rng_traj), k * dt_s)

    clean = apply_effects(ImuSamples(t_ns, motion.gyro_B, motion.force_B), effects, motion.R_WB)
    b_on_g, b_on_a = imu_errors.turn_on_bias(spec.bias, rng_turn_on)
    b_g, b_a = (_bias(spec, motion, dt_s, b_on_g, b_on_a, rng_walk) if bias
                else (np.zeros((len(k), 3)), np.zeros((len(k), 3))))
    gyro, accel = _measured(spec, dt_s, clean, b_g, b_a, rng_noise if noise else None, quantize)

    name = out_dir.name if out_dir is not None else f"sim_{preset}_seed{seed}"
    settings = {"generator": "lbdu_gtsam.sim", "version": __version__, "preset": preset,
                "duration_s": float(duration_s), "seed": int(seed), "imu_rate_hz": IMU_RATE_HZ,
                "camera_rate_hz": IMU_RATE_HZ // CAM_EVERY, "white_noise": bool(noise),
                "bias": bool(bias), "quantize": bool(quantize)}
    seq = Sequence(name=name, path=out_dir if out_dir is not None else Path("<memory>"),
                   imu=ImuSamples(t_ns, gyro, accel), noise=spec.noise,
                   gt=_ground_truth(t_ns, motion, b_g, b_a),
                   cam_t_ns=t_ns[::CAM_EVERY], calib=spec.camera, dataset="sim",
                   notes=[f"simulated: {settings}"], imu_sensor=spec.imu_comment)
    declared = None
    if declare_effects:
        declared = [{"name": n, "value": [float(x) for x in v], "units": EFFECTS[n].units}
                    for n, v in effects]
        seq.notes.append(f"effects (declared): {declared}")
    if out_dir is not None:
        write_asl(out_dir, seq, imu_comment=spec.imu_comment,
                  cam_comment=f"simulated camera ({preset}); stamps only, no images",
                  sim_info=settings, declared_effects=declared)
    return seq


def _check_settings(preset: str, duration_s: float, seed: int) -> None:
    if preset not in PRESETS:
        raise DataError("preset", f"unknown preset {preset!r}; expected one of {sorted(PRESETS)}")
    if not (1.0 <= duration_s <= MAX_DURATION_S):
        raise DataError("duration", f"expected 1 to {MAX_DURATION_S:g} s, got {duration_s!r}")
    if int(seed) != seed or seed < 0:
        raise DataError("seed", f"expected a non-negative integer, got {seed!r}")


def _new_folder(out_dir: str | Path | None) -> Path | None:
    if out_dir is None:
        return None
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise DataError(out_dir, "exists and is not an empty folder (expected a new output "
                        "folder, so no stale file survives)")
    return out_dir


def _checked_effects(effects: Iterable[tuple[str, float | np.ndarray]]
                     ) -> list[tuple[str, np.ndarray]]:
    """``effects`` with each value checked (and shaped) by its effect; DataError otherwise."""
    checked = []
    for name, value in effects:
        if name not in EFFECTS:
            raise DataError("effects", f"unknown effect {name!r}; expected one of {list(EFFECTS)}")
        try:
            checked.append((name, EFFECTS[name].check_value(value)))
        except ValueError as e:
            raise DataError("effects", str(e), field=name) from None
    return checked


def _bias(spec: Preset, motion: MotionSamples, dt_s: float, b_on_g: np.ndarray,
          b_on_a: np.ndarray, rng_walk: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Gyro and accel bias (N,3) from the turn-on values: the motion-dependent law plus
    the random walk."""
    u = imu_errors.motion_inputs(motion.gyro_B, motion.force_B, dt_s)
    return imu_errors.bias_trajectory(spec.bias, u, dt_s, b_on_g, b_on_a, spec.noise, rng_walk)


def _measured(spec: Preset, dt_s: float, clean: ImuSamples, b_g: np.ndarray, b_a: np.ndarray,
              rng_noise: np.random.Generator | None, quantize: bool
              ) -> tuple[np.ndarray, np.ndarray]:
    """Gyro (rad/s) and accel (m/s^2) readings: the effect-laden signals plus the bias,
    white noise (``rng_noise``; None: none) and the preset's LSB rounding (``quantize``)."""
    gyro, accel = clean.gyro_radps + b_g, clean.accel_mps2 + b_a
    if rng_noise is not None:
        n_g, n_a = imu_errors.white_noise(len(gyro), spec.noise, dt_s, rng_noise)
        gyro, accel = gyro + n_g, accel + n_a
    if quantize:
        gyro = imu_errors.quantize(gyro, spec.gyro_lsb_radps)
        accel = imu_errors.quantize(accel, spec.accel_lsb_mps2)
    return gyro, accel


def _ground_truth(t_ns: np.ndarray, motion: MotionSamples, b_g: np.ndarray,
                  b_a: np.ndarray) -> GroundTruth:
    q = so3.quat_from_matrix(motion.R_WB)
    # One hemisphere along the run (as EuRoC's), not w >= 0 per sample.
    q *= np.cumprod(np.r_[1.0, np.where(np.sum(q[1:] * q[:-1], -1) < 0, -1.0, 1.0)])[:, None]
    return GroundTruth(t_ns, motion.p_WB, q, motion.v_WB, b_g, b_a)
