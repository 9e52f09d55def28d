"""KLT front end on the 95 real V1_01 images (camera at rest), and the image shift ramp."""

from __future__ import annotations

import numpy as np
import pytest

from lbdu_gtsam.vision import camera
from lbdu_gtsam.vision.klt import KltTracker, track_klt
from lbdu_gtsam.vision.protocols import ShiftRamp, pixel_shift_px


@pytest.fixture(scope="module")
def v101(euroc_root):
    from lbdu_gtsam.io.asl import load_sequence

    seq = load_sequence(euroc_root / "V1_01_easy")
    assert len(seq.image_paths) == 95
    return seq


def _matched_steps(tr, f0: int, f1: int) -> np.ndarray:
    """Pixel motion (N,2) from frame f0 to f1 of the tracks seen in both."""
    sl = tr.frame_slices()
    a, b = slice(sl[f0], sl[f0 + 1]), slice(sl[f1], sl[f1 + 1])
    _, ia, ib = np.intersect1d(tr.obs_track[a], tr.obs_track[b], return_indices=True)
    return tr.uv_px[b][ib] - tr.uv_px[a][ia]


def test_tracks_on_still_camera_are_long_and_steady(v101):
    n = len(v101.image_paths)
    tracker = KltTracker(v101.calib)
    tr = tracker.run(v101.image_paths, v101.cam_t_ns[:n])
    tr.check("klt")
    per_frame = np.diff(tr.frame_slices())
    assert per_frame.min() >= 100 and per_frame.max() <= 150
    lengths = np.array(list(tr.track_lengths().values()))
    assert np.median(lengths) >= 80
    steps = np.concatenate([np.linalg.norm(_matched_steps(tr, f - 1, f), axis=1)
                            for f in range(1, n)])
    assert np.median(steps) < 0.5
    assert np.abs(camera.distort(v101.calib, tr.xy_norm) - tr.uv_px).max() < 1e-6
    print(f"KLT on {n} V1_01 images: {1e3 * np.mean(tracker.frame_time_s):.2f} ms/frame, "
          f"median track length {np.median(lengths):.0f}, median step {np.median(steps):.3f} px")


def test_image_shift_ramp_is_seen_by_the_tracker(v101):
    # A ramp from 1 s to 3 s reaching 10 px: the camera is still, so the tracked pixels
    # must move right by the ramp's value and nothing else.
    n = len(v101.image_paths)
    t_ns = v101.cam_t_ns[:n]
    ramp = ShiftRamp(start_s=1.0, duration_s=2.0, period_s=100.0, max_px=10.0)
    plain = track_klt(v101.image_paths, t_ns, v101.calib)
    shifted = track_klt(v101.image_paths, t_ns, v101.calib, distortion=ramp, t0_ns=int(t_ns[0]))
    t_s = (t_ns - t_ns[0]) * 1e-9
    f1 = int(np.argmax(t_s >= 2.9))
    expected = pixel_shift_px(t_s[f1], ramp) - pixel_shift_px(t_s[10], ramp)
    assert expected > 8.0
    moved = np.median(_matched_steps(shifted, 10, f1), axis=0)
    still = np.median(_matched_steps(plain, 10, f1), axis=0)
    assert moved[0] - still[0] == pytest.approx(expected, abs=0.2)
    assert abs(moved[1] - still[1]) < 0.2


def _checkerboard(w: int = 160, h: int = 120, cell: int = 20) -> np.ndarray:
    """8-bit checkerboard, offset so inner corners also lie 4 px from the top and left edges."""
    v, u = np.mgrid[0:h, 0:w]
    return ((((u + cell - 4) // cell + (v + cell - 4) // cell) % 2) * 255).astype(np.uint8)


@pytest.mark.parametrize("border_px", [0.0, 8.0])
def test_detection_respects_the_border_including_zero(border_px):
    from lbdu_gtsam.sim.presets import EUROC_CAM0
    from lbdu_gtsam.vision.klt import KltConfig

    image = _checkerboard()
    cfg = KltConfig(max_features=100, min_distance_px=5.0, border_px=border_px)
    ids, uv = KltTracker(EUROC_CAM0, cfg).track(image, 0)
    h, w = image.shape
    assert len(ids) > 20  # a 0 px border once masked out the whole image
    edge = np.minimum.reduce([uv[:, 0], uv[:, 1], w - 1 - uv[:, 0], h - 1 - uv[:, 1]])
    assert edge.min() >= border_px
    if border_px == 0.0:
        assert edge.min() < 8.0  # the corners 4 px in are found
