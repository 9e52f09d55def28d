"""Keyframe schedule of the smoother and the batch (``graph.keyframe_schedule``)."""

import numpy as np

from lbdu_gtsam.factors.preintegration import imu_params, imu_segments, preintegrate
from lbdu_gtsam.imu_model import fixed_noise_psd
from lbdu_gtsam.smoother.graph import GraphOptions, keyframe_schedule
from lbdu_gtsam.types import EUROC_NOISE, ImuSamples

MS = 1_000_000


def test_a_one_sample_interval_has_a_singular_covariance():
    """Why the schedule keeps a minimum gap: one IMU sample drives dv and dp through
    the same accel noise, so the 9x9 factor covariance has rank 6; two samples suffice."""
    t = np.arange(4) * 5 * MS
    imu = ImuSamples(t, np.tile([0.1, -0.2, 0.3], (4, 1)), np.tile([0.0, 0.0, 9.81], (4, 1)))
    psd = fixed_noise_psd(EUROC_NOISE, 4)
    ranks = []
    for n in (1, 2):
        seg = imu_segments(t, 0, n * 5 * MS)
        cov = preintegrate(imu, seg, psd[seg.k], bias_hat_ga=np.zeros(6),
                           params=imu_params()).preintMeasCov()
        s = np.linalg.svd(cov, compute_uv=False)
        ranks.append(int((s > s[0] * 1e-12).sum()))
    assert ranks == [6, 9]


def test_no_keyframe_within_the_minimum_gap_of_the_start_or_the_end():
    opts = GraphOptions()
    t0 = 1000 * MS
    frames = t0 + 5 * MS + np.arange(40) * 50 * MS  # camera 5 ms after the start, 20 Hz
    t_end = int(frames[-1] + 5 * MS)
    kf_t, frame_kf = keyframe_schedule(frames, t0, t_end, opts)
    gaps = np.diff(kf_t)
    assert kf_t[0] == t0 and gaps.min() >= opts.min_keyframe_gap_s * 1e9
    # the frame 5 ms after the start is skipped; every 4th from the next one on is a keyframe
    assert frame_kf[0] == -1 and kf_t[1] == frames[1]
    assert np.array_equal(kf_t, np.r_[t0, frames[1::4], t_end])
    assert np.array_equal(kf_t[frame_kf[frame_kf >= 0]], frames[frame_kf >= 0])
    # a closing stamp within the gap of the last keyframe adds none
    kf_t2, _ = keyframe_schedule(frames, t0, int(frames[37] + 10 * MS), opts)
    assert kf_t2[-1] == frames[37]
    # no frames at all: evenly spaced IMU-only keyframes up to the end
    kf_t3, _ = keyframe_schedule(None, t0, t0 + 1000 * MS, opts)
    assert kf_t3[-1] == t0 + 1000 * MS and np.diff(kf_t3).max() <= opts.max_keyframe_gap_s * 1e9
