"""The real EqVIO tracks of V1_01, read without cleaning, and bad-file errors."""

from __future__ import annotations

import numpy as np
import pytest

from lbdu_gtsam.errors import DataError
from lbdu_gtsam.vision import camera
from lbdu_gtsam.vision.eqvio import read_eqvio_tracks

CSV = "feature_tracks_eqvio_30s.csv"


@pytest.fixture(scope="module")
def v101(euroc_root):
    from lbdu_gtsam.io.asl import load_sequence

    seq = load_sequence(euroc_root / "V1_01_easy")
    tracks, meta = read_eqvio_tracks(seq.path / CSV, calib=seq.calib, cam_t_ns=seq.cam_t_ns)
    return seq, tracks, meta


def test_content_as_documented(v101):
    seq, tr, _ = v101
    assert tr.num_frames == 601
    per_frame = np.diff(tr.frame_slices())
    assert per_frame.min() == 12 and per_frame.max() == 38
    assert tr.obs_track.min() == 1 and tr.obs_track.max() == 307
    assert len(np.unique(tr.obs_track)) == 307
    assert np.allclose(np.diff(tr.frame_t_ns) * 1e-9, 0.05, atol=1e-4)  # 20 Hz


def test_stamps_align_with_cam0_timestamps(v101, euroc_root):
    _, tr, _ = v101
    ts = np.loadtxt(euroc_root / "V1_01_easy/mav0/cam0/timestamps.txt", dtype=np.int64)
    assert np.array_equal(tr.frame_t_ns, ts[:601])
    # Unsnapped, the file's decimal seconds are within 1 us of the same stamps.
    raw, _ = read_eqvio_tracks(euroc_root / "V1_01_easy" / CSV)
    assert np.abs(raw.frame_t_ns - ts[:601]).max() < 1000


def test_association_jump_is_kept(v101):
    _, tr, _ = v101
    sl = tr.frame_slices()
    for track in (5, 6, 19, 22):
        rows = np.nonzero(tr.obs_track == track)[0]
        frames = tr.obs_frame[rows]
        step = np.linalg.norm(np.diff(tr.xy_norm[rows], axis=0), axis=1)
        window = (frames[1:] >= 145) & (frames[1:] <= 152) & (np.diff(frames) == 1)
        assert step[window].max() > 0.5, track  # about 1 normalized unit
        assert np.median(step) < 0.05  # smooth elsewhere
    assert sl[-1] == tr.num_obs == 13316


def test_pixels_and_extrinsics(v101):
    seq, tr, meta = v101
    assert meta["uv_px_model"].startswith("given calibration")
    assert np.abs(camera.undistort(seq.calib, tr.uv_px) - tr.xy_norm).max() < 1e-9
    inside = camera.in_image(seq.calib, tr.uv_px)
    assert meta["uv_px_outside_image"] == int((~inside).sum()) and inside.mean() > 0.9
    assert np.abs(meta["T_BC"] - seq.calib.T_BC).max() < 1e-6
    assert meta["camera_fx"] == pytest.approx(seq.calib.intrinsics[0])


def _write(tmp_path, rows):
    header = ("row_type,t_abs,t_rel,seq,frame_idx,landmark_id,gx,gy,gz,ax,ay,az,bgx,bgy,bgz,"
              "bax,bay,baz,u_norm,v_norm,key,value")
    meta = ["meta" + "," * 20 + f"{k},{v}" for k, v in
            (("camera_fx", 458.0), ("camera_fy", 457.0), ("camera_cx", 367.0),
             ("camera_cy", 248.0), ("T_ci_tx", 0), ("T_ci_ty", 0), ("T_ci_tz", 0),
             ("T_ci_qw", 1), ("T_ci_qx", 0), ("T_ci_qy", 0), ("T_ci_qz", 0))]
    p = tmp_path / "tracks.csv"
    p.write_text("\n".join([header, *meta, *rows]) + "\n")
    return p


def _feature(t, frame, lm, x, y):
    return f"vision_feature,{t},0,0,{frame},{lm}," + "," * 12 + f"{x},{y},,"


def test_small_file_without_calibration(tmp_path):
    p = _write(tmp_path, [_feature("100.05", 0, 1, 0.1, 0.2), _feature("100.05", 0, 2, 0.0, 0.0),
                          _feature("100.1", 1, 1, 0.11, 0.2)])
    tr, meta = read_eqvio_tracks(p)
    assert tr.frame_t_ns.tolist() == [100_050_000_000, 100_100_000_000]
    assert meta["uv_px_model"].startswith("meta intrinsics")
    assert np.allclose(tr.uv_px[0], [458.0 * 0.1 + 367.0, 457.0 * 0.2 + 248.0])
    assert np.allclose(meta["T_BC"], np.eye(4))


@pytest.mark.parametrize("rows, match", [
    ([_feature("1.0", 0, 1, 0.1, 0.2)[:-1]], "line 13: expected 22 fields"),
    ([_feature("1.0", 0, 1, "abc", 0.2)], "line 13: expected integer frame_idx"),
    ([_feature("1.0", 0, 1, 0.1, 0.2), _feature("1.0", 0, 1, 0.2, 0.2)], "landmark 1 twice"),
    ([_feature("1.0", 0, 1, 0.1, 0.2), _feature("1.1", 0, 2, 0.2, 0.2)], "two stamps"),
    (["bogus" + "," * 21], "unknown row_type"),
    ([], "no vision_feature rows"),
])
def test_bad_files_raise_data_error(tmp_path, rows, match):
    with pytest.raises(DataError, match=match):
        read_eqvio_tracks(_write(tmp_path, rows))


def test_stamp_far_from_camera_stamps(tmp_path):
    p = _write(tmp_path, [_feature("1.0", 0, 1, 0.1, 0.2)])
    with pytest.raises(DataError, match="ms from the nearest camera stamp"):
        read_eqvio_tracks(p, cam_t_ns=np.array([1_100_000_000, 1_150_000_000]))
