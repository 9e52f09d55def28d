"""Graph pieces shared by the fixed-lag smoother, the batch refinement and the bench.

Variables per keyframe ``n``: ``X(n)`` Pose3 ``T_WB``, ``V(n)`` ``v_WB`` m/s,
``B(n)`` ``imuBias.ConstantBias`` (GTSAM order ``[b_a, b_g]``).

IMU factors (``imu_factor``):
- ``"learned"``: :func:`learned_imu_factor` + :func:`neural_bias_factor` (Python).
- ``"native"``: GTSAM's ``ImuFactor`` + ``BetweenFactorConstantBias`` with the same
  per-sample noise; only for a random-walk bias model, where it is the learned pair
  exactly (``tests/test_factors_equivalence.py``) at native speed.
- ``"combined"``: ``CombinedImuFactor`` (random walk, the conventional baseline).
- ``"auto"``: ``"native"`` for a random-walk model, else ``"learned"``.

Vision: one smart factor per track segment (:mod:`lbdu_gtsam.smoother.vision`) on
distorted pixels with the calibrated camera model (:class:`SmartCamera`), so the
isotropic pixel noise is the measurement's noise everywhere in the image, as the
MSCKF's per-observation whitening makes it.

Rest (:func:`rest_factors`): at a keyframe whose camera frame is at rest by the MSCKF's
test and settings (:class:`lbdu_gtsam.vision.motion.RestOptions`,
``problem.options.rest``) the features have no parallax, the smart factors are
degenerate and the IMU alone would drift (EuRoC V1_01 stands still for its first 4.7 s).
There ``V(n)`` gets a zero prior and, when keyframe ``n-1`` is at rest too, ``X(n-1),
X(n)`` an identity ``BetweenFactorPose3``: it also pins the gyro bias, which a zero
velocity does not observe.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from lbdu_gtsam.choices import DistortionModel, ImuFactor, SmartLinearization
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.factors.interval import DEFAULT_REROLL, ImuInterval
from lbdu_gtsam.factors.learned_imu import learned_imu_factor
from lbdu_gtsam.factors.neural_bias import neural_bias_factor
from lbdu_gtsam.factors.preintegration import (combined_params, from_gtsam_bias, imu_params,
                                               imu_segments, preintegrate,
                                               to_gtsam_order)
from lbdu_gtsam.imu_gaps import bridge_psd
from lbdu_gtsam.imu_model import BoundImuModel, RandomWalkBias
from lbdu_gtsam.integration import interval_psd
from lbdu_gtsam.vision.camera import distort
from lbdu_gtsam.vision.motion import RestOptions, rest_frames
from lbdu_gtsam.vision.rig import EstimatorCamera
from lbdu_gtsam.vision.tracks import FeatureTracks


@dataclass
class GraphOptions:
    """Settings shared by the smoother and the batch (``problem.options.smoother``).

    Window: keyframes at every ``keyframe_every``-th camera frame (4: 5 Hz at
    EuRoC's 20 Hz) and ``lag_s`` = 3 s. A track's smart factor holds only its
    in-window observations and is marginalized with its oldest keyframe, so what
    leaves the window is kept as a marginal, as in the MSCKF. Vision-aided
    marginal priors are only as good as the triangulation they were linearized
    at; the MSCKF's 0.5 s window (10 clones at 20 Hz) gives the smoother too
    little parallax per segment: on a simulated run (``tests/test_smoother_fixed_lag.py``
    setting) 0.5 s at every frame diverged by metres where 1 s at every 2nd frame
    stays at cm and 3 s at every 4th at mm. Kimera-VIO uses 6 s.
    """

    lag_s: float = 3.0
    keyframe_every: int = 4            # every k-th camera frame is a keyframe
    max_keyframe_gap_s: float = 0.25   # IMU-only keyframes fill longer camera gaps
    # An interval of one IMU sample has a singular covariance (its dv and dp come from
    # the same accel sample): the first keyframe after the start and the closing one
    # keep at least this gap (a camera frame closer than that to the start is no keyframe).
    min_keyframe_gap_s: float = 0.025
    imu_factor: ImuFactor = ImuFactor.AUTO
    relinearize_threshold: float = 0.01
    extra_iterations: int = 0          # extra iSAM2 updates per keyframe
    reroll_gyro_radps: float = DEFAULT_REROLL[0]
    reroll_accel_mps2: float = DEFAULT_REROLL[1]
    outlier_px: float = 10.0           # smart factor dynamic outlier rejection
    # Smart factors' landmark: GTSAM's DLT on undistorted rays, then (True) refined on the
    # pixel reprojection error (``enableEPI``). The DLT weighs rays as a pinhole does, far
    # from what a fisheye's pixel noise gives off axis: on TUM-VI room2 (30 s, IMU noise
    # x10) the batch's vision chi2/dof was 1.58 with the DLT point, 1.12 refined. It costs
    # the smoother about a quarter of its speed (room2, V1_03: 2.8 -> 2.2, 5.0 -> 3.8 x RT).
    refine_landmarks: bool = True
    landmark_distance_m: float = 20.0
    min_track_obs: int = 3
    covariance: bool = True            # marginal variances of each new keyframe
    # The default HESSIAN linearization is rank-deficient (a Schur complement) and
    # iSAM2's QR factorization cannot take it ("Indeterminant linear system" at
    # the first marginalization); the SVD form is a JacobianFactor of full rank.
    smart_linearization: SmartLinearization = SmartLinearization.JACOBIAN_SVD
    prior_rot_rad: float = 1e-3
    prior_pos_m: float = 1e-3
    prior_vel_mps: float = 0.05
    prior_gyro_bias_radps: float = 5e-3
    prior_accel_bias_mps2: float = 0.1
    # Rest detection and the V(n) = 0 std (0.01 m/s): the MSCKF's ZUPT settings
    # (``problem.options.rest``). Between two keyframes at rest, 1 mm / 1 mrad per
    # keyframe interval (0.2 s) is the no-motion pose change allowed: the displacement a
    # 0.01 m/s velocity error gives over 0.2 s, and a rotation ~10x what the gyro's
    # white noise gives there (so the IMU factor, not this one, sets the rotation and
    # the factor pins the gyro bias to the mean rate at rest). Both stay well below what
    # the detector can miss (2 px over 5 frames at fx = 458: ~4 mrad, or ~5 cm/s at 3 m
    # depth); so a start of motion called rest costs at most that much.
    zupt_between: bool = True
    zupt_rot_rad: float = 1e-3
    zupt_pos_m: float = 1e-3
    # A window estimate beyond these is diverged, not a pose of any platform in
    # these datasets (EuRoC/TUM-VI fly < 3 m/s; their MEMS biases are < 0.05 rad/s
    # and < 0.5 m/s^2): the smoother resets instead of building on it.
    max_speed_mps: float = 50.0
    max_gyro_bias_radps: float = 1.0
    max_accel_bias_mps2: float = 5.0


def resolve_imu_factor(opts: GraphOptions, model: BoundImuModel) -> ImuFactor:
    random_walk = isinstance(model.bias, RandomWalkBias)
    if opts.imu_factor == ImuFactor.AUTO:
        return ImuFactor.NATIVE if random_walk else ImuFactor.LEARNED
    if opts.imu_factor in (ImuFactor.NATIVE, ImuFactor.COMBINED) and not random_walk:
        raise DataError("options", f"imu_factor={opts.imu_factor!r} assumes a random-walk bias; "
                        "this model has bias dynamics (use 'learned' or 'auto')",
                        field="imu_factor")
    return opts.imu_factor


def keyframe_schedule(frame_t_ns: np.ndarray | None, t0_ns: int, t_end_ns: int,
                      opts: GraphOptions) -> tuple[np.ndarray, np.ndarray]:
    """Keyframe stamps (K,) int64 from ``t0_ns`` (the initial state) to ``t_end_ns``,
    and for each camera frame its keyframe index or -1.

    Every ``keyframe_every``-th frame from ``min_keyframe_gap_s`` after ``t0_ns`` on is
    a keyframe; a gap longer than ``max_keyframe_gap_s`` (an outage, or no camera at
    all) gets evenly spaced IMU-only keyframes so the window keeps moving and IMU
    factors stay short. ``t_end_ns`` closes the run unless a keyframe is within
    ``min_keyframe_gap_s`` of it.
    """
    frames = np.asarray(frame_t_ns if frame_t_ns is not None else [], dtype=np.int64)
    min_gap_ns = int(opts.min_keyframe_gap_s * 1e9)
    in_span = np.nonzero((frames >= t0_ns + min_gap_ns)
                         & (frames <= t_end_ns))[0][::opts.keyframe_every]
    anchors = np.r_[np.int64(t0_ns), frames[in_span]]
    if anchors[-1] < t_end_ns - min_gap_ns or len(anchors) == 1:
        anchors = np.r_[anchors, np.int64(t_end_ns)]
    gap_ns = int(opts.max_keyframe_gap_s * 1e9)
    out = [anchors[0]]
    for a, b in zip(anchors[:-1], anchors[1:]):
        n = int(np.ceil((b - a) / gap_ns))
        out.extend(a + (b - a) * np.arange(1, n) // n)
        out.append(b)
    kf_t = np.asarray(out, dtype=np.int64)
    frame_kf = np.full(len(frames), -1, dtype=np.int64)
    frame_kf[in_span] = np.searchsorted(kf_t, frames[in_span])
    return kf_t, frame_kf


class ImuLink:
    """The IMU factors between keyframes ``n-1`` and ``n`` in one of the modes above.

    ``bridged``: the sample indices ``k`` whose interval is a bridged IMU gap
    (:mod:`lbdu_gtsam.imu_gaps`). A link over one is a weak motion prior: the
    native factors (bias held across, whatever the bias model) with the bridge's
    noise densities on the gap, so vision re-anchors the states after it.
    """

    def __init__(self, model: BoundImuModel, mode: str, opts: GraphOptions,
                 t_i_ns: int, t_j_ns: int, n: int, b_i_ga: np.ndarray,
                 bridged: frozenset[int] = frozenset()) -> None:
        i, j = n - 1, n
        seg = imu_segments(model.imu.t_ns, t_i_ns, t_j_ns)
        gap = np.isin(seg.k, list(bridged)) if bridged else np.zeros(len(seg.k), bool)
        if gap.any() and mode == "learned":
            mode = "native"
        self.mode, self.model = mode, model
        self.t_i_ns, self.t_j_ns = t_i_ns, t_j_ns
        self.bridged = bool(gap.any())
        if mode == "learned":
            self.interval = ImuInterval(model, t_i_ns, t_j_ns, b_i_ga, reroll_threshold=(
                opts.reroll_gyro_radps, opts.reroll_accel_mps2), gravity_mps2=model.gravity_mps2)
            self.factors = [learned_imu_factor(self.interval, X(i), V(i), X(j), V(j), B(i)),
                            neural_bias_factor(self.interval, B(i), B(j))]
            return
        psd = interval_psd(model.noise_psd[seg.samples], model.integration)
        psd[gap] = bridge_psd(model.noise_psd[seg.k[gap]])   # a gap holds its sample
        scheme = model.integration
        if mode == "native":
            self.pim = preintegrate(model.imu, seg, psd, bias_hat_ga=b_i_ga,
                                    params=imu_params(model.gravity_mps2),
                                    integration=scheme, hold=gap)
            walk = gtsam.noiseModel.Diagonal.Variances(
                to_gtsam_order(model.bias_walk_psd) * seg.duration_s)
            self.factors = [gtsam.ImuFactor(X(i), V(i), X(j), V(j), B(i), self.pim),
                            gtsam.BetweenFactorConstantBias(B(i), B(j),
                                                            gtsam.imuBias.ConstantBias(), walk)]
        else:
            self.pim = preintegrate(model.imu, seg, psd, bias_hat_ga=b_i_ga,
                                    params=combined_params(model.bias_walk_psd,
                                                           model.gravity_mps2),
                                    integration=scheme, hold=gap)
            self.factors = [gtsam.CombinedImuFactor(X(i), V(i), X(j), V(j), B(i), B(j), self.pim)]

    def predict(self, nav_i: gtsam.NavState, b_i: gtsam.imuBias.ConstantBias
                ) -> tuple[gtsam.NavState, gtsam.imuBias.ConstantBias]:
        """Dead-reckoned state and bias at ``t_j`` from the estimate at ``t_i``."""
        if self.mode == "learned":
            iv, b = self.interval, b_i.vector()
            bj = iv.predict_bias(b)
            return (iv.pim.predict(nav_i, iv.virtual_bias(b)),
                    gtsam.imuBias.ConstantBias(bj[:3], bj[3:]))
        return self.pim.predict(nav_i, b_i), b_i

    def predict_held_bias(self, nav_i: gtsam.NavState, b_i: gtsam.imuBias.ConstantBias
                          ) -> tuple[gtsam.NavState, gtsam.imuBias.ConstantBias]:
        """Dead reckoning with the bias held at ``b_i``: finite from a finite state
        whatever the learned bias dynamics do (the fallback when their rollout is not)."""
        if self.mode != "learned":
            return self.predict(nav_i, b_i)
        m = self.model
        seg = imu_segments(m.imu.t_ns, self.t_i_ns, self.t_j_ns)
        pim = preintegrate(m.imu, seg, interval_psd(m.noise_psd[seg.samples], m.integration),
                           bias_hat_ga=from_gtsam_bias(b_i), params=imu_params(m.gravity_mps2),
                           integration=m.integration)
        return pim.predict(nav_i, b_i), b_i


def implausible_state(nav: gtsam.NavState, bias: gtsam.imuBias.ConstantBias,
                      opts: GraphOptions) -> str | None:
    """Why ``(nav, bias)`` cannot be an estimate (non-finite, or beyond the
    ``max_*`` limits of ``opts``), or None when it can."""
    R, p, v = nav.attitude().matrix(), nav.position(), nav.velocity()
    b_g, b_a = bias.gyroscope(), bias.accelerometer()
    if not all(np.isfinite(x).all() for x in (R, p, v, b_g, b_a)):
        return "non-finite state"
    if np.linalg.norm(v) > opts.max_speed_mps:
        return f"speed {np.linalg.norm(v):.3g} m/s > {opts.max_speed_mps:g}"
    if np.abs(b_g).max() > opts.max_gyro_bias_radps:
        return f"gyro bias {np.abs(b_g).max():.3g} rad/s > {opts.max_gyro_bias_radps:g}"
    if np.abs(b_a).max() > opts.max_accel_bias_mps2:
        return f"accel bias {np.abs(b_a).max():.3g} m/s^2 > {opts.max_accel_bias_mps2:g}"
    return None


def prior_factors(n: int, nav: gtsam.NavState, b: gtsam.imuBias.ConstantBias,
                  opts: GraphOptions, scale: float = 1.0) -> list:
    """Priors on keyframe ``n``'s pose, velocity and bias (sigmas times ``scale``)."""
    pose = gtsam.noiseModel.Diagonal.Sigmas(scale * np.r_[np.full(3, opts.prior_rot_rad),
                                                          np.full(3, opts.prior_pos_m)])
    vel = gtsam.noiseModel.Isotropic.Sigma(3, scale * opts.prior_vel_mps)
    bias = gtsam.noiseModel.Diagonal.Sigmas(scale * np.r_[np.full(3, opts.prior_accel_bias_mps2),
                                                          np.full(3, opts.prior_gyro_bias_radps)])
    return [gtsam.PriorFactorPose3(X(n), nav.pose(), pose),
            gtsam.PriorFactorVector(V(n), nav.velocity(), vel),
            gtsam.PriorFactorConstantBias(B(n), b, bias)]


def rest_keyframes(tracks: FeatureTracks | None, frame_kf: np.ndarray, K: int,
                   cam: EstimatorCamera, rest_opts: RestOptions) -> np.ndarray:
    """(K,) bool: keyframe at rest (its camera frame passes the rest test against the
    frame ``rest.frames`` before it); IMU-only keyframes never are."""
    rest = np.zeros(K, dtype=bool)
    if tracks is None or not tracks.num_obs or not rest_opts.enabled:
        return rest
    at_rest = rest_frames(tracks, cam.fx, sigma_px=cam.sigma_px, rest=rest_opts)
    f = np.nonzero(frame_kf >= 0)[0]
    rest[frame_kf[f]] = at_rest[f]
    return rest


def rest_factors(n: int, previous_at_rest: bool, opts: GraphOptions, sigma_mps: float) -> list:
    """Keyframe ``n`` at rest: ``V(n) = 0`` (std ``sigma_mps``, ``RestOptions.sigma_mps``)
    and, with ``previous_at_rest`` (keyframe ``n-1`` at rest and in the graph), no
    motion from ``X(n-1)`` to ``X(n)``."""
    out = [gtsam.PriorFactorVector(V(n), np.zeros(3),
                                   gtsam.noiseModel.Isotropic.Sigma(3, sigma_mps))]
    if previous_at_rest and opts.zupt_between:
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, opts.zupt_rot_rad),
                                                       np.full(3, opts.zupt_pos_m)])
        out.append(gtsam.BetweenFactorPose3(X(n - 1), X(n), gtsam.Pose3(), noise))
    return out


class SmartCamera:
    """Smart factors for one camera (``cam.T_BC``: its pose in the body frame, ``p_B =
    T_BC p_C``) on distorted pixels, with GTSAM's model of the calibration: ``Cal3DS2``
    (radtan: OpenCV's k1, k2, p1, p2), ``Cal3Fisheye`` (equidistant: Kannala-Brandt k1..k4)
    or, without a calibration, the pinhole ``Cal3_S2`` of ``cam.fx``.

    The tracker's pixel noise is isotropic, ``sigma_px``, so the factor's noise model is
    exact. A smart factor takes one noise model for all its observations, so in
    undistorted normalized coordinates (each observation's noise ``sigma_px D^-1 D^-T``,
    ``D = d uv / d xy``) no isotropic sigma, nor any rescaling of the measurement, whitens
    every view of a track: the per-view whitener ``D / sigma_px`` the MSCKF applies needs
    the distortion inside the projection. Rank tolerance (Kimera's 1 px) and the outlier
    threshold are in px.
    """

    def __init__(self, cam: EstimatorCamera, opts: GraphOptions) -> None:
        self.camera = cam
        self.K, self._factor = _gtsam_calibration(cam)
        self.noise = gtsam.noiseModel.Isotropic.Sigma(2, cam.sigma_px)
        self.body_P_sensor = gtsam.Pose3(np.asarray(cam.T_BC, dtype=float))
        self.params = gtsam.SmartProjectionParams()
        self.params.setDegeneracyMode(gtsam.DegeneracyMode.ZERO_ON_DEGENERACY)
        self.params.setLinearizationMode(getattr(gtsam.LinearizationMode, opts.smart_linearization.value))
        self.params.setRankTolerance(1.0)
        self.params.setEnableEPI(opts.refine_landmarks)
        self.params.setLandmarkDistanceThreshold(opts.landmark_distance_m)
        self.params.setDynamicOutlierRejectionThreshold(opts.outlier_px)

    def measure(self, xy_norm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The factors' measurements ``uv_px`` (N,2) of undistorted normalized coordinates
        (N,2) (the camera model's distortion: ``distort(undistort(uv))`` is the tracker's
        pixel to 1e-6 px), and ``usable`` (N,): False where GTSAM's ``calibrate``, which the
        smart factor's triangulation calls, does not converge (a radtan point far outside the
        image, a fisheye ray within 0.1 deg of 90 deg): its exception would fail the whole
        smoother update."""
        xy = np.asarray(xy_norm, dtype=float).reshape(-1, 2)
        cam = self.camera
        if cam.calib is None:
            return cam.fx * xy, np.ones(len(xy), dtype=bool)
        uv = distort(cam.calib, xy)
        usable = np.isfinite(uv).all(axis=1)
        for i in np.flatnonzero(usable):
            try:
                self.K.calibrate(uv[i])
            except RuntimeError:
                usable[i] = False
        return uv, usable

    def smart(self, obs: list[tuple[int, np.ndarray]]):
        """A smart factor on ``X(kf)`` for the observations ``[(kf, uv_px (2,))]`` (usable
        ones of :meth:`measure`)."""
        f = self._factor(self.noise, self.K, self.body_P_sensor, self.params)
        for kf, uv in obs:
            f.add(np.asarray(uv, dtype=float), X(kf))
        return f


def _gtsam_calibration(cam: EstimatorCamera):
    """GTSAM's calibration of ``cam`` and the smart pose factor class that takes it."""
    if cam.calib is None:
        return (gtsam.Cal3_S2(cam.fx, cam.fx, 0.0, 0.0, 0.0),
                gtsam.SmartProjectionPoseFactorCal3_S2)
    fx, fy, cx, cy = (float(v) for v in cam.calib.intrinsics)
    k = (float(v) for v in cam.calib.distortion[:4])
    if cam.calib.distortion_model == DistortionModel.RADTAN:
        return gtsam.Cal3DS2(fx, fy, 0.0, cx, cy, *k), gtsam.SmartProjectionPoseFactorCal3DS2
    return gtsam.Cal3Fisheye(fx, fy, 0.0, cx, cy, *k), gtsam.SmartProjectionPoseFactorCal3Fisheye


def nav_from_state(R_WB: np.ndarray, p_WB: np.ndarray, v_WB: np.ndarray) -> gtsam.NavState:
    return gtsam.NavState(gtsam.Rot3(np.asarray(R_WB, dtype=float)),
                          np.asarray(p_WB, dtype=float), np.asarray(v_WB, dtype=float))
