"""Outage and distortion protocols (paper Sec. V-C, V-D) on any track source."""

from __future__ import annotations

import numpy as np
import pytest

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.sim.presets import EUROC_CAM0 as EUROC
from lbdu_gtsam.vision import camera
from lbdu_gtsam.vision.protocols import (PAPER_RAMP, ShiftRamp, apply_distortion, apply_outage,
                                         apply_protocols, parse_distortion, parse_outage,
                                         pixel_shift_px, shift_image)
from lbdu_gtsam.vision.tracks import FeatureTracks

T0 = 1_403_636_579_758_555_392


def _tracks(duration_s: float = 70.0, n: int = 30, seed: int = 0) -> FeatureTracks:
    """n long-lived tracks at 20 Hz, starting 0.02 s after T0, random pixels in the centre."""
    rng = np.random.default_rng(seed)
    t_ns = T0 + 20_000_000 + np.arange(int(duration_s * 20)) * 50_000_000
    frame = np.repeat(np.arange(len(t_ns)), n)
    track = np.tile(np.arange(n), len(t_ns))
    uv = rng.uniform([100, 80], [650, 400], (len(frame), 2))
    return FeatureTracks(t_ns, frame, track, uv, camera.undistort(EUROC, uv))


@pytest.mark.parametrize("t_s, shift", [(0.0, 0.0), (14.9, 0.0), (15.0, 0.0), (17.5, 5.0),
                                        (19.99, 9.98), (20.0, 0.0), (25.0, 0.0), (30.0, 0.0),
                                        (32.5, 5.0), (47.5, 5.0), (51.0, 0.0)])
def test_paper_ramp_values(t_s, shift):
    assert pixel_shift_px(t_s) == pytest.approx(shift, abs=1e-9)


def test_ramp_is_linear_within_a_window():
    t = np.linspace(30.0, 34.99, 50)
    assert np.allclose(pixel_shift_px(t), 2.0 * (t - 30.0))
    # 10 px at fx = 458.654 is about 1.25 degrees (the paper's figure).
    assert np.degrees(np.arctan(10.0 / 458.654)) == pytest.approx(1.25, abs=0.01)


def test_outage_removes_every_frame_inside():
    tr = _tracks()
    out = apply_outage(tr, 50.0, 10.0, T0)
    t = (out.frame_t_ns - T0) * 1e-9
    t_all = (tr.frame_t_ns - T0) * 1e-9
    assert not np.any((t >= 50.0) & (t < 60.0))
    assert np.array_equal(out.frame_t_ns, tr.frame_t_ns[(t_all < 50.0) | (t_all >= 60.0)])
    out.check("outage")
    # Outside the window the observations are untouched; tracks do not cross the outage.
    before = out.obs_frame < np.searchsorted(t, 50.0)
    assert np.array_equal(out.uv_px[before], tr.uv_px[: before.sum()])
    assert not np.intersect1d(out.obs_track[before], out.obs_track[~before]).size
    assert out.num_obs == tr.num_obs - 200 * 30


def test_distortion_shifts_pixels_and_keeps_xy_consistent():
    tr = _tracks()
    out = apply_distortion(tr, EUROC, T0)
    assert out.num_obs == tr.num_obs  # the centre region stays inside the image
    t = (out.frame_t_ns[out.obs_frame] - T0) * 1e-9
    du = out.uv_px - tr.uv_px
    assert np.allclose(du[:, 1], 0.0) and np.allclose(du[:, 0], pixel_shift_px(t))
    assert du[np.isclose(t, 17.52), 0] == pytest.approx(5.04)
    assert np.abs(camera.distort(EUROC, out.xy_norm) - out.uv_px).max() < 1e-6
    shifted = du[:, 0] > 0
    assert np.all(np.abs(out.xy_norm[shifted, 0] - tr.xy_norm[shifted, 0]) > 0)


def test_distortion_drops_points_pushed_out_of_the_image():
    uv = np.array([[748.0, 200.0], [300.0, 200.0]])
    t_ns = np.array([T0 + 19_000_000_000])
    tr = FeatureTracks(t_ns, np.zeros(2, np.int64), np.arange(2), uv, camera.undistort(EUROC, uv))
    out = apply_distortion(tr, EUROC, T0)
    assert out.obs_track.tolist() == [1] and out.uv_px[0, 0] == pytest.approx(308.0)


def test_protocols_compose_in_either_order():
    tr = _tracks()
    both = apply_protocols(tr, EUROC, T0, outage="50:10", distortion="paper")
    other = apply_distortion(apply_outage(tr, 50.0, 10.0, T0), EUROC, T0, PAPER_RAMP)
    for name in ("frame_t_ns", "obs_frame", "obs_track", "uv_px", "xy_norm"):
        assert np.array_equal(getattr(both, name), getattr(other, name))
    assert apply_protocols(tr, EUROC, T0) is tr


def test_shift_image_moves_content_right():
    img = np.zeros((480, 752), np.uint8)
    img[200:210, 300:310] = 255
    out = shift_image(img, 4.0)
    cols = np.nonzero(out.max(axis=0))[0]
    assert cols.min() == 304 and cols.max() == 313
    assert shift_image(img, 0.0) is img


def test_parsing():
    assert parse_outage("50:10") == (50.0, 10.0)
    assert parse_distortion("paper") == PAPER_RAMP
    assert parse_distortion("10:2:20:4") == ShiftRamp(10.0, 2.0, 20.0, 4.0)
    for bad in ("50", "a:b", "50:0", "-1:5", "1:2:3"):
        with pytest.raises(DataError, match="--outage"):
            parse_outage(bad)
    for bad in ("wobble", "1:5:3:2"):
        with pytest.raises(DataError, match="--distortion"):
            parse_distortion(bad)
