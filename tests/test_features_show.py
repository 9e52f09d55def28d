"""``lbdu features show``: one frame's tracks with trails, over the image where one exists."""

from __future__ import annotations

import numpy as np

from lbdu_gtsam.cli import main
from lbdu_gtsam.vision.show import frame_tracks, image_at
from lbdu_gtsam.vision.store import save_tracks
from lbdu_gtsam.vision.tracks import FeatureTracks

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _tracks() -> FeatureTracks:
    """4 frames; track 7 in all, track 3 from frame 1, track 9 only in frame 0.
    Pixels encode (track, frame): u = 10 track + frame, v = 100 + frame."""
    rows = [(0, 7), (0, 9), (1, 3), (1, 7), (2, 3), (2, 7), (3, 3), (3, 7)]
    f = np.array([r[0] for r in rows])
    tid = np.array([r[1] for r in rows])
    uv = np.c_[10.0 * tid + f, 100.0 + f]
    t_ns = 1_000_000_000 + 50_000_000 * np.arange(4, dtype=np.int64)
    return FeatureTracks(t_ns, f, tid, uv, uv / 500.0, tid == 3)


def test_trails_hold_each_current_track_back_over_the_trail_length():
    ft = frame_tracks(_tracks(), 3, trail=2, where="mem")
    assert ft.track_ids.tolist() == [3, 7]
    np.testing.assert_array_equal(ft.uv_px, [[33.0, 103.0], [73.0, 103.0]])
    # frames 1..3 for both; track 9 ended before and is not drawn
    np.testing.assert_array_equal(ft.trails[0], [[31, 101], [32, 102], [33, 103]])
    np.testing.assert_array_equal(ft.trails[1], [[71, 101], [72, 102], [73, 103]])
    assert ft.outlier.tolist() == [True, False]
    assert len(frame_tracks(_tracks(), 1, trail=0, where="mem").trails[1]) == 1


def test_show_writes_a_png_and_names_the_frame_out_of_range(tmp_path, capsys):
    path = tmp_path / "tracks.npz"
    save_tracks(path, _tracks())
    out = tmp_path / "frame.png"
    assert main(["features", "show", str(path), "--frame", "2", "--out", str(out)]) == 0
    assert out.stat().st_size > 1000 and out.read_bytes()[:8] == PNG_MAGIC
    assert "frame 2" in capsys.readouterr().out
    assert main(["features", "show", str(path), "--frame", "4", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--frame" in err and "4 frames" in err and "0..3" in err and "Traceback" not in err


def test_the_image_is_the_one_stamped_like_the_frame(tmp_path):
    import cv2

    paths = []
    for k in range(2):
        paths.append(tmp_path / f"{k}.png")
        cv2.imwrite(str(paths[-1]), np.full((4, 6), 50 * (k + 1), np.uint8))
    stamps = np.array([10, 20, 30], dtype=np.int64)  # the third stamp has no image
    assert image_at(paths, stamps, 20)[0, 0] == 100
    assert image_at(paths, stamps, 30) is None and image_at(paths, stamps, 15) is None
