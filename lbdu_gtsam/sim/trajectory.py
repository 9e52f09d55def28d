"""Smooth random body trajectories with exact, analytic IMU signals.

Position is a uniform quintic B-spline (C4) whose control points wander through
a room; the convex-hull property of B-splines keeps the path inside the box the
control points are drawn in. Clustered control points give hovers, far-apart
ones aggressive segments. The first control points repeat, so every trajectory
starts at rest and level (like EuRoC, whose recordings begin standing still).

Attitude, two models (:attr:`RoomSpec.attitude`):

- ``"multirotor"``: thrust along body z, so ``z_B`` is the direction of
  ``acc_W - g`` (differential flatness); heading from a quintic yaw spline.
  ``R_WB = [x_B y_B z_B]`` with ``y_B = n(z_B x c(psi))``, ``x_B = y_B x z_B``,
  ``c(psi) = [cos psi, sin psi, 0]`` and ``n(u) = u / |u|``.
- ``"handheld"``: ``R_WB = Rz(psi) Exp(phi)`` with a quintic rotation-vector
  spline ``phi`` for free roll/pitch, as a hand-carried rig moves.

Body angular velocity is ``vee(R_WB^T dR_WB/dt)`` with ``dR_WB/dt`` from the
chain rule through the spline derivatives (jerk for the multirotor), and the
specific force is ``f_B = R_WB^T (acc_W - g_W)``: both exact up to float
rounding, no finite differences.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline

from lbdu_gtsam import so3
from lbdu_gtsam.types import GRAVITY_MPS2

DEGREE = 5  # quintic: C4, so jerk (in w) and snap are continuous
G_W = np.array([0.0, 0.0, -GRAVITY_MPS2])


@dataclass(frozen=True)
class RoomSpec:
    """Where and how the body moves.

    ``lo``/``hi`` (3,) m: the box the control points (hence the path) stay in;
    ``knot_s``: control-point spacing in time, s; ``step_m``: per-knot control
    point step (min, max) m for (hover, moderate, aggressive) segments;
    ``yaw_step_rad``: per-knot yaw step (max) for the same three;
    ``phase_weights``: probability of each segment kind; ``phase_knots``:
    (min, max) knots per segment; ``rest_s``: the still start, s;
    ``tilt_step_rad``: per-knot roll/pitch step (max) of the handheld
    rotation-vector spline, scaled by ``kind / 2`` (0 hover, 0.5 moderate,
    1 aggressive): a hover adds no tilt, it holds the tilt it began with;
    ``tilt_max_rad``: the bound of each tilt component. Both are unused by the
    multirotor model (thrust sets the tilt).
    """

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    attitude: str  # "multirotor" | "handheld"
    knot_s: float
    step_m: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
    yaw_step_rad: tuple[float, float, float]
    phase_weights: tuple[float, float, float]
    phase_knots: tuple[int, int]
    rest_s: float = 2.0
    tilt_step_rad: float = 0.0
    tilt_max_rad: float = 0.0


@dataclass(frozen=True)
class Trajectory:
    """A trajectory as splines over time ``t`` (s, 0 = start of the rest phase)."""

    spec: RoomSpec
    pos: BSpline  # p_WB(t), m
    yaw: BSpline  # psi(t), rad
    tilt: BSpline | None  # phi(t), rad (handheld only)

    @property
    def duration_s(self) -> float:
        """Length of the spline's valid domain, s."""
        return float(self.pos.t[-DEGREE - 1] - self.pos.t[DEGREE])


@dataclass(frozen=True)
class MotionSamples:
    """Exact body state and IMU signals at times ``t_s`` (s).

    ``R_WB`` (N,3,3), ``p_WB``/``v_WB``/``acc_W`` (N,3) m, m/s, m/s^2 in the world
    frame; ``gyro_B`` (N,3) rad/s and ``force_B`` (N,3) m/s^2, the true
    angular velocity and specific force in the body frame.
    """

    t_s: np.ndarray
    R_WB: np.ndarray
    p_WB: np.ndarray
    v_WB: np.ndarray
    acc_W: np.ndarray
    gyro_B: np.ndarray
    force_B: np.ndarray


def _uniform_spline(ctrl: np.ndarray, knot_s: float) -> BSpline:
    """Uniform B-spline whose valid domain starts at t = 0."""
    n = len(ctrl)
    knots = knot_s * (np.arange(n + DEGREE + 1, dtype=float) - DEGREE)
    return BSpline(knots, ctrl, DEGREE, extrapolate=False)


def random_trajectory(spec: RoomSpec, duration_s: float, rng: np.random.Generator) -> Trajectory:
    """Draw a trajectory covering ``[0, duration_s]`` from ``rng``.

    Segments alternate at random between hover (control points within a few cm),
    moderate and aggressive steps; each control point steps from the previous one
    in a random direction and is clipped to the room box.
    """
    lo, hi = np.asarray(spec.lo, float), np.asarray(spec.hi, float)
    n_rest = DEGREE + 1 + int(np.ceil(spec.rest_s / spec.knot_s))
    n_total = int(np.ceil(duration_s / spec.knot_s)) + 2 * DEGREE + 1
    start = np.array([*(0.5 * (lo[:2] + hi[:2])), lo[2] + 0.25 * (hi[2] - lo[2])])
    pts, yaws, tilts = [start] * n_rest, [0.0] * n_rest, [np.zeros(3)] * n_rest
    while len(pts) < n_total:
        kind = rng.choice(3, p=np.asarray(spec.phase_weights) / sum(spec.phase_weights))
        step_lo, step_hi = spec.step_m[kind]
        for _ in range(rng.integers(spec.phase_knots[0], spec.phase_knots[1] + 1)):
            d = rng.normal(size=3)
            d *= rng.uniform(step_lo, step_hi) / np.linalg.norm(d)
            pts.append(np.clip(pts[-1] + d, lo, hi))
            yaws.append(yaws[-1] + rng.uniform(-1.0, 1.0) * spec.yaw_step_rad[kind])
            tilt = tilts[-1] + rng.uniform(-1.0, 1.0, 3) * spec.tilt_step_rad * (kind / 2.0)
            tilt[2] = 0.0  # heading lives in the yaw spline
            tilts.append(np.clip(tilt, -spec.tilt_max_rad, spec.tilt_max_rad))
    pts, yaws, tilts = np.array(pts[:n_total]), np.array(yaws[:n_total]), np.array(tilts[:n_total])
    tilt_spline = _uniform_spline(tilts, spec.knot_s) if spec.attitude == "handheld" else None
    return Trajectory(spec, _uniform_spline(pts, spec.knot_s), _uniform_spline(yaws, spec.knot_s),
                      tilt_spline)


def _unit_and_rate(u: np.ndarray, du: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``n = u/|u|`` and ``dn/dt = (du - n (n.du)) / |u|``, batched (N,3)."""
    norm = np.linalg.norm(u, axis=-1, keepdims=True)
    n = u / norm
    return n, (du - n * np.sum(n * du, -1, keepdims=True)) / norm


def _rz(psi: np.ndarray) -> np.ndarray:
    c, s, z, o = np.cos(psi), np.sin(psi), np.zeros_like(psi), np.ones_like(psi)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1),
                     np.stack([z, z, o], -1)], -2)


def sample(traj: Trajectory, t_s: np.ndarray) -> MotionSamples:
    """Evaluate the exact state and IMU signals at ``t_s`` (s, inside the domain)."""
    t_s = np.asarray(t_s, dtype=float)
    if t_s.min() < 0.0 or t_s.max() > traj.duration_s:
        raise ValueError(f"times outside the trajectory's domain [0, {traj.duration_s:.3f}] s")
    p, v, acc = traj.pos(t_s), traj.pos.derivative(1)(t_s), traj.pos.derivative(2)(t_s)
    psi, dpsi = traj.yaw(t_s), traj.yaw.derivative(1)(t_s)
    if traj.spec.attitude == "multirotor":
        jerk = traj.pos.derivative(3)(t_s)
        thrust = acc - G_W
        if np.linalg.norm(thrust, axis=-1).min() < 0.5 * GRAVITY_MPS2:
            raise ValueError("trajectory too aggressive: near free fall, the thrust direction "
                             "is undefined")
        z, dz = _unit_and_rate(thrust, jerk)
        c = np.stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)], -1)
        dc = dpsi[:, None] * np.stack([-np.sin(psi), np.cos(psi), np.zeros_like(psi)], -1)
        y, dy = _unit_and_rate(np.cross(z, c), np.cross(dz, c) + np.cross(z, dc))
        x, dx = np.cross(y, z), np.cross(dy, z) + np.cross(y, dz)
        R = np.stack([x, y, z], -1)
        dR = np.stack([dx, dy, dz], -1)
        gyro = so3.vee(np.swapaxes(R, -1, -2) @ dR)
    else:
        phi, dphi = traj.tilt(t_s), traj.tilt.derivative(1)(t_s)
        R_tilt = so3.exp(phi)
        R = _rz(psi) @ R_tilt
        # R = Rz Exp(phi): w_B = Exp(phi)^T [0,0,dpsi] + J_r(phi) dphi.
        yaw_rate = np.stack([np.zeros_like(psi), np.zeros_like(psi), dpsi], -1)
        gyro = (np.einsum("nji,nj->ni", R_tilt, yaw_rate)
                + np.einsum("nij,nj->ni", so3.right_jacobian(phi), dphi))
    force = np.einsum("nji,nj->ni", R, acc - G_W)
    return MotionSamples(t_s, R, p, v, acc, gyro, force)
