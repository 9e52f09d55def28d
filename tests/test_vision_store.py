"""Track files: round trips and validation on load."""

from __future__ import annotations

import numpy as np
import pytest

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.vision.store import CSV_HEADER, load_tracks, save_tracks
from lbdu_gtsam.vision.tracks import FeatureTracks


def _tracks(outliers: bool) -> FeatureTracks:
    rng = np.random.default_rng(1)
    t_ns = 1_403_715_273_262_142_976 + np.arange(5) * 50_000_000
    frame = np.array([0, 0, 1, 3, 3, 3, 4])  # frame 2 has no observation
    track = np.array([4, 7, 4, 4, 7, 9, 9])
    uv = rng.uniform(0, 700, (7, 2))
    xy = rng.normal(size=(7, 2))
    flags = np.array([0, 1, 0, 0, 1, 0, 0], bool) if outliers else None
    return FeatureTracks(t_ns, frame, track, uv, xy, flags)


@pytest.mark.parametrize("suffix", [".npz", ".csv"])
@pytest.mark.parametrize("outliers", [False, True])
def test_round_trip_is_exact(tmp_path, suffix, outliers):
    tr = _tracks(outliers)
    save_tracks(tmp_path / f"t{suffix}", tr)
    back = load_tracks(tmp_path / f"t{suffix}")
    for name in ("frame_t_ns", "obs_frame", "obs_track", "uv_px", "xy_norm"):
        assert np.array_equal(getattr(back, name), getattr(tr, name)), name
    assert (back.obs_outlier is None) == (not outliers)
    if outliers:
        assert np.array_equal(back.obs_outlier, tr.obs_outlier)
    assert back.num_frames == 5 and np.diff(back.frame_slices())[2] == 0


def _csv(tmp_path, rows):
    p = tmp_path / "bad.csv"
    p.write_text("\n".join([",".join(CSV_HEADER), *rows]) + "\n")
    return p


@pytest.mark.parametrize("rows, match", [
    (["100,1,1,2,0.1,0.2,", "90,1,1,2,0.1,0.2,"], "line 3, field 't_ns': stamps go backwards"),
    (["100,1,1,2,0.1,0.2,", "100,1,3,2,0.1,0.2,"], "each track id at most once per frame"),
    (["100,1,1,2,0.1"], "line 2: expected 7 fields"),
    (["1e2,1,1,2,0.1,0.2,"], "expected an integer stamp"),
    (["100,x,1,2,0.1,0.2,"], "line 2: expected an integer track"),
    (["100,1,1,2,0.1,nan,"], "field 'xy_norm': expected finite"),
    (["100,1,1,2,0.1,0.2,1", "110,1,1,2,0.1,0.2,"], "outlier flags given for some rows"),
    # The flag is exactly 0 or 1: no other integer passes as true.
    (["100,1,1,2,0.1,0.2,2"], "line 2: .*outlier flag 0/1 or empty"),
    (["100,1,1,2,0.1,0.2,-1"], "line 2: .*outlier flag 0/1 or empty"),
    (["100,1,1,2,0.1,0.2,01"], "line 2: .*outlier flag 0/1 or empty"),
])
def test_bad_csv(tmp_path, rows, match):
    with pytest.raises(DataError, match=match):
        load_tracks(_csv(tmp_path, rows))


def test_bad_npz_and_paths(tmp_path):
    tr = _tracks(False)
    arrays = {n: getattr(tr, n) for n in ("frame_t_ns", "obs_frame", "obs_track", "uv_px", "xy_norm")}
    np.savez(tmp_path / "noformat.npz", **arrays)
    with pytest.raises(DataError, match="field 'format'"):
        load_tracks(tmp_path / "noformat.npz")
    arrays["obs_frame"] = arrays["obs_frame"][::-1].copy()
    np.savez(tmp_path / "unsorted.npz", format=np.array("lbdu-feature-tracks-1"), **arrays)
    with pytest.raises(DataError, match="sorted by frame"):
        load_tracks(tmp_path / "unsorted.npz")
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(DataError, match="not a readable .npz"):
        load_tracks(tmp_path / "junk.npz")
    with pytest.raises(DataError, match="file not found"):
        load_tracks(tmp_path / "missing.npz")
    with pytest.raises(DataError, match="expected .npz or .csv"):
        save_tracks(tmp_path / "t.txt", tr)
