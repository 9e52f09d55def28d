"""Synthetic visual-inertial data exactly matching the MSCKF's assumptions, for its tests.

The truth is integrated from chosen body rates and world accelerations with the
zero-order-hold scheme the filter models (written here with scipy's Rotation, not
with the package's code); measured IMU = truth + random-walk bias + white noise
at the given densities; features are exact projections of fixed landmarks plus
Gaussian pixel noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from lbdu_gtsam.types import (EUROC_NOISE, GRAVITY_MPS2, CameraCalib, GroundTruth, ImuNoise,
                              ImuSamples, Sequence)
from lbdu_gtsam.vision.tracks import FeatureTracks

FX, FY, CX, CY = 450.0, 450.0, 376.0, 240.0
T0_NS = 1_000_000_000_000


@dataclass
class Synthetic:
    seq: Sequence
    tracks: FeatureTracks
    R_WB: np.ndarray      # (N,3,3) at the IMU stamps
    v_WB: np.ndarray
    p_WB: np.ndarray
    b: np.ndarray         # (N,6) [b_g, b_a]


def t_bc() -> np.ndarray:
    """Camera looking along body +x, slightly offset."""
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T[:3, 3] = [0.05, -0.02, 0.01]
    return T


def make(duration_s: float = 10.0, seed: int = 0, noise: ImuNoise = EUROC_NOISE,
         sigma_px: float = 1.0, n_landmarks: int = 800, imu_noise: bool = True) -> Synthetic:
    rng = np.random.default_rng(seed)
    dt = 0.005
    n = int(round(duration_s / dt)) + 1
    t_s = np.arange(n) * dt
    ph = rng.uniform(0, 2 * np.pi, 6)
    w_B = np.c_[0.3 * np.sin(0.9 * t_s + ph[0]), 0.3 * np.cos(0.7 * t_s + ph[1]),
                0.5 * np.sin(0.5 * t_s + ph[2])]
    amp, om = np.array([0.6, 0.6, 0.3]), np.array([0.8, 0.6, 1.1])
    acc_W = amp * np.sin(om * t_s[:, None] + ph[3:])
    g = np.array([0.0, 0.0, -GRAVITY_MPS2])
    R = np.empty((n, 3, 3))
    v = np.zeros((n, 3))
    p = np.zeros((n, 3))
    R[0] = Rotation.from_rotvec(rng.normal(0, 0.2, 3)).as_matrix()
    v[0] = -amp / om * np.cos(ph[3:])   # zero-mean velocity: the body stays near the origin
    for k in range(n - 1):
        R[k + 1] = R[k] @ Rotation.from_rotvec(w_B[k] * dt).as_matrix()
        v[k + 1] = v[k] + acc_W[k] * dt
        p[k + 1] = p[k] + v[k] * dt + 0.5 * acc_W[k] * dt * dt
    a_B = np.einsum("nji,nj->ni", R, acc_W - g)   # specific force R^T (a_W - g)

    b = np.zeros((n, 6))
    b[0] = np.r_[rng.normal(0, 0.002, 3), rng.normal(0, 0.02, 3)]
    walk = np.r_[np.full(3, noise.gyro_walk), np.full(3, noise.accel_walk)]
    white = np.r_[np.full(3, noise.gyro_noise), np.full(3, noise.accel_noise)]
    scale = 1.0 if imu_noise else 0.0
    b[1:] = b[0] + np.cumsum(scale * walk * np.sqrt(dt) * rng.standard_normal((n - 1, 6)), 0)
    meas = np.c_[w_B, a_B] + b + scale * white / np.sqrt(dt) * rng.standard_normal((n, 6))

    t_ns = T0_NS + np.round(t_s * 1e9).astype(np.int64)
    imu = ImuSamples(t_ns, meas[:, :3], meas[:, 3:])
    q_xyzw = Rotation.from_matrix(R).as_quat()
    gt = GroundTruth(t_ns, p.copy(), np.c_[q_xyzw[:, 3], q_xyzw[:, :3]], v.copy(),
                     b[:, :3].copy(), b[:, 3:].copy())
    T_BC = t_bc()
    calib = CameraCalib(np.array([FX, FY, CX, CY]), "radtan", np.zeros(4), (752, 480), T_BC, 20.0)
    cam_idx = np.arange(0, n, 10)

    # Landmarks on a shell around the trajectory, seen by a 752x480 camera.
    d = rng.standard_normal((n_landmarks, 3))
    L_W = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(4.0, 8.0, (n_landmarks, 1))
    frames, ids, xy = [], [], []
    for f, k in enumerate(cam_idx):
        R_WC = R[k] @ T_BC[:3, :3]
        p_WC = p[k] + R[k] @ T_BC[:3, 3]
        P_C = (L_W - p_WC) @ R_WC
        z = P_C[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = P_C[:, :2] / z[:, None]
        u = FX * x[:, 0] + CX
        vv = FY * x[:, 1] + CY
        vis = (z > 0.3) & (u > 0) & (u < 752) & (vv > 0) & (vv < 480)
        sel = np.nonzero(vis)[0]
        frames.append(np.full(len(sel), f))
        ids.append(sel)
        xy.append(x[sel] + sigma_px / FX * rng.standard_normal((len(sel), 2)))
    xy_a = np.concatenate(xy)
    uv = np.c_[FX * xy_a[:, 0] + CX, FY * xy_a[:, 1] + CY]
    tracks = FeatureTracks(t_ns[cam_idx], np.concatenate(frames), np.concatenate(ids).astype(np.int64),
                           uv, xy_a)
    seq = Sequence("synthetic", Path("synthetic"), imu, noise, gt, t_ns[cam_idx], None, calib, "sim")
    return Synthetic(seq, tracks, R, v, p, b)
