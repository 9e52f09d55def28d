"""The MSCKF on the project's simulator (``lbdu simulate``'s continuous-time
trajectory, white IMU noise, semi-synthetic tracks without outliers): consistency
(NEES), equivalences, the learned-bias path, visual outage and faulty input; and
exactness on data generated with the filter's own zero-order-hold integration."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.stats import binom, chi2

import msckf_synth
from lbdu_gtsam import so3
from lbdu_gtsam.errors import DataError
from lbdu_gtsam.estimator import EstimationProblem, InitialState
from lbdu_gtsam.imu_gaps import ImuGapMode, ImuGapOptions
from lbdu_gtsam.imu_model import BoundImuModel, bind_raw, fixed_noise_psd
from lbdu_gtsam.msckf import MsckfOptions, run_msckf
from lbdu_gtsam.options import CameraOptions, EstimatorOptions, from_mapping
from lbdu_gtsam.sim import simulate
from lbdu_gtsam.types import GRAVITY_MPS2, ImuSamples, Sequence
from lbdu_gtsam.vision.protocols import apply_protocols
from lbdu_gtsam.vision.synth import SynthConfig, simulate_tracks
from lbdu_gtsam.vision.motion import RestOptions
from lbdu_gtsam.vision.tracks import FeatureTracks


def _sim(duration_s: float, seed: int, *, imu_noise: bool = True) -> msckf_synth.Synthetic:
    """``lbdu simulate`` (euroc-like) without the bias law and quantization, which the
    raw filter does not model; the ground truth's own bias is then zero."""
    seq = simulate(None, "euroc-like", duration_s=duration_s, seed=seed, noise=imu_noise,
                   bias=False, quantize=False)
    tracks = simulate_tracks(seq, seed=seed, config=SynthConfig(outlier_fraction=0.0))
    gt = seq.gt
    return msckf_synth.Synthetic(seq, tracks, gt.R_WB, gt.v_WB, gt.p_WB, np.c_[gt.b_g, gt.b_a])


def _zoh_imu(s: msckf_synth.Synthetic, seed: int) -> msckf_synth.Synthetic:
    """The same run with the IMU the filter's zero-order hold reproduces exactly
    (``w_k = Log(R_k^T R_k+1) / dt``, ``a_k = R_k^T (dv_k / dt - g)``) plus white noise at
    the datasheet densities. Point samples of the continuous-time trajectory lag
    this by half a sample, a model error large enough to break NEES (see below)."""
    dt = 0.005
    R, v = s.R_WB, s.v_WB
    w = so3.log(np.swapaxes(R[:-1], 1, 2) @ R[1:]) / dt
    a = np.einsum("nji,nj->ni", R[:-1], np.diff(v, axis=0) / dt - [0.0, 0.0, -GRAVITY_MPS2])
    rng = np.random.default_rng(seed)
    sd = np.r_[np.full(3, s.seq.noise.gyro_noise), np.full(3, s.seq.noise.accel_noise)]
    u = np.r_[np.c_[w, a], np.c_[w, a][-1:]] + sd / np.sqrt(dt) * rng.standard_normal((len(R), 6))
    seq = dataclasses.replace(s.seq, imu=ImuSamples(s.seq.imu.t_ns, u[:, :3], u[:, 3:]))
    return dataclasses.replace(s, seq=seq)


def _x0(s: msckf_synth.Synthetic, e0: np.ndarray | None = None) -> InitialState:
    """Truth at the first sample, displaced by ``-e0`` so that truth = x0 boxplus e0."""
    e0 = np.zeros(15) if e0 is None else e0
    return InitialState(int(s.seq.imu.t_ns[0]), s.R_WB[0] @ so3.exp(-e0[:3]), s.v_WB[0] - e0[3:6],
                        s.p_WB[0] - e0[6:9], s.b[0] - e0[9:])


def _errors(s: msckf_synth.Synthetic, res) -> np.ndarray:
    """(M,15) true minus estimate, rotation as the local error ``Log(R^T R_true)``."""
    k = np.searchsorted(s.seq.imu.t_ns, res.t_ns)
    R = so3.quat_to_matrix(res.q_WB_wxyz)
    return np.c_[so3.log(np.swapaxes(R, 1, 2) @ s.R_WB[k]), s.v_WB[k] - res.v_WB,
                 s.p_WB[k] - res.p_WB, s.b[k] - res.b]


def _run(s, model=None, tracks="same", x0=None, **msckf):
    model = model or bind_raw(s.seq.imu, s.seq.noise, "zoh")
    tracks = s.tracks if isinstance(tracks, str) else tracks
    options = EstimatorOptions(msckf=MsckfOptions(**msckf))
    return run_msckf(EstimationProblem(s.seq, model, tracks, x0 or _x0(s), options))


def test_noise_free_data_is_tracked_exactly():
    """On data integrated with the filter's own zero-order hold (``msckf_synth``):
    no model error at all, so the estimate is the truth to rounding."""
    s = msckf_synth.make(5.0, seed=3, sigma_px=0.0, imu_noise=False, n_landmarks=400)
    raw = bind_raw(s.seq.imu, s.seq.noise, "zoh")  # the data's own scheme
    res = run_msckf(EstimationProblem(s.seq, raw, s.tracks, _x0(s),
                                      EstimatorOptions(camera=CameraOptions(sigma_px=0.1))))
    e = _errors(s, res)
    assert res.diagnostics["features_used"] > 100
    assert np.abs(e).max() < 1e-9


@pytest.mark.slow
def test_monte_carlo_nees_lies_in_the_chi2_band():
    """Average NEES of the pose (6-dof: dtheta, dp) over M simulated runs with the
    filter's own IMU model (:func:`_zoh_imu`), each from an error drawn from P0: in
    the chi^2 band. The full 15-dof NEES must not be above it (the truth's bias is
    constant, the filter allows a random walk: conservative there).

    With the simulator's point-sampled IMU instead, the pose ANEES over these runs
    climbs to ~16 by 10 s (band 4-8.3): the zero-order hold is the dominant model
    error, not a small one."""
    M, sig0 = 10, np.repeat(MsckfOptions().init_sigma, 3)
    nees6, nees15 = [], []
    pose = np.r_[0:3, 6:9]
    for run in range(M):
        s = _zoh_imu(_sim(10.0, seed=100 + run), seed=run)
        e0 = sig0 * np.random.default_rng(run).standard_normal(15)
        res = _run(s, x0=_x0(s, e0), store_cov=True)
        e = _errors(s, res)
        P = res.diagnostics["P_imu"]
        nees15.append(np.einsum("ni,ni->n", e, np.linalg.solve(P, e[..., None])[..., 0]))
        P6, e6 = P[:, pose][:, :, pose], e[:, pose]
        nees6.append(np.einsum("ni,ni->n", e6, np.linalg.solve(P6, e6[..., None])[..., 0]))
    anees = np.mean(nees6, axis=0)                          # over runs, per frame
    lo, hi = chi2.ppf([0.025, 0.975], 6 * M) / M
    assert lo < anees.mean() < hi, (anees.mean(), lo, hi)
    assert np.mean((anees > lo) & (anees < hi)) > 0.9
    anees15 = np.mean(nees15, axis=0)
    assert np.mean(anees15 < chi2.ppf(0.975, 15 * M) / M) > 0.9, anees15.mean()


def test_zero_bias_ode_equals_the_random_walk_filter():
    class ZeroOde:
        """A learned-style ODE whose vector field is zero: b + 0 dt, df/db = 0."""

        def step(self, k, b, dt):
            return b + np.zeros(6) * dt, np.zeros((6, 6))

    s = _sim(4.0, seed=5)
    raw = bind_raw(s.seq.imu, s.seq.noise, "zoh")
    ode = BoundImuModel(s.seq.imu, ZeroOde(), fixed_noise_psd(s.seq.noise, len(s.seq.imu)),
                        raw.bias_walk_psd, "zoh")
    a, b = _run(s, raw), _run(s, ode)
    for name in ("p_WB", "q_WB_wxyz", "v_WB", "b", "cov_diag"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-12)


def test_learned_bias_path_uses_the_model_mean_and_jacobian():
    """Linear ODE ``f = -b / tau``: IMU-only, the bias mean follows the Euler recursion
    and its variance the discrete Lyapunov recursion, ``Phi_bb`` being the filter's
    second-order series of ``exp(-dt/tau)``."""
    tau = 0.5

    class Decay:
        def step(self, k, b, dt):
            return b - b / tau * dt, -np.eye(6) / tau

    s = _sim(2.0, seed=6)
    raw = bind_raw(s.seq.imu, s.seq.noise, "zoh")
    model = BoundImuModel(s.seq.imu, Decay(), raw.noise_psd, raw.bias_walk_psd, "zoh")
    x0 = dataclasses.replace(_x0(s), b=np.r_[0.01, -0.02, 0.005, 0.1, 0.05, -0.2])
    res = _run(s, model, tracks=None, x0=x0)
    n = np.searchsorted(s.seq.imu.t_ns, res.t_ns)           # samples since the start
    np.testing.assert_allclose(res.b, x0.b * (1 - 0.005 / tau) ** n[:, None], rtol=1e-12)
    sig_b = np.repeat(MsckfOptions().init_sigma[3:], 3) ** 2
    x = 0.005 / tau
    phi2 = (1 - x + x * x / 2) ** 2
    q = raw.bias_walk_psd * 0.005
    expected = sig_b * phi2 ** n[:, None] + q * (1 - phi2 ** n[:, None]) / (1 - phi2)
    np.testing.assert_allclose(res.cov_diag[:, 9:], expected, rtol=1e-9)
    # The random walk's variance grows instead.
    res_raw = _run(s, raw, tracks=None, x0=x0)
    assert np.all(res_raw.cov_diag[-1, 9:] > res.cov_diag[-1, 9:])


def test_visual_outage_grows_the_error_and_it_recovers():
    s = _sim(20.0, seed=7)
    tracks = apply_protocols(s.tracks, s.seq.calib, s.seq.t0_ns, outage=(8.0, 4.0))
    res = _run(s, tracks=tracks)
    t = (res.t_ns - s.seq.t0_ns) * 1e-9
    sig_v = np.sqrt(res.cov_diag[:, 3:6].sum(1))
    err_v = np.linalg.norm(_errors(s, res)[:, 3:6], axis=1)
    before, gap_end, after = (t > 7) & (t < 8), (t > 11.5) & (t < 12), (t > 15) & (t < 16)
    assert sig_v[gap_end].mean() > 3 * sig_v[before].mean()
    assert sig_v[after].mean() < 0.5 * sig_v[gap_end].mean()
    assert err_v[gap_end].mean() > err_v[before].mean()
    assert err_v[after].mean() < err_v[gap_end].mean()
    sig_p = np.sqrt(res.cov_diag[:, 6:9].sum(1))
    assert sig_p[gap_end].mean() > sig_p[before].mean()


@pytest.fixture(scope="module")
def nominal():
    s = _sim(8.0, seed=8)
    res = _run(s)
    return s, float(np.linalg.norm(_errors(s, res)[-1, 6:9]))


def _final_pos_err(s, res) -> float:
    return float(np.linalg.norm(_errors(s, res)[-1, 6:9]))


def test_dropped_imu_samples_stop_the_run_or_are_bridged(nominal):
    """Gaps in the IMU (up to 0.1 s here) stop the filter with a message naming the
    first one; bridged (:mod:`lbdu_gtsam.imu_gaps`), the filter goes on across them."""
    s, err_nominal = nominal
    t = s.seq.imu.t_ns
    keep = np.ones(len(t), bool)
    for start, n in ((300, 20), (900, 8), (1200, 19)):    # gaps up to 0.1 s
        keep[start:start + n] = False
    imu = ImuSamples(t[keep], s.seq.imu.gyro_radps[keep], s.seq.imu.accel_mps2[keep])
    seq = Sequence("gappy", s.seq.path, imu, s.seq.noise, s.seq.gt, s.seq.cam_t_ns, None,
                   s.seq.calib, "sim")
    problem = EstimationProblem(seq, bind_raw(imu, seq.noise, "zoh"), s.tracks, _x0(s))
    first_s = (t[299] - seq.t0_ns) * 1e-9
    with pytest.raises(DataError, match=rf"3 gap\(s\).*the first, {first_s:.3f} s after the "
                       rf"sequence start \(t_ns {t[299]}\), lasts 0\.105 s"):
        run_msckf(problem)
    problem.imu_gaps = ImuGapOptions(mode=ImuGapMode.BRIDGE)
    res = run_msckf(problem)
    assert [(g.t_ns, round(g.length_s, 3)) for g in res.bridged_gaps] == [
        (t[299], 0.105), (t[899], 0.045), (t[1199], 0.1)]
    assert len(res.t_ns) == s.tracks.num_frames and res.stopped is None
    assert _final_pos_err(s, res) < max(3 * err_nominal, 0.1)


def test_duplicated_and_out_of_order_frames_are_skipped(nominal):
    s, err_nominal = nominal
    tr = s.tracks
    off = tr.frame_slices()
    order = list(range(tr.num_frames))
    order.insert(41, 40)                      # frame 40 twice
    i = order.index(60)
    order[i], order[i + 1] = order[i + 1], order[i]   # frames 60 and 61 swapped
    rows = np.concatenate([np.arange(off[f], off[f + 1]) for f in order])
    new_frame = np.concatenate([np.full(off[f + 1] - off[f], i) for i, f in enumerate(order)])
    bad = FeatureTracks(tr.frame_t_ns[order], new_frame, tr.obs_track[rows], tr.uv_px[rows],
                        tr.xy_norm[rows])
    with pytest.warns(UserWarning, match="out of order"):
        res = _run(s, tracks=bad)
    assert np.all(np.diff(res.t_ns) > 0)
    # The duplicate and the late frame 60 lose their features; every camera stamp
    # still gets an estimate.
    np.testing.assert_array_equal(res.t_ns, s.seq.cam_t_ns)
    assert _final_pos_err(s, res) < max(3 * err_nominal, 0.1)


def test_nan_feature_observations_are_dropped(nominal):
    s, err_nominal = nominal
    tr = s.tracks
    xy = tr.xy_norm.copy()
    xy[tr.obs_track == tr.obs_track[500]] = np.nan       # one whole track
    xy[::97, 1] = np.nan                                 # and scattered ones
    bad = FeatureTracks(tr.frame_t_ns, tr.obs_frame, tr.obs_track, tr.uv_px, xy)
    with pytest.warns(UserWarning, match="NaN"):
        res = _run(s, tracks=bad)
    assert res.diagnostics["nan_observations"] == int(np.isnan(xy).any(1).sum())
    assert np.all(np.isfinite(res.p_WB))
    assert _final_pos_err(s, res) < max(3 * err_nominal, 0.1)


def test_no_features_runs_imu_only():
    s = _sim(3.0, seed=9)
    empty = s.tracks.select(np.zeros(s.tracks.num_obs, bool))
    res = _run(s, tracks=empty)
    assert len(res.t_ns) == empty.num_frames and res.diagnostics["features_used"] == 0
    assert np.all(np.diff(res.cov_diag[:, 6]) > 0)      # position variance only grows


@pytest.mark.parametrize("window,tests", [(10, 1000), (30, 500)])
def test_innovations_are_chi2_distributed_on_consistent_data(window, tests):
    """Data matching the filter's model exactly (``msckf_synth``): the pooled
    statistic ``sum chi2 / sum dof`` of all tested features (gate off: all
    accepted) lies in the 99.9 % band of chi^2(sum dof) / sum dof; with the gate on,
    the rejected fraction lies in the 99.9 % binomial band around 5 %. With the
    default (the paper's) 10 clones and with 30 (a longer window tests each track later
    and less often: fewer, longer tests)."""
    s = msckf_synth.make(10.0, seed=2)
    inn = _run(s, chi2_gate=False, window=window).innovations
    assert inn.accepted.all() and len(inn.chi2) > tests
    assert np.all(np.isin(inn.t_ns, s.tracks.frame_t_ns))
    assert np.all(np.isin(inn.track_id, s.tracks.obs_track))
    D = int(inn.dof.sum())
    lo, hi = chi2.ppf([0.0005, 0.9995], D) / D
    assert lo < inn.chi2.sum() / D < hi, (inn.chi2.sum() / D, lo, hi)

    gated = _run(s, window=window).innovations
    n = len(gated.chi2)
    lo, hi = binom.ppf([0.0005, 0.9995], n, 0.05)
    assert lo <= np.sum(~gated.accepted) <= hi
    np.testing.assert_array_equal(gated.accepted, gated.chi2 <= chi2.ppf(0.95, gated.dof))


def test_planted_pixel_offsets_give_a_large_statistic_and_are_rejected():
    """One track's x coordinate moved by +-5 px on alternate frames (a zig-zag no
    landmark position explains): each of its tests is far beyond chi^2(dof)'s
    1 - 1e-6 quantile and rejected, while the other features stay consistent."""
    s = msckf_synth.make(10.0, seed=2)
    tr = s.tracks
    tid = np.bincount(tr.obs_track).argmax()                  # the longest track
    rows = np.nonzero(tr.obs_track == tid)[0]
    xy = tr.xy_norm.copy()
    xy[rows, 0] += 5.0 / msckf_synth.FX * (-1.0) ** tr.obs_frame[rows]
    bad = FeatureTracks(tr.frame_t_ns, tr.obs_frame, tr.obs_track, tr.uv_px, xy)
    inn = _run(s, tracks=bad).innovations
    mine = inn.track_id == tid
    assert mine.sum() >= 2                                    # tested in several windows
    assert np.all(inn.chi2[mine] > chi2.ppf(1 - 1e-6, inn.dof[mine]))
    assert not inn.accepted[mine].any()
    assert np.mean(inn.accepted[~mine]) > 0.9


def test_zero_velocity_updates_hold_the_still_start():
    """``lbdu simulate`` stands still for its first ~2.6 s; the initial state has a
    zero bias (a static alignment's), so the IMU alone drifts there. The rest test
    fires on (nearly) every still frame after its first ``rest.frames``, and the
    zero-velocity updates keep the error over the rest to a fraction of the drift."""
    seq = simulate(None, "euroc-like", duration_s=6.0, seed=3)
    tracks = simulate_tracks(seq, seed=0, config=SynthConfig(pixel_sigma_px=0.3))
    g = seq.gt.interpolate(np.array([seq.imu.t_ns[0]]))
    x0 = InitialState(int(seq.imu.t_ns[0]), g.R_WB[0], g.v_WB[0], g.p_WB[0], np.zeros(6))
    runs = {name: run_msckf(EstimationProblem(
                seq, bind_raw(seq.imu, seq.noise, "zoh"), tracks, x0,
                from_mapping(EstimatorOptions, {"camera": {"sigma_px": 0.5}, **opts})))
            for name, opts in (("with", {}), ("without", {"rest": {"disparity_px": 0.0}}))}
    gt = seq.gt.interpolate(runs["with"].t_ns)
    still = np.linalg.norm(gt.v_WB, axis=1) < 1e-6
    n_rest = still.sum() - RestOptions().frames
    assert runs["without"].diagnostics["zero_velocity_updates"] == 0
    assert 0.8 * n_rest <= runs["with"].diagnostics["zero_velocity_updates"] <= n_rest + 5
    err = {k: np.linalg.norm(r.p_WB - gt.p_WB, axis=1)[still] for k, r in runs.items()}
    assert err["with"].max() < 0.25 * err["without"].max()
