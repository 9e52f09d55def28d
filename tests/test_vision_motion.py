"""Rest detection (``lbdu_gtsam.vision.motion``), shared by the MSCKF and the smoother."""

from __future__ import annotations

import numpy as np
import pytest

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.msckf import MsckfOptions
from lbdu_gtsam.options import EstimatorOptions, from_mapping
from lbdu_gtsam.sim.simulate import simulate
from lbdu_gtsam.vision.motion import (RestOptions, at_rest, matched_observations, rest_frames,
                                      rest_threshold_px)
from lbdu_gtsam.vision.synth import SynthConfig, simulate_tracks
from lbdu_gtsam.vision.tracks import FeatureTracks

FX = 400.0


def shifted(n: int, shift_px: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` random normalized points and the same points moved by ``shift_px`` pixels
    in random directions."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.5, 0.5, (n, 2))
    a = rng.uniform(0, 2 * np.pi, n)
    return xy, xy + shift_px / FX * np.c_[np.cos(a), np.sin(a)]


def test_threshold_is_twice_the_pixel_noise_or_the_floor():
    assert rest_threshold_px(1.0, 0.5) == 2.0
    assert rest_threshold_px(0.1, 0.5) == 0.5


@pytest.mark.parametrize("shift_px,expected", [(1.9, True), (2.1, False), (0.0, True)])
def test_median_displacement_against_the_threshold(shift_px, expected):
    then, now = shifted(20, shift_px)
    assert at_rest(then, now, FX, sigma_px=1.0) is expected
    # Half the tracks moving far (e.g. outliers or a moving object) do not change the median.
    now[:9] += 50.0 / FX
    assert at_rest(then, now, FX, sigma_px=1.0) is expected


def test_too_few_tracks_are_not_rest():
    then, now = shifted(9, 0.0)
    assert not at_rest(then, now, FX, sigma_px=1.0, rest=RestOptions(min_tracks=10))
    assert at_rest(then, now, FX, sigma_px=1.0, rest=RestOptions(min_tracks=9))
    assert not at_rest(np.zeros((0, 2)), np.zeros((0, 2)), FX, sigma_px=1.0,
                   rest=RestOptions(min_tracks=0))


def test_observations_are_matched_by_track_id():
    # Frame 0: tracks 5, 2, 9; frame 1: tracks 9, 7, 5 (7 is new, 2 was lost).
    xy = np.array([[0.5, 0], [0.2, 0], [0.9, 0], [0.91, 0], [0.7, 0], [0.51, 0]])
    tracks = FeatureTracks(np.array([0, 50_000_000]), np.array([0, 0, 0, 1, 1, 1]),
                           np.array([5, 2, 9, 9, 7, 5]), xy * FX, xy)
    then, now = matched_observations(tracks, 0, 1)
    np.testing.assert_array_equal(then[:, 0], [0.5, 0.9])
    np.testing.assert_array_equal(now[:, 0], [0.51, 0.91])


def test_fires_only_while_the_simulated_platform_stands_still():
    seq = simulate(None, "euroc-like", duration_s=5.0, seed=3)
    tracks = simulate_tracks(seq, seed=0, config=SynthConfig(pixel_sigma_px=0.3))
    rest = rest_frames(tracks, seq.calib.intrinsics[0], sigma_px=0.5)
    gt = seq.gt.interpolate(tracks.frame_t_ns)
    speed = np.linalg.norm(gt.v_WB, axis=1)
    # Every frame called rest is still (a frame into the motion moves < 2 mm/s) ...
    assert rest.any() and speed[rest].max() < 2e-3
    # ... and nearly every still frame with 5 frames of history is called rest.
    still = speed < 1e-6
    still[:5] = False
    assert rest[still].mean() > 0.9
    assert not rest[:5].any()


def test_one_rest_section_for_both_estimators_and_no_old_flat_keys():
    opts = from_mapping(EstimatorOptions, {"rest": {"frames": 12, "sigma_mps": 0.05},
                                           "smoother": {"zupt_between": False}})
    assert opts.rest == RestOptions(frames=12, sigma_mps=0.05)
    assert opts.smoother.zupt_between is False and opts.msckf == MsckfOptions()
    assert not from_mapping(RestOptions, {"disparity_px": 0.0}).enabled
    with pytest.raises(DataError, match="unknown key 'zupt_frames'; valid keys: msckf, smoother"):
        from_mapping(EstimatorOptions, {"zupt_frames": 12})
